"""The privileged critic (``algo.critic=privileged``): asymmetric actor-critic in simulation.

In training, the critic (PPO's value, DDPG's Q) may see what the simulator knows and the
controller does not: the true tracking error ``r_k - y_k``, the ground-truth attack flag,
the load disturbance acting now and the normalised time ``s_k`` (so the episode's time
limit is part of the critic's state even when the actor has no clock).
:class:`PrivilegedInfo` writes them under ``"privileged"`` ([B, 4]) in the training env only. The actor reads ``"observation"`` alone, so ``policy.pt`` (the deterministic
actor) has no path to them, and the evaluation env does not produce them.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs import Transform

PRIVILEGED_KEY = "privileged"
N_PRIVILEGED = 4  # true error, attack flag, load, s_k


class PrivilegedInfo(Transform):
    """``"privileged" = [r_k - y_k, attack active, d_k, s_k]`` on every step and reset.

    ``d_k`` is the load acting with the next input (the plant's disturbance table at step
    ``k``; the plant is the environment's base env).

    Args:
        num_envs: batch size.
        dtype: floating dtype.
    """

    def __init__(self, num_envs: int, dtype: torch.dtype = torch.float32):
        super().__init__(in_keys=[("plant", "y")], out_keys=[PRIVILEGED_KEY])
        self.num_envs, self.dtype = int(num_envs), dtype

    def _info(self, td: TensorDictBase) -> TensorDictBase:
        dt = self.dtype
        e_true = td.get(("ref", "r")) - td.get(("plant", "y"))
        flag = td.get(("attack", "active")).to(dt)
        load = self.parent.base_env.disturbance.at(td.get(("plant", "k")))
        s = td.get(("ref", "s")).to(dt)
        td.set(PRIVILEGED_KEY, torch.stack((e_true.to(dt), flag, load.to(dt), s), -1))
        return td

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._info(next_tensordict)

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        return self._info(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        shape = (self.num_envs, N_PRIVILEGED)
        observation_spec[PRIVILEGED_KEY] = Unbounded(shape, dtype=self.dtype)
        return observation_spec


def is_privileged(algo) -> bool:
    return getattr(algo, "critic", "actor_obs") == "privileged"


def time_limit_terminal(cfg) -> bool:
    """Whether the last step of an episode is terminal for the critic's targets
    (``algo.time_limit_terminal``): only if the critic sees the time, through the privileged
    entries or ``controller.obs_clock``; else the time limit is a truncation that bootstraps
    (the critic cannot tell the last step from any other)."""
    if not getattr(cfg.algo, "time_limit_terminal", False):
        return False
    return is_privileged(cfg.algo) or bool(cfg.controller.obs_clock)


def critic_in_keys(algo, *extra) -> list:
    """The critic's input keys: ``"observation"`` (+ ``"privileged"``) + ``extra``."""
    keys = ["observation"]
    if is_privileged(algo):
        keys.append(PRIVILEGED_KEY)
    return keys + list(extra)


def critic_in_dim(algo, obs_dim: int) -> int:
    """Width of the critic's observation input."""
    return obs_dim + (N_PRIVILEGED if is_privileged(algo) else 0)
