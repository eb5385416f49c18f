"""Offline searches on the training draws: the tuned constant and the clock canary.

Two references a learned controller must be measured against (docs/learning.md):

* ``controller.tuning=tuned`` — the best **constant** parameters of the parameters the agent
  sets (RL-PID: the three gains; RL-MPC: ``w_Δu``, i.e. the ratio ``ρ = w_Δu / w_y``), found
  by a grid search in log space over the whole box ``[θ_min, θ_max]`` followed by finer grids
  around the best point (:func:`search_constant`). Beating the fixed start shows tuning;
  beating the tuned constant shows adaptation.
* ``controller.tuning=clock`` (MPC) — the **clock canary**: the tuned MPC whose ``w_Δu``
  follows a schedule in normalised time ``s_k = k/N`` alone, ``w_in`` inside ``[s_on,
  s_off)`` and ``w_out`` outside, the window and both levels chosen by the same kind of
  search (:func:`search_clock`). It receives no feedback about any attack; a task on which
  it beats the best constant rewards knowing *when* things happen, not resilience (the
  report flags such a study as *leaking timing*).

Both score a candidate by the mean squared true tracking error ``r_k - y_k`` over
``controller.search_episodes`` episodes of the **training** distribution (the run seed's
generator, ``train.attacks``, ``train.magnitudes``), every candidate on the same episodes
(common random numbers): one batched environment per round, built by the assembly
(:attr:`~cps_bench.controllers.base.BuildContext.closed_loop_env`). The candidates act
through the residual action map, so they are exactly parameters an agent could hold. The
results are cached per configuration and seed in the process.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch

from cps_bench.config.scenarios import training_config

TUNINGS_SEARCHED = ("tuned", "clock")


@dataclass(frozen=True)
class Clock:
    """The canary's schedule: ``w_Δu = w_in`` for ``s_on <= k/N < s_off``, else ``w_out``."""

    s_on: float
    s_off: float
    w_in: float
    w_out: float
    mse: float  # on the training draws
    mse_constant: float  # the best constant's, on the same draws

    def steps(self, n_steps: int) -> tuple[int, int]:
        """``(k_on, k_off)``: the window in steps."""
        return round(self.s_on * n_steps), round(self.s_off * n_steps)


@dataclass(frozen=True)
class Tuned:
    """The best constant parameters (every parameter of the wrapper, ``[P]``) and its score."""

    params: tuple[float, ...]
    mse: float
    mse_start: float  # the fixed start's, on the same draws


_CACHE: dict[tuple, Any] = {}


def apply_tuning(wrapper, ctx, seeds=None) -> None:
    """Give ``wrapper`` its searched start (``tuning=tuned``) and schedule (``tuning=clock``):
    one search per run seed (``seeds``, default the config's), each episode of group ``k``
    the results of ``seeds[k]`` (a seed set's layout). No-op for the other tunings."""
    tuning = getattr(ctx.cfg.controller, "tuning", "manual")
    if tuning not in TUNINGS_SEARCHED:
        return
    seeds = [int(ctx.cfg.seed)] if seeds is None else [int(s) for s in seeds]
    per = wrapper.num_envs // len(seeds)
    tuned = [search_constant(ctx, wrapper, s) for s in seeds]
    start = torch.tensor([t.params for t in tuned], dtype=wrapper.dtype)
    wrapper.set_start(start.repeat_interleave(per, dim=0) if len(seeds) > 1 else start[0])
    if tuning == "clock":
        clocks = [search_clock(ctx, wrapper, s, t) for s, t in zip(seeds, tuned)]
        wrapper.set_clock(clocks, per)


def _search_cfg(cfg, driven_scale: list[float]):
    """The config the candidates run in: the fixed start (``tuning=manual``), residual
    actions wide enough to reach the whole box, the training distribution, no detector."""
    ctrl = replace(
        cfg.controller,
        tuning="manual",
        action_mode="residual",
        residual_scale=list(driven_scale),
        obs="paper",
        obs_clock=False,
        oracle=False,
    )
    det = replace(cfg.detector, name="none", response="none")
    return training_config(replace(cfg, controller=ctrl, detector=det, seeds=None))


