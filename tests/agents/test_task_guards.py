"""Guards of the benchmark task: what the actor sees, what GAE computes, what training draws,
and the clock canary's verdict.

* the actor's observation holds nothing privileged (``algo.critic=privileged`` adds entries
  for the critic only, and they never flow back into ``"observation"``);
* GAE by hand with ``λ = 0.5`` and a terminal last step (TorchRL's estimator and the learner's);
* the training env never draws a held-out attack type, on the ids of collected batches;
* the clock canary on a tiny study: leaking on a task whose attack always comes at the
  same time, no leak on the default task.
"""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from cps_bench.agents.common import end_at_time_limit
from cps_bench.agents.ppo import make_loss, make_ppo_models
from cps_bench.agents.privileged import PRIVILEGED_KEY
from cps_bench.agents.training import make_train_env
from cps_bench.config.registry import ATTACKS
from cps_bench.config.schema import load, trained_attacks


def _cfg(*extra: str):
    return load(["controller=mpc", "algo=ppo", "debug=smoke", *extra])


# --------------------------------------------------------------------------- the actor's input


def _rollout_obs(cfg, steps: int) -> tuple[TensorDict, torch.Tensor]:
    """Roll the training env with the same seeded random actions; every observation."""
    env = make_train_env(cfg)
    g = torch.Generator().manual_seed(7)
    td = env.reset()
    obs = [td["observation"].clone()]
    tds = []
    for _ in range(steps):
        a = torch.rand(env.action_spec.shape, generator=g) * 2.0 - 1.0
        td = env.step(td.set("action", a.to(env.action_spec.dtype)))
        tds.append(td.clone())
        td = env.step_mdp(td)
        obs.append(td["observation"].clone())
    return torch.stack(tds, 1), torch.stack(obs, 1)


def test_the_privileged_critic_changes_nothing_the_actor_sees():
    steps = 120  # past the start of most attack windows and several load changes
    td_p, obs_p = _rollout_obs(_cfg("algo.critic=privileged"), steps)
    td_a, obs_a = _rollout_obs(_cfg("algo.critic=actor_obs"), steps)
    assert PRIVILEGED_KEY in td_p["next"].keys() and PRIVILEGED_KEY not in td_a["next"].keys()  # noqa: SIM118 (a TensorDict has no `in`)
    assert torch.equal(obs_p, obs_a)
    # the privileged entries did move (else the comparison would prove nothing)
    priv = td_p["next", PRIVILEGED_KEY]
    assert priv[..., 1].sum() > 0 and priv[..., 2].abs().max() > 0  # attack flag, load
    # and the observation is not a copy of any of them
    for j in range(priv.shape[-1]):
        col = priv[..., j : j + 1]
        assert not (td_p["next", "observation"] - col).abs().amin(-1).eq(0).all()


def test_moving_the_privileged_sources_leaves_the_observation_unchanged():
    cfg = _cfg("algo.critic=privileged")
    env = make_train_env(cfg)
    td = env.reset()
    td = env.step(td.set("action", torch.zeros(env.action_spec.shape)))["next"]
    info = next(t for t in env.transform if type(t).__name__ == "PrivilegedInfo")
    moved = td.clone()
    moved.set(("plant", "y"), moved.get(("plant", "y")) + 3.0)
    moved.set(("attack", "active"), ~moved.get(("attack", "active")))
    env.base_env.disturbance.table.add_(1.0)  # the load acting now
    out = info._call(moved.clone())
    assert torch.equal(out["observation"], td["observation"])
    before, after = td[PRIVILEGED_KEY], out[PRIVILEGED_KEY]
    torch.testing.assert_close(after[:, 0], before[:, 0] - 3.0)  # the true error
    assert torch.equal(after[:, 1].bool(), ~before[:, 1].bool())  # the flag
    torch.testing.assert_close(after[:, 2], before[:, 2] + 1.0)  # the load


# --------------------------------------------------------------------------- GAE by hand


GAMMA, LAMBDA = 0.9, 0.5
REWARDS = [1.0, -2.0, 0.5, 3.0]
VALUES = [0.4, 1.0, -0.5, 2.0]  # V(s_t)
NEXT = [1.0, -0.5, 2.0, 9.0]  # V(s_{t+1}); the last is past the time limit


def _gae_by_hand(terminal_last: bool) -> list[float]:
    T = len(REWARDS)
    adv = [0.0] * T
    nxt = 0.0
    for t in reversed(range(T)):
        boot = 0.0 if (terminal_last and t == T - 1) else GAMMA * NEXT[t]
        delta = REWARDS[t] + boot - VALUES[t]
        cont = 0.0 if t == T - 1 else GAMMA * LAMBDA
        nxt = delta + cont * nxt
        adv[t] = nxt
    return adv


def _trajectory() -> TensorDict:
    T = len(REWARDS)
    col = lambda xs: torch.tensor(xs, dtype=torch.float32).reshape(1, T, 1)  # noqa: E731
    last = torch.zeros(1, T, 1, dtype=torch.bool)
    last[0, -1] = True
    return TensorDict(
        {
            "observation": col(VALUES),
            "next": {
                "observation": col(NEXT),
                "reward": col(REWARDS),
                "done": last.clone(),
                "truncated": last.clone(),
                "terminated": torch.zeros_like(last),
            },
        },
        batch_size=[1, T],
    )


def _lookup_critic():
    """A critic whose value is the observation's first entry: values known by hand."""
    return TensorDictModule(lambda o: o[..., :1], in_keys=["observation"], out_keys=["state_value"])


