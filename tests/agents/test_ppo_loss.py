"""PPO's loss and collection policy compute what TorchRL's ``ClipPPOLoss`` and
``ProbabilisticActor`` compute, on the networks of one seed (:func:`make_ppo_models`)."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import ExplorationType
from torchrl.envs.utils import set_exploration_type
from torchrl.modules import TanhNormal

from cps_bench.agents.ppo import LATENT_KEY, PPO, make_loss, make_ppo_models
from cps_bench.agents.stacked import linear_params
from cps_bench.agents.training import make_train_env
from cps_bench.config.schema import load
from cps_bench.envs.draws import seed_everything


@pytest.fixture(scope="module")
def setup():
    """A learner of one seed and TorchRL's modules on the same networks (seed 0's)."""
    cfg = load(["controller=pid", "algo=ppo", "algo.critic=actor_obs", "train.num_envs=2"])
    env = make_train_env(cfg)
    learner = PPO(cfg, env, [0])
    seed_everything(0)
    actor, critic, loc_net = make_ppo_models(env, cfg.algo)
    loss, _ = make_loss(actor, critic, cfg.algo)
    with torch.no_grad():  # a trained actor: off its near-zero start, the same in both
        loc_net[-1].weight.normal_(std=0.5, generator=torch.Generator().manual_seed(1))
        learner.actor[-2][0].copy_(loc_net[-1].weight)
    dim = env.observation_spec["observation"].shape[-1]
    td = TensorDict({"observation": torch.randn(256, dim)}, [256])
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        learner.policy(td)
        for p, q in zip(linear_params(loc_net), learner.actor, strict=True):
            p.add_(0.01 * torch.randn_like(p))  # the policy moved since collection: ratios != 1
            q[0].copy_(p)
    td["advantage"] = torch.randn(256, 1) * 3 + 1
    td["value_target"] = torch.randn(256, 1)
    return env, actor, loss, learner, td


def _grads(module_params, out):
    for p in module_params:
        p.grad = None
    (out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]).sum().backward()
    return [p.grad.clone() for p in module_params]


def test_loss_is_clip_ppo_loss(setup):
    """The learner's loss of one seed's minibatch is ClipPPOLoss.forward's, with its gradients."""
    _, actor, loss, learner, td = setup
    ref = loss(td)
    assert 0.05 < float(ref["clip_fraction"]) < 0.95  # both branches of the clip are exercised
    mb = {k: td.get(k).unsqueeze(0) for k in (*learner.critic_keys, LATENT_KEY,
          f"{LATENT_KEY}_log_prob", "advantage", "value_target")}  # fmt: skip
    ours = learner.loss(mb)
    for k in ("loss_objective", "loss_critic", "loss_entropy", "clip_fraction"):
        torch.testing.assert_close(ours[k][0], ref[k], rtol=1e-5, atol=1e-7)
    scale = actor.module[0].module[1].state_independent_scale
    theirs = [*linear_params(actor.module[0].module[0]), scale, *linear_params(loss.critic_network.module)]  # fmt: skip
    for g_ours, g_ref in zip(_grads(learner.params, ours), _grads(theirs, ref), strict=True):
        torch.testing.assert_close(g_ours[0], g_ref, rtol=1e-4, atol=1e-7)


def test_latent_ratio_is_the_tanh_normal_ratio(setup):
    """log π(a) - log π'(a) of the TanhNormal on the action = the Gaussian's on z."""
    env, actor, _, _, td = setup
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
    """The learner's sample and log-prob are those of the ProbabilisticActor's distribution."""
    _, actor, _, learner, td = setup
    obs = td["observation"][:4].repeat_interleave(2000, 0)
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        out = learner.policy(TensorDict({"observation": obs}, [obs.shape[0]]))
        dist = actor.get_dist(out.clone())
    z = out[LATENT_KEY]
    torch.testing.assert_close(
        out[f"{LATENT_KEY}_log_prob"], dist.log_prob(z), rtol=1e-5, atol=1e-5
    )
    mean = z.reshape(4, 2000, -1).mean(1)
    std = z.reshape(4, 2000, -1).std(1)
    torch.testing.assert_close(mean, dist.mean.reshape(4, 2000, -1)[:, 0], rtol=0, atol=0.05)
    torch.testing.assert_close(std, dist.stddev.reshape(4, 2000, -1)[:, 0], rtol=0.1, atol=0)
    # deterministic: z is the actor's mean
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        det = learner.policy(TensorDict({"observation": obs[:8]}, [8]))
        loc, _ = actor.module[0].module(obs[:8])
    torch.testing.assert_close(det[LATENT_KEY], loc, rtol=0, atol=0)
