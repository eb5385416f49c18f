"""What the agent sees and what it is paid for, recomputed by hand from the env's outputs.

* the reward under an attacked, lossy channel is computed on the measured error
  ``r - y_meas`` (what the controller sees), never on the true output;
* the observation is ``[(z - mean) / std clipped to ±10, parameters scaled to [0, 1], k/N]``
  with ``z = [y_meas, r, r - y_meas, u_{k-1}]`` and the running mean/std of every ``z`` seen
  so far (std, not variance);
* the reference schedule: ``r = 1.0`` from the first step, ``2.0`` from t = 5 s (step 50 at
  Ts = 0.1 s) exactly.
"""

from __future__ import annotations

import math

import pytest
import torch

from cps_bench.config.registry import REWARDS
from cps_bench.config.schema import load
from cps_bench.controllers.assembly import make_env
from cps_bench.controllers.base import RunningNorm, controller_of
from cps_bench.envs.attacks import types_for
from cps_bench.envs.rewards import effort_cost, terminal_reward

ATTACKED_LOSSY = [
    "channel=lossy",
    "channel.p_drop=0.3",
    "channel.max_delay=3",
    "channel.noise_std=0.05",
    "attack.timing=fixed",
    "eval.heldout=[]",
    "attack.start=0.0",
    "attack.end=1.0",
    "attack.bias=0.5",
    "attack.rate=0.5",
    "episode.steps=40",
]


@pytest.mark.parametrize("mode", ["exp", "pro", "lya", "lin"])
def test_reward_uses_the_measured_error_under_attack(mode):
    """Step by step, the reward equals the formula on ``r - y_meas``, not on ``r - y``."""
    cfg = load([*ATTACKED_LOSSY, f"reward={mode}"])
    rc = cfg.reward
    B = 10
    env = make_env(cfg, B, attacks=["fdi", "drift", "dos", "noise", "none"] * 2, seed=5)
    td = env.reset()
    integ = ((td["ref", "r"] - td["y_meas"]) * cfg.plant.Ts).clamp(-rc.i_max, rc.i_max)
    integ_true = ((td["ref", "r"] - td["plant", "y"]) * cfg.plant.Ts).clamp(-rc.i_max, rc.i_max)
    u_prev = torch.zeros(B)
    g = torch.Generator().manual_seed(0)
    gap, attacked = [], 0
    for k in range(cfg.episode.steps):
        td.set("action", (2 * torch.rand(B, 3, generator=g) - 1) * 0.05)
        nxt = env.step(td)["next"]
        u = nxt["controller", "u"]
        effort = effort_cost(u - u_prev, u, rc)
        last = k == cfg.episode.steps - 1

        def expected(e_prev, e, i_prev, i_new, last=last, effort=effort):
            r = REWARDS[mode].impl(e, e_prev, i_new, i_prev, rc) - effort - rc.cost * e * e
            return r + terminal_reward(e, rc) if last else r

        e_prev, e = td["ref", "r"] - td["y_meas"], nxt["ref", "r"] - nxt["y_meas"]
        integ_new = (integ + e * cfg.plant.Ts).clamp(-rc.i_max, rc.i_max)
        t_prev, t_e = td["ref", "r"] - td["plant", "y"], nxt["ref", "r"] - nxt["plant", "y"]
        integ_true_new = (integ_true + t_e * cfg.plant.Ts).clamp(-rc.i_max, rc.i_max)
        reward = nxt["reward"].squeeze(-1)
        attacked += int(nxt["attack", "active"].sum())
        torch.testing.assert_close(reward, expected(e_prev, e, integ, integ_new))
        gap.append((reward - expected(t_prev, t_e, integ_true, integ_true_new)).abs())
        integ, integ_true, u_prev, td = integ_new, integ_true_new, u, nxt
    # the same formula on the true error would be far off: the test tells the two apart
    assert torch.stack(gap).max() > 0.1
    assert attacked > 100  # the attacks were on for most of the episodes' steps


def test_reward_without_controller_uses_the_applied_action():
    """Without a wrapper the effort terms use the action (the plant input) and y_meas."""
    cfg = load([*ATTACKED_LOSSY, "reward=lin", "reward.cost=0.0", "reward.du_penalty=abs"])
    rc = cfg.reward
    env = make_env(cfg, 4, attacks=["fdi"], controller=False, seed=1)
    td = env.reset()
    u = torch.tensor([[1.0], [2.0], [3.0], [4.0]])
    td.set("action", u)
    nxt = env.step(td)["next"]
    e = nxt["ref", "r"] - nxt["y_meas"]
    want = -rc.alpha_err * e.abs() - rc.beta_du * u[:, 0] - rc.gamma_u * u[:, 0] ** 2
    torch.testing.assert_close(nxt["reward"].squeeze(-1), want)
    # the attacked measurement is far from the true output: the test tells them apart
    assert (nxt["y_meas"] - nxt["plant", "y"]).abs().min() > 0.2


