"""Gymnasium adapter: one episode stream of the batched TorchRL environment.

Importing this module registers ``cps_bench/RLPID-v0`` (``controller=pid``) and
``cps_bench/RLMPC-v0`` (``controller=mpc``); both accept ``overrides: list[str]`` (Hydra
overrides of the default config), e.g.
``gymnasium.make("cps_bench/RLPID-v0", overrides=["reward=exp", "seed=3"])``.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
import torch
from gymnasium import spaces

from cps_bench.assembly import make_env
from cps_bench.config import Config, load
from cps_bench.controllers.base import controller_of
from cps_bench.scenarios import training_config

ENV_IDS = {"cps_bench/RLPID-v0": "pid", "cps_bench/RLMPC-v0": "mpc"}


class CPSGymEnv(gymnasium.Env):
    """``make_env(cfg, 1, attacks=cfg.train.attacks)`` behind the gymnasium API.

    The agent's action is the controller wrapper's action (gain or weight increments,
    ``Box(-Δ, Δ)``); the observation is the wrapper's (``[z normalised online, parameters
    scaled to [0, 1], s_k]``, float32), the reward the configured one. Episodes never
    terminate; they are truncated after ``episode.steps`` steps (stepping on without a reset
    raises). ``info`` carries the true output ``y``, the measurement ``y_meas`` the
    controller used, the input ``u`` it commanded and the ground-truth ``attack`` flag.

    Seeding: ``reset(seed=s)`` re-seeds the environment's generator (plant draws, channel,
    attacks) and, unless the wrapper's normalisation is frozen, clears the online
    observation statistics, so that a seeded reset restarts the whole stream reproducibly.
    ``reset()`` without a seed goes on with the stream.

    Args:
        cfg: the validated config (controller, reward, channel, ...).
        attacks: attack types drawn per episode; default ``cfg.train.attacks``.

    Example:
        >>> from cps_bench.config import load
        >>> env = CPSGymEnv(load(["controller=pid", "controller.obs=paper"]))
        >>> obs, info = env.reset(seed=0)
        >>> obs.shape, env.action_space.shape
        ((8,), (3,))
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, cfg: Config, *, attacks: list[str] | None = None):
        super().__init__()
        self.cfg = cfg
        types = list(cfg.train.attacks) if attacks is None else list(attacks)
        self.env = make_env(training_config(cfg), 1, attacks=types)
        self.wrapper = w = controller_of(self.env)
        spec = self.env.action_spec
        self._action_dtype = spec.dtype
        self.action_space = spaces.Box(
            low=spec.space.low[0].numpy().astype(np.float32),
            high=spec.space.high[0].numpy().astype(np.float32),
            dtype=np.float32,
        )
        clip = float(w.norm.clip)
        n_par = w.n_params
        dim = self.env.observation_spec["observation"].shape[-1]
        if dim == 4 + n_par + 1:  # the paper's layout: [z normalised, parameters scaled, s_k]
            low = np.concatenate([np.full(4, -clip), np.zeros(n_par + 1)]).astype(np.float32)
            high = np.concatenate([np.full(4, clip), np.ones(n_par + 1)]).astype(np.float32)
        else:  # feature layouts with unbounded entries (controller.obs=extended)
            low = np.full(dim, -np.inf, dtype=np.float32)
            high = np.full(dim, np.inf, dtype=np.float32)
        self.observation_space = spaces.Box(low=low, high=high, dtype=np.float32)
        self._obs_low, self._obs_high = low, high
        self._td = None
        self._ended = True

    # -- helpers -----------------------------------------------------------------------------
    def _obs(self, td) -> np.ndarray:
        # Clipping only acts for a frozen, never fitted normaliser (raw z) or params outside
        # their bounds; the copy makes every returned array independent of the tensors.
        obs = td.get("observation")[0].numpy()
        return np.clip(obs, self._obs_low, self._obs_high)

    @staticmethod
    def _info(td) -> dict[str, Any]:
        return {
            "y": td.get(("plant", "y")).item(),
            "y_meas": td.get("y_meas").item(),
            "u": td.get(("controller", "u")).item(),
            "attack": bool(td.get(("attack", "active")).item()),
        }

    def _clear_norm(self) -> None:
        norm = self.wrapper.norm
        if not norm.frozen:  # through load_state_dict, so that derived caches are dropped too
            norm.load_state_dict({k: torch.zeros_like(v) for k, v in norm.state_dict().items()})

    # -- gymnasium API -----------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        if seed is not None:
            self.env.set_seed(int(seed))
            self._clear_norm()
        td = self.env.reset()
        self._td = td
        self._ended = False
        return self._obs(td), self._info(td)

    def step(self, action) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._ended:
            raise RuntimeError("the episode has ended (or not started): call reset() first")
        a = torch.as_tensor(np.asarray(action, dtype=np.float32), dtype=self._action_dtype)
        td = self._td
        td.set("action", a.reshape(1, -1))
        # TransformedEnv._step is what env.step wraps (minus shape/done bookkeeping that the
        # plant already does and the ("next", ...) nesting): ~12 % faster at batch size 1.
        nxt = self.env._step(td)
        self._td = nxt
        truncated = bool(nxt.get("truncated").item())
        terminated = bool(nxt.get("terminated").item())
        self._ended = truncated or terminated
        return self._obs(nxt), nxt.get("reward").item(), terminated, truncated, self._info(nxt)


def make_gym_env(
    controller: str = "pid", overrides: list[str] | None = None, **kwargs: Any
) -> CPSGymEnv:
    """Entry point of the registered ids: ``load([f"controller={controller}", *overrides])``.

    Args:
        controller: controller option (``pid`` for RLPID, ``mpc`` for RLMPC).
        overrides: further Hydra overrides of the default config.
        **kwargs: passed to :class:`CPSGymEnv` (e.g. ``attacks``).
    """
    cfg = load([f"controller={controller}", *(overrides or [])])
    return CPSGymEnv(cfg, **kwargs)


for _env_id, _controller in ENV_IDS.items():
    if _env_id not in gymnasium.registry:
        gymnasium.register(
            id=_env_id,
            entry_point="cps_bench.envs.gym:make_gym_env",
            kwargs={"controller": _controller},
        )
