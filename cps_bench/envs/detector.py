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
   ``S_k = max(g⁺, g⁻)``, both reset to 0 when ``S_k`` exceeds the threshold ``h``;
4. alarm: on for ``hold`` steps after the last exceedance ``S_k > h``;
5. estimate: ``x̂_k = y_meas_k`` while the measurement is trusted (no alarm, a new
   packet), else the model's prediction ``p_k`` (open loop from the last trusted
   estimate);
6. response ``model``: while the alarm is on, ``y_meas`` (what the controller, the
   observation and the reward read) is replaced by ``x̂_k``; ``none``: unchanged.

Keys written: ``("detector", "y_raw")`` the measurement as received, ``("detector",
"y_hat")`` the estimate ``x̂_k``, ``("detector", "residual")`` ``ρ_k``, ``("detector",
"z")``, ``("detector", "stat")`` ``S_k``, ``("detector", "alarm")``.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import Transform

from cps_bench.config import DetectorConfig, PlantConfig


def model_error_bound(plant: PlantConfig, max_delay: int = 0) -> float:
    """``δ``: bound of the one-step prediction error per unit of ``m = K u - x``.

    The nominal model's one-step error is ``(Ts/τ - Ts/τ̄) m``, at most
    ``max |Ts/τ - Ts/τ̄|`` over ``τ ∈ [τ̄ - σ_τ, τ̄ + σ_τ]``; a packet delayed by ``d``
    steps hides ``d`` steps of motion, each at most ``Ts/(τ̄ - σ_τ) |m|``.

    Example:
        >>> round(model_error_bound(PlantConfig(), max_delay=0), 4)
        0.0167
    """
    Ts, tm, ts = plant.Ts, plant.tau_mean, plant.tau_std
    mismatch = max(abs(Ts / (tm - ts) - Ts / tm), abs(Ts / (tm + ts) - Ts / tm))
    return mismatch + max_delay * Ts / (tm - ts)


def stat_step(
    kind: str,
    z: torch.Tensor,
    state: dict[str, torch.Tensor],
    *,
    drift: float,
    threshold: float | torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Advance the statistic by one residual ``z``; return ``(S_k, exceeded)``.

    ``state`` holds ``g_pos, g_neg`` (cusum) or ``buf`` ([window, ...]) and ``pos`` (chi2)
    and is updated in place (its tensors are replaced). Shared by the transform and by
    the offline threshold sweeps (:mod:`cps_bench.detection`), where ``z`` and
    ``threshold`` carry an extra leading axis of thresholds.
    """
    if kind == "cusum":
        g_pos = (state["g_pos"] + z - drift).clamp(min=0.0)
        g_neg = (state["g_neg"] - z - drift).clamp(min=0.0)
        s = torch.maximum(g_pos, g_neg)
        over = s > threshold
        state["g_pos"] = torch.where(over, 0.0, g_pos)
        state["g_neg"] = torch.where(over, 0.0, g_neg)
        return s, over
    buf = state["buf"].clone()
    pos = int(state["pos"])
    buf[pos] = z * z
    state["buf"], state["pos"] = buf, torch.tensor((pos + 1) % buf.shape[0])
    s = buf.sum(0)
    return s, s > threshold


class Detector(Transform):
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
                "calibrate them first (cps_bench.detection.calibrate)"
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
        self.replace = cfg.response == "model"
        z = torch.zeros(B, dtype=dtype)
        for name in ("x_hat", "y_prev", "u_prev", "g_pos", "g_neg"):
            self.register_buffer(name, z.clone())
        self.register_buffer("buf", torch.zeros(cfg.window, B, dtype=dtype))
        self.register_buffer("pos", torch.zeros((), dtype=torch.int64))
        self.register_buffer("count", torch.zeros(B, dtype=torch.int64))
        self.register_buffer("stat", z.clone())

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
        return observation_spec

    # -- the two paths -----------------------------------------------------------------------
    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        u = tensordict.get("action").reshape(self.num_envs)
        self.u_prev = u.clamp(self.u_min, self.u_max).to(self.dtype)  # the command sent
        return tensordict

    def _state(self) -> dict[str, torch.Tensor]:
        if self.kind == "cusum":
            return {"g_pos": self.g_pos, "g_neg": self.g_neg}
        return {"buf": self.buf, "pos": self.pos}

    def _set_state(self, st: dict[str, torch.Tensor]) -> None:
        for k, v in st.items():
            setattr(self, k, v)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        y = next_tensordict.get("y_meas")
        u = self.u_prev
        pred = self.a * self.x_hat + self.b * u
        fresh = y != self.y_prev
        res = torch.where(fresh, y - pred, 0.0)
        scale = (self.sigma**2 + (self.delta * (self.K * u - self.x_hat)).square()).sqrt()
        z = res / scale
        st = self._state()
        s, over = stat_step(self.kind, z, st, drift=self.cfg.drift, threshold=self.threshold)
        self._set_state(st)
        self.count = torch.where(over, self.cfg.hold, (self.count - 1).clamp(min=0))
        alarm = self.count > 0
        trusted = ~alarm & fresh
        self.x_hat = torch.where(trusted, y, pred)
        self.y_prev, self.stat = y, s
        return self._write(next_tensordict, y, res, z, s, alarm)

    def _write(self, td, y, res, z, s, alarm) -> TensorDictBase:
        td.set(("detector", "y_raw"), y)
        td.set(("detector", "y_hat"), self.x_hat)
        td.set(("detector", "residual"), res)
        td.set(("detector", "z"), z)
        td.set(("detector", "stat"), s)
        td.set(("detector", "alarm"), alarm)
        if self.replace:
            td.set("y_meas", torch.where(alarm, self.x_hat, y))
        return td

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        mask = tensordict.get("_reset", None) if tensordict is not None else None
        m = (
            torch.ones(self.num_envs, dtype=torch.bool)
            if mask is None
            else mask.reshape(self.num_envs)
        )
        y = tensordict_reset.get("y_meas")
        self.x_hat = torch.where(m, y, self.x_hat)
        self.y_prev = torch.where(m, y, self.y_prev)
        for name in ("u_prev", "g_pos", "g_neg", "stat"):
            setattr(self, name, torch.where(m, 0.0, getattr(self, name)))
        self.buf = torch.where(m, 0.0, self.buf)
        self.count = torch.where(m, 0, self.count)
        zero = torch.zeros_like(y)
        return self._write(tensordict_reset, y, zero, zero, self.stat, self.count > 0)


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
