"""DDPG for S seeds at once: :class:`~cps_bench.agents.ddpg.DDPG` with stacked parameters.

The same algorithm as the single-seed trainer, seed by seed: the exploration noise
(TorchRL's Ornstein–Uhlenbeck or additive Gaussian, written out) draws from each seed's own
generator and keeps its per-episode state in the collector's tensordict as TorchRL's does;
one replay storage ``[S, buffer_size, ...]`` written round-robin as TorchRL's
``LazyTensorStorage`` and sampled per seed (``randint`` from that seed's generator, the
indices TorchRL's sampler draws); with ``algo.obs_norm=sample`` each seed's samples are
normalised with its own group's statistics. The update is
:class:`~cps_bench.agents.ddpg.TensorUpdate`'s on ``[S, batch, ...]``: each seed's losses
are its batch means, summed over seeds, gradient norms clipped per seed, one Adam per
network over the stacked parameters, the soft target update one ``_foreach_lerp_``.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import expand_as_right, expand_right
from torchrl.envs import ExplorationType, InitTracker
from torchrl.envs.utils import exploration_type

from cps_bench.agents.common import BoxMap, end_at_time_limit
from cps_bench.agents.ddpg import (
    ACTIVATION,
    LOSS_NAMES,
    RAW_KEY,
    UNIT_KEY,
    _noise_level,
    anneal_noise,
    buffer_keys,
)
from cps_bench.agents.privileged import time_limit_terminal
from cps_bench.agents.stacked import (
    StackedAlgorithm,
    clip_grad_norm_per_seed,
    groups,
    normalise_groups,
    register_stacked,
    stacked_mlp,
    take,
)

NOISE_KEY, STEPS_KEY = "_ou_prev_noise", "_ou_steps"  # TorchRL's OU state keys


class StackedExploration(TensorDictModuleBase):
    """``actor -> noise on [-1, 1] -> clip -> action`` of S seeds (DDPG's exploration policy).

    The noise is TorchRL's (``OrnsteinUhlenbeckProcessModule`` / ``AdditiveGaussianModule``
    of the single-seed learner: its level, parameters and formulas), with seed ``k``'s
    random numbers drawn from seed ``k``'s generator for group ``k``.
    """

    def __init__(self, learner: StackedDDPG):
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


class StackedReplay:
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


@register_stacked("ddpg")
class StackedDDPG(StackedAlgorithm):
    """DDPG's part of the seed-set loop.

    Its state: online and target networks, both Adams, the noise level, the update count,
    the seeds' generators and (``algo.checkpoint_buffer``) the replay storage.
    """

    name = "ddpg"
    activation = ACTIVATION

    def __init__(self, cfg, env, singles):
        env.append_transform(InitTracker())
        super().__init__(cfg, env, singles)
        algo, steps = self.algo, [s.algo.step for s in singles]
        self.noise = singles[0].algo.noise  # level and parameters (the same for every seed)
        self.actor = _stack([s.actor for s in steps], True)
        self.critic = _stack([s.critic for s in steps], True)
        self.target_actor = _stack([s.target_actor for s in steps], False)
        self.target_critic = _stack([s.target_critic for s in steps], False)
        self.gamma, self.keys = steps[0].gamma, steps[0].keys
        self.tau = 1 - singles[0].algo.target_updater.eps  # ForeachSoftUpdate's weight
        self.loss_fn = F.mse_loss if algo.loss_function == "l2" else F.smooth_l1_loss
        self.optim_actor = torch.optim.Adam(self.actor, lr=algo.lr_actor, foreach=True)
        self.optim_critic = torch.optim.Adam(self.critic, lr=algo.lr_critic, foreach=True)
        self.buffer = StackedReplay(algo.buffer_size)
        self.buffer_keys = buffer_keys(algo)
        self.n_updates = 0
        self.policy = StackedExploration(self)

    def _q(self, batch: dict, a: torch.Tensor, params, nxt: bool = False) -> torch.Tensor:
        state = [batch[("next", k) if nxt else k] for k in self.keys]
        return stacked_mlp(torch.cat([*state, a], -1), params, torch.relu)

    def _actor(self, obs: torch.Tensor, params) -> torch.Tensor:
        return torch.tanh(stacked_mlp(obs, params, torch.relu))

    def critic_loss(self, batch: dict) -> torch.Tensor:
        """``TensorUpdate.critic_loss`` per seed, ``[S]``."""
        with torch.no_grad():
            a_next = self._actor(batch[("next", "observation")], self.target_actor)
            q_next = self._q(batch, a_next, self.target_critic, nxt=True)
            not_terminated = (~batch[("next", "terminated")]).int()
            target = batch[("next", "reward")] + self.gamma * not_terminated * q_next
        pred = self._q(batch, batch[UNIT_KEY], self.critic).squeeze(-1)
        return self.loss_fn(pred, target.squeeze(-1), reduction="none").mean(1)

    def actor_loss(self, batch: dict) -> torch.Tensor:
        """``TensorUpdate.actor_loss`` per seed, ``[S]``."""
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


def _stack(lists: list[list[torch.Tensor]], grad: bool) -> list[torch.Tensor]:
    out = [torch.stack([p.detach() for p in ps]).clone() for ps in zip(*lists)]
    return [p.requires_grad_(grad) for p in out]
