"""Plants: registered options ``plant=<name>``, one module each (docs/plants.md).

A plant is a batched TorchRL environment (:class:`Plant`) whose action is the plant input
``u`` and whose output keys are the same for every plant (``("plant", "y")``, ...). What a
controller may know of it is its *nominal* discrete linear model (:class:`LinearModel`, a
classmethod of the plant class: a function of the config alone, the same in every episode),
its SIMC description (:meth:`Plant.simc_model`), the input bounds and ``Ts``.
:meth:`Plant.true_model` gives the *true* linear model of every episode at the current step
(the per-episode parameters; for a nonlinear plant the linearisation at the current state):
with :meth:`Plant.true_state`, what an oracle may know, never a regular controller (a
transform reaches the plant as ``self.parent.base_env``).

Registering a plant (the module's last lines)::

    PLANTS.register("tank", schema=TankConfig, impl=TankPlant, order=30)
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from cps_bench.config.registry import PLANTS
from cps_bench.envs.disturbances import Disturbance
from cps_bench.envs.draws import Draws
from cps_bench.envs.reference import Reference, normalised_time
from cps_bench.envs.state import FreshOnLoad, reset_mask


@dataclass(frozen=True)
class LinearModel:
    """A discrete SISO model around an operating point (float64 numpy arrays).

    ``x_{k+1} - x_op = A (x_k - x_op) + B (u_k - u_op)``, ``y_k - y_op = C (x_k - x_op)``.
    A linear plant has ``x_op = 0``, ``u_op = y_op = 0``.

    Args:
        A: ``[n, n]``.
        B: ``[n, 1]``.
        C: ``[1, n]``.
        Ts: sampling time.
        x_op, u_op, y_op: operating point (``x_op`` defaults to zeros).
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    Ts: float
    x_op: np.ndarray = field(default=None)  # type: ignore[assignment]
    u_op: float = 0.0
    y_op: float = 0.0

    def __post_init__(self) -> None:
        A = np.atleast_2d(np.asarray(self.A, dtype=float))
        n = A.shape[0]
        object.__setattr__(self, "A", A)
        object.__setattr__(self, "B", np.asarray(self.B, dtype=float).reshape(n, 1))
        object.__setattr__(self, "C", np.asarray(self.C, dtype=float).reshape(1, n))
        x_op = np.zeros(n) if self.x_op is None else np.asarray(self.x_op, dtype=float)
        object.__setattr__(self, "x_op", x_op.reshape(n))
        if A.shape != (n, n):
            raise ValueError(f"A must be square; got {A.shape}")

    @property
    def n(self) -> int:
        return int(self.A.shape[0])

    @property
    def state_is_output(self) -> bool:
        """One state, measured directly (``C = 1``, ``y_op = x_op``): ``x̂ = y_meas`` is exact."""
        return self.n == 1 and float(self.C[0, 0]) == 1.0 and float(self.x_op[0]) == self.y_op

    @property
    def is_affine(self) -> bool:
        """The operating point is not the origin (the model acts on deviations)."""
        return bool(np.any(self.x_op != 0.0) or self.u_op != 0.0 or self.y_op != 0.0)

    def dc_gain(self) -> float:
        """Steady-state gain ``C (I - A)^{-1} B`` (``dy/du`` at rest)."""
        return float((self.C @ np.linalg.solve(np.eye(self.n) - self.A, self.B))[0, 0])

    def with_input_disturbance(self) -> LinearModel:
        """The model augmented with a constant input disturbance ``d`` as a last state:
        ``x_{k+1} = A x_k + B (u_k + d_k)``, ``d_{k+1} = d_k`` (offset-free MPC's model)."""
        n = self.n
        A = np.zeros((n + 1, n + 1))
        A[:n, :n], A[:n, n], A[n, n] = self.A, self.B[:, 0], 1.0
        B = np.vstack([self.B, [[0.0]]])
        C = np.hstack([self.C, [[0.0]]])
        x_op = np.append(self.x_op, 0.0)
        return LinearModel(A, B, C, Ts=self.Ts, x_op=x_op, u_op=self.u_op, y_op=self.y_op)

    def steady_state(self, y: float) -> np.ndarray:
        """The state at rest whose output is ``y`` (on the model's DC line)."""
        du = (y - self.y_op) / self.dc_gain()
        return self.x_op + np.linalg.solve(np.eye(self.n) - self.A, self.B)[:, 0] * du


