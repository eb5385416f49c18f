"""Gymnasium adapter: one episode stream of the batched TorchRL environment.

Importing this module registers ``cps_bench/RLPID-v0`` (``controller=pid``) and
``cps_bench/RLMPC-v0`` (``controller=mpc``); both accept ``overrides: list[str]`` (Hydra
overrides of the default config), e.g.
``gymnasium.make("cps_bench/RLPID-v0", overrides=["reward=exp", "seed=3"])``.

``gymnasium.make`` returns the env inside gymnasium's wrappers (``OrderEnforcing``, the
passive checker), so this adapter's own methods (:meth:`CPSGymEnv.torchrl_policy`,
:meth:`CPSGymEnv.norm_state`) are on ``env.unwrapped``; :func:`evaluate_agent` takes the
wrapped env and scores an agent with the project's evaluation. The ids, spaces, interface
versions and the normaliser: ``docs/gym.md``; a worked example: ``examples/gym_sb3.py``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from typing import TYPE_CHECKING, Any

import gymnasium
import numpy as np
import torch
from gymnasium import spaces

from cps_bench.config.scenarios import training_config
from cps_bench.config.schema import Config, load
from cps_bench.controllers.assembly import make_env
from cps_bench.controllers.base import controller_of

if TYPE_CHECKING:
    from cps_bench.evaluation.evaluate import EvalResult

ENV_IDS = {"cps_bench/RLPID-v0": "pid", "cps_bench/RLMPC-v0": "mpc"}
INTERFACES = ("v1", "v0")
CALIB_SEED = 20_261_214  # the generator seed of the v1 normaliser's calibration episodes
CALIB_EPISODES = 16
_NORM_CACHE: dict[str, dict[str, torch.Tensor]] = {}


def fixed_norm_state(cfg: Config, attacks: list[str]) -> dict[str, torch.Tensor]:
    """The v1 normaliser: fitted on the fixed controller's episodes, the same for every seed.

    :data:`CALIB_EPISODES` episodes of ``training_config(cfg)`` (the training attack mix and
    magnitudes) at the zero action, generator seeded :data:`CALIB_SEED`; cached per config.
    """
    from cps_bench.evaluation.evaluate import zero_policy

    key = repr((replace(cfg, seed=0), sorted(attacks)))
    if key not in _NORM_CACHE:
        env = make_env(training_config(cfg), CALIB_EPISODES, attacks=attacks, seed=CALIB_SEED)
        with torch.no_grad():
            env.rollout(cfg.episode.steps, zero_policy(env), break_when_any_done=False)
        state = controller_of(env).norm.state_dict()
        _NORM_CACHE[key] = {k: v.clone() for k, v in state.items()}
    return _NORM_CACHE[key]


class CPSGymEnv(gymnasium.Env):
    """``make_env(cfg, 1, attacks=cfg.train.attacks)`` behind the gymnasium API.

    The agent's action is the controller wrapper's action (``Box(-1, 1)`` for the default
    residual mode, ``Box(-Δ, Δ)`` for increments); the observation is the wrapper's
    (``[z normalised, parameters]``, float32; ``s_k`` too with ``controller.obs_clock=true``), the reward the configured one. ``info``
    carries the reference ``r``, the true output ``y``, the measurement ``y_meas`` the controller used, the input
    ``u`` it commanded and the ground-truth ``attack`` flag. Stepping on after the end of an
    episode without a reset raises.

    ``interface``:

    * ``v1`` (default): the observation normaliser is **fixed**: fitted once per config on
      :data:`CALIB_EPISODES` episodes of the fixed controller (zero action) of the training
      distribution with the generator seeded :data:`CALIB_SEED`, then frozen, so every
      instance of a config, in training and in evaluation, maps a state to the same
      observation (:meth:`norm_state` is what :func:`cps_bench.evaluation.evaluate.evaluate` needs).
      With ``controller.obs_clock=true`` the episode **terminates** after ``episode.steps``
      steps: the observation holds the time ``s_k = k/N``, so the horizon is part of the
      task (the last step does not bootstrap). Without the clock (the default) the agent
      cannot tell the last step from any other, so the time limit is a *truncation*.
    * ``v0`` (the first adapter): the normaliser adapts online in every instance (each of a
      vector of envs with its own statistics; a seeded reset clears them) and the episode is
      *truncated* after ``episode.steps`` steps.

    Seeding: ``reset(seed=s)`` re-seeds the environment's generator (plant draws, channel,
    attacks), so that a seeded reset restarts the whole stream reproducibly; ``reset()``
    without a seed goes on with the stream.

    Args:
        cfg: the validated config (controller, reward, channel, ...).
        attacks: attack types drawn per episode; default ``cfg.train.attacks``.
        interface: ``v1`` | ``v0``.

    Example:
        >>> from cps_bench.config.schema import load
        >>> env = CPSGymEnv(load(["controller=pid", "controller.obs=paper"]))
        >>> obs, info = env.reset(seed=0)
        >>> obs.shape, env.action_space.shape
        ((8,), (3,))
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, cfg: Config, *, attacks: list[str] | None = None, interface: str = "v1"):
        super().__init__()
        if interface not in INTERFACES:
            raise ValueError(
                f"interface={interface!r} is not allowed: one of {', '.join(INTERFACES)}"
            )
        self.cfg = cfg
        self.interface = interface
        types = list(cfg.train.attacks) if attacks is None else list(attacks)
        self.env = make_env(training_config(cfg), 1, attacks=types)
        self.wrapper = w = controller_of(self.env)
        if interface == "v1":
            w.norm.load_state_dict(fixed_norm_state(cfg, types))
            w.freeze_norm(True)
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
        tail = n_par + int(w.observe_clock)
        if dim == 4 + tail:  # the paper's layout: [z normalised, parameters scaled(, s_k)]
            low = np.concatenate([np.full(4, -clip), np.zeros(tail)]).astype(np.float32)
            high = np.concatenate([np.full(4, clip), np.ones(tail)]).astype(np.float32)
        else:  # feature layouts with unbounded entries (controller.obs=extended)
            low = np.full(dim, -np.inf, dtype=np.float32)
            high = np.full(dim, np.inf, dtype=np.float32)
        self.observation_space = spaces.Box(low=low, high=high, dtype=np.float32)
        self._obs_low, self._obs_high = low, high
        self._td = None
        self._ended = True

    # -- helpers -----------------------------------------------------------------------------
    def _agent_obs(self, obs: np.ndarray) -> np.ndarray:
        """The wrapper's observations ``[..., dim]`` as the agent receives them."""
        # Clipping only acts for a frozen, never fitted normaliser (raw z) or params outside
        # their bounds; the copy makes every returned array independent of the tensors.
        return np.clip(obs, self._obs_low, self._obs_high)

    def _env_action(self, action: np.ndarray) -> torch.Tensor:
        """The agent's actions ``[..., action_dim]`` as the wrapper's action tensor."""
        return torch.as_tensor(np.asarray(action, dtype=np.float32), dtype=self._action_dtype)

    def _obs(self, td) -> np.ndarray:
        return self._agent_obs(td.get("observation")[0].numpy())

    @staticmethod
    def _info(td) -> dict[str, Any]:
        return {
            "r": td.get(("ref", "r")).item(),
            "y": td.get(("plant", "y")).item(),
            "y_meas": td.get("y_meas").item(),
            "u": td.get(("controller", "u")).item(),
            "attack": bool(td.get(("attack", "active")).item()),
        }

    def _clear_norm(self) -> None:
        norm = self.wrapper.norm
        if not norm.frozen:  # through load_state_dict, so that derived caches are dropped too
            norm.load_state_dict({k: torch.zeros_like(v) for k, v in norm.state_dict().items()})

    def norm_state(self) -> dict[str, torch.Tensor]:
        """The observation normaliser's state now (v1: the fixed one), for the evaluation."""
        return {k: v.clone() for k, v in self.wrapper.norm.state_dict().items()}

    def torchrl_policy(self, predict: Callable[[np.ndarray], np.ndarray]):
        """A policy for :func:`cps_bench.evaluation.evaluate.evaluate` from ``predict(obs) -> action``.

        On an env from ``gymnasium.make``: ``env.unwrapped.torchrl_policy(predict)`` (or
        :func:`evaluate_agent`, which does it all).

        ``predict`` is the agent as it was trained on this adapter (e.g.
        ``lambda o: model.predict(o, deterministic=True)[0]``); it receives the batch of
        observations exactly as :meth:`step` returns them and its actions are mapped as
        :meth:`step` maps them, so the evaluation scores what the agent learned.
        """

        def policy(td):
            obs = self._agent_obs(td.get("observation").numpy())
            act = np.asarray(predict(obs), dtype=np.float32).reshape(obs.shape[0], -1)
            td.set("action", self._env_action(act).to(td.get("observation").dtype))
            return td

        return policy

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
        a = self._env_action(action)
        td = self._td
        td.set("action", a.reshape(1, -1))
        # TransformedEnv._step is what env.step wraps (minus shape/done bookkeeping that the
        # plant already does and the ("next", ...) nesting): ~12 % faster at batch size 1.
        nxt = self.env._step(td)
        self._td = nxt
        truncated = bool(nxt.get("truncated").item())
        terminated = bool(nxt.get("terminated").item())
        if self.interface == "v1" and self.wrapper.observe_clock:  # s_k observed: a horizon
            terminated, truncated = terminated or truncated, False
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


