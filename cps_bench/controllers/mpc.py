"""``controller=mpc``: RL-MPC, the action increments the MPC weights, the QP acts on ``y_meas``."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import torch
from tensordict import TensorDictBase

from cps_bench.controllers import oracle
from cps_bench.controllers.base import ControllerWrapper, tunable_from_config
from cps_bench.controllers.mpc_qp import MPCQP
from cps_bench.envs.state import register_state
from cps_bench.registry import CONTROLLERS
from cps_bench.schemas import ControllerConfig, box, check, one_of


@dataclass
class MPCControllerConfig(ControllerConfig):
    """RL-MPC / fixed MPC (docs/model.md, Controllers)."""

    name: str = "mpc"
    ny: int = 20
    nu: int = 5
    w_init: list[float] = field(default_factory=lambda: [1.0, 0.1])
    w_min: list[float] = field(default_factory=lambda: [0.1, 0.01])
    w_max: list[float] = field(default_factory=lambda: [100.0, 10.0])
    action_scale: list[float] = field(default_factory=lambda: [1.0, 0.1])
    i_max: float = 10.0  # clamp of the running error integral used by reward=lya
    solver: str = "fast"  # fast (batched exact QP) | clarabel (direct) | cvxpy (reference)
    residual_scale: list[float] = field(default_factory=lambda: [2.0])  # on rho = w_du / w_y
    # with oracle=true: bound (w_y = w_max[0], w_du = w_min[1]: the smallest move penalty any
    # RL-MPC can set, the MSE bound) | fixed (w_init: the fixed MPC's cost, information only)
    oracle_weights: str = "bound"

    def __post_init__(self) -> None:
        check(self.ny >= 1, "controller.ny", self.ny, "must be >= 1")
        check(self.nu >= 1, "controller.nu", self.nu, "must be >= 1")
        check(self.nu <= self.ny, "controller.nu", self.nu, f"must be <= controller.ny={self.ny}")
        box("w", self.w_init, self.w_min, self.w_max, 2, "w_y, w_du")
        check(
            self.w_min[0] > 0 and self.w_min[1] > 0,
            "controller.w_min",
            list(self.w_min),
            "weights must be > 0",
        )
        self._check_action_scale(2)
        self._check_action_mode(1)
        one_of("controller.solver", self.solver, ("fast", "clarabel", "cvxpy"))
        one_of("controller.oracle_weights", self.oracle_weights, ("bound", "fixed"))


def solve_mpc(
    qp: MPCQP,
    solver: str,
    x0: torch.Tensor,
    r: torch.Tensor,
    u_prev: torch.Tensor,
    w_y: torch.Tensor,
    w_du: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(u_0*, ok)`` for every episode; ``solver`` is fast | clarabel | cvxpy.

    ``fast`` uses the exact batched active-set solver (the numpy single-instance path at
    batch size 1); ``clarabel`` and ``cvxpy`` solve instance by instance (reference).
    """
    B = r.shape[0]
    x = x0.reshape(B, -1)
    if solver == "fast" and B > 1:
        return qp.solve_batch(x, r, u_prev, w_y, w_du)
    solve = {"fast": qp.solve_fast, "clarabel": qp.solve_clarabel, "cvxpy": qp.solve_cvxpy}[solver]
    xs, rs, us = x.double().numpy(), r.double().numpy(), u_prev.double().numpy()
    wy, wd = w_y.double().numpy(), w_du.double().numpy()
    u0 = np.empty(B)
    ok = np.empty(B, dtype=bool)
    for i in range(B):
        seq, ok[i] = solve(xs[i], float(rs[i]), float(us[i]), float(wy[i]), float(wd[i]))
        u0[i] = seq[0]
    return torch.from_numpy(u0).to(r.dtype), torch.from_numpy(ok)


