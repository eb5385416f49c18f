"""Residual attack detection on the measurement path, and the model-based response.

The detector is the defender's: it knows the nominal plant ``a = 1 - Ts/τ̄``,
``b = Ts K/τ̄``, the range ``τ̄ ± σ_τ`` of the time constant, the input bounds, the
command it sent (``u_{k-1}``, read on the action path before any actuator attack) and
whether a new packet arrived (a sample that repeats the previous one bit for bit is the
receiver holding). It does not see the true output nor the attacked plant input.

Every step ``k``:

1. prediction ``p_k = a x̂_{k-1} + b sat(u_{k-1})``;
2. residual ``ρ_k = y_meas_k - p_k`` (0 when no new packet arrived), normalised by
   ``s_k = sqrt(σ² + (δ m_k)²)`` with ``m_k = K sat(u_{k-1}) - x̂_{k-1}``: the noise ``σ``
   plus the worst one-step model error over the τ range, ``δ = max |Ts/τ - Ts/τ̄|``, and
   the motion a packet delayed by up to ``max_delay`` steps hides,
   ``max_delay · Ts/(τ̄ - σ_τ)`` (see :func:`model_error_bound`): ``z_k = ρ_k/s_k``;
3. statistic: ``chi2`` ``S_k = Σ z²`` over the last ``window`` steps; ``cusum`` the
   two-sided Page test ``g⁺ = max(0, g⁺ + z - ν)``, ``g⁻ = max(0, g⁻ - z - ν)``,
   ``S_k = max(g⁺, g⁻)``;
4. alarm: raised when ``S_k > h``; while it is on the statistic rests and a step with
   ``|z_k| < clear`` (the measurement agrees with the open-loop estimate) is
   consistent; ``hold`` consistent steps in a row clear it;
5. estimate: while the measurement is trusted (no alarm, a new packet) the observer
   ``x̂_k = p_k + L ρ_k`` (gain ``L``, ``detector.gain``), else the model's prediction
   ``x̂_k = p_k`` (open loop from the last trusted estimate);
6. response ``model``: while the alarm is on, ``y_meas`` (what the controller, the
   observation and the reward read) is replaced by ``x̂_k``; ``none``: unchanged;
   ``isolate``: as ``model`` unless the alarm is found to come from the actuator
   (:mod:`cps_bench.envs.isolation`: a shadow observer that keeps trusting the measurement,
   its innovation tested over the alarm's first ``isolate_steps`` steps, the estimate
   meanwhile), when the measurement is trusted again (the plant does move; replacing it is
   what makes an input attack worse under ``model``). Writes ``("detector", "hypothesis")``
   (0 undecided, 1 sensor, 2 actuator).

Keys written: ``("detector", "y_raw")`` the measurement as received, ``("detector",
"y_hat")`` the estimate ``x̂_k``, ``("detector", "residual")`` ``ρ_k``, ``("detector",
"z")``, ``("detector", "stat")`` ``S_k``, ``("detector", "alarm")``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import Transform

from cps_bench.config.schema import DetectorConfig
from cps_bench.envs.isolation import ACTUATOR, isolate_step, isolation_state
from cps_bench.envs.plants.lpv import PlantConfig
from cps_bench.envs.state import FreshOnLoad, reset_mask
from cps_bench.envs.step import Component


def model_error_bound(plant: PlantConfig, max_delay: int = 0) -> float:
    """``δ``: bound of the one-step prediction error per unit of ``m = K u - x``.

    The nominal model's one-step error is ``(Ts/τ - Ts/τ̄) m``, at most
    ``max |Ts/τ - Ts/τ̄|`` over ``τ ∈ [τ̄ - σ_τ, τ̄ + σ_τ]``; a packet delayed by ``d``
    steps hides ``d`` steps of motion, each at most ``Ts/(τ̄ - σ_τ) |m|``.

    Examples:
        >>> round(model_error_bound(PlantConfig(), max_delay=0), 4)
        0.0167
    """
    Ts, tm, ts = plant.Ts, plant.tau_mean, plant.tau_std
    mismatch = max(abs(Ts / (tm - ts) - Ts / tm), abs(Ts / (tm + ts) - Ts / tm))
    return mismatch + max_delay * Ts / (tm - ts)


def stat_state(kind: str, shape: tuple[int, ...], window: int, dtype=torch.float64) -> dict:
    """A fresh state for :func:`alarm_step` (statistic, alarm level, consistent-step count)."""
    z = torch.zeros(shape, dtype=dtype)
    st = {
        "alarm": torch.zeros(shape, dtype=torch.bool),
        "calm": torch.zeros(shape, dtype=torch.int64),
    }
    if kind == "cusum":
        st.update(g_pos=z, g_neg=z.clone())
    else:
        st.update(
            buf=torch.zeros((window, *shape), dtype=dtype), pos=torch.zeros((), dtype=torch.int64)
        )
    return st


def alarm_step(
    kind: str,
    z: torch.Tensor,
    st: dict,
    *,
    drift: float,
    threshold: float | torch.Tensor,
    hold: int,
    clear: float,
) -> torch.Tensor:
    """Advance statistic and alarm by one normalised residual ``z``; return ``S_k``.

    Without an alarm the statistic runs; ``S_k > h`` raises the alarm. While the alarm is
    on, a step with ``|z| < clear`` is consistent; ``hold`` consistent steps in a row
    clear it, and the statistic restarts from 0. ``st`` (from :func:`stat_state`) is
    updated (its tensors replaced). Shared by the transform and the offline threshold
    sweeps (:mod:`cps_bench.evaluation.detection`), where tensors carry a leading threshold axis.
    """
    if kind == "cusum":
        g_pos = (st["g_pos"] + z - drift).clamp(min=0.0)
        g_neg = (st["g_neg"] - z - drift).clamp(min=0.0)
        s = torch.maximum(g_pos, g_neg)
    else:
        buf, pos = st["buf"].clone(), st["pos"]
        buf[pos] = z * z
        st["pos"] = (pos + 1) % buf.shape[0]
        s = buf.sum(0)
    was = st["alarm"]
    calm = torch.where(was & (z.abs() < clear), st["calm"] + 1, 0)
    alarm = torch.where(was, calm < hold, s > threshold)
    st["alarm"], st["calm"] = alarm, calm
    # the statistic rests while the alarm is on and restarts when it clears
    if kind == "cusum":
        st["g_pos"] = torch.where(alarm, 0.0, g_pos)
        st["g_neg"] = torch.where(alarm, 0.0, g_neg)
    else:
        st["buf"] = torch.where(alarm, 0.0, buf)
    return s


@dataclass(frozen=True)
class ResidualModel:
    """One step of the detector on tensors: prediction, residual, statistic, estimate.

    What :class:`Detector` computes each step, as a function of its state; a detector-aware
    attack (``attack=stealthy``, ``stealthy_knows=detector``) runs a replica of it on what
    it sees, so both compute the same numbers with the same code.

    Args:
        kind: ``chi2`` or ``cusum``.
        a, b: the nominal model ``x_{k+1} = a x_k + b u_k``.
        K, u_min, u_max: the nominal gain and the input bounds.
        delta: the model-error bound :func:`model_error_bound`.
        sigma, threshold: the calibrated noise scale and threshold ``h``.
        drift, window, hold, clear, gain: the detector's parameters (``DetectorConfig``).
    """

    kind: str
    a: float
    b: float
    K: float
    u_min: float
    u_max: float
    delta: float
    sigma: float
    threshold: float
    drift: float
    window: int
    hold: int
    clear: float
    gain: float

    def state(self, num_envs: int, dtype=torch.float32) -> dict[str, torch.Tensor]:
        """A fresh statistic state for ``num_envs`` episodes (:func:`stat_state`)."""
        return stat_state(self.kind, (num_envs,), self.window, dtype=dtype)

    def predict(self, x_hat: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(p_k, s_k)``: the prediction and the residual's scale for the command ``u``."""
        pred = self.a * x_hat + self.b * u
        scale = (self.sigma**2 + (self.delta * (self.K * u - x_hat)).square()).sqrt()
        return pred, scale

    def step(self, st: dict, x_hat, y_prev, u, y) -> tuple[torch.Tensor, ...]:
        """Advance on the measurement ``y``: ``(x̂_k, ρ_k, z_k, S_k, alarm)``; ``st`` updated."""
        pred, scale = self.predict(x_hat, u)
        fresh = y != y_prev
        res = torch.where(fresh, y - pred, 0.0)
        z = res / scale
        s = alarm_step(
            self.kind, z, st, drift=self.drift, threshold=self.threshold, hold=self.hold,
            clear=self.clear,
        )  # fmt: skip
        alarm = st["alarm"]
        trusted = ~alarm & fresh
        return torch.where(trusted, pred + self.gain * res, pred), res, z, s, alarm

    def z_bounds(self, st: dict, level: float) -> tuple[torch.Tensor, torch.Tensor]:
        """``[lo, hi]``: the normalised residuals ``z`` of the next step that keep ``S <= level``.

        CUSUM: ``g⁺ + z - ν <= level`` and ``g⁻ - z - ν <= level``; χ²: ``z² <= level`` minus
        the squares that stay in the window. An empty range (the statistic is above
        ``level`` already) shrinks to its nearest point to 0.
        """
        if self.kind == "cusum":
            hi = level - st["g_pos"] + self.drift
            lo = -(level - st["g_neg"] + self.drift)
        else:
            buf = st["buf"]
            rest = buf.sum(0) - buf[st["pos"]]
            hi = (level - rest).clamp(min=0.0).sqrt()
            lo = -hi
        hi = torch.maximum(hi, lo.clamp(max=0.0))
        lo = torch.minimum(lo, hi.clamp(min=0.0))
        return lo, hi


