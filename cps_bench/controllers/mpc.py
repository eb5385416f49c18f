"""``controller=mpc``: RL-MPC, the action increments the MPC weights, the QP acts on ``y_meas``."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import torch
from tensordict import TensorDictBase

from cps_bench.config.base import ControllerConfig, box, check, one_of
from cps_bench.config.registry import CONTROLLERS
from cps_bench.controllers.base import ControllerWrapper, tunable_from_config
from cps_bench.controllers.estimator import KalmanFilter
from cps_bench.controllers.mpc_qp import MPCQP
from cps_bench.envs.plants import LinearModel
from cps_bench.envs.state import register_state


@dataclass
class MPCControllerConfig(ControllerConfig):
    """RL-MPC / fixed MPC (docs/model.md, Controllers)."""

    name: str = "mpc"
    # manual (w_init) | tuned (the best constant w_du on the training draws) | clock (the clock
    # canary: the tuned MPC with w_du scheduled in time alone; cps_bench/controllers/search.py)
    tuning: str = "manual"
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
    # state estimate: auto (x = y_meas if the plant's state is its output, else kalman) |
    # measured | kalman (steady-state Kalman filter on y_meas, cps_bench/controllers/estimator.py)
    estimator: str = "auto"
    kf_q: float = 1e-4  # Kalman filter design: process noise variance per state
    kf_r: float = 1e-4  # Kalman filter design: measurement noise variance
    # offset-free MPC: input (the model gets a constant input disturbance, estimated by the
    # Kalman filter with process noise kf_q_d, so a load leaves no steady offset) | none |
    # auto (input when the task has a load disturbance, disturbance.kinds non-empty)
    disturbance_model: str = "auto"
    kf_q_d: float = 1e-4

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
        self._check_search(("manual", "tuned", "clock"))
        one_of("controller.oracle_weights", self.oracle_weights, ("bound", "fixed"))
        one_of("controller.estimator", self.estimator, ESTIMATORS)
        check(self.kf_q > 0, "controller.kf_q", self.kf_q, "must be > 0")
        check(self.kf_r > 0, "controller.kf_r", self.kf_r, "must be > 0")
        one_of("controller.disturbance_model", self.disturbance_model, DISTURBANCE_MODELS)
        check(self.kf_q_d > 0, "controller.kf_q_d", self.kf_q_d, "must be > 0")
        check(
            self.disturbance_model != "input" or self.estimator != "measured",
            "controller.estimator",
            self.estimator,
            "controller.disturbance_model=input estimates the load with the Kalman filter: "
            "use auto or kalman (or controller.disturbance_model=none)",
        )

    def check_plant(self, plant, model: LinearModel) -> None:
        check(
            self.estimator != "measured" or model.state_is_output,
            "controller.estimator",
            self.estimator,
            f"plant={plant.name} has {model.n} states and measures one output: use auto or kalman",
        )


ESTIMATORS = ("auto", "measured", "kalman")
DISTURBANCE_MODELS = ("auto", "input", "none")


def offset_free(cfg: MPCControllerConfig, loaded: bool) -> bool:
    """Whether the MPC models an input disturbance (``controller.disturbance_model``; ``auto``:
    when the task has a load disturbance, ``loaded``)."""
    return cfg.disturbance_model == "input" or (cfg.disturbance_model == "auto" and loaded)


def uses_kalman(cfg: MPCControllerConfig, model: LinearModel, loaded: bool = False) -> bool:
    """Whether the MPC estimates its state with the Kalman filter (``controller.estimator``;
    always when it is offset-free)."""
    if cfg.estimator == "kalman" or offset_free(cfg, loaded):
        return True
    return cfg.estimator == "auto" and not model.state_is_output


def solve_mpc(
    qp: MPCQP,
    solver: str,
    x0: torch.Tensor,
    r: torch.Tensor,
    u_prev: torch.Tensor,
    w_y: torch.Tensor,
    w_du: torch.Tensor,
    *,
    group: int | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(u_0*, ok)`` for every episode; ``solver`` is fast | clarabel | cvxpy.

    ``fast`` uses the exact batched active-set solver (the numpy single-instance path at
    batch size 1, or for groups of one episode: ``group``, the episodes per seed of a seed
    set, default the batch); ``clarabel`` and ``cvxpy`` solve instance by instance (reference).
    """
    B = r.shape[0]
    x = x0.reshape(B, -1)
    if solver == "fast" and (B if group is None else group) > 1:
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

    The MPC predicts with the plant's nominal model (``a = 1 - Ts/τ̄``, ``b = Ts K/τ̄`` on
    ``plant=lpv``; in deviations from the operating point of a linearised model). Offset-free
    (``controller.disturbance_model=input``, or ``auto`` on a task with a load disturbance,
    the default): the model is augmented with a
    constant input disturbance and the state and the load are estimated by the Kalman filter
    on ``y_meas``, so an unmeasured load leaves no steady offset. Otherwise it predicts from
    ``x̂ = y_meas`` when the plant's state is its output, else from the Kalman filter's
    estimate (``controller.estimator``). It applies ``u_0*``. A failed or inaccurate solve
    holds ``u_{k-1}`` and is counted in ``fallbacks``. Observation: ``[z (4), w_y, w_Δu
    (scaled)]`` (+ the extended features, + ``s_k`` with ``controller.obs_clock=true``).

    Args:
        cfg: MPC parameters (horizons, weights, bounds, solver, estimator).
        Ts: sampling time.
        model: the plant's nominal model.
        u_min, u_max: input bounds.
        num_envs: batch size.
        loaded: the task has a load disturbance (``controller.disturbance_model=auto``).
        n_steps: episode length N (``controller.tuning=clock``'s time ``s = k/N``).
    """

    param_names = ("w_y", "w_du")

    def __init__(
        self,
        cfg: MPCControllerConfig,
        *,
        Ts: float,
        model: LinearModel,
        u_min: float,
        u_max: float,
        num_envs: int,
        dtype: torch.dtype = torch.float32,
        loaded: bool = False,
        n_steps: int = 300,
    ):
        super().__init__(
            action_scale=list(cfg.action_scale),
            Ts=Ts,
            u_min=u_min,
            u_max=u_max,
            num_envs=num_envs,
            dtype=dtype,
        )
        self.cfg, m = cfg, model
        self.cfg_steps = int(n_steps)  # episode length N (the clock's s = k/N)
        self.offset_free = offset_free(cfg, loaded)
        self.kf = None
        if uses_kalman(cfg, m, loaded):
            q_d = cfg.kf_q_d if self.offset_free else None
            self.kf = KalmanFilter(
                m, q=cfg.kf_q, r=cfg.kf_r, num_envs=num_envs, dtype=dtype, q_d=q_d
            )
        qm = self.kf.model if self.kf is not None else m  # the model the QP predicts with
        lo, hi = u_min - m.u_op, u_max - m.u_op  # the QP works in deviations
        self.qp = MPCQP(qm.A, qm.B, qm.C, ny=cfg.ny, nu=cfg.nu, u_min=lo, u_max=hi)
        self.shift = (float(m.x_op[0]), m.u_op, m.y_op) if m.is_affine else None
        self.register_buffer("param_low", torch.tensor(cfg.w_min, dtype=dtype))
        self.register_buffer("param_high", torch.tensor(cfg.w_max, dtype=dtype))
        self.w_init = torch.tensor(cfg.w_init, dtype=dtype)
        register_state(
            self,
            params=self.w_init.expand(num_envs, 2).clone(),
            integ=torch.zeros(num_envs, dtype=dtype),  # observed with controller.obs=extended
            k_clock=torch.zeros(num_envs, dtype=torch.int64),  # steps since the reset
        )
        self.clock: tuple[torch.Tensor, ...] | None = None  # (k_on, k_off, w_in, w_out), [B]
        # the log action modes set w_du only: the QP depends on rho = w_du / w_y alone
        self.setup_learning(cfg, init=self.w_init, driven=[1], nominal=m)

    def set_clock(self, clocks, per: int) -> None:
        """The clock canary's schedules (:class:`~cps_bench.controllers.search.Clock`, one per
        group of ``per`` episodes): ``w_Δu`` by the step count since the episode's reset."""
        N = self.cfg_steps

        def col(values, dtype):
            return torch.tensor(values, dtype=dtype).repeat_interleave(per)

        ons, offs = zip(*(c.steps(N) for c in clocks))
        self.clock = (
            col(ons, torch.int64),
            col(offs, torch.int64),
            col([c.w_in for c in clocks], self.dtype),
            col([c.w_out for c in clocks], self.dtype),
        )

    def control(self, e, y_meas, r, action):
        st = self.st
        if action is not None:
            st.params = self.action_map.apply(st.params, action)
        if self.clock is not None:  # the canary: w_du from the clock alone
            k_on, k_off, w_in, w_out = self.clock
            kc = st.k_clock
            w = torch.where((kc >= k_on) & (kc < k_off), w_in, w_out)
            st.params = torch.stack((st.params[:, 0], w), dim=-1)
            st.k_clock = kc + 1
        st.integ = (st.integ + e * self.Ts).clamp(-self.cfg.i_max, self.cfg.i_max)
        w_y, w_du = st.params.unbind(-1)
        if self.kf is not None:
            self.kf.update(y_meas, st.u)  # st.u: the input applied at k-1
            x = self.kf.estimate()
        else:
            x = y_meas
        if self.shift is None:
            u, ok = solve_mpc(
                self.qp, self.cfg.solver, x, r, st.u, w_y, w_du, group=self.group_size
            )
        else:
            x_op, u_op, y_op = self.shift
            dx = x if self.kf is not None else x - x_op
            args = (dx, r - y_op, st.u - u_op, w_y, w_du)
            u, ok = solve_mpc(self.qp, self.cfg.solver, *args, group=self.group_size)
            u = u + u_op
        if not bool(ok.all()):
            self.count_fallbacks(ok)
            u = torch.where(ok, u, st.u)
        return u.to(self.dtype)

    def reset_state(self, mask: torch.Tensor, td: TensorDictBase) -> None:
        st = self.st
        st.params = torch.where(mask.unsqueeze(-1), self.param_init, st.params)
        st.integ = torch.where(mask, 0.0, st.integ)
        st.k_clock = torch.where(mask, 0, st.k_clock)
        if self.kf is not None:
            self.kf.reset(mask, td.get("y_meas"))

    @classmethod
    def extra(cls, ctx) -> dict:
        return {"loaded": bool(ctx.cfg.disturbance.kinds), "n_steps": ctx.cfg.episode.steps}

    from_config = classmethod(tunable_from_config)


