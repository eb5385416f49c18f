"""PPO for S seeds at once: :class:`~cps_bench.agents.ppo.PPO` with stacked parameters.

The same algorithm as the single-seed trainer, seed by seed: the collection policy samples
``z ~ N(loc, scale)`` with each seed's own generator; per batch, the learning rate of the
linear schedule, GAE once (TorchRL's ``GAE`` on the values of the stacked critic, row by
row as the single-seed one), then ``algo.epochs`` passes, each over one permutation per
seed (drawn from that seed's generator), in minibatches of ``algo.minibatch_size`` per
seed. The loss is :class:`~cps_bench.agents.ppo.GaussianClipPPOLoss`'s written on
``[S, minibatch, ...]``: advantages standardised per seed and minibatch, each seed's loss
its minibatch mean, the seeds' losses summed (each seed's gradient is its own), the
gradient norm clipped per seed, one fused Adam over the stacked parameters.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.nn.utils import mappings
from torch import nn
from torchrl.envs import ExplorationType
from torchrl.envs.utils import exploration_type
from torchrl.objectives.value import GAE

from cps_bench.agents.common import BoxMap, end_at_time_limit
from cps_bench.agents.ppo import _HALF_LOG_2PI, ACTIVATION, LATENT_KEY, LOSS_NAMES
from cps_bench.agents.privileged import time_limit_terminal
from cps_bench.agents.stacked import (
    StackedAlgorithm,
    clip_grad_norm_per_seed,
    groups,
    register_stacked,
    stack_mlps,
    stacked_mlp,
    take,
)

SCALE_LB = 1e-4  # AddStateIndependentNormalScale's floor of the scale


class StackedSampler(nn.Module):
    """:class:`~cps_bench.agents.ppo.TanhGaussianSampler` of S seeds on ``[S*N, d]``."""

    def __init__(self, learner: StackedPPO):
        super().__init__()
        self.learner = [learner]  # not a submodule: the learner owns the parameters
        self.to_box = BoxMap(learner.low, learner.high)

    def forward(self, obs: torch.Tensor):
        lr = self.learner[0]
        S = lr.S
        with torch.no_grad():
            loc, scale = lr.loc_scale(groups(obs, S))
            if exploration_type() in (ExplorationType.RANDOM, None):
                noise = lr.gens.randn(*loc.shape[1:])
                z = loc + scale * noise
            else:
                noise = torch.zeros_like(loc)
                z = loc
            log_prob = (-0.5 * noise * noise - scale.log() - _HALF_LOG_2PI).sum(-1)
            action = self.to_box(torch.tanh(z))
        n = obs.shape[0]
        return z.reshape(n, -1), log_prob.reshape(n), action.reshape(n, -1)


@register_stacked("ppo")
class StackedPPO(StackedAlgorithm):
    """PPO's part of the seed-set loop; its state: parameters, Adam, the seeds' generators."""

    name = "ppo"
    activation = ACTIVATION

    def __init__(self, cfg, env, singles):
        super().__init__(cfg, env, singles)
        algo = self.algo
        scales = [s.algo.actor.module[0].module[1] for s in singles]
        self.actor = stack_mlps([s.algo.loc_net for s in singles])
        self.log_std = torch.stack([m.state_independent_scale.detach() for m in scales])
        self.log_std = self.log_std.clone().requires_grad_(True)
        self.scale_fn = scales[0]  # its mapping (exp) and floor; the parameter is ours
        lm = singles[0].algo.loss_module
        self.critic = stack_mlps([s.algo.loss_module.critic_network.module for s in singles])
        self.critic_keys = list(lm.critic_network.in_keys)
        self.params = [*self.actor, self.log_std, *self.critic]
        self.optimizer = torch.optim.Adam(self.params, lr=algo.lr, eps=1e-5, fused=True)
        self.clip = lm._clip_bounds  # ClipPPOLoss's (float32 log1p of the clip range)
        self.coef = (lm.critic_coeff, lm.entropy_coeff)
        self.gae = GAE(
            gamma=algo.gamma, lmbda=algo.gae_lambda, value_network=None, average_gae=False
        )
        self.n_mb = algo.frames_per_batch // algo.minibatch_size
        total_iters = math.ceil(cfg.train.total_frames / algo.frames_per_batch)
        self.total_updates = total_iters * algo.epochs * self.n_mb
        self.lr = algo.lr
        keys = [LATENT_KEY, f"{LATENT_KEY}_log_prob", "action"]
        self.policy = TensorDictModule(StackedSampler(self), ["observation"], keys)

    def loc_scale(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``obs`` ``[S, B, d]`` -> ``(loc, scale)`` ``[S, B, act]`` as the actor's first module."""
        loc = stacked_mlp(obs, self.actor, torch.tanh)
        scale = self.log_std.unsqueeze(1).expand_as(loc)
        fn = self.scale_fn
        return loc, mappings(fn.scale_mapping)(scale).clamp_min(fn.scale_lb)

    def value(self, td: TensorDictBase) -> torch.Tensor:
        """The stacked critic on ``td`` ``[S*N, ...]`` (its critic inputs), ``[S*N, ..., 1]``."""
        x = torch.cat([td.get(k) for k in self.critic_keys], -1)
        lead = x.shape[:-1]
        v = stacked_mlp(x.reshape(self.S, -1, x.shape[-1]), self.critic, torch.tanh)
        return v.reshape(*lead, 1)

    def advantages(self, data: TensorDictBase) -> TensorDictBase:
        """GAE of the batch: the stacked critic's values, then TorchRL's ``GAE`` row by row."""
        with torch.no_grad():
            data.set("state_value", self.value(data))
            data.set(("next", "state_value"), self.value(data.get("next")))
            return self.gae(data)

    def update(self, data: TensorDictBase, *, iteration: int, frames: int) -> list[dict]:
        algo, S = self.algo, self.S
        alpha = 1.0 - (iteration * algo.epochs * self.n_mb) / self.total_updates
        self.lr = algo.lr * max(alpha, 0.0) if algo.anneal_lr else algo.lr
        for group in self.optimizer.param_groups:
            group["lr"] = self.lr
        if time_limit_terminal(self.cfg):
            data = end_at_time_limit(data)
        data = self.advantages(data)
        keys = [*self.critic_keys, LATENT_KEY, f"{LATENT_KEY}_log_prob"]
        keys += ["advantage", "value_target"]
        flat = {k: data.get(k).reshape(S, -1, *data.get(k).shape[2:]) for k in keys}
        n = next(iter(flat.values())).shape[1]
        losses = []
        for _ in range(algo.epochs):
            perm = self.gens.randperm(n)
            for idx in perm.split(algo.minibatch_size, dim=1):
                losses.append(self.step({k: take(v, idx) for k, v in flat.items()}))
        mean = torch.stack(losses).mean(0)  # [S, 4]
        return [dict(zip(LOSS_NAMES, row)) for row in mean]

    def loss(self, mb: dict) -> dict[str, torch.Tensor]:
        """``GaussianClipPPOLoss.forward`` per seed: each output ``[S]``."""
        critic_coef, entropy_coef = self.coef
        adv = mb["advantage"]
        mean = adv.mean(dim=(1, 2), keepdim=True)
        std = adv.std(dim=(1, 2), keepdim=True).clamp_min(torch.finfo(torch.float).resolution)
        adv = (adv - mean) / std
        loc, scale = self.loc_scale(mb["observation"])
        log_scale = scale.log()
        dz = (mb[LATENT_KEY] - loc) / scale
        log_prob = (-0.5 * dz * dz - log_scale - _HALF_LOG_2PI).sum(-1)
        log_weight = (log_prob - mb[f"{LATENT_KEY}_log_prob"]).unsqueeze(-1)
        log_weight_clip = log_weight.clamp(*self.clip)
        gain = torch.minimum(log_weight.exp() * adv, log_weight_clip.exp() * adv)
        entropy = (log_scale + (0.5 + _HALF_LOG_2PI)).sum(-1)
        x = torch.cat([mb[k] for k in self.critic_keys], -1)
        err = mb["value_target"] - stacked_mlp(x, self.critic, torch.tanh)
        return {
            "loss_objective": -gain.mean(dim=(1, 2)),
            "loss_critic": critic_coef * (err * err).mean(dim=(1, 2)),
            "loss_entropy": -entropy_coef * entropy.mean(1),
            "clip_fraction": (log_weight_clip != log_weight).float().mean(dim=(1, 2)),
        }

    def step(self, mb: dict) -> torch.Tensor:
        """One gradient step of every seed; returns ``[S, 4]`` (objective, critic, entropy, grad norm)."""
        loss = self.loss(mb)
        total = loss["loss_objective"] + loss["loss_critic"] + loss["loss_entropy"]
        total.sum().backward()
        gn = clip_grad_norm_per_seed(self.params, self.algo.max_grad_norm)
        self.optimizer.step()
        self.optimizer.zero_grad(set_to_none=True)
        out = (loss["loss_objective"], loss["loss_critic"], loss["loss_entropy"], gn)
        return torch.stack(out, -1).detach()

    def metrics(self) -> dict[str, float]:
        return {"lr": self.lr}

    def actor_params(self) -> list[torch.Tensor]:
        return self.actor

    def state_dict(self) -> dict:
        return {
            "params": [p.detach().clone() for p in self.params],
            "optimizer": self.optimizer.state_dict(),
            "generators": self.gens.state_dict(),
            "lr": self.lr,
        }

    def load_state_dict(self, state: dict) -> None:
        with torch.no_grad():
            for p, v in zip(self.params, state["params"]):
                p.copy_(v)
        self.optimizer.load_state_dict(state["optimizer"])
        self.gens.load_state_dict(state["generators"])
        self.lr = state["lr"]