# ----------------------------------------------------------------------- observation


def test_running_norm_mean_std_by_hand():
    norm = RunningNorm(2)
    x = torch.tensor([[1.0, 2.0, 3.0, 4.0], [10.0, 10.0, 10.0, 30.0]])
    out = norm(x)
    torch.testing.assert_close(norm.mean, torch.tensor([2.5, 15.0], dtype=torch.float64))
    # population variance 1.25 and 75: the std is its square root (plus the eps floor)
    want_std = torch.tensor([math.sqrt(1.25 + 1e-6), math.sqrt(75.0 + 1e-6)], dtype=torch.float64)
    torch.testing.assert_close(norm.std, want_std)
    want = (x.double() - norm.mean.unsqueeze(-1)) / want_std.unsqueeze(-1)
    torch.testing.assert_close(out, want.float())
    assert float(norm.count) == 4


def test_running_norm_accumulates_freezes_and_clips():
    norm = RunningNorm(1, clip=3.0)
    norm(torch.tensor([[0.0, 2.0]]))
    norm(torch.tensor([[4.0, 6.0]]))  # all four samples: mean 3, variance 5
    assert float(norm.count) == 4
    torch.testing.assert_close(norm.mean, torch.tensor([3.0], dtype=torch.float64))
    torch.testing.assert_close(norm.std**2, torch.tensor([5.0 + 1e-6], dtype=torch.float64))
    norm.frozen = True
    out = norm(torch.tensor([[3.0 + math.sqrt(5.0), 100.0, -100.0]]))
    torch.testing.assert_close(out, torch.tensor([[1.0, 3.0, -3.0]]), atol=1e-5, rtol=0)
    assert float(norm.count) == 4  # frozen: the statistics did not move
    torch.testing.assert_close(norm.mean, torch.tensor([3.0], dtype=torch.float64))
    # a masked update takes only the masked columns
    norm.frozen = False
    norm(torch.tensor([[100.0, 3.0]]), torch.tensor([False, True]))
    assert float(norm.count) == 5
    torch.testing.assert_close(norm.mean, torch.tensor([3.0], dtype=torch.float64))


def test_running_norm_state_round_trip():
    a = RunningNorm(4)
    a(torch.randn(4, 30) * 3 + 1)
    b = RunningNorm(4)
    b.load_state_dict(a.state_dict())
    a.frozen = b.frozen = True
    x = torch.randn(4, 5)
    torch.testing.assert_close(b(x), a(x))


@pytest.mark.parametrize("clock", [False, True])
@pytest.mark.parametrize("obs", ["paper", "extended"])
@pytest.mark.parametrize("controller", ["pid", "mpc"])
def test_observation_contents_and_scaling_by_hand(controller, obs, clock):
    """The first four normalised features are z; ``paper`` shows the parameters scaled to
    [0, 1], ``extended`` as ``log((θ + ε) / (θ_0 + ε))``, ε = 1e-3 of the range; the time
    ``s_k`` comes last only with ``controller.obs_clock=true`` (not by default)."""
    over = [f"controller={controller}", f"controller.obs={obs}", *ATTACKED_LOSSY]
    cfg = load([*over, f"controller.obs_clock={str(clock).lower()}"])
    B, N = 5, cfg.episode.steps
    env = make_env(cfg, B, attacks=list(types_for(cfg.attack.target)), seed=2)
    wrapper = controller_of(env)
    low, high = wrapper.param_low.double(), wrapper.param_high.double()
    n_norm = 4 if obs == "paper" else 9
    td = env.reset()
    params0 = td["controller", "params"].double().clone()  # the fixed start
    seen = []  # every z the normaliser has taken in, as [4, B] float64
    g = torch.Generator().manual_seed(4)
    u_prev = torch.zeros(B, dtype=torch.float64)
    for k in range(N):
        y, r = td["y_meas"].double(), td["ref", "r"].double()
        z = torch.stack((y, r, r - y, u_prev))
        seen.append(z)
        allz = torch.cat(seen, dim=1)
        mean = allz.mean(1, keepdim=True)
        std = (allz.var(1, unbiased=False, keepdim=True) + 1e-6).sqrt()
        ob = td["observation"].double()
        assert ob.shape == (B, n_norm + len(wrapper.param_names) + int(clock))
        want = ((z - mean) / std).clamp(-10, 10).T
        torch.testing.assert_close(ob[:, :4], want, atol=2e-5, rtol=1e-5)
        params = td["controller", "params"].double()
        if obs == "paper":
            p_want = (params - low) / (high - low)
        else:
            eps = 1e-3 * (high - low)
            p_want = torch.log((params + eps) / (params0 + eps))
        n_p = len(wrapper.param_names)
        torch.testing.assert_close(ob[:, n_norm : n_norm + n_p], p_want, atol=1e-5, rtol=1e-5)
        if clock:
            torch.testing.assert_close(ob[:, -1], torch.full((B,), k / N, dtype=torch.float64))
        assert torch.equal(td["plant", "k"], torch.full((B,), k))
        td.set("action", (2 * torch.rand(env.action_spec.shape, generator=g) - 1) * 0.1)
        nxt = env.step(td)["next"]
        u_prev = nxt["controller", "u"].double()
        td = nxt