class OracleMPCWrapper(MPCWrapper):
    """``controller.oracle=true``: the MPC on the true state with the true model of each
    episode (definition in :mod:`cps_bench.controllers.oracle` and docs/observations.md).

    Every step it reads the plant's :meth:`~cps_bench.envs.plants.Plant.true_model` and
    :meth:`~cps_bench.envs.plants.Plant.true_state` (the plant is the environment's base
    env), offset-free also the load acting now (predicted to hold over the horizon), and
    solves each episode's QP, in deviations from the model's operating point, by
    the exact single-instance path; one :class:`MPCQP` per distinct model, cached. A failed
    solve holds ``u_{k-1}``, as the MPC's.
    """

    MAX_CACHE = 4096

    def __init__(self, cfg, **kwargs):
        if cfg.oracle_weights == "bound":
            cfg = replace(cfg, w_init=[cfg.w_max[0], cfg.w_min[1]])
        super().__init__(cfg, **kwargs)
        self._qps: dict[bytes, MPCQP] = {}
        self._plant = None

    def measurement(self, td: TensorDictBase) -> torch.Tensor:
        """The true output ``y_k`` (no channel, no sensor attack)."""
        return td.get(("plant", "y"))

    def _qp(self, A: np.ndarray, Bm: np.ndarray, C: np.ndarray, u_op: float) -> MPCQP:
        key = np.concatenate([A.ravel(), Bm.ravel(), C.ravel(), [u_op]]).tobytes()
        qp = self._qps.get(key)
        if qp is None:
            if len(self._qps) >= self.MAX_CACHE:
                self._qps.clear()
            cfg, lo, hi = self.cfg, self.u_min - u_op, self.u_max - u_op
            qp = MPCQP(A, Bm, C, ny=cfg.ny, nu=cfg.nu, u_min=lo, u_max=hi)
            self._qps[key] = qp
        return qp

    def control(self, e, y_meas, r, action):
        st = self.st
        if action is not None:
            st.params = self.action_map.apply(st.params, action)
        st.integ = (st.integ + e * self.Ts).clamp(-self.cfg.i_max, self.cfg.i_max)
        if self._plant is None:  # the base env of the environment this transform is in
            self._plant = self.parent.base_env
        plant = self._plant
        m = {k: v.numpy() for k, v in plant.true_model().items()}
        x = plant.true_state().numpy() - m["x_op"]
        if self.offset_free:  # the true load of this step, predicted to hold
            d = plant.disturbance.at(plant.st.k).double().numpy()
            m, x = _with_load(m), np.concatenate([x, d[:, None]], axis=1)
        rs, us = r.double().numpy() - m["y_op"], st.u.double().numpy() - m["u_op"]
        w = st.params.double().numpy()
        u = np.empty(self.num_envs)
        ok = np.empty(self.num_envs, dtype=bool)
        for i in range(self.num_envs):
            qp = self._qp(m["A"][i], m["B"][i], m["C"][i], float(m["u_op"][i]))
            seq, ok[i] = qp.solve_fast(x[i], float(rs[i]), float(us[i]), w[i, 0], w[i, 1])
            u[i] = (seq[0] if ok[i] else us[i]) + m["u_op"][i]
        self.count_fallbacks(torch.from_numpy(ok))
        return torch.from_numpy(u).to(self.dtype)


