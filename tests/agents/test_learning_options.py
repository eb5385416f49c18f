"""algo.critic=privileged (asymmetric actor-critic) and DDPG's algo.obs_norm."""

from __future__ import annotations

import pytest
import torch

from cps_bench.agents.ddpg import DDPG, buffer_keys, make_ddpg_models
from cps_bench.agents.ppo import make_ppo_models
from cps_bench.agents.privileged import PRIVILEGED_KEY
from cps_bench.agents.training import make_train_env
from cps_bench.config.schema import ConfigError, load
from cps_bench.controllers.assembly import make_env
from cps_bench.controllers.base import controller_of


def _cfg(algo: str, *extra: str):
    return load(["controller=mpc", f"algo={algo}", "debug=smoke", *extra])


def test_privileged_info_is_the_true_error_and_the_attack_flag():
    cfg = _cfg("ppo", "algo.critic=privileged", "train.attacks=[fdi]")
    env = make_train_env(cfg)
    td = env.rollout(cfg.episode.steps, break_when_any_done=False)
    priv = td["next", PRIVILEGED_KEY]
    e_true = td["next", "ref", "r"] - td["next", "plant", "y"]
    torch.testing.assert_close(priv[..., 0], e_true)
    assert torch.equal(priv[..., 1].bool(), td["next", "attack", "active"])
    assert priv[..., 1].sum() > 0  # the window is in the episode
    # the measured error differs from the true one under FDI: the critic knows more
    e_meas = td["next", "ref", "r"] - td["next", "y_meas"]
    assert (e_meas - e_true).abs().max() > 0.4


@pytest.mark.parametrize("algo", ["ppo", "ddpg"])
def test_privileged_inputs_reach_the_critic_only(algo):
    cfg = _cfg(algo, "algo.critic=privileged")
    env = make_train_env(cfg)
    if algo == "ppo":
        actor, critic, net = make_ppo_models(env, cfg.algo)
    else:
        actor, critic, net = make_ddpg_models(env, cfg.algo)
    assert PRIVILEGED_KEY in critic.in_keys
    assert list(actor.in_keys) == ["observation"]
    obs_dim = controller_of(env).obs_dim
    assert net[0].in_features == obs_dim  # the policy network: the actor's observation only
    # changing the privileged inputs changes the critic, never the actor
    td = env.reset()
    out1 = actor(td.clone())
    td2 = td.clone()
    td2.set(PRIVILEGED_KEY, td2.get(PRIVILEGED_KEY) + 5.0)
    out2 = actor(td2)
    key = "loc" if algo == "ppo" else "action_unit"
    assert torch.equal(out1[key], out2[key])
    if algo == "ddpg":
        td.set("action_unit", out1["action_unit"])
        td2.set("action_unit", out1["action_unit"])
    assert not torch.equal(
        critic(td)["state_action_value" if algo == "ddpg" else "state_value"],
        critic(td2)["state_action_value" if algo == "ddpg" else "state_value"],
    )


def test_evaluation_env_has_no_privileged_inputs():
    env = make_env(_cfg("ppo", "algo.critic=privileged"), 2)
    assert PRIVILEGED_KEY not in env.reset()


def _filled_buffer(algo_extra: tuple[str, ...]):
    """The replay storage of a DDPG learner of one seed, filled with 40 steps of its env."""
    cfg = _cfg("ddpg", *algo_extra, "algo.batch_size=64")
    env = make_train_env(cfg)
    learner = DDPG(cfg, env, [cfg.seed])
    wrapper = controller_of(env)
    td = env.rollout(40, break_when_any_done=False)
    td.set("action_unit", torch.zeros_like(td["action"]))
    rows = td.reshape(-1)
    learner.buffer.extend({k: rows.get(k).unsqueeze(0) for k in buffer_keys(cfg.algo)})
    return cfg, wrapper, td, learner


