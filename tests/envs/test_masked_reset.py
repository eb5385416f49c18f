"""Masked partial resets of the whole environment: every transform and wrapper, not only the plant.

Training resets finished episodes one by one (``"_reset"`` mask). The test runs three copies
of the same environment with the same actions:

* **A** resets the masked episodes at step ``K1``;
* **B** resets all episodes at step ``K1`` (a full reset draws the same random numbers);
* **C** never resets, and replays A's random numbers except those A drew during its reset;
* **D** is a new environment whose first reset gets the random numbers of A's reset.

After the reset, A's masked episodes must equal B's and D's (a reset episode is a fresh
episode: plant, channel FIFO, attack type and hold, controller parameters and state,
detector estimate and statistic, the reward's ``u_prev`` and integral; D also catches a
reset that leaves stale state in every episode alike), and A's other episodes must equal C's (a reset leaves the other
episodes alone). Every output is compared exactly: measurement, observation, command,
parameters, attack flags and reward.
"""

from __future__ import annotations

import pytest
import torch

from cps_bench.config.schema import load
from cps_bench.controllers.assembly import make_env
from cps_bench.controllers.base import controller_of
from cps_bench.envs.attacks import types_for
from cps_bench.envs.draws import Draws

B = 6
K1, K2 = 20, 25  # steps before and after the masked reset
MASK = torch.tensor([True, False, True, False, False, True])
KEYS = [
    ("plant", "y"),
    ("plant", "u"),
    ("plant", "tau"),
    ("plant", "k"),
    "y_meas",
    "observation",
    ("controller", "u"),
    ("controller", "params"),
    ("attack", "id"),
    ("attack", "active"),
    "reward",
]
DETECTOR_KEYS = [("detector", k) for k in ("y_hat", "residual", "z", "stat", "alarm")]
# the detector (its estimate, statistic and alarm; with response=model it rewrites y_meas),
# the extended observation's innovation features and log_increment's log factor
EXTRA = {
    "cusum": ["detector=cusum", "detector.threshold=2.0", "detector.sigma=0.05",
              "controller.obs=extended", "controller.action_mode=log_increment"],
    "chi2": ["detector=chi2", "detector.threshold=3.0", "detector.sigma=0.05",
             "detector.response=model"],
}  # fmt: skip


class RecordingDraws(Draws):
    """Draws that keep every value they hand out, in order, with the stream's name."""

    def __init__(self, seed: int):
        super().__init__(seed)
        self.log: list[tuple[str, torch.Tensor]] = []

    def _keep(self, name, value):
        self.log.append((name, value.clone()))
        return value

    def uniform(self, name, shape):
        return self._keep(name, super().uniform(name, shape))

    def normal(self, name, shape):
        return self._keep(name, super().normal(name, shape))

    def integers(self, name, high, shape):
        return self._keep(name, super().integers(name, high, shape))


class ReplayDraws(Draws):
    """Draws that hand out a recorded list, checking the stream names."""

    def __init__(self, log: list[tuple[str, torch.Tensor]]):
        super().__init__(0)
        self.log = list(log)
        self.i = 0

    def _next(self, name, shape):
        want, value = self.log[self.i]
        assert want == name and tuple(value.shape) == tuple(shape), (self.i, want, name)
        self.i += 1
        return value.clone()

    def uniform(self, name, shape):
        return self._next(name, shape)

    def normal(self, name, shape):
        return self._next(name, shape)

    def integers(self, name, high, shape):
        return self._next(name, shape)


def _cfg(controller: str, target: str, extra: str | None = None):
    over = [
        f"controller={controller}",
        "channel=lossy",
        "channel.p_drop=0.3",
        "channel.max_delay=3",
        "channel.noise_std=0.05",
        "channel.drift_start=0.1",
        "channel.drift_rate=0.01",
        "episode.steps=60",
        "attack.start=0.1",
        "attack.end=0.9",
        f"attack.target={target}",
        "reward=lya",
    ]
    if controller == "koopman":
        over.append("controller.id_steps=400")
    return load([*over, *EXTRA.get(extra, [])])


def _actions(env, n: int) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(7)
    high = env.action_spec.space.high
    return [(2 * torch.rand(high.shape, generator=g) - 1) * high for _ in range(n)]


def _build(cfg, draws):
    env = make_env(cfg, B, attacks=list(types_for(cfg.attack.target)), draws=draws)
    norm = controller_of(env).norm
    # the same non-trivial statistics in every copy, frozen: the observation is comparable
    g = torch.Generator().manual_seed(3)
    dim = norm.mean.numel()
    norm.update(torch.randn(dim, 50, generator=g, dtype=torch.float64).float() + 1.0)
    norm.frozen = True
    return env


