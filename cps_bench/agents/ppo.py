"""PPO on the batched CPS env, in the style of TorchRL's ``sota-implementations/ppo``.

A batch is ``algo.frames_per_batch`` frames over ``train.num_envs`` lockstep episodes per
seed (default: one whole episode per env). GAE is computed once per batch; then
``algo.epochs`` passes over it in minibatches of ``algo.minibatch_size``. The minibatches of
an epoch are cut from the batch with one permutation (no per-minibatch sampling from a
replay buffer, which is where TorchRL loops otherwise lose most of their time on small
minibatches).

The policy is a tanh-squashed Gaussian on the action bounds (``env.action_spec_unbatched``):
the actor (TorchRL's ``ProbabilisticActor``, :func:`make_ppo_models`) samples the pre-tanh
Gaussian ``z ~ N(loc, scale)`` (key ``"action_latent"``, an ``IndependentNormal``: analytic
log-prob and entropy) and a fixed map writes ``"action" = center + half_range * tanh(z)``.
The loss is ``ClipPPOLoss``'s on ``z``: the tanh's Jacobian depends on the stored sample
only, so the probability ratio (and the clipped objective) is the one of the
``TanhNormal`` on the action, without building the transformed distribution every
minibatch; the entropy bonus is the Gaussian's analytic entropy (the ``TanhNormal`` has
none, its Monte-Carlo estimate cost a sample and a log-prob per minibatch). The
deterministic policy is :class:`~cps_bench.agents.common.BoundedMLP` on the same mean
network (``center + half_range * tanh(loc)``), i.e. what the policy returns under
``set_exploration_type(ExplorationType.DETERMINISTIC)``.

The learner (:class:`PPO`) trains the seeds of a run at once, seed by seed the same
algorithm (:mod:`cps_bench.agents.stacked`): the collection policy samples with each
seed's own generator; per batch, the learning rate of the linear schedule, GAE once
(TorchRL's ``GAE`` on the values of the stacked critic, row by row), then ``algo.epochs``
passes, each over one permutation per seed (drawn from that seed's generator), in
minibatches of ``algo.minibatch_size`` per seed. The loss is ``ClipPPOLoss.forward`` written
on ``[S, minibatch, ...]`` (the tests hold it to TorchRL's): advantages standardised per
seed and minibatch, each seed's loss its minibatch mean, the seeds' losses summed (each
seed's gradient is its own), the gradient norm clipped per seed, one fused Adam over the
stacked parameters.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import torch
from tensordict import TensorDictBase
from tensordict.nn import AddStateIndependentNormalScale, TensorDictModule
from tensordict.nn.utils import mappings
from torch import nn
from torchrl.envs import ExplorationType
from torchrl.envs.utils import exploration_type
from torchrl.modules import IndependentNormal, ProbabilisticActor, ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from cps_bench.agents.common import BoxMap, end_at_time_limit, make_mlp
from cps_bench.agents.loop import Algorithm
from cps_bench.agents.privileged import critic_in_dim, critic_in_keys, time_limit_terminal
from cps_bench.agents.stacked import (
    build_seeds,
    clip_grad_norm_per_seed,
    groups,
    stack_mlps,
    stacked_mlp,
    take,
)
from cps_bench.config.base import (
    CRITICS,
    CollectorAlgoConfig,
    check,
    hidden_layers,
    one_of,
    positive,
    unit,
)
from cps_bench.config.registry import ALGOS

if TYPE_CHECKING:
    from cps_bench.config.schema import Config


@dataclass
class PPOConfig(CollectorAlgoConfig):
    """PPO hyper-parameters (``algo=ppo``, cps_bench/agents/ppo.py).

    ``frames_per_batch`` is one collector batch over all ``train.num_envs`` episodes; the
    default 4800 = 16 envs x 300 steps, so every batch holds whole episodes. It must be a
    multiple of ``train.num_envs`` and of ``minibatch_size``.
    """

    name: str = "ppo"
    frames_per_batch: int = 4800
    minibatch_size: int = 1200
    epochs: int = 10
    lr: float = 3e-4
    anneal_lr: bool = True  # linear decay to 0 over the budget
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_epsilon: float = 0.2
    entropy_coef: float = 1e-3
    critic_coef: float = 0.5
    max_grad_norm: float = 0.5
    init_std: float = 0.5  # initial std of the Gaussian before the tanh (action units of 1)
    hidden: list[int] = field(default_factory=lambda: [64, 64])
    time_limit_terminal: bool = True  # the last step of an episode does not bootstrap
    compile: bool = False  # torch.compile the update step
    critic: str = "privileged"  # privileged (+ true error and attack flag) | actor_obs

    def __post_init__(self) -> None:
        one_of("algo.critic", self.critic, CRITICS)
        positive(
            "algo",
            self,
            "frames_per_batch",
            "minibatch_size",
            "epochs",
            "lr",
            "clip_epsilon",
            "max_grad_norm",
            "init_std",
        )
        unit("algo", self, "gamma", "gae_lambda")
        check(self.entropy_coef >= 0, "algo.entropy_coef", self.entropy_coef, "must be >= 0")
        check(self.critic_coef > 0, "algo.critic_coef", self.critic_coef, "must be > 0")
        check(
            self.frames_per_batch % self.minibatch_size == 0,
            "algo.minibatch_size",
            self.minibatch_size,
            f"must divide algo.frames_per_batch={self.frames_per_batch}",
        )
        hidden_layers("algo.hidden", self.hidden)


ACTIVATION = "tanh"
LATENT_KEY = "action_latent"  # the pre-tanh Gaussian sample
LOG_PROB_KEY = f"{LATENT_KEY}_log_prob"
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)
LOSS_NAMES = ("loss_objective", "loss_critic", "loss_entropy", "grad_norm")


def make_ppo_models(env, algo: PPOConfig) -> tuple[ProbabilisticActor, ValueOperator, nn.Module]:
    """Actor (Gaussian on the pre-tanh action ``z``), critic, and the actor's mean network.

    :class:`PPO` stacks these networks of each seed; the TorchRL modules are what its
    loss and collection policy compute (``tests/agents/test_ppo_loss.py``).

    Args:
        env: the training env (for the observation and action specs).
        algo: PPO hyper-parameters (``hidden``, ``init_std``).
    """
    obs_dim = env.observation_spec["observation"].shape[-1]
    act_dim = env.action_spec_unbatched.shape[-1]
    loc_net = make_mlp(obs_dim, act_dim, algo.hidden, ACTIVATION)
    for layer in loc_net.modules():
        if isinstance(layer, nn.Linear):
            nn.init.orthogonal_(layer.weight, math.sqrt(2))
            layer.bias.data.zero_()
    last = [m for m in loc_net.modules() if isinstance(m, nn.Linear)][-1]
    nn.init.orthogonal_(last.weight, 0.01)  # start near a = 0: the fixed controller
    scale = AddStateIndependentNormalScale(act_dim, init_value=math.log(algo.init_std))
    actor = ProbabilisticActor(
        TensorDictModule(nn.Sequential(loc_net, scale), ["observation"], ["loc", "scale"]),
        in_keys=["loc", "scale"],
        out_keys=[LATENT_KEY],
        distribution_class=IndependentNormal,
        return_log_prob=True,
        default_interaction_type=ExplorationType.RANDOM,
    )
    value_net = make_mlp(critic_in_dim(algo, obs_dim), 1, algo.hidden, ACTIVATION)
    for layer in value_net.modules():
        if isinstance(layer, nn.Linear):
            nn.init.orthogonal_(layer.weight, math.sqrt(2))
            layer.bias.data.zero_()
    last = [m for m in value_net.modules() if isinstance(m, nn.Linear)][-1]
    nn.init.orthogonal_(last.weight, 1.0)
    critic = ValueOperator(value_net, in_keys=critic_in_keys(algo))  # the actor: observation only
    return actor, critic, loc_net


def make_loss(actor, critic, algo: PPOConfig) -> tuple[ClipPPOLoss, GAE]:
    """TorchRL's PPO loss (normalised advantages, entropy bonus) and its ``GAE`` estimator on
    one seed's networks: what :class:`PPO` computes (its clip bounds and coefficients are
    this loss's)."""
    adv = GAE(gamma=algo.gamma, lmbda=algo.gae_lambda, value_network=critic, average_gae=False)
    loss = ClipPPOLoss(
        actor_network=actor,
        critic_network=critic,
        clip_epsilon=algo.clip_epsilon,
        entropy_coeff=algo.entropy_coef,
        critic_coeff=algo.critic_coef,
        loss_critic_type="l2",
        normalize_advantage=True,
        functional=False,  # no parameter swapping per call (no target networks here)
        log_explained_variance=False,  # not logged
    )
    return loss, adv