def test_observation_frozen_normaliser_keeps_statistics():
    cfg = load(["episode.steps=30"])
    env = make_env(cfg, 3)
    wrapper = controller_of(env)
    env.rollout(10)
    state = {k: v.clone() for k, v in wrapper.norm.state_dict().items()}
    wrapper.freeze_norm(True)
    env.rollout(10)
    for k, v in wrapper.norm.state_dict().items():
        assert torch.equal(v, state[k]), k
    wrapper.freeze_norm(False)
    env.rollout(10)
    assert float(wrapper.norm.count) == float(state["count"]) + 3 * 11


# ----------------------------------------------------------------------- reference


def test_reference_schedule_start_value_and_step_time():
    cfg = load(["episode.reference=paper"])
    assert cfg.plant.Ts == 0.1 and cfg.episode.steps == 300
    env = make_env(cfg, 2, controller=False, reward=False)
    td = env.reset()
    rs, ss = [td["ref", "r"][0].item()], [td["ref", "s"][0].item()]
    for _ in range(cfg.episode.steps):
        td.set("action", torch.ones(2, 1))
        td = env.step(td)["next"]
        rs.append(td["ref", "r"][0].item())
        ss.append(td["ref", "s"][0].item())
    assert rs[0] == 1.0  # r_0
    first_two = rs.index(2.0)
    assert first_two == 50  # t = 50 * 0.1 s = 5 s
    assert set(rs[:50]) == {1.0} and set(rs[50:]) == {2.0}
    assert ss[0] == 0.0 and ss[150] == pytest.approx(0.5) and ss[-1] == 1.0


def test_reference_follows_the_configured_schedule():
    cfg = load(
        ["episode.steps=40", "episode.reference=paper", "episode.ref_times=[0.0,1.0,2.5]",
         "episode.ref_values=[0.5,-1.0,3.0]"]
    )  # fmt: skip
    env = make_env(cfg, 1, controller=False, reward=False)
    td = env.reset()
    rs = [td["ref", "r"].item()]
    for _ in range(30):
        td.set("action", torch.zeros(1, 1))
        td = env.step(td)["next"]
        rs.append(td["ref", "r"].item())
    assert rs[:10] == [0.5] * 10 and rs[10:25] == [-1.0] * 15 and rs[25:] == [3.0] * 6


# ----------------------------------------------------------------------- attack window


@pytest.mark.parametrize("target", ["sensor", "actuator"])
def test_attack_acts_exactly_in_its_window(target):
    """FDI with start 0.2, end 0.4 of 50 steps: active for k in [10, 20), nowhere else."""
    cfg = load(
        ["channel=ideal", "episode.steps=50", "attack.timing=fixed", "eval.heldout=[]", "attack.start=0.2",
         "attack.end=0.4",
         "attack.bias=0.5", f"attack.target={target}"]
    )  # fmt: skip
    env = make_env(cfg, 2, attacks=["fdi"], controller=False, reward=False)
    clean = make_env(cfg, 2, attacks=["none"], controller=False, reward=False)
    td, tc = env.reset(), clean.reset()
    active, shift = [], []
    for _ in range(50):
        active.append(bool(td["attack", "active"][0]))
        if target == "sensor":
            shift.append(float(td["y_meas"][0] - td["plant", "y"][0]))
        for t in (td, tc):
            t.set("action", torch.full((2, 1), 2.0))
        td, tc = env.step(td)["next"], clean.step(tc)["next"]
        if target == "actuator":
            shift.append(float(td["plant", "u"][0] - tc["plant", "u"][0]))
    assert [k for k, a in enumerate(active) if a] == list(range(10, 20))
    # the measurement at step k (sensor) or the input applied at step k (actuator)
    assert [k for k, s in enumerate(shift) if abs(s) > 1e-6] == list(range(10, 20))
    assert shift[10] == pytest.approx(0.5)