class Detector(Component, FreshOnLoad, Transform):
    """A ``chi2`` or ``cusum`` residual detector; optionally replaces ``y_meas`` on alarm.

    Sits after the attack and before the controller wrapper. See the module docstring
    for the equations.

    Args:
        cfg: detector parameters (``cfg.name`` selects the statistic).
        plant: the nominal plant (model, τ range, input bounds).
        max_delay: the network's largest delay in steps (0 on the ideal channel).
        num_envs: batch size.
        dtype: floating dtype.
        threshold, sigma: override ``cfg.threshold`` / ``cfg.sigma`` (calibration runs
            pass ``threshold=inf``); both must end up > 0.
    """

    def __init__(
        self,
        cfg: DetectorConfig,
        *,
        plant: PlantConfig,
        max_delay: int = 0,
        num_envs: int,
        dtype: torch.dtype = torch.float32,
        threshold: float | None = None,
        sigma: float | None = None,
    ):
        super().__init__(
            in_keys=["y_meas"], out_keys=["y_meas"], in_keys_inv=["action"], out_keys_inv=[]
        )
        h = cfg.threshold if threshold is None else float(threshold)
        sig = cfg.sigma if sigma is None else float(sigma)
        if not (h > 0 and sig > 0):
            raise ValueError(
                f"detector.threshold={h} / detector.sigma={sig} must be > 0: "
                "calibrate them first (cps_bench.evaluation.detection.calibrate)"
            )
        if cfg.name not in ("chi2", "cusum"):
            raise ValueError(f"detector.name={cfg.name!r} is not allowed: one of chi2, cusum")
        self.cfg, self.kind = cfg, cfg.name
        self.threshold, self.sigma = h, sig
        self.num_envs = B = int(num_envs)
        self.dtype = dtype
        self.a = 1.0 - plant.Ts / plant.tau_mean
        self.b = plant.Ts * plant.K / plant.tau_mean
        self.K, self.u_min, self.u_max = plant.K, plant.u_min, plant.u_max
        self.delta = model_error_bound(plant, max_delay)
        self.model = ResidualModel(
            self.kind, self.a, self.b, self.K, self.u_min, self.u_max, self.delta, sig, h,
            cfg.drift, cfg.window, cfg.hold, cfg.clear, cfg.gain,
        )  # fmt: skip
        self.replace = cfg.response in ("model", "isolate")
        self.isolate = cfg.response == "isolate"
        z = torch.zeros(B, dtype=dtype)
        for name in ("x_hat", "y_prev", "u_prev", "stat"):
            self.register_buffer(name, z.clone())
        # the statistic's state as buffers ``s_<name>`` (state_dict, checkpoints)
        self._st_keys = tuple(stat_state(self.kind, (B,), cfg.window, dtype=dtype))
        for k, v in stat_state(self.kind, (B,), cfg.window, dtype=dtype).items():
            self.register_buffer(f"s_{k}", v)
        if self.isolate:  # the shadow observer and the decision's state
            self.register_buffer("x_shadow", z.clone())
            for k, v in isolation_state(B, dtype).items():
                self.register_buffer(f"i_{k}", v)

    @property
    def st(self) -> dict[str, torch.Tensor]:
        """The statistic's state (see :func:`stat_state`); assign a dict to replace it."""
        return {k: getattr(self, f"s_{k}") for k in self._st_keys}

    @st.setter
    def st(self, state: dict[str, torch.Tensor]) -> None:
        for k, v in state.items():
            setattr(self, f"s_{k}", v)

    # -- specs -------------------------------------------------------------------------------
    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        B, dt = observation_spec.shape, self.dtype
        observation_spec["detector"] = Composite(
            y_raw=Unbounded(B, dtype=dt),
            y_hat=Unbounded(B, dtype=dt),
            residual=Unbounded(B, dtype=dt),
            z=Unbounded(B, dtype=dt),
            stat=Unbounded(B, dtype=dt),
            alarm=Categorical(2, B, dtype=torch.bool),
            shape=B,
        )
        if self.isolate:
            observation_spec["detector", "hypothesis"] = Bounded(0, 2, B, dtype=torch.int64)
        return observation_spec

    # -- the two paths -----------------------------------------------------------------------
    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        u = tensordict.get("action").reshape(self.num_envs)
        self.u_prev = u.clamp(self.u_min, self.u_max).to(self.dtype)  # the command sent
        return tensordict

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        y = next_tensordict.get("y_meas")
        st = self.st
        self.x_hat, res, z, s, alarm = self.model.step(st, self.x_hat, self.y_prev, self.u_prev, y)
        self.st = st
        if self.isolate:
            self._isolate(y, alarm)
        self.y_prev, self.stat = y, s
        return self._write(next_tensordict, y, res, z, s, alarm)

    def _isolate(self, y: torch.Tensor, alarm: torch.Tensor) -> None:
        """The shadow observer's step (it always trusts a new sample) and the decision."""
        m = self.model
        pred, scale = m.predict(self.x_shadow, self.u_prev)
        res = torch.where(y != self.y_prev, y - pred, 0.0)
        self.x_shadow = pred + m.gain * res
        st = {k: getattr(self, f"i_{k}") for k in ("n", "acc", "peak", "hyp", "was")}
        isolate_step(st, res / scale, alarm, steps=self.cfg.isolate_steps,
                     level=self.cfg.isolate_level)  # fmt: skip
        for k, v in st.items():
            setattr(self, f"i_{k}", v)

    def _write(self, td, y, res, z, s, alarm) -> TensorDictBase:
        td.set(("detector", "y_raw"), y)
        td.set(("detector", "y_hat"), self.x_hat)
        td.set(("detector", "residual"), res)
        td.set(("detector", "z"), z)
        td.set(("detector", "stat"), s)
        td.set(("detector", "alarm"), alarm)
        if self.isolate:
            td.set(("detector", "hypothesis"), self.i_hyp)
            alarm = alarm & (self.i_hyp != ACTUATOR)  # an input attack: trust the sensor
        if self.replace:
            td.set("y_meas", torch.where(alarm, self.x_hat, y))
        return td

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        m = reset_mask(tensordict, self.num_envs)
        y = tensordict_reset.get("y_meas")
        self.x_hat = torch.where(m, y, self.x_hat)
        self.y_prev = torch.where(m, y, self.y_prev)
        if self.isolate:
            self.x_shadow = torch.where(m, y, self.x_shadow)
            for k, v in isolation_state(self.num_envs, self.dtype).items():
                setattr(self, f"i_{k}", torch.where(m, v, getattr(self, f"i_{k}")))
        for name in ("u_prev", "stat"):
            setattr(self, name, torch.where(m, 0.0, getattr(self, name)))
        fresh = stat_state(self.kind, (self.num_envs,), self.cfg.window, dtype=self.dtype)
        st = self.st
        for k, v in st.items():
            if v.dim():  # [B] or [window, B]; the window position is shared
                st[k] = torch.where(m if v.dim() == 1 else m.unsqueeze(0), fresh[k], v)
        self.st = st
        zero = torch.zeros_like(y)
        return self._write(tensordict_reset, y, zero, zero, self.stat, st["alarm"])


def make_detector(
    cfg, *, num_envs: int, dtype=torch.float32, threshold=None, sigma=None
) -> Detector | None:
    """The detector for ``cfg.detector`` (``None`` for ``detector=none``)."""
    d = cfg.detector
    if d.name == "none":
        return None
    delay = cfg.channel.max_delay if cfg.channel.enabled else 0
    return Detector(
        d,
        plant=cfg.plant,
        max_delay=delay,
        num_envs=num_envs,
        dtype=dtype,
        threshold=threshold,
        sigma=sigma,
    )
