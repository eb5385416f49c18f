"""The shortcuts of the environment's step change nothing: cached coefficients, the mix's effects.

* The LPV plant computes ``1 - Ts/τ`` and ``Ts K/τ`` once per draw of τ: the cache must
  follow every way τ changes (a reset, an in-place change, a loaded state).
* The attack applies only the effects of the episode mix's types: the measurements must be
  those of applying every registered effect (what it did before), over resets and windows.
"""

from __future__ import annotations

import copy

import torch

from cps_bench.config.schema import load
from cps_bench.controllers.assembly import make_env
from cps_bench.envs.attacks import Attack


def _plant_step(env, td, u: float):
    """One step with input ``u``: ``(next td, x before, τ in force, x after)``."""
    plant = env.base_env
    x, tau = plant.st.x.clone(), plant.st.tau_ep.clone()
    td.set("action", torch.full((plant.num_envs, 1), u))
    return env.step(td)["next"], x, tau, plant.st.x.clone()


def _expect(cfg, x, tau, u: float) -> torch.Tensor:
    Ts, K = cfg.plant.Ts, cfg.plant.K
    return (1.0 - Ts / tau) * x + (Ts * K / tau) * torch.full_like(x, u)


def test_lpv_coefficients_follow_every_change_of_tau():
    cfg = load(["channel=ideal", "disturbance=none"])
    env = make_env(cfg, 4, controller=False, reward=False)
    plant = env.base_env
    td = env.reset()
    for u in (2.0, 5.0, 1.0):
        td, x, tau, after = _plant_step(env, td, u)
        assert torch.equal(after, _expect(cfg, x, tau, u))
    plant.st.tau_ep.mul_(1.5)  # in place: the cache must notice
    td, x, tau, after = _plant_step(env, td, 3.0)
    assert torch.equal(after, _expect(cfg, x, tau, 3.0))
    other = make_env(cfg, 4, controller=False, reward=False, seed=cfg.seed + 1)
    other.reset()
    assert not torch.equal(other.base_env.st.tau_ep, plant.st.tau_ep)
    env.load_state_dict(other.state_dict())  # a loaded state: its τ
    td, x, tau, after = _plant_step(env, td, 1.0)
    assert torch.equal(tau, other.base_env.st.tau_ep)
    assert torch.equal(after, _expect(cfg, x, tau, 1.0))
    td, x, tau, after = _plant_step(env, env.reset(), 4.0)  # a new draw of τ
    assert torch.equal(after, _expect(cfg, x, tau, 4.0))


def _all_effects(attack: Attack, k, value):
    """``Attack.corrupt`` as it was: every registered effect applied, in the registry's order."""
    timing = attack.timing
    window = timing.window(k)
    at_start = k == timing.k_a
    out = value
    for eff in attack.effects:
        out = eff.apply(
            out, value=value, k=k, k_a=timing.k_a, k_b=timing.k_b, window=window, at_start=at_start
        )
    return out, window & attack.attacked


def test_effects_outside_the_mix_change_nothing():
    cfg = load(["episode.steps=40", "attack.magnitudes=random", "eval.heldout=[]"])
    B = 64
    for types in (["none", "drift", "noise", "dos", "fdi"], ["fdi", "dos"], ["drift"]):
        env = make_env(cfg, B, attacks=types, controller=False, reward=False)
        env.reset()
        attack = next(t for t in env.transform if isinstance(t, Attack))
        gen = torch.Generator().manual_seed(len(types))
        for k_step in range(cfg.episode.steps + 1):
            if k_step % 20 == 0:  # new types, windows and magnitudes
                env.reset()
            k = torch.full((B,), k_step % 20 * 2, dtype=torch.int64)
            value = torch.randn(B, generator=gen)
            # the same state in copied buffers, drawing from the same generator
            ref = copy.deepcopy(attack, {id(attack.draws): attack.draws})
            before = attack.draws.get_state()
            got, active = attack.corrupt(k, value)
            after = attack.draws.get_state()
            attack.draws.set_state(before)  # the reference draws the same numbers
            want, want_active = _all_effects(ref, k, value)
            now = attack.draws.get_state()  # and no other ones
            assert now.keys() == after.keys()
            assert all(torch.equal(now[n], after[n]) for n in now)
            assert torch.equal(got, want), (types, k_step)
            assert torch.equal(active, want_active)
