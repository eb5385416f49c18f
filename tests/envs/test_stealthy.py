"""The attacks that know the defender (docs/attacks.md): ``stealthy`` keeps the detector's
statistic below its fraction of the threshold, ``covert`` shows the defender the
attack-free measurement; their knowledge and fraction are checked; they draw from their
own streams only."""

from __future__ import annotations

import pytest
import torch

from cps_bench.config.scenarios import DEFAULT_HELDOUT, HELDOUT
from cps_bench.config.schema import load, trained_attacks
from cps_bench.controllers.assembly import make_env
from cps_bench.envs.plants import nominal_model
from cps_bench.runner.cli import precheck
from tests.envs.test_streams import MIX, SHORT, _draws, _same

# the nominal plant without noise, loss or load: the one-step forecasts of the attacks are
# exact there, and a given threshold and scale (no calibration on a noise-free loop)
NOMINAL = ["channel=ideal", "plant.tau_std=0", "disturbance=none", "controller=mpc"]
GIVEN = ["detector.sigma=0.01", "detector.threshold=5"]


def _rollout(overrides: list[str], B: int = 6, seed: int = 4):
    cfg = load(overrides)
    env = make_env(cfg, B, seed=seed)
    zeros = torch.zeros(env.action_spec.shape, dtype=env.action_spec.dtype)
    td = env.rollout(
        cfg.episode.steps, lambda td: td.set("action", zeros), break_when_any_done=False
    )
    return td["next"]


def _cusum(z: list[float], nu: float) -> list[float]:
    g_pos = g_neg = 0.0
    out = []
    for x in z:
        g_pos, g_neg = max(0.0, g_pos + x - nu), max(0.0, g_neg - x - nu)
        out.append(max(g_pos, g_neg))
    return out


def _chi2(z: list[float], window: int) -> list[float]:
    return [sum(x * x for x in z[max(0, k - window + 1) : k + 1]) for k in range(len(z))]


@pytest.mark.parametrize(
    ("kind", "target"),
    [("cusum", "sensor"), ("chi2", "actuator"),  # the other two pairs: make test-slow
     pytest.param("cusum", "actuator", marks=pytest.mark.slow),
     pytest.param("chi2", "sensor", marks=pytest.mark.slow)],
)  # fmt: skip
def test_the_statistic_stays_below_its_fraction_of_the_threshold(kind, target):
    """By hand: the statistic recomputed from the detector's residuals stays at most
    ``stealthy_fraction · h`` in every episode and step, no alarm, while the blind attacker
    with the same bias is caught."""
    over = [*NOMINAL, *GIVEN, f"detector={kind}", "attack=stealthy", f"attack.target={target}"]
    f, h = 0.5, 5.0
    nxt = _rollout([*over, f"attack.stealthy_fraction={f}"])
    z, win = nxt["detector", "z"].double(), nxt["attack", "active"]
    assert win.any(-1).all()
    if target == "actuator":
        # an actuator attacker cannot take back a residual with the input at a bound (the
        # reference steps down, the command is 0): those steps are out of its reach
        u = nxt["plant", "u"]
        reach = (u > 0.0) & (u < 10.0)
        assert reach[win].float().mean() > 0.9
        win = win & reach
    for b in range(z.shape[0]):
        zb = z[b].tolist()
        stat = _cusum(zb, 0.25) if kind == "cusum" else _chi2(zb, 10)
        stat = torch.tensor(stat, dtype=torch.float64)
        calm = nxt["detector", "alarm"][b].cumsum(-1) == 0  # until an alarm (after the window)
        got = nxt["detector", "stat"][b].double()
        torch.testing.assert_close(got[calm], stat[calm], rtol=1e-5, atol=1e-5)
        # inside the window (its end, where the bias leaves at once, is not hidden)
        assert stat[win[b]].max() <= f * h + 1e-4  # float32 rounding of the measurement
        assert stat[win[b]].max() >= 0.9 * f * h  # it uses the room it has
    assert not nxt["detector", "alarm"][win].any()
    blind = _rollout([*over, "attack.stealthy_knows=none"])
    assert blind["detector", "alarm"][blind["attack", "active"]].any()


def test_the_sensor_attack_is_exact_on_the_noisy_lossy_loop():
    """With noise, loss, delays and loads the sensor attacker still replicates the detector
    exactly: the statistic never passes the fraction, and the bias gets through."""
    nxt = _rollout(["controller=mpc", "detector=cusum", "detector.sigma=0.05",
                    "detector.threshold=20", "attack=stealthy"], B=8)  # fmt: skip
    active = nxt["attack", "active"]
    # before the window a false alarm is possible; the attack itself raises none
    assert nxt["detector", "stat"][active].max() <= 10.0 + 1e-3
    alarm_before = (nxt["detector", "alarm"] & ~active).cumsum(-1) > 0
    assert not (nxt["detector", "alarm"] & active & ~alarm_before).any()
    dev = (nxt["y_meas"] - nxt["plant", "y"])[active]
    assert dev.max() > 0.9  # up to the bias 1.0 (plus the channel's noise)