def _key(kind: str, cfg, seed: int) -> tuple:
    ctrl = replace(cfg.controller, tuning="manual")
    return (kind, repr(replace(cfg, controller=ctrl, seed=0, seeds=None)), int(seed))


def _bounds(wrapper) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[int]]:
    """``(start, low, high, driven)`` of the wrapper's parameters, the low bound of a driven
    parameter lifted to 1e-3 of its range (log space)."""
    start = wrapper.fixed_start.double().reshape(-1).numpy()
    lo = wrapper.param_low.double().numpy()
    hi = wrapper.param_high.double().numpy()
    driven = wrapper.action_map.driven.tolist()
    lo = np.maximum(lo, 1e-3 * (hi - lo))
    return start, lo, hi, driven


def _scale(start, lo, hi, driven) -> list[float]:
    """A residual scale per driven parameter that reaches both ends of its box."""
    out = []
    for i in driven:
        s = max(start[i], lo[i])
        out.append(max(math.log(hi[i] / s), math.log(s / lo[i]), 1e-6))
    return out


def _actions(theta: np.ndarray, start, lo, driven, scale) -> np.ndarray:
    """Residual actions ``a = log(θ / θ_0) / c`` of candidates ``theta`` ``[C, D]``."""
    s = np.array([max(start[i], lo[i]) for i in driven])
    return np.clip(np.log(theta / s) / np.asarray(scale), -1.0, 1.0)


def score(ctx, cfg, seed: int, actions: np.ndarray) -> np.ndarray:
    """Mean squared true error of each candidate over ``controller.search_episodes`` training
    episodes: candidate ``c`` acts ``actions[c, k]`` at step ``k`` (``[C, N, A]``)."""
    C, N = actions.shape[0], cfg.episode.steps
    E = cfg.controller.search_episodes
    env = ctx.closed_loop_env(cfg, E, seeds=[int(seed)] * C)
    acts = torch.as_tensor(actions, dtype=env.action_spec.dtype).repeat_interleave(E, dim=0)
    td = env.reset()
    sq = torch.zeros(C * E, dtype=torch.float64)
    with torch.no_grad():
        for k in range(N):
            e = (td.get(("ref", "r")) - td.get(("plant", "y"))).double()
            sq += e * e
            td = env.step(td.set("action", acts[:, k]))["next"]
    return (sq / N).reshape(C, E).mean(1).numpy()


def _grid(lo: float, hi: float, n: int) -> np.ndarray:
    return np.exp(np.linspace(math.log(lo), math.log(hi), n))


def search_constant(ctx, wrapper, seed: int) -> Tuned:
    """The best constant parameters on run seed ``seed``'s training draws (module docstring):
    a grid of ``controller.search_points`` log-spaced values per driven parameter over its
    box, then ``controller.search_rounds`` finer grids (5 points per parameter, spacing
    halving every round) around the best."""
    cfg = ctx.cfg
    key = _key("tuned", cfg, seed)
    if key in _CACHE:
        return _CACHE[key]
    start, lo, hi, driven = _bounds(wrapper)
    scale = _scale(start, lo, hi, driven)
    scfg = _search_cfg(cfg, scale)
    N, c = cfg.episode.steps, cfg.controller
    axes = [_grid(lo[i], hi[i], c.search_points) for i in driven]
    cand = np.array(list(itertools.product(*axes)))
    width = np.array([math.log(hi[i] / lo[i]) / (c.search_points - 1) for i in driven])
    base = np.zeros((1, len(driven)))  # the fixed start: action 0
    scores = score(ctx, scfg, seed, np.repeat(np.concatenate([base, _actions(
        cand, start, lo, driven, scale)])[:, None, :], N, axis=1))  # fmt: skip
    mse_start, scores = float(scores[0]), scores[1:]
    best, best_mse = cand[int(np.argmin(scores))], float(scores.min())
    for _ in range(c.search_rounds):
        width = width / 2.0
        axes = [
            np.clip(best[j] * np.exp(width[j] * np.arange(-2, 3)), lo[i], hi[i])
            for j, i in enumerate(driven)
        ]
        cand = np.array(list(itertools.product(*axes)))
        s = score(ctx, scfg, seed, np.repeat(_actions(cand, start, lo, driven, scale)[:, None],
                                             N, axis=1))  # fmt: skip
        if float(s.min()) < best_mse:
            best, best_mse = cand[int(np.argmin(s))], float(s.min())
    params = start.copy()
    params[driven] = best
    out = Tuned(tuple(float(p) for p in params), best_mse, mse_start)
    _CACHE[key] = out
    names = ", ".join(f"{n}={v:.4g}" for n, v in zip(wrapper.param_names, out.params))
    print(
        f"[cps_bench] tuned constant (seed {seed}): {names}; training draws: mse "
        f"{out.mse:.4g} against {out.mse_start:.4g} for the fixed start",
        flush=True,
    )
    return out