def _sample(learner, n: int) -> dict:
    """``n`` samples of the learner's one seed (``[n, ...]`` per key)."""
    return {k: v[0] for k, v in learner.sample(n).items()}


def test_ddpg_samples_are_normalised_with_the_statistics_at_sampling_time():
    cfg, wrapper, td, learner = _filled_buffer(("algo.obs_norm=sample",))
    assert "observation_raw" in buffer_keys(cfg.algo) and "observation" not in buffer_keys(cfg.algo)
    # the statistics move after the transitions were stored
    wrapper.norm.update(torch.randn(wrapper.norm.sum.numel(), 500) * 3.0 + 2.0)
    batch = _sample(learner, cfg.algo.batch_size)
    n = wrapper.norm.sum.numel()
    raw = batch["observation_raw"]
    want = ((raw[:, :n].double() - wrapper.norm.mean) / wrapper.norm.std).clamp(-10, 10)
    torch.testing.assert_close(batch["observation"][:, :n].double(), want, atol=1e-5, rtol=1e-5)
    assert torch.equal(batch["observation"][:, n:], raw[:, n:])
    want_next = wrapper.normalise_raw(batch["next", "observation_raw"])
    assert torch.equal(batch["next", "observation"], want_next)
    # the observation the env handed out at collection differs: it used older statistics
    stale = td["observation"].reshape(-1, td["observation"].shape[-1])
    stale_raw = td["observation_raw"].reshape(-1, stale.shape[-1])
    fresh = wrapper.normalise_raw(stale_raw)
    assert (fresh - stale).abs().max() > 0.1


def test_ddpg_stored_keeps_the_collected_observation():
    cfg, wrapper, td, learner = _filled_buffer(("algo.obs_norm=stored",))
    batch = _sample(learner, cfg.algo.batch_size)
    assert "observation_raw" not in batch
    stored = td["observation"].reshape(-1, td["observation"].shape[-1])
    # every sampled observation is one of the collected ones, unchanged
    d = (batch["observation"][:, None, :] - stored[None]).abs().amax(-1).amin(-1)
    assert d.max() == 0


def test_ddpg_frozen_norm_stops_after_warmup_and_policy_pt_has_no_critic_path(tmp_path):
    from tensordict import TensorDict

    from cps_bench.agents.training import load_policy, train

    cfg = _cfg("ddpg", "algo.obs_norm=frozen", "algo.warmup_frames=960", "algo.critic=privileged")
    res = train(cfg, job_dir=tmp_path)
    # count = frames seen by the norm: the warm-up (+ the reset observations), not the budget
    assert 960 <= float(res.norm_state["count"]) < 960 + 2 * 320
    assert res.frames == cfg.train.total_frames
    # policy.pt: the actor alone, on the actor's observation width
    blob = torch.load(res.policy_path, weights_only=True)
    obs_dim = controller_of(make_env(cfg, 1)).obs_dim
    assert blob["obs_dim"] == obs_dim
    first = [v for k, v in blob["actor"].items() if k.endswith("weight")][0]
    assert first.shape[1] == obs_dim
    policy, _ = load_policy(res.policy_path, cfg)
    assert list(policy.in_keys) == ["observation"]
    out = policy(TensorDict({"observation": torch.zeros(3, obs_dim)}, [3]))  # nothing else needed
    assert out["action"].shape == (3, 1)


@pytest.mark.parametrize(
    ("overrides", "key"),
    [
        (["algo=ppo", "algo.critic=oracle"], "algo.critic"),
        (["algo=ddpg", "algo.obs_norm=later"], "algo.obs_norm"),
        (["reward.du_penalty=cube"], "reward.du_penalty"),
        (["reward.cost=-1"], "reward.cost"),
        (["reward.shaping_gamma=1.5"], "reward.shaping_gamma"),
    ],
)
def test_bad_values_name_the_key(overrides, key):
    with pytest.raises(ConfigError) as err:
        load(["debug=smoke", *overrides])
    assert err.value.key == key
