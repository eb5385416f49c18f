"""DDPG on the batched CPS env, in the style of TorchRL's ``sota-implementations/ddpg``.

The actor acts in ``[-1, 1]^d`` (key ``"action_unit"``); exploration noise
(Ornstein–Uhlenbeck by default, additive Gaussian with ``algo.noise=gaussian``) is added
there, and a fixed affine map writes the env's ``"action"`` on the action bounds (``±Δ``),
so the noise level is a fraction of each bound whatever Δ is. The critic reads
``("observation", "action_unit")``. The deterministic policy is the actor without noise,
``center + half_range * tanh(mlp(obs))``.

Each iteration collects ``algo.frames_per_batch`` frames, stores them in a
``LazyTensorStorage`` replay buffer and, once ``algo.warmup_frames`` are in, takes
``algo.updates_per_batch`` gradient steps (critic, then actor, then a ``SoftUpdate`` of
both target networks). The noise is annealed over ``algo.noise_anneal * total_frames``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import Bounded, LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import InitTracker
from torchrl.modules import AdditiveGaussianModule, OrnsteinUhlenbeckProcessModule, ValueOperator
from torchrl.objectives import DDPGLoss, SoftUpdate, ValueEstimators

from cps_bench.agents.common import (
    BoxMap,
    EpisodeStats,
    deterministic_policy,
    end_at_time_limit,
    make_mlp,
)
from cps_bench.agents.loop import Algorithm
from cps_bench.agents.privileged import (
    PRIVILEGED_KEY,
    critic_in_dim,
    critic_in_keys,
    time_limit_terminal,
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
class DDPGConfig(CollectorAlgoConfig):
    """DDPG hyper-parameters (``algo=ddpg``, cps_bench/agents/ddpg.py).

    Each collector batch (``frames_per_batch`` over all ``train.num_envs`` episodes) is
    followed by ``updates_per_batch`` gradient steps on ``batch_size`` transitions sampled
    from the replay buffer, once ``warmup_frames`` have been collected. Exploration noise
    (``noise=ou`` or ``gaussian``) acts on the actor's output in [-1, 1] before it is scaled
    to the action bounds, and is annealed from ``noise_sigma`` to ``noise_sigma *
    noise_end`` over ``noise_anneal`` (a fraction of ``train.total_frames``).
    """

    name: str = "ddpg"
    frames_per_batch: int = 320
    updates_per_batch: int = 8
    batch_size: int = 256
    buffer_size: int = 200_000
    warmup_frames: int = 4800
    lr_actor: float = 1e-4
    lr_critic: float = 3e-4
    gamma: float = 0.99
    tau: float = 0.005  # SoftUpdate: target <- (1 - tau) target + tau online
    loss_function: str = "l2"  # critic regression: l2 | smooth_l1 (Huber)
    policy_delay: int = 1  # actor (and target) update every policy_delay critic updates
    # actor loss += action_l2 * mean(a^2), a in [-1, 1]: a pull towards the fixed controller
    action_l2: float = 1.0
    max_grad_norm: float = 1.0
    noise: str = "ou"  # ou | gaussian
    noise_sigma: float = 0.3
    noise_end: float = 0.1  # final noise as a fraction of noise_sigma
    noise_anneal: float = 0.8
    ou_theta: float = 0.15
    ou_dt: float = 0.1
    hidden: list[int] = field(default_factory=lambda: [64, 64])
    time_limit_terminal: bool = True  # the last step of an episode does not bootstrap
    checkpoint_buffer: bool = True  # save the replay buffer in checkpoint.pt (exact resume)
    critic: str = "privileged"  # privileged (+ true error and attack flag) | actor_obs
    # stored: normalised when collected (moving statistics) | sample: raw observations
    # stored, normalised with the statistics at sampling time | frozen: norm frozen after warm-up
    obs_norm: str = "sample"

    def __post_init__(self) -> None:
        one_of("algo.critic", self.critic, CRITICS)
        one_of("algo.obs_norm", self.obs_norm, ("stored", "sample", "frozen"))
        positive(
            "algo",
            self,
            "frames_per_batch",
            "updates_per_batch",
            "batch_size",
            "buffer_size",
            "lr_actor",
            "lr_critic",
            "tau",
            "max_grad_norm",
            "noise_sigma",
            "ou_theta",
            "ou_dt",
        )
        check(self.warmup_frames >= 0, "algo.warmup_frames", self.warmup_frames, "must be >= 0")
        unit("algo", self, "gamma", "tau", "noise_end", "noise_anneal")
        one_of("algo.noise", self.noise, ("ou", "gaussian"))
        one_of("algo.loss_function", self.loss_function, ("l2", "smooth_l1"))
        check(self.policy_delay >= 1, "algo.policy_delay", self.policy_delay, "must be >= 1")
        check(self.action_l2 >= 0, "algo.action_l2", self.action_l2, "must be >= 0")
        check(
            self.batch_size <= self.buffer_size,
            "algo.batch_size",
            self.batch_size,
            f"must be <= algo.buffer_size={self.buffer_size}",
        )
        hidden_layers("algo.hidden", self.hidden)


ACTIVATION = "relu"
UNIT_KEY = "action_unit"
BUFFER_KEYS = [
    "observation",
    UNIT_KEY,
    ("next", "observation"),
    ("next", "reward"),
    ("next", "done"),
    ("next", "terminated"),
]


class ClipToBox(BoxMap):
    """The noisy unit action clipped to ``[-1, 1]``, and ``center + half_range * x`` on the bounds.

    The clip is the projection onto the unit spec that the noise modules' ``safe`` option
    does (``torch.clamp``), without the spec checks of their forward hook.
    """

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = x.clamp(-1.0, 1.0)
        return x, super().forward(x)


def make_ddpg_models(env, algo: DDPGConfig):
    """Actor in ``[-1, 1]`` (``TensorDictModule``), Q critic, and the actor's MLP.

    Args:
        env: the training env (for the observation and action specs).
        algo: DDPG hyper-parameters (``hidden``).
    """
    obs_dim = env.observation_spec["observation"].shape[-1]
    act_dim = env.action_spec_unbatched.shape[-1]
    mlp = make_mlp(obs_dim, act_dim, algo.hidden, ACTIVATION)
    last = [m for m in mlp.modules() if isinstance(m, nn.Linear)][-1]
    nn.init.uniform_(last.weight, -3e-3, 3e-3)  # start near a = 0: the fixed controller
    nn.init.zeros_(last.bias)
    actor = TensorDictModule(nn.Sequential(mlp, nn.Tanh()), ["observation"], [UNIT_KEY])
    q_net = make_mlp(critic_in_dim(algo, obs_dim) + act_dim, 1, algo.hidden, ACTIVATION)
    last = [m for m in q_net.modules() if isinstance(m, nn.Linear)][-1]
    nn.init.uniform_(last.weight, -3e-3, 3e-3)
    critic = ValueOperator(  # the actor reads "observation" only
        q_net, in_keys=critic_in_keys(algo, UNIT_KEY), out_keys=["state_action_value"]
    )
    return actor, critic, mlp


def make_exploration(env, actor, algo: DDPGConfig, total_frames: int):
    """``actor -> noise on [-1, 1] -> affine map to "action"`` and the noise module."""
    act_dim = env.action_spec_unbatched.shape[-1]
    unit_spec = Bounded(-1.0, 1.0, (act_dim,))
    anneal = max(1, int(algo.noise_anneal * total_frames))
    if algo.noise == "ou":
        noise = OrnsteinUhlenbeckProcessModule(
            spec=unit_spec,
            eps_init=1.0,
            eps_end=algo.noise_end,
            annealing_num_steps=anneal,
            theta=algo.ou_theta,
            sigma=algo.noise_sigma,
            dt=algo.ou_dt,
            action_key=UNIT_KEY,
            safe=False,  # ClipToBox clips to [-1, 1]
        )
    else:
        noise = AdditiveGaussianModule(
            spec=unit_spec,
            sigma_init=1.0,
            sigma_end=algo.noise_end,
            annealing_num_steps=anneal,
            std=algo.noise_sigma,
            action_key=UNIT_KEY,
            safe=False,  # ClipToBox clips to [-1, 1]
        )
    low, high = env.action_spec_unbatched.space.low, env.action_spec_unbatched.space.high
    to_env = TensorDictModule(ClipToBox(low, high), [UNIT_KEY], [UNIT_KEY, "action"])
    return TensorDictSequential(actor, noise, to_env), noise


class ForeachSoftUpdate(SoftUpdate):
    """``SoftUpdate`` with one ``torch._foreach_lerp_`` over cached parameter lists.

    The same ``target.lerp_(source, 1 - eps)`` per parameter as ``SoftUpdate._step``,
    without walking the parameter TensorDicts at every update.
    """

    _pairs: tuple[list[torch.Tensor], list[torch.Tensor]] | None = None

    def step(self) -> None:
        if self._pairs is None:
            if not self.initialized:
                self.init_()
            for name in self._target_names:
                getattr(self.loss_module, name)
            src = [p.data for p in self._sources.values(True, True)]
            tgt = [
                self._targets.get((f"target_{key[0]}", *key[1:])).data
                for key in self._sources.keys(True, True)
            ]
            self._pairs = (src, tgt)
        src, tgt = self._pairs
        torch._foreach_lerp_(tgt, src, 1 - self.eps)


def anneal_noise(noise: nn.Module, frames: int) -> None:
    """``noise.step(frames)`` of TorchRL's OU / Gaussian modules without its per-frame loop.

    TorchRL subtracts ``(init - end) / annealing_num_steps`` from the level once per frame
    (floored at ``end``) with float32 tensor ops, a few microseconds each; the same float32
    arithmetic on numpy scalars gives the same bits (tested) for a fraction of the cost.
    """
    name = "eps" if hasattr(noise, "eps") else "sigma"
    level, end = getattr(noise, name), getattr(noise, f"{name}_end")
    delta = (getattr(noise, f"{name}_init") - end) / noise.annealing_num_steps  # as TorchRL
    x, d, e = np.float32(level.item()), np.float32(delta.item()), np.float32(end.item())
    for _ in range(frames):
        x = max(e, np.float32(x - d))
        if x == e:
            break
    level.data.fill_(float(x))


def make_loss(actor, critic, algo: DDPGConfig) -> tuple[DDPGLoss, SoftUpdate]:
    """``DDPGLoss`` with target actor and critic (TD(0) targets) and their soft update."""
    loss = DDPGLoss(
        actor, critic, loss_function=algo.loss_function, delay_actor=True, delay_value=True
    )
    loss.make_value_estimator(ValueEstimators.TD0, gamma=algo.gamma)
    return loss, ForeachSoftUpdate(loss, tau=algo.tau)


def make_replay_buffer(algo: DDPGConfig) -> TensorDictReplayBuffer:
    """Uniform replay over a ``LazyTensorStorage`` of ``algo.buffer_size`` transitions.

    The trainer samples every batch of a round at once (``sample(batch_size * updates)``).
    """
    return TensorDictReplayBuffer(storage=LazyTensorStorage(algo.buffer_size))


def ddpg_update(
    loss_module: DDPGLoss,
    optim_actor: torch.optim.Optimizer,
    optim_critic: torch.optim.Optimizer,
    target_updater: SoftUpdate,
    batch: TensorDictBase,
    max_grad_norm: float,
    *,
    update_actor: bool = True,
    action_l2: float = 0.0,
) -> torch.Tensor:
    """A critic step, then (if ``update_actor``) an actor step and a soft target update.

    Returns ``[loss_value, loss_actor]`` (``loss_actor`` is NaN when the actor is not updated).
    """
    loss_value, _ = loss_module.loss_value(batch)
    loss_value.backward()
    nn.utils.clip_grad_norm_(optim_critic.param_groups[0]["params"], max_grad_norm)
    optim_critic.step()
    optim_critic.zero_grad(set_to_none=True)
    if not update_actor:
        return torch.stack((loss_value.detach(), torch.full_like(loss_value, float("nan"))))
    loss_actor, _ = loss_module.loss_actor(batch)
    if action_l2 > 0:  # the actor shares its parameters with loss_module.actor_network_params
        a = loss_module.actor_network(batch.select("observation"))[UNIT_KEY]
        loss_actor = loss_actor + action_l2 * a.square().mean()
    loss_actor.backward()
    nn.utils.clip_grad_norm_(optim_actor.param_groups[0]["params"], max_grad_norm)
    optim_actor.step()
    optim_actor.zero_grad(set_to_none=True)
    target_updater.step()
    return torch.stack((loss_value, loss_actor)).detach()


def _mlp(x: torch.Tensor, params: list[torch.Tensor]) -> torch.Tensor:
    """TorchRL's ``MLP`` (Linear, ReLU, ..., Linear) on its parameter list, in layer order."""
    n = len(params) // 2
    for i in range(n):
        x = F.linear(x, params[2 * i], params[2 * i + 1])
        if i < n - 1:
            x = torch.relu(x)
    return x


