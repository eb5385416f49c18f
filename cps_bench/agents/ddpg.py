"""DDPG on the batched CPS env, in the style of TorchRL's ``sota-implementations/ddpg``.

The actor acts in ``[-1, 1]^d`` (key ``"action_unit"``); exploration noise
(Ornstein–Uhlenbeck by default, additive Gaussian with ``algo.noise=gaussian``) is added
there, and a fixed affine map writes the env's ``"action"`` on the action bounds (``±Δ``),
so the noise level is a fraction of each bound whatever Δ is. The critic reads
``("observation", "action_unit")``. The deterministic policy is the actor without noise,
``center + half_range * tanh(mlp(obs))``.

Each iteration collects ``algo.frames_per_batch`` frames per seed, stores them in the replay
storage (TorchRL's ``LazyTensorStorage`` with its round-robin writer, written out:
:class:`ReplayBuffer`) and, once ``algo.warmup_frames`` are in, takes
``algo.updates_per_batch`` gradient steps (critic, then actor, then a soft update of both
target networks). The noise is annealed over ``algo.noise_anneal * total_frames``.

The learner (:class:`DDPG`) trains the seeds of a run at once, seed by seed the same
algorithm (:mod:`cps_bench.agents.stacked`): the exploration noise (TorchRL's
Ornstein–Uhlenbeck or additive Gaussian, written out) draws from each seed's own generator
and keeps its per-episode state in the collector's tensordict as TorchRL's does; one replay
storage ``[S, buffer_size, ...]`` sampled per seed (``randint`` from that seed's generator,
the indices TorchRL's sampler draws, every batch of a round at once); with
``algo.obs_norm=sample`` each seed's samples are normalised with its own group's
statistics. The update is ``DDPGLoss``'s on ``[S, batch, ...]`` (the tests hold it to
TorchRL's): each seed's losses are its batch means, summed over seeds, gradient norms
clipped per seed, one Adam per network over the stacked parameters, the soft target update
one ``_foreach_lerp_``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from tensordict.utils import expand_as_right, expand_right
from torch import nn
from torchrl.data import Bounded
from torchrl.envs import ExplorationType, InitTracker
from torchrl.envs.utils import exploration_type
from torchrl.modules import AdditiveGaussianModule, OrnsteinUhlenbeckProcessModule, ValueOperator
from torchrl.objectives import DDPGLoss, SoftUpdate, ValueEstimators

from cps_bench.agents.common import BoxMap, end_at_time_limit, make_mlp
from cps_bench.agents.loop import Algorithm
from cps_bench.agents.privileged import (
    PRIVILEGED_KEY,
    critic_in_dim,
    critic_in_keys,
    time_limit_terminal,
)
from cps_bench.agents.stacked import (
    build_seeds,
    clip_grad_norm_per_seed,
    groups,
    normalise_groups,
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
RAW_KEY = "observation_raw"
LOSS_NAMES = ("loss_value", "loss_actor")
BUFFER_KEYS = [
    "observation",
    UNIT_KEY,
    ("next", "observation"),
    ("next", "reward"),
    ("next", "done"),
    ("next", "terminated"),
]


def buffer_keys(algo: DDPGConfig) -> list:
    """What the replay buffer stores: raw observations with ``algo.obs_norm=sample``,
    the privileged critic inputs with ``algo.critic=privileged``."""
    keys = list(BUFFER_KEYS)
    if algo.obs_norm == "sample":
        keys[0], keys[2] = RAW_KEY, ("next", RAW_KEY)
    if algo.critic == "privileged":
        keys += [PRIVILEGED_KEY, ("next", PRIVILEGED_KEY)]
    return keys


def make_ddpg_models(env, algo: DDPGConfig):
    """Actor in ``[-1, 1]`` (``TensorDictModule``), Q critic, and the actor's MLP
    (:class:`DDPG` stacks these networks of each seed).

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


def make_noise(env, algo: DDPGConfig, total_frames: int) -> nn.Module:
    """TorchRL's exploration noise on ``[-1, 1]`` (its level, parameters and annealing):
    ``OrnsteinUhlenbeckProcessModule`` or ``AdditiveGaussianModule``; :class:`Exploration`
    adds it with each seed's random numbers."""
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
            safe=False,  # Exploration clips to [-1, 1]
        )
    else:
        noise = AdditiveGaussianModule(
            spec=unit_spec,
            sigma_init=1.0,
            sigma_end=algo.noise_end,
            annealing_num_steps=anneal,
            std=algo.noise_sigma,
            action_key=UNIT_KEY,
            safe=False,  # Exploration clips to [-1, 1]
        )
    return noise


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
    """TorchRL's ``DDPGLoss`` with target actor and critic (TD(0) targets) and their soft
    update on one seed's networks: what :class:`DDPG` computes (its discount and soft-update
    weight are these modules')."""
    loss = DDPGLoss(
        actor, critic, loss_function=algo.loss_function, delay_actor=True, delay_value=True
    )
    loss.make_value_estimator(ValueEstimators.TD0, gamma=algo.gamma)
    return loss, SoftUpdate(loss, tau=algo.tau)


