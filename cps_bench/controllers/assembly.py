"""``make_env``: the one place where plant, channel, attack, controller and reward meet.

This module sits above :mod:`cps_bench.envs` and :mod:`cps_bench.controllers`; neither
imports it. A controller that identifies a model first (Koopman) gets the plant and
channel through :attr:`~cps_bench.controllers.base.BuildContext.open_loop_env`, which is
built here.

Several seeds in one env (``make_env(cfg, E, seeds=[s_0, ..., s_{S-1}], run_seeds=[...])``):
the batch is ``S * E`` episodes in groups, group ``k`` being episodes ``k * E .. (k + 1) * E
- 1``; it behaves bit for bit as the ``E`` episodes of ``make_env(cfg with seed=run_seeds[k],
E, seed=seeds[k])`` for the same actions: its own generator
(:class:`~cps_bench.envs.draws.GroupedDraws`), its own observation statistics
(:meth:`~cps_bench.controllers.base.ControllerWrapper.set_groups`,
``controller_of(env).norm.group_state(k)`` is that env's ``norm.state_dict()``), its own
seed-dependent controller parts (Koopman's identified model). ``run_seeds`` (default
``seeds``) is what a controller builds from, ``cfg.seed`` of the single-seed run: training
seeds the generator with the run seed, evaluation with run seed + ``eval.seed_offset``. Not
with a detector (its calibration is per seed).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import replace

import torch
from omegaconf import DictConfig
from torchrl.envs import Compose

from cps_bench.config.registry import CONTROLLERS
from cps_bench.config.schema import Config, to_object
from cps_bench.controllers.base import BuildContext, ControllerWrapper
from cps_bench.envs.attacks import Attack
from cps_bench.envs.channel import CPSChannel
from cps_bench.envs.detector import make_detector
from cps_bench.envs.draws import Draws, GroupedDraws
from cps_bench.envs.plants import nominal_model, plant_class
from cps_bench.envs.rewards import Reward
from cps_bench.envs.step import CPSEnv


def make_env(
    cfg: Config | DictConfig,
    num_envs: int,
    *,
    attacks: Sequence[str] | None = None,
    seed: int | None = None,
    controller: bool = True,
    reward: bool = True,
    dtype: torch.dtype = torch.float32,
    draws: Draws | GroupedDraws | None = None,
    detector: dict | None = None,
    seeds: Sequence[int] | None = None,
    run_seeds: Sequence[int] | None = None,
    attack_groups: Sequence | None = None,
) -> CPSEnv:
    """Build plant (``cfg.plant``, a registered one, with its reference and load disturbance) →
    channel → attack → (detector) → controller wrapper → reward for ``cfg``.

    The result is a ``TransformedEnv`` (:class:`~cps_bench.envs.step.CPSEnv`) whose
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
        seeds: a seed set instead of ``seed``: ``num_envs`` episodes per seed, the batch
            is ``len(seeds) * num_envs`` (the group layout is in the module docstring).
        run_seeds: with ``seeds``, each group's run seed (its ``cfg.seed``); default ``seeds``.
        attack_groups: with ``seeds``, each group's attack config (several scenarios in one
            env, :class:`~cps_bench.envs.attacks.Attack` ``groups``): group ``k`` is then
            ``make_env(cfg with attack=attack_groups[k], ...)``'s episodes; ``attacks`` is
            ignored.

    Examples:
        >>> from cps_bench.config.schema import load
        >>> env = make_env(load(["channel=lossy", "attack=dos"]), 8, controller=False)
        >>> env.rollout(5)["next", "y_meas"].shape
        torch.Size([8, 5])
    """
    cfg = to_object(cfg)
    if num_envs < 1:
        raise ValueError(f"num_envs={num_envs} must be >= 1")
    run = None  # the run seeds of a seed set
    if seeds is not None:
        seeds, run = seed_groups(cfg, seeds, run_seeds, seed=seed, controller=controller)
        draws = draws if draws is not None else GroupedDraws(seeds, num_envs, dtype=dtype)
        num_envs *= len(seeds)
    draws = draws if draws is not None else Draws(cfg.seed if seed is None else seed, dtype=dtype)
    n = cfg.episode.steps
    # the detector (only with the controller wrapper); an attack that knows it replicates it
    det = None
    if controller and cfg.detector.name != "none":
        det = make_detector(cfg, num_envs=num_envs, dtype=dtype, **(detector or {}))
    plant = plant_class(cfg.plant)(
        cfg.plant,
        cfg.episode,
        num_envs=num_envs,
        draws=draws,
        dtype=dtype,
        disturbance=cfg.disturbance,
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
            groups=_attack_groups(attack_groups, seeds),
            defender=None if det is None else det.model,
            model=nominal_model(cfg.plant),
            u_bounds=(cfg.plant.u_min, cfg.plant.u_max),
        ),
    ]
    # the oracle (controller.oracle=true) commands the plant input without an attack on it
    transforms[1].protect_actuator = controller and bool(cfg.controller.oracle)
    if det is not None:
        transforms.append(det)
    if controller:
        transforms.append(make_controller(cfg, num_envs=num_envs, dtype=dtype, seeds=run))
    if reward:
        transforms.append(Reward(cfg.reward, Ts=cfg.plant.Ts, num_envs=num_envs, dtype=dtype))
    env = CPSEnv(plant, Compose(*transforms))
    env.draws = draws
    return env


def _attack_groups(attack_groups, seeds) -> list | None:
    if attack_groups is None:
        return None
    if seeds is None or len(attack_groups) != len(seeds):
        raise ValueError(
            f"make_env: attack_groups needs seeds, one attack config per seed group "
            f"(got {len(attack_groups)} for seeds={seeds})"
        )
    return list(attack_groups)


def open_loop_env(cfg: Config) -> Callable[..., CPSEnv]:
    """``f(num_envs, *, seed, dtype)``: the plant and channel of ``cfg``, no attack, input ``u``."""

    def build(num_envs: int, *, seed: int, dtype: torch.dtype = torch.float32):
        return make_env(
            cfg, num_envs, attacks=["none"], seed=seed, controller=False, reward=False, dtype=dtype
        )

    return build


def closed_loop_env(cfg: Config, num_envs: int, *, seeds: Sequence[int]) -> CPSEnv:
    """The training env of ``cfg`` (``train.attacks``; no reward) for the seed set ``seeds``
    (a seed may repeat: its groups then run the same episodes); what an offline search of a
    controller's parameters evaluates its candidates in (:mod:`cps_bench.controllers.search`)."""
    return make_env(cfg, num_envs, attacks=cfg.train.attacks, seeds=seeds, reward=False)