class TensorUpdate:
    """:func:`ddpg_update` on plain tensors: the same operations in the same order, without
    ``DDPGLoss``'s TensorDict selections, parameter swaps (``to_module``) and value estimator.

    It reads the loss module's own parameter objects (online, target and the optimisers'),
    so the loss module, its state dict and the checkpoints are those of the TorchRL path;
    ``tests/agents/test_ddpg_parts.py`` holds it to :func:`ddpg_update` bit for bit over a
    run of updates. The critic reads ``cat(critic inputs, action_unit)`` (TorchRL's ``MLP``
    concatenates its inputs), the target is TorchRL's TD(0) ``r + gamma * (1 - terminated)
    * Q'(s', pi'(s'))``, the losses ``mse`` and ``-Q(s, pi(s))`` averaged over the batch.
    """

    def __init__(self, loss_module: DDPGLoss, algo: DDPGConfig, critic_keys: list):
        lm = loss_module
        self.actor = list(lm.actor_network_params.values(True, True))
        self.critic = list(lm.value_network_params.values(True, True))
        self.target_actor = list(lm.target_actor_network_params.values(True, True))
        self.target_critic = list(lm.target_value_network_params.values(True, True))
        self.gamma = lm.value_estimator.gamma
        self.keys = [k for k in critic_keys if k != UNIT_KEY]  # the critic's state inputs
        self.loss = F.mse_loss if algo.loss_function == "l2" else F.smooth_l1_loss
        self.algo = algo

    def actor_forward(self, obs: torch.Tensor, params: list[torch.Tensor]) -> torch.Tensor:
        return torch.tanh(_mlp(obs, params))

    def _q(self, batch, a: torch.Tensor, params: list[torch.Tensor], nxt: bool = False):
        state = [batch.get(("next", k) if nxt else k) for k in self.keys]
        return _mlp(torch.cat([*state, a], -1), params)

    def critic_loss(self, batch: TensorDictBase) -> torch.Tensor:
        with torch.no_grad():
            a_next = self.actor_forward(batch.get(("next", "observation")), self.target_actor)
            q_next = self._q(batch, a_next, self.target_critic, nxt=True)
            not_terminated = (~batch.get(("next", "terminated"))).int()
            target = batch.get(("next", "reward")) + self.gamma * not_terminated * q_next
        pred = self._q(batch, batch.get(UNIT_KEY), self.critic).squeeze(-1)
        return self.loss(pred, target.squeeze(-1), reduction="none").mean()

    def actor_loss(self, batch: TensorDictBase) -> torch.Tensor:
        obs = batch.get("observation")
        a = self.actor_forward(obs, self.actor)
        q = self._q(batch, a, [p.detach() for p in self.critic]).squeeze(-1)
        loss = (-q).mean()
        if self.algo.action_l2 > 0:  # a second actor forward, as ddpg_update's
            loss = loss + self.algo.action_l2 * self.actor_forward(obs, self.actor).square().mean()
        return loss

    def __call__(self, optim_actor, optim_critic, target_updater, batch, *, update_actor=True):
        """One update as :func:`ddpg_update`; returns ``[loss_value, loss_actor]``."""
        max_norm = self.algo.max_grad_norm
        loss_value = self.critic_loss(batch)
        loss_value.backward()
        nn.utils.clip_grad_norm_(self.critic, max_norm)
        optim_critic.step()
        optim_critic.zero_grad(set_to_none=True)
        if not update_actor:
            return torch.stack((loss_value.detach(), torch.full_like(loss_value, float("nan"))))
        loss_actor = self.actor_loss(batch)
        loss_actor.backward()
        nn.utils.clip_grad_norm_(self.actor, max_norm)
        optim_actor.step()
        optim_actor.zero_grad(set_to_none=True)
        target_updater.step()
        return torch.stack((loss_value, loss_actor)).detach()