class MPCWrapper(ControllerWrapper):
    """RL-MPC: ``W_{k+1} = clip(W_k + a_k, W_min, W_max)``, then the QP (docs/model.md, Controllers).

    The MPC predicts with the nominal model ``a = 1 - Ts/τ̄``, ``b = Ts K/τ̄`` from
    ``x̂ = y_meas`` and applies ``u_0*``. A failed or inaccurate solve holds ``u_{k-1}``
    and is counted in ``fallbacks``. Observation: ``[z (4), w_y, w_Δu (scaled), s_k]``.

    Args:
        cfg: MPC parameters (horizons, weights, bounds, solver).
        Ts, K, tau_mean: sampling time and nominal plant.
        u_min, u_max: input bounds.
        num_envs: batch size.
    """

    param_names = ("w_y", "w_du")

    def __init__(
        self,
        cfg: MPCControllerConfig,
        *,
        Ts: float,
        K: float,
        tau_mean: float,
        u_min: float,
        u_max: float,
        num_envs: int,
        dtype: torch.dtype = torch.float32,
    ):
        super().__init__(
            action_scale=list(cfg.action_scale),
            Ts=Ts,
            u_min=u_min,
            u_max=u_max,
            num_envs=num_envs,
            dtype=dtype,
        )
        self.cfg = cfg
        a, b = 1.0 - Ts / tau_mean, Ts * K / tau_mean
        self.qp = MPCQP([[a]], [[b]], [[1.0]], ny=cfg.ny, nu=cfg.nu, u_min=u_min, u_max=u_max)
        self.register_buffer("param_low", torch.tensor(cfg.w_min, dtype=dtype))
        self.register_buffer("param_high", torch.tensor(cfg.w_max, dtype=dtype))
        self.w_init = torch.tensor(cfg.w_init, dtype=dtype)
        register_state(
            self,
            params=self.w_init.expand(num_envs, 2).clone(),
            integ=torch.zeros(num_envs, dtype=dtype),  # observed with controller.obs=extended
        )
        # the log action modes set w_du only: the QP depends on rho = w_du / w_y alone
        self.setup_learning(cfg, init=self.w_init, driven=[1], nominal=(a, b))

    def control(self, e, y_meas, r, action):
        st = self.st
        if action is not None:
            st.params = self.action_map.apply(st.params, action)
        st.integ = (st.integ + e * self.Ts).clamp(-self.cfg.i_max, self.cfg.i_max)
        w_y, w_du = st.params.unbind(-1)
        u, ok = solve_mpc(self.qp, self.cfg.solver, y_meas, r, st.u, w_y, w_du)
        if not bool(ok.all()):
            self.fallbacks += int((~ok).sum())
            u = torch.where(ok, u, st.u)
        return u.to(self.dtype)

    def reset_state(self, mask: torch.Tensor, td: TensorDictBase) -> None:
        st = self.st
        st.params = torch.where(mask.unsqueeze(-1), self.w_init, st.params)
        st.integ = torch.where(mask, 0.0, st.integ)

    from_config = classmethod(tunable_from_config)


class OracleMPCWrapper(MPCWrapper):
    """``controller.oracle=true``: the MPC on the true state with the true model of each
    episode (definition in :mod:`cps_bench.controllers.oracle` and docs/observations.md).

    One :class:`MPCQP` per distinct model, cached (the models of a batch of
    ``tau_schedule=episode`` episodes are fixed for the episode); each episode's QP is
    solved by the exact single-instance path. A failed solve holds ``u_{k-1}``, as the MPC's.
    """

    MAX_CACHE = 4096

    def __init__(self, cfg, *, plant_cfg, **kwargs):
        if cfg.oracle_weights == "bound":
            cfg = replace(cfg, w_init=[cfg.w_max[0], cfg.w_min[1]])
        super().__init__(cfg, **kwargs)
        self.plant_cfg = plant_cfg
        self.true_model = oracle.TRUE_MODELS[oracle.plant_name(plant_cfg)]
        self._qps: dict[bytes, MPCQP] = {}
        self._model: tuple[np.ndarray, ...] | None = None

    def measurement(self, td: TensorDictBase) -> torch.Tensor:
        """The true output (and, kept for :meth:`control`, the true model of the step)."""
        self._model = self.true_model(td, self.plant_cfg)
        return td.get(("plant", "y"))

    def _qp(self, A: np.ndarray, Bm: np.ndarray, C: np.ndarray) -> MPCQP:
        key = np.concatenate([A.ravel(), Bm.ravel(), C.ravel()]).tobytes()
        qp = self._qps.get(key)
        if qp is None:
            if len(self._qps) >= self.MAX_CACHE:
                self._qps.clear()
            cfg = self.cfg
            qp = MPCQP(A, Bm, C, ny=cfg.ny, nu=cfg.nu, u_min=self.u_min, u_max=self.u_max)
            self._qps[key] = qp
        return qp

    def control(self, e, y_meas, r, action):
        st = self.st
        if action is not None:
            st.params = self.action_map.apply(st.params, action)
        st.integ = (st.integ + e * self.Ts).clamp(-self.cfg.i_max, self.cfg.i_max)
        A, Bm, C, x = self._model
        rs, us = r.double().numpy(), st.u.double().numpy()
        w = st.params.double().numpy()
        u = np.empty(self.num_envs)
        ok = np.empty(self.num_envs, dtype=bool)
        for i in range(self.num_envs):
            seq, ok[i] = self._qp(A[i], Bm[i], C[i]).solve_fast(
                x[i], float(rs[i]), float(us[i]), float(w[i, 0]), float(w[i, 1])
            )
            u[i] = seq[0] if ok[i] else us[i]
        self.fallbacks += int((~ok).sum())
        return torch.from_numpy(u).to(self.dtype)


def build_mpc(ctx):
    """``controller=mpc``: the MPC wrapper, or with ``controller.oracle=true`` the oracle."""
    if not ctx.cfg.controller.oracle:
        return MPCWrapper.from_config(ctx)
    p = ctx.cfg.plant
    return OracleMPCWrapper(
        ctx.cfg.controller, plant_cfg=p, Ts=p.Ts, K=p.K, tau_mean=p.tau_mean, **ctx.bounds
    )


CONTROLLERS.register(
    "mpc",
    schema=MPCControllerConfig,
    impl=build_mpc,
    order=20,
    tunable=True,
    style={"color": "tab:brown", "ls": "-."},
    variants={"mpc_oracle": {"color": "tab:gray", "ls": ":"}},  # controller.oracle=true
)
