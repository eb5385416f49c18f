"""PPO on the batched CPS env, in the style of TorchRL's ``sota-implementations/ppo``.

A batch is ``algo.frames_per_batch`` frames over ``train.num_envs`` lockstep episodes
(default: one whole episode per env). GAE is computed once per batch; then ``algo.epochs``
passes over it in minibatches of ``algo.minibatch_size``. The minibatches of an epoch are
cut from the batch with one permutation and one ``split`` (no per-minibatch sampling from
a replay buffer), which is where TorchRL loops otherwise lose most of their time on small
minibatches.

The policy is a tanh-squashed Gaussian on the action bounds (``env.action_spec_unbatched``):
the ``ProbabilisticActor`` samples the pre-tanh Gaussian ``z ~ N(loc, scale)`` (key
``"action_latent"``, an ``IndependentNormal``: analytic log-prob and entropy) and a fixed
map writes ``"action" = center + half_range * tanh(z)``. ``ClipPPOLoss`` works on ``z``: the
tanh's Jacobian depends on the stored sample only, so the probability ratio (and the
clipped objective) is the one of the ``TanhNormal`` on the action, without building the
transformed distribution every minibatch; the entropy bonus is the Gaussian's analytic
entropy (the ``TanhNormal`` has none, its Monte-Carlo estimate cost a sample and a
log-prob per minibatch). The deterministic policy is :class:`BoundedMLP` on the same mean
network (``center + half_range * tanh(loc)``), i.e. what the policy returns under
``set_exploration_type(ExplorationType.DETERMINISTIC)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import AddStateIndependentNormalScale, TensorDictModule
from torch import nn
from torchrl.envs import ExplorationType
from torchrl.envs.utils import exploration_type
from torchrl.modules import IndependentNormal, ProbabilisticActor, ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from cps_bench.agents.common import BoxMap, deterministic_policy, end_at_time_limit, make_mlp
from cps_bench.agents.loop import Algorithm
from cps_bench.agents.privileged import critic_in_dim, critic_in_keys, time_limit_terminal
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
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


class TanhGaussianSampler(nn.Module):
    """Collection: ``z ~ N(loc, scale)``, its log-prob, and ``center + half_range * tanh(z)``.

    What the ``ProbabilisticActor`` with its ``IndependentNormal`` samples and logs, written
    out on tensors (no distribution object per step). Under
    ``set_exploration_type(DETERMINISTIC)`` (or ``MODE``/``MEAN``) ``z`` is the mean.

    Args:
        loc_scale: maps the observation to ``(loc, scale)`` (the actor's first module).
        low, high: action bounds.
    """

    def __init__(self, loc_scale: nn.Module, low: torch.Tensor, high: torch.Tensor):
        super().__init__()
        self.loc_scale = loc_scale
        self.to_box = BoxMap(low, high)

    def forward(self, obs: torch.Tensor):
        loc, scale = self.loc_scale(obs)
        if exploration_type() in (ExplorationType.RANDOM, None):
            noise = torch.randn_like(loc)
            z = loc + scale * noise
        else:
            noise = torch.zeros_like(loc)
            z = loc
        log_prob = (-0.5 * noise * noise - scale.log() - _HALF_LOG_2PI).sum(-1)
        return z, log_prob, self.to_box(torch.tanh(z))


def make_policy(env, actor: ProbabilisticActor) -> TensorDictModule:
    """The collection policy on ``actor``'s networks: writes ``z``, its log-prob, ``"action"``."""
    low, high = _bounds(env)
    sampler = TanhGaussianSampler(actor.module[0].module, low, high)
    keys = [LATENT_KEY, f"{LATENT_KEY}_log_prob", "action"]
    return TensorDictModule(sampler, in_keys=["observation"], out_keys=keys)


def make_ppo_models(env, algo: PPOConfig) -> tuple[ProbabilisticActor, ValueOperator, nn.Module]:
    """Actor (Gaussian on the pre-tanh action ``z``), critic, and the actor's mean network.

    :func:`make_policy` puts the actor on the action bounds for collection.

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


class GaussianClipPPOLoss(ClipPPOLoss):
    """``ClipPPOLoss`` with a tensor-level forward for a Gaussian actor and a value critic.

    The objective, keys, parameters and state dict are ``ClipPPOLoss``'s (advantages
    standardised by its own helper, the clipped surrogate on ``log π(z) - log π_old(z)``,
    ``-entropy_coeff`` times the analytic entropy, ``critic_coeff`` times the squared error
    of the value); only the path is shorter: the actor's and the critic's networks are
    called on the observation tensor, and the Gaussian's log-prob and entropy are written
    out, instead of building the distribution and the intermediate TensorDicts per
    minibatch. It needs an actor whose first module maps ``"observation"`` to
    ``(loc, scale)`` with an ``IndependentNormal`` on top, a critic reading
    ``"observation"`` (and ``"privileged"``, :mod:`cps_bench.agents.privileged`) and ``loss_critic_type="l2"`` (``make_loss`` builds exactly that; the
    tests hold it to the parent's forward). Outputs: ``loss_objective``, ``loss_critic``,
    ``loss_entropy``, ``entropy``, ``clip_fraction``.
    """

    @property
    def _critic_keys(self) -> list:
        return list(self.critic_network.in_keys)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        keys = self.tensor_keys
        obs = tensordict.get("observation")
        z = tensordict.get(keys.action)
        adv = tensordict.get(keys.advantage)
        adv = self._maybe_normalize_advantage(adv, tensordict, update_norm=False)
        loc, scale = self.actor_network.module[0].module(obs)
        log_scale = scale.log()
        dz = (z - loc) / scale
        log_prob = (-0.5 * dz * dz - log_scale - _HALF_LOG_2PI).sum(-1)
        log_weight = (log_prob - tensordict.get(keys.sample_log_prob)).unsqueeze(-1)
        low, high = self._clip_bounds
        log_weight_clip = log_weight.clamp(low, high)
        gain = torch.minimum(log_weight.exp() * adv, log_weight_clip.exp() * adv)
        entropy = (log_scale + (0.5 + _HALF_LOG_2PI)).sum(-1)
        # the critic's inputs: "observation" (+ "privileged" with algo.critic=privileged)
        value = self.critic_network.module(*(tensordict.get(k) for k in self._critic_keys))
        err = tensordict.get(keys.value_target) - value
        return TensorDict(
            loss_objective=-gain.mean(),
            loss_critic=self.critic_coeff * (err * err).mean(),
            loss_entropy=-self.entropy_coeff * entropy.mean(),
            entropy=entropy.detach().mean(),
            clip_fraction=(log_weight_clip != log_weight).float().mean(),
        )


def make_loss(actor, critic, algo: PPOConfig) -> tuple[ClipPPOLoss, GAE]:
    """The PPO loss (normalised advantages, entropy bonus) and its ``GAE`` estimator."""
    adv = GAE(gamma=algo.gamma, lmbda=algo.gae_lambda, value_network=critic, average_gae=False)
    loss = GaussianClipPPOLoss(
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


def ppo_update(
    loss_module: ClipPPOLoss,
    optimizer: torch.optim.Optimizer,
    minibatch: TensorDictBase,
    max_grad_norm: float,
) -> torch.Tensor:
    """One gradient step on ``minibatch``; returns ``[objective, critic, entropy, grad norm]``."""
    loss = loss_module(minibatch)
    total = loss["loss_objective"] + loss["loss_critic"] + loss["loss_entropy"]
    total.backward()
    gn = nn.utils.clip_grad_norm_(optimizer.param_groups[0]["params"], max_grad_norm)
    optimizer.step()
    optimizer.zero_grad(set_to_none=True)
    return torch.stack(
        (loss["loss_objective"], loss["loss_critic"], loss["loss_entropy"], gn)
    ).detach()


LOSS_NAMES = ("loss_objective", "loss_critic", "loss_entropy", "grad_norm")


class PPO(Algorithm):
    """PPO's part of the training loop (:func:`cps_bench.agents.loop.train_loop`).

    Built from the training env: actor (Gaussian on the pre-tanh action), critic, the clipped
    loss with its GAE estimator and one Adam over both networks. Per batch: the learning
    rate of the linear schedule, advantages once, then ``algo.epochs`` passes over one
    permutation each. Its checkpoint state is the loss module (both networks) and the
    optimiser.
    """

    name = "ppo"
    activation = ACTIVATION

    def __init__(self, cfg: Config, env):
        super().__init__(cfg, env)
        algo: PPOConfig = self.algo
        self.actor, critic, self.loc_net = make_ppo_models(env, algo)
        self.loss_module, self.adv_module = make_loss(self.actor, critic, algo)
        params = self.loss_module.parameters()
        self.optimizer = torch.optim.Adam(params, lr=algo.lr, eps=1e-5, fused=True)
        self.n_mb = algo.frames_per_batch // algo.minibatch_size
        total_iters = math.ceil(cfg.train.total_frames / algo.frames_per_batch)
        self.total_updates = total_iters * algo.epochs * self.n_mb
        self.policy = make_policy(env, self.actor)
        self.step = torch.compile(ppo_update) if algo.compile else ppo_update
        self.lr = algo.lr

    def update(self, data: TensorDictBase, *, iteration: int, frames: int) -> dict:
        algo = self.algo
        # the learning rate of this iteration, then advantages once per batch
        alpha = 1.0 - (iteration * algo.epochs * self.n_mb) / self.total_updates
        self.lr = algo.lr * max(alpha, 0.0) if algo.anneal_lr else algo.lr
        for group in self.optimizer.param_groups:
            group["lr"] = self.lr
        if time_limit_terminal(self.cfg):
            data = end_at_time_limit(data)
        with torch.no_grad():
            data = self.adv_module(data)
        # epochs over one permutation each
        flat = data.reshape(-1).select(*_loss_keys(self.loss_module), strict=False)
        losses = []
        for _ in range(algo.epochs):
            for mb in flat[torch.randperm(flat.shape[0])].split(algo.minibatch_size):
                losses.append(self.step(self.loss_module, self.optimizer, mb, algo.max_grad_norm))
        return dict(zip(LOSS_NAMES, torch.stack(losses).mean(0)))

    def metrics(self) -> dict[str, float]:
        return {"lr": self.lr}

    def state_dict(self) -> dict:
        return {
            "loss_module": self.loss_module.state_dict(),
            "optimizer": self.optimizer.state_dict(),
        }

    def load_state_dict(self, state: dict) -> None:
        self.loss_module.load_state_dict(state["loss_module"])
        self.optimizer.load_state_dict(state["optimizer"])

    def deterministic_policy(self) -> TensorDictModule:
        return deterministic_policy(self.loc_net, *_bounds(self.env))


def _bounds(env) -> tuple[torch.Tensor, torch.Tensor]:
    spec = env.action_spec_unbatched
    return spec.space.low.clone(), spec.space.high.clone()


def _loss_keys(loss_module: ClipPPOLoss) -> list:
    keys = list(loss_module.in_keys)
    vk = loss_module.tensor_keys
    return keys + [vk.advantage, vk.value_target, vk.value, vk.sample_log_prob]


ALGOS.register("ppo", schema=PPOConfig, impl=PPO, order=10, trains=True)