def adapter(env: gymnasium.Env) -> CPSGymEnv:
    """The :class:`CPSGymEnv` inside ``env`` (``gymnasium.make`` wraps it), or ``env`` itself."""
    base = getattr(env, "unwrapped", env)
    if not isinstance(base, CPSGymEnv):
        raise TypeError(f"env={type(base).__name__} is not allowed: not a cps_bench gymnasium env")
    return base


def evaluate_agent(
    env: gymnasium.Env,
    predict: Callable[[np.ndarray], np.ndarray],
    cfg: Config | None = None,
    episodes: int | None = None,
    progress: Callable[[str], None] | None = None,
) -> EvalResult:
    """Score an agent trained on ``env`` with :func:`cps_bench.evaluation.evaluate.evaluate`.

    The evaluation suite (``eval.scenarios`` and ``eval.heldout``, the evaluation seeds, the
    same draws as every controller of the project) on ``predict`` through the adapter's
    observation and action maps and its observation normaliser, e.g.::

        ev = evaluate_agent(env, lambda o: model.predict(o, deterministic=True)[0])
        ev.all_row["mse"]

    Args:
        env: the env the agent was trained on (from ``gymnasium.make`` or a
            :class:`CPSGymEnv`; with a vector of envs, any one of them: the v1 normaliser is
            the same for every instance).
        predict: the agent: a batch of observations ``[E, obs_dim]`` -> actions ``[E, act_dim]``.
        cfg: the evaluation's config; default the env's (its ``eval.*`` settings). It must
            give the same observation as the env's (controller, detector).
        episodes: ``eval.episodes`` instead of the config's.
        progress: a callable for one line per scenario (default: silent).
    """
    from cps_bench.evaluation.evaluate import evaluate

    base = adapter(env)
    cfg = base.cfg if cfg is None else cfg
    if episodes is not None:
        cfg = replace(cfg, eval=replace(cfg.eval, episodes=int(episodes)))
    policy = base.torchrl_policy(predict)
    return evaluate(cfg, policy=policy, norm_state=base.norm_state(), progress=progress)


for _env_id, _controller in ENV_IDS.items():
    if _env_id not in gymnasium.registry:
        gymnasium.register(
            id=_env_id,
            entry_point="cps_bench.envs.gym:make_gym_env",
            kwargs={"controller": _controller},
        )
