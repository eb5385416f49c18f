"""The PPO loss's tensor-level forward computes what ClipPPOLoss.forward computes."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import ExplorationType
from torchrl.envs.utils import set_exploration_type
from torchrl.modules import TanhNormal
from torchrl.objectives import ClipPPOLoss

from cps_bench.agents.ppo import LATENT_KEY, make_loss, make_policy, make_ppo_models
from cps_bench.agents.training import make_train_env
from cps_bench.config.schema import load


@pytest.fixture(scope="module")
def setup():
    torch.manual_seed(0)
    cfg = load(["controller=pid", "algo=ppo", "algo.critic=actor_obs", "train.num_envs=2"])
    env = make_train_env(cfg)
    dim = env.observation_spec["observation"].shape[-1]
    actor, critic, loc_net = make_ppo_models(env, cfg.algo)
    torch.nn.init.normal_(loc_net[-1].weight, std=0.5)
    loss, _ = make_loss(actor, critic, cfg.algo)
    td = TensorDict({"observation": torch.randn(256, dim)}, [256])
    with torch.no_grad():
        make_policy(env, actor)(td)
        critic(td)
        for p in loc_net.parameters():  # the policy moved since collection: ratios != 1
            p.add_(0.01 * torch.randn_like(p))
    td["advantage"] = torch.randn(256, 1) * 3 + 1
    td["value_target"] = torch.randn(256, 1)
    return env, actor, loss, td


def _grads(loss, out):
    loss.zero_grad()
    (out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]).backward()
    return [p.grad.clone() for p in loss.parameters()]


def test_forward_matches_clip_ppo_loss(setup):
    _, _, loss, td = setup
    ours = loss(td)
    ref = ClipPPOLoss.forward(loss, td)
    assert 0.05 < float(ref["clip_fraction"]) < 0.95  # both branches of the clip are exercised
    for k in ("loss_objective", "loss_critic", "loss_entropy", "entropy", "clip_fraction"):
        torch.testing.assert_close(ours[k], ref[k], rtol=1e-5, atol=1e-7)
    for g_ours, g_ref in zip(_grads(loss, ours), _grads(loss, ref), strict=True):
        torch.testing.assert_close(g_ours, g_ref, rtol=1e-4, atol=1e-7)


def test_latent_ratio_is_the_tanh_normal_ratio(setup):
    """log π(a) - log π'(a) of the TanhNormal on the action = the Gaussian's on z."""
    env, actor, _, td = setup
    spec = env.action_spec_unbatched
    low, high = spec.space.low, spec.space.high
    with torch.no_grad():
        loc, scale = actor.module[0].module(td["observation"])
    loc2, scale2 = loc + 0.1, scale * 1.2
    action = td["action"]
    tn1 = TanhNormal(loc, scale, low=low, high=high, tanh_loc=False)
    tn2 = TanhNormal(loc2, scale2, low=low, high=high, tanh_loc=False)
    n1 = torch.distributions.Normal(loc, scale)
    n2 = torch.distributions.Normal(loc2, scale2)
    z = td[LATENT_KEY]
    ok = (z.abs() < 3).all(-1)  # away from the tanh's saturation (float32 atanh)
    assert ok.sum() > 100
    lhs = (tn1.log_prob(action) - tn2.log_prob(action))[ok]
    rhs = (n1.log_prob(z).sum(-1) - n2.log_prob(z).sum(-1))[ok]
    torch.testing.assert_close(lhs, rhs, rtol=1e-3, atol=1e-3)
    half = (high - low) / 2
    torch.testing.assert_close(action, (high + low) / 2 + half * torch.tanh(z))
    assert math.isfinite(float(td[f"{LATENT_KEY}_log_prob"].sum()))


def test_collection_policy_samples_the_actor_distribution(setup):
    """make_policy's sample and log-prob are those of the ProbabilisticActor's distribution."""
    env, actor, _, td = setup
    obs = td["observation"][:4].repeat_interleave(2000, 0)
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        out = make_policy(env, actor)(TensorDict({"observation": obs}, [obs.shape[0]]))
        dist = actor.get_dist(out.clone())
    z = out[LATENT_KEY]
    torch.testing.assert_close(
        out[f"{LATENT_KEY}_log_prob"], dist.log_prob(z), rtol=1e-5, atol=1e-5
    )
    mean = z.reshape(4, 2000, -1).mean(1)
    std = z.reshape(4, 2000, -1).std(1)
    torch.testing.assert_close(mean, dist.mean.reshape(4, 2000, -1)[:, 0], rtol=0, atol=0.05)
    torch.testing.assert_close(std, dist.stddev.reshape(4, 2000, -1)[:, 0], rtol=0.1, atol=0)