def seed_groups(
    cfg: Config,
    seeds: Sequence[int],
    run_seeds: Sequence[int] | None,
    *,
    seed: int | None,
    controller: bool,
) -> tuple[list[int], list[int]]:
    """``(seeds, run_seeds)`` of a seed set as ints, checked (see :func:`make_env`)."""
    if seed is not None:
        raise ValueError(f"make_env: seed={seed} and seeds={list(seeds)}: give one of them")
    seeds = [int(s) for s in seeds]
    run = seeds if run_seeds is None else [int(s) for s in run_seeds]
    if not seeds or len(run) != len(seeds):
        raise ValueError(
            f"make_env: seeds={seeds} must be non-empty and run_seeds={run} as long as seeds"
        )
    if controller and cfg.detector.name != "none":
        raise ValueError(
            f"detector={cfg.detector.name} is not allowed with a seed set (its calibration "
            "is per seed): use detector=none or one seed per env"
        )
    return seeds, run


def make_controller(
    cfg: Config, *, num_envs: int, dtype=torch.float32, seeds: Sequence[int] | None = None
) -> ControllerWrapper:
    """The registered wrapper of ``cfg.controller`` (its ``name`` selects the entry).

    With ``seeds`` (run seeds) the batch is ``len(seeds)`` groups, one per seed
    (:meth:`ControllerWrapper.set_groups`); it is built from ``cfg`` with
    ``seed=seeds[0]``.
    """
    entry = CONTROLLERS[cfg.controller.name]
    if seeds is None:
        ctx = BuildContext(cfg, int(num_envs), dtype, open_loop_env(cfg), closed_loop_env)
        return entry.impl(ctx)
    cfg = replace(cfg, seed=int(seeds[0]))
    ctx = BuildContext(cfg, int(num_envs), dtype, open_loop_env(cfg), closed_loop_env)
    wrapper = entry.impl(ctx)
    wrapper.set_groups(int(num_envs) // len(seeds), seeds, ctx)
    return wrapper