def _with_load(m: dict) -> dict:
    """The per-episode true models of ``Plant.true_model`` (numpy) augmented with a constant
    input load as a last state (as :meth:`LinearModel.with_input_disturbance`)."""
    A, Bm, C = m["A"], m["B"], m["C"]
    nb, n = A.shape[0], A.shape[1]
    Aa = np.zeros((nb, n + 1, n + 1))
    Aa[:, :n, :n], Aa[:, :n, n:], Aa[:, n, n] = A, Bm, 1.0
    Ba = np.concatenate([Bm, np.zeros((nb, 1, 1))], axis=1)
    Ca = np.concatenate([C, np.zeros((nb, 1, 1))], axis=2)
    return {**m, "A": Aa, "B": Ba, "C": Ca}


def build_mpc(ctx):
    """``controller=mpc``: the MPC wrapper, or with ``controller.oracle=true`` the oracle."""
    cls = OracleMPCWrapper if ctx.cfg.controller.oracle else MPCWrapper
    return cls.from_config(ctx)


CONTROLLERS.register(
    "mpc",
    schema=MPCControllerConfig,
    impl=build_mpc,
    order=20,
    tunable=True,
    style={"color": "tab:brown", "ls": "-."},
    variants={
        "mpc_tuned": {"color": "tab:pink", "ls": "-."},  # controller.tuning=tuned
        "mpc_clock": {"color": "tab:cyan", "ls": ":"},  # the clock canary (tuning=clock)
        "mpc_oracle": {"color": "tab:gray", "ls": ":"},  # controller.oracle=true
    },
)