def test_without_a_detector_the_stealthy_attack_is_its_bias():
    """The bias, and with ``stealthy_exit`` (3 s) its fade over the window's last 30 steps."""
    over = ["channel=ideal", "controller=pid", "attack=stealthy"]
    nxt = _rollout([*over, "attack.stealthy_exit=0"], B=3)
    active = nxt["attack", "active"]
    torch.testing.assert_close(
        (nxt["y_meas"] - nxt["plant", "y"])[active], torch.ones(int(active.sum()))
    )
    nxt = _rollout(over, B=3)
    dev = (nxt["y_meas"] - nxt["plant", "y"])[0][nxt["attack", "active"][0]]
    want = torch.ones_like(dev)
    want[-30:] = torch.arange(30, 0, -1) / 30.0
    torch.testing.assert_close(dev, want, atol=1e-5, rtol=0)


@pytest.mark.parametrize(
    "detector", [[], pytest.param(["detector=cusum", *GIVEN], marks=pytest.mark.slow)]
)
def test_the_covert_measurement_is_the_nominal_models_attack_free_prediction(detector):
    """On the nominal plant the covert attack's measurement inside the window equals the
    attack-free run's, which is the nominal model's prediction by hand; the true output
    is driven away. With a detector (the transforms' step) as without (the fast step)."""
    att = _rollout([*NOMINAL, *detector, "attack=covert"])
    free = _rollout([*NOMINAL, *detector, "attack=none"])
    win = att["attack", "active"]
    assert win.any()
    torch.testing.assert_close(att["y_meas"][win], free["y_meas"][win], atol=1e-5, rtol=0)
    assert (att["plant", "y"] - free["plant", "y"]).abs().max() > 0.5
    # the nominal model by hand on the attack-free inputs: x_{k+1} = a x_k + b u_k
    m = nominal_model(load(NOMINAL).plant)
    a, b = float(m.A[0, 0]), float(m.B[0, 0])
    u, y = free["plant", "u"].double(), free["plant", "y"].double()
    x = torch.zeros(u.shape[0], dtype=torch.float64)  # plant.x0 = 0 at the reset
    pred = []
    for k in range(u.shape[1]):
        x = a * x + b * u[:, k]
        pred.append(x)
    torch.testing.assert_close(torch.stack(pred, -1), y, atol=1e-4, rtol=0)
    # blind: the same injection shows in the measurement
    blind = _rollout([*NOMINAL, *detector, "attack=covert", "attack.covert_knows=none"])
    assert (blind["y_meas"] - free["y_meas"])[win].abs().max() > 0.3


@pytest.mark.parametrize(
    "args, key, message",
    [
        (["attack=stealthy", "attack.stealthy_fraction=0"], "attack.stealthy_fraction", "(0, 1)"),
        (["attack=stealthy", "attack.stealthy_fraction=1.0"], "attack.stealthy_fraction", "(0, 1)"),
        (["attack=stealthy", "attack.stealthy_knows=model"], "attack.stealthy_knows", "cannot use"),
        (["attack=stealthy", "attack.stealthy_knows=all"], "attack.stealthy_knows", "one of"),
        (["attack=covert", "attack.covert_knows=detector"], "attack.covert_knows", "cannot use"),
        (["attack=covert", "attack.target=sensor"], "attack.target", "actuator only"),
        (["attack=stealthy", "attack.stealthy_rate=-1"], "attack.stealthy_rate", ">= 0"),
    ],
)
def test_bad_input_is_one_line_naming_the_key(args, key, message):
    err = precheck(args, store=False)
    assert err is not None and "\n" not in err
    assert err.startswith(f"{key}=")
    assert message in err


def test_held_out_outside_the_training_mix_and_the_default_suite():
    assert "stealthy" not in trained_attacks() and "covert" not in trained_attacks()
    assert {"stealthy", "stealthy_act", "covert"} <= set(HELDOUT)
    assert not {"stealthy", "stealthy_act", "covert"} & set(DEFAULT_HELDOUT)
    assert load([]).eval.heldout == list(DEFAULT_HELDOUT)


def test_the_stealthy_draws_come_from_its_own_stream():
    before = _draws(SHORT, MIX)
    mixed = _draws(SHORT, [*MIX, "stealthy"])
    assert "attack.stealthy" in mixed and "attack.stealthy" not in before
    _same(mixed, before, [s for s in before if s != "attack"])
