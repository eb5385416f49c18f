"""The registered plants: dynamics against an independent integration, the models the
controllers design with, the Kalman filter, and what each plant refuses."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from cps_bench.config import base as schemas
from cps_bench.config.registry import PLANTS
from cps_bench.config.schema import ConfigError, EpisodeConfig, load
from cps_bench.controllers.assembly import make_env
from cps_bench.controllers.base import controller_of
from cps_bench.controllers.estimator import KalmanFilter, kalman_gain
from cps_bench.controllers.pid import simc_gains
from cps_bench.envs.plants import LinearModel, nominal_model, simc_model
from cps_bench.envs.plants.lpv import LPVPlant, PlantConfig
from cps_bench.envs.plants.second_order import SecondOrderConfig, SecondOrderPlant
from cps_bench.envs.plants.tank import TankConfig, TankPlant, tank_step


def rk4(f, x: np.ndarray, T: float, n: int) -> np.ndarray:
    """``n`` RK4 steps of ``ẋ = f(x)`` over ``T`` (an independent, fine integration)."""
    dt = T / n
    for _ in range(n):
        k1 = f(x)
        k2 = f(x + 0.5 * dt * k1)
        k3 = f(x + 0.5 * dt * k2)
        k4 = f(x + dt * k3)
        x = x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def fixed(env, steps: int = 300):
    """A rollout of the fixed controller (zero action: its parameters stay at the start)."""
    zero = torch.zeros(env.action_spec.shape)
    return env.rollout(steps, policy=lambda td: td.set("action", zero), break_when_any_done=False)


def drive(env, inputs: np.ndarray) -> np.ndarray:
    """The true outputs ``y_1 .. y_N`` of ``env`` (batch 1) for the inputs ``u_0 .. u_{N-1}``."""
    td = env.reset()
    ys = []
    for u in inputs:
        td = env.step(td.set("action", torch.tensor([[u]], dtype=env.dtype)))["next"]
        ys.append(float(td["plant", "y"][0]))
    return np.array(ys)


def test_the_plants_are_registered_in_order():
    assert PLANTS.names() == ("lpv", "second_order", "tank")
    assert load([]).plant == PlantConfig()  # plant=lpv stays the default


def test_second_order_zoh_matches_a_fine_integration_of_the_two_lags():
    env = SecondOrderPlant(
        SecondOrderConfig(), EpisodeConfig(steps=60), num_envs=1, dtype=torch.float64
    )
    env.set_seed(3)
    rng = np.random.default_rng(0)
    inputs = rng.uniform(0.0, 4.0, 60)
    ys = drive(env, inputs)
    t1, t2 = float(env.st.tau1[0]), float(env.st.tau2[0])
    assert abs(t1 - 2.0) > 1e-3 and abs(t2 - 0.5) > 1e-3  # drawn, not the nominal values
    K, Ts = 1.5, 0.1
    x, want = np.zeros(2), []
    for u in inputs:
        x = rk4(lambda s, u=u: np.array([(K * u - s[0]) / t1, (s[0] - s[1]) / t2]), x, Ts, 200)
        want.append(x[1])
    np.testing.assert_allclose(ys, want, rtol=0, atol=1e-9)
    assert np.ptp(ys) > 1.0  # the test drives the plant through a range


def test_second_order_true_model_is_the_step_that_acts():
    env = SecondOrderPlant(
        SecondOrderConfig(), EpisodeConfig(steps=20), num_envs=3, dtype=torch.float64
    )
    td = env.reset()
    for _ in range(4):
        td = env.step(td.set("action", torch.full((3, 1), 2.0, dtype=torch.float64)))["next"]
    m = env.true_model()
    x = env.true_state()
    assert x.shape == (3, 2) and x.dtype == torch.float64
    u = torch.tensor([1.0, 3.0, 5.0], dtype=torch.float64)
    td = env.step(td.set("action", u.unsqueeze(-1)))["next"]
    pred = (m["A"] @ x.unsqueeze(-1) + m["B"] * u.view(3, 1, 1)).squeeze(-1)
    torch.testing.assert_close(env.st.x, pred, rtol=0, atol=1e-12)
    torch.testing.assert_close(td["plant", "y"], (m["C"] @ pred.unsqueeze(-1)).view(3))
    assert float((m["A"][0] - m["A"][1]).abs().max()) > 1e-4  # per-episode parameters


def test_second_order_nominal_model_and_simc():
    cfg = SecondOrderConfig()
    m = SecondOrderPlant.nominal_model(cfg)
    assert m.n == 2 and not m.state_is_output and not m.is_affine
    assert m.dc_gain() == pytest.approx(1.5, rel=1e-12)
    # the continuous poles -1/τ1, -1/τ2 map to exp(-Ts/τ)
    np.testing.assert_allclose(
        np.sort(np.linalg.eigvals(m.A).real), np.sort([math.exp(-0.1 / 0.5), math.exp(-0.1 / 2)])
    )
    # Skogestad's second-order rule: Kc = τ1/(K(τc+θ)), τI = min(τ1, 4(τc+θ)), τD = τ2
    kc, tau_i, tau_d = 2.0 / (1.5 * 1.1), 2.0, 0.5
    got = simc_gains(1.5, 2.0, theta=0.1, tau_c=1.0, tau2=0.5)
    assert got == pytest.approx((kc * (1 + tau_d / tau_i), kc / tau_i, kc * tau_d), rel=1e-12)
    pid = controller_of(make_env(load(["plant=second_order", "controller.tuning=simc"]), 1))
    assert pid.gains_init.tolist() == pytest.approx(list(got), rel=1e-6)
    assert simc_model(PlantConfig()).tau2 == 0.0  # lpv: the first-order (PI) rule


def test_tank_rk4_matches_a_fine_integration():
    cfg = TankConfig(h0=0.5)
    env = TankPlant(cfg, EpisodeConfig(steps=80), num_envs=1, dtype=torch.float64)
    env.set_seed(5)
    rng = np.random.default_rng(1)
    inputs = rng.uniform(0.3, 2.5, 80)
    ys = drive(env, inputs)
    c = float(env.st.c[0])
    assert abs(c - 1.0) > 1e-3
    h, want = np.array([0.5]), []
    for u in inputs:
        h = rk4(lambda x, u=u: (u - c * np.sqrt(np.maximum(x, 0.0))) / cfg.area, h, cfg.Ts, 500)
        want.append(h[0])
    np.testing.assert_allclose(ys, want, rtol=0, atol=1e-8)
    assert np.ptp(ys) > 0.5


def test_tank_linearisation_matches_finite_differences():
    cfg = TankConfig()
    m = TankPlant.nominal_model(cfg)
    h0, u0 = cfg.h_op, m.u_op
    assert m.state_is_output and m.is_affine and m.y_op == h0
    assert u0 == pytest.approx(cfg.c_mean * math.sqrt(h0), rel=1e-15)

    def F(h, u):
        t = torch.tensor([h], dtype=torch.float64)
        return float(tank_step(t, torch.tensor([u], dtype=torch.float64), cfg.c_mean,
                               area=cfg.area, Ts=cfg.Ts, substeps=cfg.substeps)[0])  # fmt: skip

    assert F(h0, u0) == pytest.approx(h0, abs=1e-12)  # the operating point is at rest
    eps = 1e-5
    dFdh = (F(h0 + eps, u0) - F(h0 - eps, u0)) / (2 * eps)
    dFdu = (F(h0, u0 + eps) - F(h0, u0 - eps)) / (2 * eps)
    assert float(m.A[0, 0]) == pytest.approx(dFdh, abs=1e-8)
    assert float(m.B[0, 0]) == pytest.approx(dFdu, abs=1e-8)
    # and the local model of the true plant at another level, from true_model()
    env = TankPlant(TankConfig(h0=0.8), EpisodeConfig(steps=10), num_envs=1, dtype=torch.float64)
    env.reset()
    tm = env.true_model()
    c, h = float(env.st.c[0]), 0.8
    assert float(tm["u_op"][0]) == pytest.approx(c * math.sqrt(h), rel=1e-12)
    G = lambda hh, uu: float(tank_step(torch.tensor([hh], dtype=torch.float64),  # noqa: E731
                                       torch.tensor([uu], dtype=torch.float64), c, area=cfg.area,
                                       Ts=cfg.Ts, substeps=cfg.substeps)[0])  # fmt: skip
    u1 = float(tm["u_op"][0])
    assert float(tm["A"][0, 0, 0]) == pytest.approx(
        (G(h + eps, u1) - G(h - eps, u1)) / (2 * eps), abs=1e-8
    )
    assert float(tm["B"][0, 0, 0]) == pytest.approx(
        (G(h, u1 + eps) - G(h, u1 - eps)) / (2 * eps), abs=1e-8
    )
    # away from h_op the nominal model is wrong: the gain at h = 0.8 is 27 % lower
    assert 2 * math.sqrt(0.8) / 1.0 / (2 * math.sqrt(1.5)) == pytest.approx(0.730, abs=1e-3)


def test_lpv_step_is_the_hand_formula():
    env = LPVPlant(PlantConfig(), EpisodeConfig(steps=10), num_envs=2, dtype=torch.float64)
    td = env.reset()
    tau = env.st.tau_ep.clone()
    td = env.step(td.set("action", torch.tensor([[2.0], [4.0]], dtype=torch.float64)))["next"]
    want = (0.1 * 1.5 / tau) * torch.tensor([2.0, 4.0], dtype=torch.float64)
    torch.testing.assert_close(td["plant", "y"], want, rtol=0, atol=1e-15)
    m = env.true_model()
    torch.testing.assert_close(m["A"].view(2), 1 - 0.1 / tau)


def test_kalman_gain_solves_the_riccati_equation():
    m = SecondOrderPlant.nominal_model(SecondOrderConfig())
    L, P = kalman_gain(m, q=1e-4, r=1e-4)
    A, C, Q, R = m.A, m.C, 1e-4 * np.eye(2), 1e-4
    S = float((C @ P @ C.T)[0, 0]) + R
    resid = A @ P @ A.T - (A @ P @ C.T) @ (C @ P @ A.T) / S + Q - P
    assert np.abs(resid).max() < 1e-11 * np.abs(P).max()
    assert np.all(np.linalg.eigvalsh(P) > 0)
    closed = np.linalg.eigvals(A - np.outer(A @ L, C))  # the predictor's error dynamics
    assert np.abs(closed).max() < 1.0
    with pytest.raises(ValueError, match="q > 0 and r > 0"):
        kalman_gain(m, q=0.0, r=1e-4)


def test_kalman_filter_converges_on_the_noiseless_plant():
    cfg = SecondOrderConfig(tau1_std=0.0, tau2_std=0.0)  # the plant is the nominal model
    env = SecondOrderPlant(cfg, EpisodeConfig(steps=300), num_envs=2, dtype=torch.float64)
    kf = KalmanFilter(
        SecondOrderPlant.nominal_model(cfg), q=1e-4, r=1e-4, num_envs=2, dtype=torch.float64
    )
    td = env.reset()
    kf.reset(torch.ones(2, dtype=torch.bool), td["plant", "y"])
    kf.st.x = torch.tensor([[1.0, 0.0], [-0.5, 0.3]], dtype=torch.float64)  # a wrong start
    rng = np.random.default_rng(2)
    u_prev = torch.zeros(2, dtype=torch.float64)
    errors = []
    for _ in range(150):
        kf.update(td["plant", "y"], u_prev)
        errors.append(float((kf.estimate() - env.st.x).abs().max()))
        u_prev = torch.tensor(rng.uniform(0, 3, 2))
        td = env.step(td.set("action", u_prev.unsqueeze(-1)))["next"]
    assert errors[0] > 0.1
    assert errors[-1] < 1e-6
    assert max(errors[100:]) < 1e-4


QUIET = ["episode.reference=paper", "disturbance=none"]  # the paper's step, no load


def test_mpc_on_second_order_runs_the_kalman_filter_and_tracks():
    over = ["plant=second_order", "controller=mpc", "channel=ideal", "plant.tau1_std=0", *QUIET]
    env = make_env(load([*over, "plant.tau2_std=0"]), 2)
    w = controller_of(env)
    assert w.kf is not None
    td = fixed(env)
    y, r = td["next", "plant", "y"], td["next", "ref", "r"]
    assert float((y[:, -50:] - r[:, -50:]).abs().max()) < 0.02
    # x̂ of the filter is the plant's state at the end (noiseless, exact model)
    torch.testing.assert_close(w.kf.estimate(), env.base_env.st.x, atol=1e-3, rtol=0)
    with pytest.raises(ConfigError, match=r"^controller\.estimator='measured' is not allowed"):
        load(["plant=second_order", "controller=mpc", "controller.estimator=measured"])
    lpv = controller_of(make_env(load(["controller=mpc", *QUIET]), 1))
    assert lpv.kf is None  # no load: the LPV's state is its output, x̂ = y_meas
    loaded = controller_of(make_env(load(["controller=mpc"]), 1))
    assert loaded.kf is not None and loaded.kf.model.n == 2  # offset-free: x and the load


@pytest.mark.parametrize(
    "plant", ["lpv", "second_order", pytest.param("tank", marks=pytest.mark.slow)]
)
@pytest.mark.parametrize("controller", ["pid", "mpc", "adaptive"])
def test_every_baseline_tracks_on_every_plant(plant, controller):
    over = [f"plant={plant}", f"controller={controller}", "channel=ideal", *QUIET]
    env = make_env(load(over), 4)
    td = fixed(env)
    y, r = td["next", "plant", "y"], td["next", "ref", "r"]
    assert torch.isfinite(y).all()
    assert float((y[:, -30:] - r[:, -30:]).abs().mean()) < 0.1, plant


def test_nominal_models_of_the_registered_plants():
    for name in PLANTS.names():
        cfg = load([f"plant={name}"]).plant
        m = nominal_model(cfg)
        assert isinstance(m, LinearModel) and m.Ts == cfg.Ts
        assert np.abs(np.linalg.eigvals(m.A)).max() < 1.0  # stable open loop
    assert nominal_model(TankConfig()).dc_gain() == pytest.approx(2 * math.sqrt(1.5), rel=1e-12)


def test_what_the_plants_refuse_and_warn(capsys):
    with pytest.raises(ConfigError) as exc:
        load(["plant=tank", "detector=chi2"])
    assert str(exc.value).startswith("detector='chi2' is not allowed: not with plant=tank")
    with pytest.raises(ConfigError, match=r"^plant\.h_op=0\.0 is not allowed: must be > 0"):
        load(["plant=tank", "plant.h_op=0"])
    with pytest.raises(ConfigError, match=r"^plant\.tau2_mean=0\.1 is not allowed"):
        load(["plant=second_order", "plant.tau2_mean=0.1", "plant.tau2_std=0.2"])
    with pytest.raises(ConfigError, match=r"^plant\.name='tank' is not allowed: select"):
        load(["plant.name=tank"])  # an lpv node named tank
    schemas._WARNED.clear()  # once per process: another test may have printed it
    load(["plant=second_order", "controller=adaptive"])
    assert (
        "warning: controller=adaptive identifies the first-order model" in capsys.readouterr().err
    )


@pytest.mark.parametrize(
    "module",
    ["cps_bench.envs.plants.lpv", "cps_bench.envs.plants.second_order",
     "cps_bench.envs.plants.tank", "cps_bench.controllers.estimator", "cps_bench.controllers.pid"],
)  # fmt: skip
def test_the_examples_in_the_docstrings_hold(module):
    import doctest
    import importlib

    res = doctest.testmod(importlib.import_module(module))
    assert res.attempted >= 1 and res.failed == 0


@pytest.mark.parametrize("plant", ["second_order", pytest.param("tank", marks=pytest.mark.slow)])
def test_the_paper_study_runs_on_a_plant_with_one_override(plant):
    from tests.test_experiment_paper import sweeper_jobs

    jobs = sweeper_jobs(["experiment=paper", f"plant={plant}"])
    assert len(jobs) == len(sweeper_jobs(["experiment=paper"]))
    assert {j["plant"] for j in jobs} == {plant}
    kinds = {
        tuple(sorted((k, v) for k, v in j.items() if k not in ("seed", "reward"))) for j in jobs
    }
    for kind in kinds:  # every kind of job composes and validates on the plant
        cfg = load([f"{k}={v}" for k, v in kind])
        assert cfg.plant.name == plant and cfg.eval.episodes == 16


@pytest.mark.parametrize("plant", ["second_order", "tank"])
def test_the_env_state_of_a_plant_round_trips(plant):
    """A second env loaded with the first one's state continues with identical steps
    (plant parameters and state, the Kalman filter, the generator: what checkpoints hold)."""
    cfg = load([f"plant={plant}", "controller=mpc", "controller.estimator=kalman"])
    a, b = make_env(cfg, 3), make_env(cfg, 3, seed=99)
    rng = torch.Generator().manual_seed(0)
    actions = [torch.rand(3, 1, generator=rng) * 2 - 1 for _ in range(30)]
    td = a.reset()
    for act in actions[:10]:
        td = a.step(td.set("action", act))["next"]
    b.reset()
    b.load_state_dict(a.state_dict())
    tb = td.clone()
    for act in actions[10:]:
        td = a.step(td.set("action", act))["next"]
        tb = b.step(tb.set("action", act))["next"]
        assert torch.equal(td["plant", "y"], tb["plant", "y"])
        assert torch.equal(td["y_meas"], tb["y_meas"])
        assert torch.equal(td["controller", "u"], tb["controller", "u"])
    assert any(k.endswith("kf.x") for k in a.state_dict())


def test_an_unknown_plant_key_lists_the_selected_plants_keys():
    from cps_bench.runner.cli import precheck

    msg = precheck(["plant=tank", "plant.K=2"], store=False)
    assert msg == (
        "plant.K is not a configuration key: keys of plant are Ts, area, c_mean, c_std, h0, "
        "h_op, name, r_range, substeps, u_max, u_min"
    )
    assert precheck(["plant=second_order", "plant.tau_mean=2"], store=False).endswith(
        "keys of plant are K, Ts, name, r_range, tau1_mean, tau1_std, tau2_mean, tau2_std, "
        "u_max, u_min"
    )


@pytest.mark.parametrize(
    "plant",
    [
        "lpv",
        pytest.param("second_order", marks=pytest.mark.slow),
        pytest.param("tank", marks=pytest.mark.slow),
    ],
)
def test_a_constant_load_leaves_no_offset_with_integral_action_or_offset_free_mpc(plant):
    """A load of 0.3 (input units) from the start: the PID's integral and the offset-free MPC
    (the default on a loaded task) bring y back to r; the MPC without a disturbance model
    acts as a proportional feedback on ``x̂ = y_meas``: it keeps an offset of the load's
    sign, below ``K d`` (the offset with no feedback at all)."""
    base = [f"plant={plant}", "channel=ideal", "disturbance=step", "episode.reference=paper"]
    ends = {}
    for name, over in (
        ("pid", ["controller=pid", "controller.tuning=simc"]),
        ("mpc", ["controller=mpc"]),
        ("mpc_plain", ["controller=mpc", "controller.disturbance_model=none"]),
    ):
        cfg = load([*base, *over, "episode.steps=600"])
        env = make_env(cfg, 2)
        td = env.reset()
        env.base_env.disturbance.table = torch.full_like(env.base_env.disturbance.table, 0.3)
        zeros = torch.zeros(env.action_spec.shape)
        for _ in range(cfg.episode.steps - 1):
            td = env.step(td.set("action", zeros))["next"]
        assert torch.allclose(td["plant", "d"], torch.tensor(0.3))
        ends[name] = float((td["plant", "y"] - td["ref", "r"]).mean())
    assert abs(ends["pid"]) < 0.01 and abs(ends["mpc"]) < 0.01, ends
    gain = nominal_model(load([f"plant={plant}"]).plant).dc_gain()
    assert 0.05 < ends["mpc_plain"] < gain * 0.3, ends
