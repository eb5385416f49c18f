"""``controller=koopman``: the Koopman baseline, EDMD with control identified through the channel, then MPC.

At construction an identification environment (same plant, channel and config, no attack,
its own seed) is driven by random multi-level inputs; the measured triples
``(y_meas_k, u_k, y_meas_{k+1})`` are fitted by :func:`~cps_bench.controllers.koopman.fit_edmdc`.
Every step, the wrapper lifts ``y_meas`` and solves the MPC QP (docs/model.md,
Controllers) on the lifted linear model with fixed weights.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
import torch
from tensordict import TensorDictBase

from cps_bench.config.base import ControllerConfig, check, warn_once
from cps_bench.config.registry import CONTROLLERS
from cps_bench.controllers.base import BuildContext, ControllerWrapper
from cps_bench.controllers.koopman import (
    Y_RANGE,
    KoopmanModel,
    excitation_inputs,
    fit_edmdc,
    lift,
)
from cps_bench.controllers.mpc import MPCControllerConfig, solve_mpc
from cps_bench.controllers.mpc_qp import MPCQP
from cps_bench.envs.plants import nominal_gain
from cps_bench.envs.state import register_state


@dataclass
class KoopmanControllerConfig(ControllerConfig):
    """EDMD-with-control model and MPC on the lifted model (docs/model.md, Controllers)."""

    name: str = "koopman"
    n_features: int = 6  # lifted dimension (polynomial + RBF features of y_meas)
    id_steps: int = 2000  # excitation samples collected through the channel
    id_episodes: int = 8
    ridge: float = 1e-6
    ny: int = 20
    nu: int = 5
    w: list[float] = field(default_factory=lambda: [1.0, 0.1])
    # excitation input range [lo, hi]; [] = [u_min, min(u_max, 4 / K)] (y over the lifting range)
    id_u_range: list[float] = field(default_factory=list)

    def __post_init__(self) -> None:
        check(self.n_features >= 1, "controller.n_features", self.n_features, "must be >= 1")
        check(self.id_steps >= 50, "controller.id_steps", self.id_steps, "must be >= 50")
        check(self.id_episodes >= 1, "controller.id_episodes", self.id_episodes, "must be >= 1")
        check(self.ridge >= 0, "controller.ridge", self.ridge, "must be >= 0")
        check(self.ny >= 1, "controller.ny", self.ny, "must be >= 1")
        check(self.nu >= 1, "controller.nu", self.nu, "must be >= 1")
        check(self.nu <= self.ny, "controller.nu", self.nu, f"must be <= controller.ny={self.ny}")
        check(
            len(self.w) == 2 and min(self.w) > 0,
            "controller.w",
            list(self.w),
            "needs 2 positive weights (w_y, w_du)",
        )
        check(
            len(self.id_u_range) == 0
            or (len(self.id_u_range) == 2 and self.id_u_range[0] < self.id_u_range[1]),
            "controller.id_u_range",
            list(self.id_u_range),
            "needs [] or [lo, hi] with lo < hi",
        )
        self._check_no_action("the Koopman baseline has fixed weights")

    def check_plant(self, plant, model) -> None:
        """Runs on every plant; says so where lifting ``y_meas`` alone does not fit."""
        if model.n > 1:
            warn_once(
                f"controller=koopman lifts y_meas alone; plant={plant.name} has {model.n} "
                "states, so the lifted model cannot represent the unmeasured one (docs/plants.md)"
            )


ID_SEED_OFFSET = 7919  # the identification experiment's seed is cfg.seed + this


def excitation_range(cfg) -> tuple[float, float]:
    """Input range of the identification experiment.

    ``controller.id_u_range`` when given, else ``[u_min, min(u_max, 4 / K)]`` (``K`` the
    plant's nominal gain, :func:`~cps_bench.envs.plants.nominal_gain`): inputs whose
    nominal steady state ``K u`` spans the operating range ``[0, 4]`` of the lifting (and of
    the MAM limits), so the data covers where the loop works and the features are fitted
    where they are defined. Either way the range is intersected with ``[u_min, u_max]``.
    """
    c, p = cfg.controller, cfg.plant
    if len(c.id_u_range):
        lo, hi = (float(v) for v in c.id_u_range)
    else:
        lo, hi = p.u_min, Y_RANGE[1] / nominal_gain(p)
    lo, hi = max(lo, p.u_min), min(hi, p.u_max)
    if not hi > lo:
        raise ValueError(
            f"controller.id_u_range: the excitation range [{lo}, {hi}] is empty within "
            f"[plant.u_min, plant.u_max] = [{p.u_min}, {p.u_max}]"
        )
    return lo, hi


def collect_id_data(
    cfg, *, episodes: int, steps: int, seed: int, open_loop_env: Callable
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Excitation data measured through the configured channel (no attack).

    ``episodes`` parallel episodes share ``steps`` samples (as evenly as possible); an episode
    that reaches ``episode.steps`` is reset and goes on with a fresh one. The inputs are
    :func:`excitation_inputs` from ``numpy.random.default_rng(seed)``; the environment is
    seeded with ``seed`` too, so the data is a function of ``(cfg, episodes, steps, seed)``.

    Args:
        cfg: the full config (plant, channel, episode).
        episodes: parallel identification episodes.
        steps: total number of samples over all episodes.
        seed: seed of the inputs and of the environment.
        open_loop_env: builds the plant and channel without attack, controller or reward
            (:attr:`~cps_bench.controllers.base.BuildContext.open_loop_env`).

    Returns:
        ``(Y, U, Y_next)``, each a flat float64 array of ``steps`` samples: the measurement,
        the input as it entered the plant (after saturation) and the next measurement.
    """
    E = int(episodes)
    n_env = [steps // E + (i < steps % E) for i in range(E)]
    T = max(n_env)
    lo, hi = excitation_range(cfg)
    rng = np.random.default_rng(seed)
    U = np.stack([excitation_inputs(T, u_min=lo, u_max=hi, rng=rng) for _ in range(E)])
    env = open_loop_env(E, seed=seed, dtype=torch.float64)
    n_ep = cfg.episode.steps
    Y, U_app, Y_next = np.empty((E, T)), np.empty((E, T)), np.empty((E, T))
    td = env.reset()
    for k in range(T):
        if k > 0 and k % n_ep == 0:  # all episodes end together
            td = env.reset()
        td.set("action", torch.from_numpy(U[:, k : k + 1]).clone())
        td = env.step(td)
        nxt = td["next"]
        Y[:, k] = td["y_meas"].numpy()
        U_app[:, k] = nxt["plant", "u"].numpy()
        Y_next[:, k] = nxt["y_meas"].numpy()
        td = nxt
    keep = np.arange(T)[None, :] < np.asarray(n_env)[:, None]
    return Y[keep], U_app[keep], Y_next[keep]


def identify(cfg, open_loop_env: Callable) -> KoopmanModel:
    """The EDMDc model of ``cfg.controller`` fitted on :func:`collect_id_data` (deterministic)."""
    c = cfg.controller
    Y, U, Y_next = collect_id_data(
        cfg,
        episodes=c.id_episodes,
        steps=c.id_steps,
        seed=cfg.seed + ID_SEED_OFFSET,
        open_loop_env=open_loop_env,
    )
    return fit_edmdc(Y, U, Y_next, n_features=c.n_features, ridge=c.ridge)


class KoopmanWrapper(ControllerWrapper):
    """MPC on an EDMD-with-control model of the measured output, fixed weights.

    Identification (once, at construction): :func:`identify`, i.e. ``id_steps`` samples
    from ``id_episodes`` episodes of the configured plant and channel without attack, seeded
    with ``cfg.seed + 7919``; same seed, same model. Control at step ``k``: ``z_0 =
    lift(y_meas_k)``, the condensed MPC QP for ``z+ = A z + B u``, ``y = C z``
    (:class:`~cps_bench.controllers.mpc_qp.MPCQP`, horizons ``ny``, ``nu``) with
    ``u_{-1} = u_{k-1}`` and weights ``w``; apply ``u_0*``. A failed or inaccurate solve
    holds ``u_{k-1}`` and is counted in ``fallbacks``.

    ``params`` are the fixed weights ``(w_y, w_du)``, scaled for the observation by the RL-MPC
    weight bounds. There is no learnable parameter: the action is an ignored dummy.

    Args:
        c: Koopman parameters.
        cfg: the full config (the identification experiment needs plant, channel, seed).
        open_loop_env: builds the identification environment (see :func:`collect_id_data`).
        u_min, u_max: input bounds.
        num_envs: batch size.
        dtype: floating dtype.

    Examples:
        >>> from cps_bench.config.schema import load
        >>> from cps_bench.controllers.assembly import make_env
        >>> env = make_env(load(["controller=koopman", "controller.id_steps=400"]), 2)
        >>> env.rollout(20)["next", "controller", "u"].shape
        torch.Size([2, 20])
    """

    param_names = ("w_y", "w_du")

    def __init__(
        self,
        c: KoopmanControllerConfig,
        *,
        cfg,
        open_loop_env: Callable,
        u_min: float,
        u_max: float,
        num_envs: int,
        dtype: torch.dtype = torch.float32,
    ):
        super().__init__(
            action_scale=[],
            Ts=cfg.plant.Ts,
            u_min=u_min,
            u_max=u_max,
            num_envs=num_envs,
            dtype=dtype,
        )
        self.cfg = c
        self.model = identify(cfg, open_loop_env)
        self.qp = MPCQP(
            self.model.A, self.model.B, self.model.C, ny=c.ny, nu=c.nu, u_min=u_min, u_max=u_max
        )
        bounds = MPCControllerConfig()
        self.register_buffer("param_low", torch.tensor(bounds.w_min, dtype=dtype))
        self.register_buffer("param_high", torch.tensor(bounds.w_max, dtype=dtype))
        w = torch.tensor(c.w, dtype=dtype).expand(self.num_envs, 2).clone()
        register_state(self, params=w)  # fixed: a buffer like every wrapper's parameters
        self._w_y, self._w_du = w.double().unbind(-1)

    def set_groups(self, per: int, seeds, ctx: BuildContext | None = None) -> None:
        """A seed set: group ``k`` controls with the model identified with run seed ``seeds[k]``.

        The model built at construction (run seed ``ctx.cfg.seed``) is reused for that seed;
        every other seed runs its own identification (:func:`identify`).
        """
        if ctx is None:
            raise ValueError("controller=koopman: set_groups needs the build context (ctx)")
        super().set_groups(per, seeds, ctx)
        built = {int(ctx.cfg.seed): (self.model, self.qp)}
        c = self.cfg
        for s in seeds:
            if int(s) not in built:
                m = identify(replace(ctx.cfg, seed=int(s)), ctx.open_loop_env)
                qp = MPCQP(m.A, m.B, m.C, ny=c.ny, nu=c.nu, u_min=self.u_min, u_max=self.u_max)
                built[int(s)] = (m, qp)
        self.group_models = [built[int(s)] for s in seeds]
        # groups of the same run seed (several scenarios in one env) solve as one batch: the
        # batched solver is per instance; groups of one episode keep the per-group solve
        # (at batch size 1 the solver takes its single-instance path)
        rows: dict[int, list[int]] = {}
        for k, s in enumerate(seeds):
            rows.setdefault(int(s), []).extend(range(k * int(per), (k + 1) * int(per)))
        self._seed_rows = None
        if len(rows) < len(seeds) and int(per) > 1:
            self._seed_rows = [(built[s], torch.tensor(r)) for s, r in rows.items()]

    def control(self, e, y_meas, r, action):
        if self.groups is None:
            args = (y_meas, r, self.st.u, self._w_y, self._w_du)
            u, ok = self._control(self.model, self.qp, *args)
        elif self._seed_rows is not None:
            u = torch.empty(y_meas.shape[0], dtype=torch.float64)
            ok = torch.empty(y_meas.shape[0], dtype=torch.bool)
            for (model, qp), idx in self._seed_rows:
                args = (y_meas[idx], r[idx], self.st.u[idx], self._w_y[idx], self._w_du[idx])
                u[idx], ok[idx] = self._control(model, qp, *args)
        else:
            per, us, oks = self.groups[1], [], []
            for k, (model, qp) in enumerate(self.group_models):
                rows = slice(k * per, (k + 1) * per)
                args = (y_meas[rows], r[rows], self.st.u[rows], self._w_y[rows], self._w_du[rows])
                u, ok = self._control(model, qp, *args)
                us.append(u)
                oks.append(ok)
            u, ok = torch.cat(us), torch.cat(oks)
        if not bool(ok.all()):
            self.count_fallbacks(ok)
        return u.to(self.dtype)

    def _control(self, model, qp, y_meas, r, u_prev, w_y, w_du):
        """``(u_k, ok)`` of the episodes given (one model): lift, QP, ``u_{k-1}`` on failure."""
        z0 = lift(y_meas.double(), model.n_features, y_range=model.y_range)
        u_prev = u_prev.double()
        u, ok = solve_mpc(qp, "fast", z0, r.double(), u_prev, w_y, w_du)
        if not bool(ok.all()):
            u = torch.where(ok, u, u_prev.clamp(self.u_min, self.u_max))
        return u, ok

    def reset_state(self, mask: torch.Tensor, td: TensorDictBase) -> None:
        pass  # the weights are fixed; u_{k-1} is reset by the base class

    @classmethod
    def from_config(cls, ctx: BuildContext) -> KoopmanWrapper:
        return cls(ctx.cfg.controller, cfg=ctx.cfg, open_loop_env=ctx.open_loop_env, **ctx.bounds)


CONTROLLERS.register(
    "koopman",
    schema=KoopmanControllerConfig,
    impl=KoopmanWrapper.from_config,
    order=40,
    tunable=False,
    style={"color": "tab:olive", "ls": (0, (5, 1, 1, 1))},
)