def search_clock(ctx, wrapper, seed: int, tuned: Tuned) -> Clock:
    """The clock canary's schedule on run seed ``seed``'s training draws: ``w_out`` starts at
    the tuned constant; every window ``[s_on, s_off)`` on a 0.1 grid and ``w_in`` on the log
    grid of ``w_Δu`` are tried; then the window edges ±0.05 and ``w_out`` on the grid."""
    cfg = ctx.cfg
    key = _key("clock", cfg, seed)
    if key in _CACHE:
        return _CACHE[key]
    start, lo, hi, driven = _bounds(wrapper)
    if len(driven) != 1:
        raise ValueError("controller.tuning=clock: the schedule sets one parameter (MPC's w_du)")
    i = driven[0]
    scale = _scale(start, lo, hi, driven)
    scfg = _search_cfg(cfg, scale)
    N, c = cfg.episode.steps, cfg.controller
    levels = _grid(lo[i], hi[i], c.search_points)
    s = np.arange(N) / N

    def plans(cands):  # (s_on, s_off, w_in, w_out) -> actions [C, N, 1]
        out = np.empty((len(cands), N, 1))
        for j, (on, off, w_in, w_out) in enumerate(cands):
            inside = (s >= on - 1e-9) & (s < off - 1e-9)
            theta = np.where(inside, w_in, w_out)[:, None]
            out[j] = _actions(theta, start, lo, driven, scale)
        return out

    w_out = tuned.params[i]
    edges = np.round(np.arange(0.0, 1.0 + 1e-9, 0.1), 10)
    cands = [(a, b, w, w_out) for a, b in itertools.combinations(edges, 2) for w in levels]
    sc = score(ctx, scfg, seed, plans(cands))
    best, best_mse = cands[int(np.argmin(sc))], float(sc.min())
    a, b, w_in, _ = best
    fine = [(a + da, b + db) for da in (-0.05, 0.0, 0.05) for db in (-0.05, 0.0, 0.05)]
    fine = [(x, y) for x, y in fine if 0.0 <= x < y <= 1.0]
    cands = [(x, y, w_in, w) for x, y in fine for w in levels]
    sc = score(ctx, scfg, seed, plans(cands))
    if float(sc.min()) < best_mse:
        best, best_mse = cands[int(np.argmin(sc))], float(sc.min())
    if best_mse >= tuned.mse:  # no schedule beats the constant: the canary is the constant
        best, best_mse = (0.0, 0.0, w_out, w_out), tuned.mse
    out = Clock(float(best[0]), float(best[1]), float(best[2]), float(best[3]), best_mse,
                tuned.mse)  # fmt: skip
    _CACHE[key] = out
    print(
        f"[cps_bench] clock canary (seed {seed}): w_du={out.w_in:.4g} for s in "
        f"[{out.s_on:.2f}, {out.s_off:.2f}), {out.w_out:.4g} outside; training draws: mse "
        f"{out.mse:.4g} against {out.mse_constant:.4g} for the best constant",
        flush=True,
    )
    return out