class GaussianSampler(nn.Module):
    """Collection on ``[S*N, d]``: per seed ``z ~ N(loc, scale)`` (its own generator), its
    log-prob, and ``center + half_range * tanh(z)``.

    What the ``ProbabilisticActor`` with its ``IndependentNormal`` samples and logs, written
    out on tensors (no distribution object per step). Under
    ``set_exploration_type(DETERMINISTIC)`` (or ``MODE``/``MEAN``) ``z`` is the mean.
    """

    def __init__(self, learner: PPO):
        super().__init__()
        self.learner = [learner]  # not a submodule: the learner owns the parameters
        self.to_box = BoxMap(learner.low, learner.high)

    def forward(self, obs: torch.Tensor):
        lr = self.learner[0]
        with torch.no_grad():
            loc, scale = lr.loc_scale(groups(obs, lr.S))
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


class PPO(Algorithm):
    """PPO's part of the training loop (:func:`cps_bench.agents.loop.train_loop`).

    Built from the training env: each seed's actor (Gaussian on the pre-tanh action) and
    critic (:func:`make_ppo_models`), stacked; the clipped loss with its GAE estimator and
    one fused Adam over every seed's parameters. Per batch: the learning rate of the linear
    schedule, advantages once, then ``algo.epochs`` passes over one permutation per seed
    each. Its checkpoint state: the parameters, the optimiser and the seeds' generators.
    """

    name = "ppo"
    activation = ACTIVATION

    def __init__(self, cfg: Config, env, seeds: list[int]):
        super().__init__(cfg, env, seeds)
        algo: PPOConfig = self.algo
        # Create the models: each seed's, as its run builds them, stacked
        models, self.gens = build_seeds(self.seeds, lambda: make_ppo_models(env, algo))
        actors, critics, loc_nets = zip(*models)
        scales = [a.module[0].module[1] for a in actors]
        self.actor = stack_mlps(loc_nets)
        self.log_std = torch.stack([m.state_independent_scale.detach() for m in scales])
        self.log_std = self.log_std.clone().requires_grad_(True)
        self.scale_fn = scales[0]  # its mapping (exp) and floor; the parameter is ours
        self.critic = stack_mlps([c.module for c in critics])
        self.critic_keys = list(critics[0].in_keys)
        # Create the loss: ClipPPOLoss's clip bounds and coefficients, TorchRL's GAE
        ref, _ = make_loss(actors[0], critics[0], algo)
        self.clip = tuple(b.clone() for b in ref._clip_bounds)  # float32 log1p of the range
        self.coef = (ref.critic_coeff.clone(), ref.entropy_coeff.clone())
        self.gae = GAE(
            gamma=algo.gamma, lmbda=algo.gae_lambda, value_network=None, average_gae=False
        )
        # Create the optimiser
        self.params = [*self.actor, self.log_std, *self.critic]
        self.optimizer = torch.optim.Adam(self.params, lr=algo.lr, eps=1e-5, fused=True)
        self.n_mb = algo.frames_per_batch // algo.minibatch_size
        total_iters = math.ceil(cfg.train.total_frames / algo.frames_per_batch)
        self.total_updates = total_iters * algo.epochs * self.n_mb
        self.lr = algo.lr
        # Create the collection policy
        keys = [LATENT_KEY, LOG_PROB_KEY, "action"]
        self.policy = TensorDictModule(GaussianSampler(self), ["observation"], keys)
        self.step = torch.compile(self.gradient_step) if algo.compile else self.gradient_step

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
        # the learning rate of this iteration, then advantages once per batch
        alpha = 1.0 - (iteration * algo.epochs * self.n_mb) / self.total_updates
        self.lr = algo.lr * max(alpha, 0.0) if algo.anneal_lr else algo.lr
        for group in self.optimizer.param_groups:
            group["lr"] = self.lr
        if time_limit_terminal(self.cfg):
            data = end_at_time_limit(data)
        data = self.advantages(data)
        # epochs over one permutation per seed each
        keys = [*self.critic_keys, LATENT_KEY, LOG_PROB_KEY, "advantage", "value_target"]
        flat = {k: data.get(k).reshape(S, -1, *data.get(k).shape[2:]) for k in keys}
        n = next(iter(flat.values())).shape[1]
        losses, mb = [], algo.minibatch_size
        for _ in range(algo.epochs):
            perm = self.gens.randperm(n)  # [S, n]: each seed's own
            shuffled = {k: take(v, perm) for k, v in flat.items()}
            for i in range(0, n, mb):  # (contiguous: a set's minibatch is [S, mb, ...] rows)
                batch = {k: v[:, i : i + mb].contiguous() for k, v in shuffled.items()}
                losses.append(self.step(batch))
        mean = torch.stack(losses).mean(0)  # [S, 4]
        return [dict(zip(LOSS_NAMES, row)) for row in mean]

    def loss(self, mb: dict) -> dict[str, torch.Tensor]:
        """``ClipPPOLoss.forward`` per seed on ``mb`` (``key -> [S, B, ...]``): each output ``[S]``."""
        critic_coef, entropy_coef = self.coef
        adv = mb["advantage"]
        mean = adv.mean(dim=(1, 2), keepdim=True)
        std = adv.std(dim=(1, 2), keepdim=True).clamp_min(torch.finfo(torch.float).resolution)
        adv = (adv - mean) / std
        loc, scale = self.loc_scale(mb["observation"])
        log_scale = scale.log()
        dz = (mb[LATENT_KEY] - loc) / scale
        log_prob = (-0.5 * dz * dz - log_scale - _HALF_LOG_2PI).sum(-1)
        log_weight = (log_prob - mb[LOG_PROB_KEY]).unsqueeze(-1)
        log_weight_clip = log_weight.clamp(*self.clip)
        gain = torch.minimum(log_weight.exp() * adv, log_weight_clip.exp() * adv)
        entropy = (log_scale + (0.5 + _HALF_LOG_2PI)).sum(-1)
        # the critic's inputs: "observation" (+ "privileged" with algo.critic=privileged)
        x = torch.cat([mb[k] for k in self.critic_keys], -1)
        err = mb["value_target"] - stacked_mlp(x, self.critic, torch.tanh)
        return {
            "loss_objective": -gain.mean(dim=(1, 2)),
            "loss_critic": critic_coef * (err * err).mean(dim=(1, 2)),
            "loss_entropy": -entropy_coef * entropy.mean(1),
            "clip_fraction": (log_weight_clip != log_weight).float().mean(dim=(1, 2)),
        }

    def gradient_step(self, mb: dict) -> torch.Tensor:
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


ALGOS.register("ppo", schema=PPOConfig, impl=PPO, order=10, trains=True)
