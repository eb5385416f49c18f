"""``make_env``: the one place where plant, channel, attack, controller and reward meet.

This module sits above :mod:`cps_bench.envs` and :mod:`cps_bench.controllers`; neither
imports it. A controller that identifies a model first (Koopman) gets the plant and
channel through :attr:`~cps_bench.controllers.base.BuildContext.open_loop_env`, which is
built here.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from omegaconf import DictConfig
from torchrl.envs import Compose

from cps_bench.config import Config, to_object
from cps_bench.controllers.base import BuildContext, ControllerWrapper
from cps_bench.envs.attacks import Attack
from cps_bench.envs.channel import CPSChannel
from cps_bench.envs.detector import make_detector
from cps_bench.envs.draws import Draws
from cps_bench.envs.plants import plant_class
from cps_bench.envs.rewards import Reward
from cps_bench.envs.state import CPSEnv
from cps_bench.registry import CONTROLLERS


def make_env(
    cfg: Config | DictConfig,
    num_envs: int,
    *,
    attacks: Sequence[str] | None = None,
    seed: int | None = None,
    controller: bool = True,
    reward: bool = True,
    dtype: torch.dtype = torch.float32,
    draws: Draws | None = None,
    detector: dict | None = None,
) -> CPSEnv:
    """Build plant (``cfg.plant``, a registered one) → channel → attack → (detector) → controller wrapper → reward for ``cfg``.

    The result is a ``TransformedEnv`` (:class:`~cps_bench.envs.state.CPSEnv`) whose
    ``state_dict`` holds the whole state of the environment: every component's buffers and
    the random generator; ``load_state_dict`` restores it.

    Args:
        cfg: the composed config (validated here if it is a ``DictConfig``).
        num_envs: number of parallel episodes (the batch size).
        attacks: attack types, one drawn per episode at each reset; default
            ``[cfg.attack.name]`` (training passes ``cfg.train.attacks``).
        seed: seed of the environment's generator; default ``cfg.seed``.
        controller: add the configured controller wrapper (the agent's action then
            nudges its parameters); without it the action is the plant input ``u``.
        reward: add the reward transform.
        dtype: floating dtype of every tensor.
        draws: source of randomness (tests inject a scripted one).
        detector: keyword overrides of the detector (``threshold``, ``sigma``), e.g. for
            its calibration; the detector (``cfg.detector``, before the controller) is
            only added with the controller wrapper.

    Example:
        >>> from cps_bench.config import load
        >>> env = make_env(load(["channel=lossy", "attack=dos"]), 8, controller=False)
        >>> env.rollout(5)["next", "y_meas"].shape
        torch.Size([8, 5])
    """
    cfg = to_object(cfg)
    if num_envs < 1:
        raise ValueError(f"num_envs={num_envs} must be >= 1")
    seed = cfg.seed if seed is None else seed
    draws = draws if draws is not None else Draws(seed, dtype=dtype)
    n = cfg.episode.steps
    plant = plant_class(cfg.plant)(
        cfg.plant, cfg.episode, num_envs=num_envs, draws=draws, dtype=dtype
    )
    transforms = [
        CPSChannel(cfg.channel, n_steps=n, num_envs=num_envs, draws=draws),
        Attack(
            cfg.attack,
            types=list(attacks) if attacks is not None else [cfg.attack.name],
            n_steps=n,
            Ts=cfg.plant.Ts,
            noise_std=cfg.channel.noise_std,
            num_envs=num_envs,
            draws=draws,
        ),
    ]
    if controller and cfg.detector.name != "none":
        transforms.append(make_detector(cfg, num_envs=num_envs, dtype=dtype, **(detector or {})))
    if controller:
        transforms.append(make_controller(cfg, num_envs=num_envs, dtype=dtype))
    if reward:
        transforms.append(Reward(cfg.reward, Ts=cfg.plant.Ts, num_envs=num_envs, dtype=dtype))
    env = CPSEnv(plant, Compose(*transforms))
    env.draws = draws
    return env


def open_loop_env(cfg: Config) -> Callable[..., CPSEnv]:
    """``f(num_envs, *, seed, dtype)``: the plant and channel of ``cfg``, no attack, input ``u``."""

    def build(num_envs: int, *, seed: int, dtype: torch.dtype = torch.float32):
        return make_env(
            cfg, num_envs, attacks=["none"], seed=seed, controller=False, reward=False, dtype=dtype
        )

    return build


def make_controller(cfg: Config, *, num_envs: int, dtype=torch.float32) -> ControllerWrapper:
    """The registered wrapper of ``cfg.controller`` (its ``name`` selects the entry)."""
    entry = CONTROLLERS[cfg.controller.name]
    return entry.impl(BuildContext(cfg, int(num_envs), dtype, open_loop_env(cfg)))