LOSS_NAMES = ("loss_value", "loss_actor")
RAW_KEY = "observation_raw"


def buffer_keys(algo: DDPGConfig) -> list:
    """What the replay buffer stores: raw observations with ``algo.obs_norm=sample``,
    the privileged critic inputs with ``algo.critic=privileged``."""
    keys = list(BUFFER_KEYS)
    if algo.obs_norm == "sample":
        keys[0], keys[2] = RAW_KEY, ("next", RAW_KEY)
    if algo.critic == "privileged":
        keys += [PRIVILEGED_KEY, ("next", PRIVILEGED_KEY)]
    return keys


def sample_batch(buffer, algo: DDPGConfig, wrapper, size: int | None = None) -> TensorDictBase:
    """``size`` replay samples (default: the buffer's batch size); with ``obs_norm=sample``
    their raw observations are normalised here, with the observation statistics as they are now."""
    batch = buffer.sample(size)
    if algo.obs_norm == "sample":
        for key in (RAW_KEY, ("next", RAW_KEY)):
            out = "observation" if key == RAW_KEY else ("next", "observation")
            batch.set(out, wrapper.normalise_raw(batch.get(key)))
    return batch


class DDPG(Algorithm):
    """DDPG's part of the training loop (:func:`cps_bench.agents.loop.train_loop`).

    Built from the training env (``InitTracker`` appended for the OU noise): actor, critic,
    the exploration policy and its noise, ``DDPGLoss`` with target networks and their soft
    update, two Adam optimisers and the replay buffer. Per batch: store it, anneal the
    noise, and once ``algo.warmup_frames`` are in, ``algo.updates_per_batch`` gradient steps.
    A point of the curves is logged once per finished round of episodes. Its checkpoint
    state: loss module (networks and target networks), optimisers, noise, update count
    and (``algo.checkpoint_buffer``) the replay buffer.
    """

    name = "ddpg"
    activation = ACTIVATION

    def __init__(self, cfg: Config, env):
        env.append_transform(InitTracker())
        super().__init__(cfg, env)
        algo: DDPGConfig = self.algo
        actor, critic, self.actor_mlp = make_ddpg_models(env, algo)
        self.policy, self.noise = make_exploration(env, actor, algo, cfg.train.total_frames)
        self.loss_module, self.target_updater = make_loss(actor, critic, algo)
        lm = self.loss_module
        self.optim_actor = torch.optim.Adam(
            lm.actor_network_params.values(True, True), lr=algo.lr_actor, foreach=True
        )
        self.optim_critic = torch.optim.Adam(
            lm.value_network_params.values(True, True), lr=algo.lr_critic, foreach=True
        )
        self.buffer = make_replay_buffer(algo)
        self.keys = buffer_keys(algo)
        self.n_updates = 0
        self.step = TensorUpdate(self.loss_module, algo, critic_in_keys(algo, UNIT_KEY))

    def update(self, data: TensorDictBase, *, iteration: int, frames: int) -> dict:
        algo, wrapper = self.algo, self.wrapper
        if time_limit_terminal(self.cfg):
            data = end_at_time_limit(data)
        self.buffer.extend(data.reshape(-1).select(*self.keys))
        anneal_noise(self.noise, data.numel())
        if algo.obs_norm == "frozen" and frames >= algo.warmup_frames:
            wrapper.freeze_norm(True)
        if frames < algo.warmup_frames:
            return {}
        # every batch of this round at once (same indices as one sample() per update)
        n = algo.batch_size * algo.updates_per_batch
        losses = []
        for batch in sample_batch(self.buffer, algo, wrapper, n).split(algo.batch_size):
            self.n_updates += 1
            losses.append(
                self.step(
                    self.optim_actor,
                    self.optim_critic,
                    self.target_updater,
                    batch,
                    update_actor=self.n_updates % algo.policy_delay == 0,
                )
            )
        losses = torch.stack(losses)
        return {k: v[~v.isnan()] for k, v in zip(LOSS_NAMES, losses.unbind(-1))}

    def ready_to_log(self, stats: EpisodeStats) -> bool:
        return stats.episodes > 0

    def metrics(self) -> dict[str, float]:
        return {"noise": _noise_level(self.noise)}

    def state_dict(self) -> dict:
        state = {
            "updates": self.n_updates,
            "loss_module": self.loss_module.state_dict(),
            "optim_actor": self.optim_actor.state_dict(),
            "optim_critic": self.optim_critic.state_dict(),
            "noise": self.noise.state_dict(),
        }
        if self.algo.checkpoint_buffer:
            state["buffer"] = self.buffer.state_dict()
        return state

    def load_state_dict(self, state: dict) -> None:
        self.n_updates = state["updates"]
        self.loss_module.load_state_dict(state["loss_module"])
        self.optim_actor.load_state_dict(state["optim_actor"])
        self.optim_critic.load_state_dict(state["optim_critic"])
        self.noise.load_state_dict(state["noise"])
        if "buffer" in state:
            self.buffer.load_state_dict(state["buffer"])

    def deterministic_policy(self) -> TensorDictModule:
        spec = self.env.action_spec_unbatched
        return deterministic_policy(self.actor_mlp, spec.space.low.clone(), spec.space.high.clone())


def _noise_level(noise) -> float:
    level = noise.eps if hasattr(noise, "eps") else noise.sigma
    return float(level)


ALGOS.register("ddpg", schema=DDPGConfig, impl=DDPG, order=20, trains=True)