NOISE_KEY, STEPS_KEY = "_ou_prev_noise", "_ou_steps"  # TorchRL's OU state keys


class Exploration(TensorDictModuleBase):
    """``actor -> noise on [-1, 1] -> clip -> action`` of S seeds (DDPG's exploration policy).

    The noise is TorchRL's (:func:`make_noise`: its level, parameters and formulas), with
    seed ``k``'s random numbers drawn from seed ``k``'s generator for group ``k``; the clip
    is the projection onto the unit box that the noise modules' ``safe`` option does
    (``torch.clamp``), without the spec checks of their forward hook.
    """

    def __init__(self, learner: DDPG):
        super().__init__()
        self.learner = [learner]  # not a submodule: the learner owns the parameters
        self.to_box = BoxMap(learner.low, learner.high)
        self.in_keys = ["observation", "is_init"]
        ou = learner.algo.noise == "ou"
        self.out_keys = [NOISE_KEY, STEPS_KEY, UNIT_KEY, "action"] if ou else [UNIT_KEY, "action"]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        lr = self.learner[0]
        with torch.no_grad():
            obs = td.get("observation")
            unit = torch.tanh(stacked_mlp(groups(obs, lr.S), lr.actor, torch.relu))
            unit = unit.reshape(obs.shape[0], -1)
            if exploration_type() in (ExplorationType.RANDOM, None):
                if lr.algo.noise == "ou":
                    unit = self._ou(td, unit)
                else:
                    unit = self._gaussian(unit)
            unit = unit.clamp(-1.0, 1.0)
            td.set(UNIT_KEY, unit)
            td.set("action", self.to_box(unit))
        return td

    def _ou(self, td: TensorDictBase, unit: torch.Tensor) -> torch.Tensor:
        """``_OrnsteinUhlenbeckProcess.add_sample`` with per-seed normal draws."""
        lr = self.learner[0]
        ou, eps = lr.noise.ou, lr.noise.eps
        if STEPS_KEY not in td:
            noise = torch.zeros(unit.shape)
            steps = torch.zeros(td.batch_size, dtype=torch.long)
        else:
            noise, steps = td.get(NOISE_KEY).clone(), td.get(STEPS_KEY).clone()
        is_init = td.get("is_init").squeeze(-1)
        noise = torch.masked_fill(noise, expand_right(is_init, noise.shape), 0)
        steps = torch.masked_fill(steps, expand_right(is_init, steps.shape), 0)
        prev = noise + ou.x0
        rand = lr.gens.randn(unit.shape[0] // lr.S, unit.shape[1]).reshape(unit.shape)
        noise = (
            prev
            + ou.theta * (ou.mu - prev) * ou.dt
            + ou.current_sigma(expand_as_right(steps, prev)) * np.sqrt(ou.dt) * rand
        )
        td.set(NOISE_KEY, noise - ou.x0)
        td.set(STEPS_KEY, steps + 1)
        return unit + eps * noise

    def _gaussian(self, unit: torch.Tensor) -> torch.Tensor:
        """``AdditiveGaussianModule._add_noise`` with per-seed normal draws."""
        lr = self.learner[0]
        m = lr.noise
        shape = (unit.shape[0] // lr.S, unit.shape[1])
        noise = lr.gens.normal(m.mean.expand(shape), m.std.expand(shape)).reshape(unit.shape)
        return (unit + noise * m.sigma).clamp(-1.0, 1.0)


class ReplayBuffer:
    """S replay buffers in one storage ``[S, capacity, ...]``, written as TorchRL's.

    TorchRL's ``RoundRobinWriter`` on a ``LazyTensorStorage``: ``extend`` writes at
    ``(cursor + arange(n)) % capacity``; ``len`` is the number of stored transitions; a
    seed's sample is ``randint(0, len, (n,))`` from its generator (``RandomSampler``).
    """

    def __init__(self, capacity: int):
        self.capacity, self.cursor, self.size = int(capacity), 0, 0
        self.data: dict = {}

    def extend(self, rows: dict) -> None:
        """Append ``rows`` (``key -> [S, n, ...]``)."""
        n = next(iter(rows.values())).shape[1]
        index = torch.arange(self.cursor, self.cursor + n) % self.capacity
        for k, v in rows.items():
            if k not in self.data:
                self.data[k] = v.new_zeros(v.shape[0], self.capacity, *v.shape[2:])
            self.data[k][:, index] = v
        self.cursor = (self.cursor + n) % self.capacity
        self.size = min(self.size + n, self.capacity)

    def sample(self, gens, n: int) -> dict:
        idx = gens.randint(self.size, n)
        return {k: take(v, idx) for k, v in self.data.items()}

    def state_dict(self) -> dict:
        data = {"/".join(k) if isinstance(k, tuple) else k: v for k, v in self.data.items()}
        return {"cursor": self.cursor, "size": self.size, "data": data}

    def load_state_dict(self, state: dict) -> None:
        self.cursor, self.size = int(state["cursor"]), int(state["size"])
        self.data = {tuple(k.split("/")) if "/" in k else k: v for k, v in state["data"].items()}


class DDPG(Algorithm):
    """DDPG's part of the training loop (:func:`cps_bench.agents.loop.train_loop`).

    Built from the training env (``InitTracker`` appended for the OU noise): each seed's
    actor and critic (:func:`make_ddpg_models`), stacked, with their target networks; the
    exploration policy and its noise, two Adam optimisers and the replay storage. Per
    batch: store it, anneal the noise, and once ``algo.warmup_frames`` are in,
    ``algo.updates_per_batch`` gradient steps (critic, then actor, then a soft update of
    both target networks). A point of the curves is logged once per finished round of
    episodes. Its checkpoint state: online and target networks, both Adams, the noise
    level, the update count, the seeds' generators and (``algo.checkpoint_buffer``) the
    replay storage.
    """

    name = "ddpg"
    activation = ACTIVATION

    def __init__(self, cfg: Config, env, seeds: list[int]):
        env.append_transform(InitTracker())
        super().__init__(cfg, env, seeds)
        algo: DDPGConfig = self.algo
        # Create the models: each seed's, as its run builds them, stacked; the targets
        # start as copies of the online networks (as DDPGLoss's do)
        models, self.gens = build_seeds(self.seeds, lambda: make_ddpg_models(env, algo))
        actors, critics, mlps = zip(*models)
        self.actor = stack_mlps(mlps)
        self.critic = stack_mlps([c.module for c in critics])
        self.target_actor = stack_mlps(mlps, grad=False)
        self.target_critic = stack_mlps([c.module for c in critics], grad=False)
        # Create the loss: DDPGLoss's TD(0) discount and SoftUpdate's weight
        ref, target_updater = make_loss(actors[0], critics[0], algo)
        self.gamma = ref.value_estimator.gamma.clone()
        self.tau = 1 - target_updater.eps  # the lerp weight of SoftUpdate's step
        self.keys = [k for k in critics[0].in_keys if k != UNIT_KEY]  # the critic's state inputs
        self.loss_fn = F.mse_loss if algo.loss_function == "l2" else F.smooth_l1_loss
        # Create the optimisers, the replay storage and the exploration policy
        self.optim_actor = torch.optim.Adam(self.actor, lr=algo.lr_actor, foreach=True)
        self.optim_critic = torch.optim.Adam(self.critic, lr=algo.lr_critic, foreach=True)
        self.buffer = ReplayBuffer(algo.buffer_size)
        self.buffer_keys = buffer_keys(algo)
        self.n_updates = 0
        self.noise = make_noise(env, algo, cfg.train.total_frames)  # the same for every seed
        self.policy = Exploration(self)

    def _q(self, batch: dict, a: torch.Tensor, params, nxt: bool = False) -> torch.Tensor:
        state = [batch[("next", k) if nxt else k] for k in self.keys]
        return stacked_mlp(torch.cat([*state, a], -1), params, torch.relu)

    def _actor(self, obs: torch.Tensor, params) -> torch.Tensor:
        return torch.tanh(stacked_mlp(obs, params, torch.relu))

    def critic_loss(self, batch: dict) -> torch.Tensor:
        """The critic's loss per seed, ``[S]``: TorchRL's TD(0) target ``r + gamma * (1 -
        terminated) * Q'(s', pi'(s'))`` and ``algo.loss_function`` averaged over the batch."""
        with torch.no_grad():
            a_next = self._actor(batch[("next", "observation")], self.target_actor)
            q_next = self._q(batch, a_next, self.target_critic, nxt=True)
            not_terminated = (~batch[("next", "terminated")]).int()
            target = batch[("next", "reward")] + self.gamma * not_terminated * q_next
        pred = self._q(batch, batch[UNIT_KEY], self.critic).squeeze(-1)
        return self.loss_fn(pred, target.squeeze(-1), reduction="none").mean(1)

    def actor_loss(self, batch: dict) -> torch.Tensor:
        """The actor's loss per seed, ``[S]``: ``-Q(s, pi(s))`` averaged over the batch, plus
        ``algo.action_l2`` times the mean squared unit action (a second actor forward, as
        the loss of DDPGLoss's actor and a separate penalty compute it)."""
        obs = batch["observation"]
        q = self._q(batch, self._actor(obs, self.actor), [p.detach() for p in self.critic])
        loss = (-q.squeeze(-1)).mean(1)
        if self.algo.action_l2 > 0:
            loss = loss + self.algo.action_l2 * self._actor(obs, self.actor).square().mean((1, 2))
        return loss

    def step(self, batch: dict, *, update_actor: bool) -> torch.Tensor:
        """One update of every seed; returns ``[S, 2]`` (value loss, actor loss or NaN)."""
        max_norm = self.algo.max_grad_norm
        loss_value = self.critic_loss(batch)
        loss_value.sum().backward()
        clip_grad_norm_per_seed(self.critic, max_norm)
        self.optim_critic.step()
        self.optim_critic.zero_grad(set_to_none=True)
        if not update_actor:
            nan = torch.full_like(loss_value, float("nan"))
            return torch.stack((loss_value.detach(), nan), -1)
        loss_actor = self.actor_loss(batch)
        loss_actor.sum().backward()
        clip_grad_norm_per_seed(self.actor, max_norm)
        self.optim_actor.step()
        self.optim_actor.zero_grad(set_to_none=True)
        src = [p.detach() for p in self.actor + self.critic]
        torch._foreach_lerp_(self.target_actor + self.target_critic, src, self.tau)
        return torch.stack((loss_value, loss_actor), -1).detach()

    def sample(self, n: int) -> dict:
        """``n`` replay samples per seed; ``obs_norm=sample`` normalises them per group here."""
        batch = self.buffer.sample(self.gens, n)
        if self.algo.obs_norm == "sample":
            for key in (RAW_KEY, ("next", RAW_KEY)):
                out = "observation" if key == RAW_KEY else ("next", "observation")
                batch[out] = normalise_groups(self.wrapper, batch[key])
        return batch

    def update(self, data: TensorDictBase, *, iteration: int, frames: int) -> list[dict]:
        algo, S = self.algo, self.S
        if time_limit_terminal(self.cfg):
            data = end_at_time_limit(data)
        rows = {k: data.get(k) for k in self.buffer_keys}
        self.buffer.extend({k: v.reshape(S, -1, *v.shape[2:]) for k, v in rows.items()})
        anneal_noise(self.noise, data.numel() // S)
        if algo.obs_norm == "frozen" and frames >= algo.warmup_frames:
            self.wrapper.freeze_norm(True)
        if frames < algo.warmup_frames:
            return [{} for _ in range(S)]
        batch = self.sample(algo.batch_size * algo.updates_per_batch)
        losses = []
        for j in range(algo.updates_per_batch):
            mb = {
                k: v[:, j * algo.batch_size : (j + 1) * algo.batch_size] for k, v in batch.items()
            }
            self.n_updates += 1
            losses.append(self.step(mb, update_actor=self.n_updates % algo.policy_delay == 0))
        losses = torch.stack(losses, 1)  # [S, updates, 2]
        return [{k: v[~v.isnan()] for k, v in zip(LOSS_NAMES, seed.unbind(-1))} for seed in losses]

    def ready_to_log(self, stats: list) -> bool:
        return stats[0].episodes > 0

    def metrics(self) -> dict[str, float]:
        return {"noise": _noise_level(self.noise)}

    def actor_params(self) -> list[torch.Tensor]:
        return self.actor

    def state_dict(self) -> dict:
        nets = (self.actor, self.critic, self.target_actor, self.target_critic)
        state = {
            "updates": self.n_updates,
            "nets": [[p.detach().clone() for p in ps] for ps in nets],
            "optim_actor": self.optim_actor.state_dict(),
            "optim_critic": self.optim_critic.state_dict(),
            "noise": self.noise.state_dict(),
            "generators": self.gens.state_dict(),
        }
        if self.algo.checkpoint_buffer:
            state["buffer"] = self.buffer.state_dict()
        return state

    def load_state_dict(self, state: dict) -> None:
        self.n_updates = state["updates"]
        nets = (self.actor, self.critic, self.target_actor, self.target_critic)
        with torch.no_grad():
            for ps, vs in zip(nets, state["nets"]):
                for p, v in zip(ps, vs):
                    p.copy_(v)
        self.optim_actor.load_state_dict(state["optim_actor"])
        self.optim_critic.load_state_dict(state["optim_critic"])
        self.noise.load_state_dict(state["noise"])
        self.gens.load_state_dict(state["generators"])
        if "buffer" in state:
            self.buffer.load_state_dict(state["buffer"])


def _noise_level(noise) -> float:
    level = noise.eps if hasattr(noise, "eps") else noise.sigma
    return float(level)


ALGOS.register("ddpg", schema=DDPGConfig, impl=DDPG, order=20, trains=True)