def _run(env, actions, reset: str | None, keys=KEYS):
    """Reset, K1 steps, optional reset ("mask" | "all") at K1, K2 steps; outputs after K1."""
    td = env.reset()
    for a in actions[:K1]:
        td.set("action", a)
        td = env.step(td)["next"]
    if reset == "mask":
        td.set("_reset", MASK.unsqueeze(-1))
        td = env.reset(td)
    elif reset == "all":
        td = env.reset()
    outs = []
    for a in actions[K1 : K1 + K2]:
        td.set("action", a)
        nxt = env.step(td)["next"]
        outs.append(nxt.select(*keys).clone())
        td = nxt
    return td, outs


@pytest.mark.parametrize(
    ("controller", "target", "extra"),
    [("pid", "sensor", None), ("pid", "actuator", None), ("mpc", "sensor", None),
     ("adaptive", "sensor", None), ("koopman", "sensor", None), ("pid", "sensor", "cusum"),
     ("mpc", "sensor", "chi2")],
)  # fmt: skip
def test_masked_reset_is_fresh_for_masked_and_untouched_for_others(controller, target, extra):
    cfg = _cfg(controller, target, extra)
    keys = KEYS + (DETECTOR_KEYS if extra else [])
    rec = RecordingDraws(11)
    env_a = _build(cfg, rec)
    actions = _actions(env_a, K1 + K2)
    # A: where its reset's draws sit in the log
    td = env_a.reset()
    for a in actions[:K1]:
        td.set("action", a)
        td = env_a.step(td)["next"]
    n0 = len(rec.log)
    td.set("_reset", MASK.unsqueeze(-1))
    td_a = env_a.reset(td)
    n1 = len(rec.log)
    assert n1 > n0  # the reset draws (plant, channel, attack type)
    outs_a = []
    for a in actions[K1 : K1 + K2]:
        td_a.set("action", a)
        nxt = env_a.step(td_a)["next"]
        outs_a.append(nxt.select(*keys).clone())
        td_a = nxt
    log = rec.log

    _, outs_b = _run(_build(cfg, Draws(11)), actions, "all", keys)
    _, outs_c = _run(_build(cfg, ReplayDraws(log[:n0] + log[n1:])), actions, None, keys)
    # D: a new env whose first reset gets the draws of A's reset (fresh, never used)
    env_d, outs_d = _build(cfg, ReplayDraws(log[n0:])), []
    td_d = env_d.reset()
    for a in actions[K1 : K1 + K2]:
        td_d.set("action", a)
        td_d = env_d.step(td_d)["next"]
        outs_d.append(td_d.select(*keys).clone())

    m, keep = MASK, ~MASK
    for t, (a, b, c, d) in enumerate(zip(outs_a, outs_b, outs_c, outs_d)):
        for key in keys:
            va, vb, vc, vd = a.get(key), b.get(key), c.get(key), d.get(key)
            assert torch.equal(va[m], vb[m]), f"step {t} after the reset, {key}: reset episodes"
            assert torch.equal(va[m], vd[m]), f"step {t} after the reset, {key}: not fresh"
            assert torch.equal(va[keep], vc[keep]), f"step {t} after the reset, {key}: others"
    # the comparison is not vacuous: the reset episodes differ from their old course
    ya = torch.stack([o.get("y_meas") for o in outs_a])
    yc = torch.stack([o.get("y_meas") for o in outs_c])
    assert (ya[:, m] - yc[:, m]).abs().max() > 0.1


def test_masked_reset_zeroes_the_rewards_previous_command():
    """The first reward of a reset episode charges |u_0 - 0|, not |u_0 - u_last|."""
    cfg = load(
        ["channel=ideal", "episode.steps=60", "reward=lin", "reward.gamma_u=0.0",
         "reward.cost=0.0", "reward.du_penalty=abs"]
    )  # fmt: skip
    env = make_env(cfg, 2)
    td = env.reset()
    zero = torch.zeros(2, 3)
    for _ in range(10):
        td.set("action", zero)
        td = env.step(td)["next"]
    u_last = td.get(("controller", "u")).clone()
    assert (u_last > 0.5).all()  # the PID is pushing
    td.set("_reset", torch.tensor([[True], [False]]))
    td = env.reset(td)
    td.set("action", zero)
    nxt = env.step(td)["next"]
    u = nxt.get(("controller", "u"))
    e = nxt.get(("ref", "r")) - nxt.get("y_meas")
    expected = -cfg.reward.alpha_err * e.abs() - cfg.reward.beta_du * torch.stack(
        [u[0].abs(), (u[1] - u_last[1]).abs()]
    )
    torch.testing.assert_close(nxt.get("reward").squeeze(-1), expected)


def test_masked_reset_updates_the_normaliser_with_the_reset_episodes_only():
    cfg = load(["episode.steps=60"])
    env = make_env(cfg, 4)
    norm = controller_of(env).norm
    td = env.reset()
    assert float(norm.count) == 4
    for _ in range(3):
        td.set("action", torch.zeros(4, 3))
        td = env.step(td)["next"]
    assert float(norm.count) == 16
    td.set("_reset", torch.tensor([[True], [False], [False], [True]]))
    env.reset(td)
    assert float(norm.count) == 18