@pytest.mark.parametrize("terminal_last", [True, False])
def test_gae_by_hand_with_lambda_half(terminal_last):
    cfg = _cfg(f"algo.gamma={GAMMA}", f"algo.gae_lambda={LAMBDA}", "algo.critic=actor_obs")
    env = make_train_env(cfg)
    actor, _, _ = make_ppo_models(env, cfg.algo)
    _, adv = make_loss(actor, _lookup_critic(), cfg.algo)
    data = _trajectory()
    if terminal_last:
        data = end_at_time_limit(data)
    out = adv(data)
    want = torch.tensor(_gae_by_hand(terminal_last))
    torch.testing.assert_close(out["advantage"].reshape(-1), want)
    torch.testing.assert_close(
        out["value_target"].reshape(-1), want + torch.tensor(VALUES), rtol=1e-6, atol=1e-6
    )
    # λ matters: the hand result with λ = 0.95 differs (the test can tell λ ignored)
    assert abs(want[0].item() - _gae_lambda_095(terminal_last)) > 0.05


def _gae_lambda_095(terminal_last: bool) -> float:
    global LAMBDA
    old, LAMBDA = LAMBDA, 0.95
    try:
        return _gae_by_hand(terminal_last)[0]
    finally:
        LAMBDA = old


@pytest.mark.parametrize("terminal_last", [True, False])
def test_learner_gae_by_hand_with_lambda_half(terminal_last):
    """The learner's GAE (on the values its critic wrote) is the one above."""
    from cps_bench.agents.ppo import PPO

    extra = (f"algo.gamma={GAMMA}", f"algo.gae_lambda={LAMBDA}", "algo.critic=actor_obs")
    cfg = _cfg(*extra)
    seeds = [0, 1]
    stacked = PPO(cfg, make_train_env(cfg, seeds=seeds), seeds)
    data = _trajectory()
    data.set("state_value", data.get("observation").clone())
    data.set(("next", "state_value"), data.get(("next", "observation")).clone())
    if terminal_last:
        data = end_at_time_limit(data)
    out = stacked.gae(data)
    torch.testing.assert_close(
        out["advantage"].reshape(-1), torch.tensor(_gae_by_hand(terminal_last))
    )


# --------------------------------------------------------------------------- held-out attacks


def test_training_never_draws_a_heldout_attack_type(tmp_path, monkeypatch):
    from cps_bench.agents.ppo import PPO
    from cps_bench.agents.training import train

    cfg = _cfg("train.total_frames=9600", "algo.epochs=1", "eval.heldout=[replay,dos_act]")
    seen: list[torch.Tensor] = []
    orig = PPO.update

    def spy(self, data, **kw):
        seen.append(data.get(("next", "attack", "id")).reshape(-1).clone())
        return orig(self, data, **kw)

    monkeypatch.setattr(PPO, "update", spy)
    train(cfg, job_dir=tmp_path)
    ids = torch.cat(seen).unique().tolist()
    trained = {ATTACKS.index(a) for a in cfg.train.attacks}
    assert set(cfg.train.attacks) == set(trained_attacks())
    assert "replay" not in cfg.train.attacks
    assert set(ids) <= trained, (ids, trained)
    assert ATTACKS.index("replay") not in ids
    # the draws cover the mix (the assertion above is not vacuous)
    assert len(ids) >= 3


# --------------------------------------------------------------------------- the clock canary


CANARY_SEEDS = [0, 1, 2]
LITERAL = ("disturbance=none", "episode.reference=paper", "attack.timing=fixed")


def _canary_rows(*extra: str) -> list[dict]:
    """The canary and the tuned constant of a tiny study: 3 seeds, 3-point grids, 4 episodes."""
    from pathlib import Path

    from cps_bench.evaluation.evaluate import evaluate_seeds
    from cps_bench.report.canary import canary_rows
    from cps_bench.report.types import Configuration, Job

    configs = []
    for tuning in ("tuned", "clock"):
        cfg = load(
            ["controller=mpc", f"controller.tuning={tuning}", "algo=none", "debug=smoke"]
            + ["controller.search_episodes=4", "controller.search_points=3"]
            + ["eval.episodes=4", "eval.scenarios=[none,fdi]", "eval.heldout=[fdi_strong]"]
            + list(extra)
        )
        conf = Configuration(f"mpc_{tuning}", "none", "")
        for seed, res in zip(CANARY_SEEDS, evaluate_seeds(cfg, CANARY_SEEDS)):
            kpis = {row["scenario"]: row for row in res.rows}
            conf.jobs.append(Job(Path("."), conf.controller, "none", "", seed, kpis))
        configs.append(conf)
    return canary_rows(configs, n_boot=1000)


@pytest.mark.slow  # two small studies with their schedule searches: ~50 s each
@pytest.mark.parametrize("task", ["literal", "default"])
def test_the_clock_canary_flags_a_fixed_attack_time_and_not_the_default(task):
    from cps_bench.report.canary import leaking, verdict_line

    rows = _canary_rows(*(LITERAL if task == "literal" else ()))
    assert [r["scenario"] for r in rows] == ["all", "all_heldout"]
    assert all(r["n_seeds"] == len(CANARY_SEEDS) for r in rows)
    if task == "literal":
        assert leaking(rows) is True, rows
        assert verdict_line(rows).startswith("**This study leaks timing**")
    else:
        assert leaking(rows) is False, rows
        assert verdict_line(rows).startswith("No timing leak")