@dataclass(frozen=True)
class SIMCModel:
    """What SIMC tuning reads: ``K e^{-θ s} / ((τ1 s + 1)(τ2 s + 1))`` (``τ2 = 0``: first order).

    ``θ`` is added by the PID (one sample, ``Ts``), so it is not part of the plant's description.
    """

    K: float
    tau1: float
    tau2: float = 0.0


class Plant(FreshOnLoad, EnvBase):
    """Base class of a batched plant; the action is the input ``u`` (``[num_envs, 1]``).

    Output keys (every plant): ``("plant", "y")`` true output, ``("plant", "tau")`` the
    plant's dominant time constant at the current step (the parameter the trajectories show),
    ``("plant", "u")`` the saturated input of the step that led here (0 after a reset),
    ``("plant", "d")`` the load disturbance that acted with it (input units; 0 after a reset),
    ``("plant", "k")`` step index, ``("ref", "r")`` reference, ``("ref", "s")`` ``k/N``.

    Every plant gets the reference schedule (:class:`~cps_bench.envs.reference.Reference`,
    levels in ``plant.r_range``) and the load disturbance
    (:class:`~cps_bench.envs.disturbances.Disturbance`, entering as ``sat(u_k) + d_k``) from
    this base class; a subclass's dynamics see the loaded input in :meth:`advance`.

    A subclass registers its per-episode state as buffers (``register_state``; ``st.k`` is
    required) and implements :meth:`draw_episodes` (the masked episodes' parameters and
    initial state), :meth:`advance` (one step with the saturated input), :meth:`output`,
    :meth:`time_constant`, :meth:`true_model` and the classmethods :meth:`nominal_model`
    and :meth:`simc_model`.

    Args:
        plant: the plant's schema (``cfg.plant``).
        episode: episode length and reference schedule.
        num_envs: number of parallel episodes (the batch size).
        draws: source of randomness (shared with the other components).
        dtype: floating dtype.
        disturbance: the disturbance config (``cfg.disturbance``); ``None``: no load.
    """

    def __init__(
        self,
        plant: Any,
        episode: Any,
        *,
        num_envs: int,
        draws: Draws | None = None,
        dtype: torch.dtype = torch.float32,
        device: str | torch.device = "cpu",
        disturbance: Any = None,
    ):
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.cfg = plant
        self.n_steps = int(episode.steps)
        self.num_envs = int(num_envs)
        self.dtype = dtype
        self.draws = draws if draws is not None else Draws(0, dtype=dtype, device=device)
        self.reference = Reference(
            episode,
            r_range=plant.r_range,
            Ts=plant.Ts,
            num_envs=self.num_envs,
            draws=self.draws,
            dtype=dtype,
        )
        self.disturbance = Disturbance(
            disturbance if disturbance is not None else _NO_LOAD,
            n_steps=self.n_steps,
            Ts=plant.Ts,
            gain=nominal_gain(plant),
            num_envs=self.num_envs,
            draws=self.draws,
            dtype=dtype,
        )
        self.s_table = normalised_time(self.n_steps, dtype=dtype)

    # -- to implement ------------------------------------------------------------------------
    @classmethod
    def nominal_model(cls, cfg: Any) -> LinearModel:
        """The discrete linear model a controller designs with (nominal parameters)."""
        raise NotImplementedError

    @classmethod
    def output_range(cls, cfg: Any) -> tuple[float, float]:
        """The outputs every episode can hold at rest with an input in ``[u_min, u_max]``
        (over the parameter draws): what ``plant.r_range`` must lie in. Default: the nominal
        DC gain times the input bounds."""
        g = cls.nominal_model(cfg).dc_gain()
        lo, hi = sorted((g * cfg.u_min, g * cfg.u_max))
        return lo, hi

    @classmethod
    def simc_model(cls, cfg: Any) -> SIMCModel:
        """The nominal model as SIMC reads it (gain and time constants).

        Optional: a plant without one refuses ``controller.tuning=simc``.
        """
        raise NotImplementedError

    def true_model(self) -> dict[str, torch.Tensor]:
        """The true discrete model of every episode now: ``A [B,n,n]``, ``B [B,n,1]``,
        ``C [B,1,n]``, ``x_op [B,n]``, ``u_op [B]``, ``y_op [B]`` (float64)."""
        raise NotImplementedError

    def true_state(self) -> torch.Tensor:
        """The true state ``x_k`` of every episode, ``[B, n]`` float64 (the layout of
        :meth:`true_model`; what an oracle starts its prediction from)."""
        return self.st.x.to(torch.float64).reshape(self.num_envs, -1)

    def draw_episodes(self, mask: torch.Tensor) -> None:
        """Draw the parameters and reset the state of the masked episodes (not ``st.k``)."""
        raise NotImplementedError

    def advance(self, u: torch.Tensor) -> None:
        """One step of every episode with the saturated input ``u`` ([B]); not ``st.k``."""
        raise NotImplementedError

    def output(self) -> torch.Tensor:
        """The true output ``y_k`` ([B])."""
        raise NotImplementedError

    def time_constant(self) -> torch.Tensor:
        """The dominant time constant acting on the next input ([B]; ``("plant", "tau")``)."""
        raise NotImplementedError

    # -- specs -------------------------------------------------------------------------------
    def _make_spec(self) -> None:
        B, dt, N = self.num_envs, self.dtype, self.n_steps
        self.observation_spec = Composite(
            plant=Composite(
                y=Unbounded((B,), dtype=dt),
                tau=Unbounded((B,), dtype=dt),
                u=Unbounded((B,), dtype=dt),
                d=Unbounded((B,), dtype=dt),
                k=Bounded(0, N, (B,), dtype=torch.int64),
                shape=(B,),
            ),
            ref=Composite(
                r=Unbounded((B,), dtype=dt),
                s=Bounded(0.0, 1.0, (B,), dtype=dt),
                shape=(B,),
            ),
            shape=(B,),
        )
        self.action_spec = Bounded(self.cfg.u_min, self.cfg.u_max, (B, 1), dtype=dt)
        self.reward_spec = Unbounded((B, 1), dtype=dt)
        self.done_spec = Composite(
            done=Categorical(2, (B, 1), dtype=torch.bool),
            terminated=Categorical(2, (B, 1), dtype=torch.bool),
            truncated=Categorical(2, (B, 1), dtype=torch.bool),
            shape=(B,),
        )

    # -- the env -----------------------------------------------------------------------------
    def output_values(
        self, u: torch.Tensor, tau: torch.Tensor, d: torch.Tensor
    ) -> tuple[dict, dict]:
        """The ``"plant"`` and ``"ref"`` entries of the output now, as two plain dicts."""
        k = self.st.k
        kk = k.clamp(max=self.n_steps)
        r, s = self.reference.at(kk), self.s_table.index_select(0, kk)
        return {"y": self.output(), "tau": tau, "u": u, "d": d, "k": k}, {"r": r, "s": s}

    def _output(self, u: torch.Tensor, tau: torch.Tensor, d: torch.Tensor) -> dict:
        plant, ref = self.output_values(u, tau, d)
        return {"plant": self._td(plant), "ref": self._td(ref)}

    def _td(self, source: dict) -> TensorDict:
        """A TensorDict of the batch shape without re-validating tensors built here.

        Every entry is a fresh ``[B]`` / ``[B, 1]`` tensor of this env's device and dtype
        (the specs say so), so the checks of ``TensorDict(...)`` are skipped on the hot path.
        """
        return TensorDict._new_unsafe(source, batch_size=self.batch_size, device=self.device)

    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        st, B = self.st, self.num_envs
        mask = reset_mask(tensordict, B)
        self.draw_episodes(mask)
        self.reference.reset(mask)
        self.disturbance.reset(mask)
        st.k = torch.where(mask, torch.zeros_like(st.k), st.k)
        zeros = torch.zeros((B, 1), dtype=torch.bool)
        nothing = torch.zeros(B, dtype=self.dtype)
        out = self._output(nothing, self.time_constant(), nothing.clone())
        out.update(done=zeros, terminated=zeros, truncated=zeros.clone())
        return self._td(out)

    def advance_step(self, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One step with the commanded input ``action`` (``[B, 1]``): ``(u, d, truncated)``.

        ``u`` ([B]) is the saturated input, ``d`` ([B]) the load that acted with it (the
        plant advances with ``u + d``), ``truncated`` ([B, 1] bool) marks the episodes that
        reached their last step.
        """
        cfg, st = self.cfg, self.st
        u = action.reshape(self.num_envs).clamp(cfg.u_min, cfg.u_max)
        if self.disturbance.active:
            d = self.disturbance.at(st.k)
            self.advance(u + d)
        else:
            d = self.disturbance.zeros
            self.advance(u)
        st.k = st.k + 1
        return u, d, (st.k >= self.n_steps).unsqueeze(-1)

    def step_entries(self, action: torch.Tensor) -> dict:
        """One step with the commanded input ``action`` ([B, 1]): the output's entries as
        nested plain dicts (``"plant"``, ``"ref"``, a zero ``"reward"`` and the done flags);
        what :meth:`_step` and the env's step (:class:`~cps_bench.envs.step.CPSEnv`) give."""
        u, d, truncated = self.advance_step(action)
        plant, ref = self.output_values(u, self.time_constant(), d)
        return {
            "plant": plant,
            "ref": ref,
            "reward": torch.zeros((self.num_envs, 1), dtype=self.dtype),
            "done": truncated,
            "terminated": torch.zeros_like(truncated),
            "truncated": truncated.clone(),
        }

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        out = self.step_entries(tensordict.get("action"))
        out["plant"], out["ref"] = self._td(out["plant"]), self._td(out["ref"])
        return self._td(out)

    def get_extra_state(self) -> dict:
        return {"draws": self.draws.get_state()}

    def set_extra_state(self, state: dict) -> None:
        self.draws.set_state(state["draws"])

    def _set_seed(self, seed: int | None) -> None:
        if seed is not None:
            self.draws.seed(seed)


class _NoLoad:
    kinds: tuple = ()


_NO_LOAD = _NoLoad()


def plant_class(cfg_plant: Any) -> type[Plant]:
    """The registered class of ``cfg.plant`` (its ``name`` selects the entry)."""
    return PLANTS[cfg_plant.name].impl


def nominal_model(cfg_plant: Any) -> LinearModel:
    """The nominal model of the configured plant (what every controller designs with)."""
    return plant_class(cfg_plant).nominal_model(cfg_plant)


def simc_model(cfg_plant: Any) -> SIMCModel | None:
    """The configured plant's SIMC description, ``None`` if its class gives none."""
    try:
        return plant_class(cfg_plant).simc_model(cfg_plant)
    except NotImplementedError:
        return None


def nominal_gain(cfg_plant: Any) -> float:
    """The nominal steady-state gain: the SIMC ``K`` if given, else the model's DC gain."""
    simc = simc_model(cfg_plant)
    return simc.K if simc is not None else nominal_model(cfg_plant).dc_gain()
