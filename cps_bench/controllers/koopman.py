"""Koopman (EDMD-with-control) model of the measured plant output.

The measurement ``y`` is lifted to ``z = lift(y)`` with ``y`` itself as the first feature, and
a linear model ``z_{k+1} = A z_k + B u_k``, ``y_k = C z_k`` with ``C = e_1`` is fitted by
ridge least squares (EDMDc). Numpy float64; :func:`lift` also accepts torch tensors so that a
controller can lift batched measurements in torch.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

Y_RANGE = (0.0, 4.0)  # operating range of y: centres of the RBF features


def _rbf_grid(n_rbf: int, y_min: float, y_max: float) -> tuple[np.ndarray, float]:
    span = y_max - y_min
    if n_rbf == 1:
        return np.array([0.5 * (y_min + y_max)]), 0.5 * span
    centres = np.linspace(y_min, y_max, n_rbf)
    return centres, span / (n_rbf - 1)


def lift(
    y: np.ndarray | torch.Tensor | float,
    n_features: int,
    *,
    y_range: tuple[float, float] = Y_RANGE,
) -> np.ndarray | torch.Tensor:
    """Lifted features of the measurement, ``[...]`` -> ``[..., n_features]``.

    Features, in order (``s = max(|y_min|, |y_max|)``, so each is O(1..s) on the range)::

        z_0 = y                                   (always: output map C = e_1)
        z_1 = y^2 / s                             (n_features >= 2)
        z_j = exp(-((y - c_j) / w)^2),  j >= 2    (n_features >= 3)

    with ``n_features - 2`` Gaussian RBF centres ``c_j`` evenly spaced on ``y_range`` and
    width ``w`` equal to the centre spacing (half the range for a single centre). The RBFs
    are bounded and local, so they stay well scaled and do not blow up outside the range.

    Args:
        y: measurements, any shape; numpy arrays / floats give float64 numpy, torch tensors
            give a tensor of the same dtype and device.
        n_features: lifted dimension (>= 1).
        y_range: operating range ``(y_min, y_max)`` of ``y`` for the RBF grid and scaling.

    Returns:
        ``Z`` with a trailing feature axis of size ``n_features``.
    """
    if n_features < 1:
        raise ValueError(f"n_features must be >= 1, got {n_features}")
    y_min, y_max = (float(v) for v in y_range)
    if not y_max > y_min:
        raise ValueError(f"y_range must be increasing, got {y_range}")
    is_torch = isinstance(y, torch.Tensor)
    xp = torch if is_torch else np
    if not is_torch:
        y = np.asarray(y, dtype=np.float64)
    feats = [y]
    if n_features >= 2:
        scale = max(abs(y_min), abs(y_max))
        feats.append(y * y / scale)
    if n_features >= 3:
        centres, width = _rbf_grid(n_features - 2, y_min, y_max)
        if is_torch:
            c = torch.as_tensor(centres, dtype=y.dtype, device=y.device)
        else:
            c = centres
        feats.append(xp.exp(-(((y[..., None] - c) / width) ** 2)))
        return xp.concatenate([feats[0][..., None], feats[1][..., None], feats[2]], -1)
    return xp.stack(feats, -1)


@dataclass
class KoopmanModel:
    """Lifted linear model ``z+ = A z + B u``, ``y = C z``, ``z = lift(y)``.

    Args:
        A: ``[n, n]`` lifted state matrix.
        B: ``[n, 1]`` input matrix.
        C: ``[1, n]`` output matrix (``e_1``).
        y_range: the lifting's operating range (must match the one used for fitting).
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    y_range: tuple[float, float] = field(default=Y_RANGE)

    @property
    def n_features(self) -> int:
        return int(self.A.shape[0])

    def lift(self, y: np.ndarray | float) -> np.ndarray:
        """Lift measurements with this model's features (``[...]`` -> ``[..., n]``)."""
        return lift(np.asarray(y, dtype=np.float64), self.n_features, y_range=self.y_range)

    def rollout(self, y0: np.ndarray | float, u_seq: np.ndarray) -> np.ndarray:
        """Free run of the lifted linear model (``y0`` is lifted once, never re-lifted).

        This is the prediction an MPC on the lifted model makes.

        Args:
            y0: initial measurement(s), shape ``[...]``.
            u_seq: inputs ``u_0 .. u_{T-1}``, shape ``[..., T]`` (or ``[T]``, broadcast).

        Returns:
            ``y_hat_1 .. y_hat_T``, shape ``[..., T]``.
        """
        u_seq = np.asarray(u_seq, dtype=np.float64)
        z = self.lift(y0)
        out = []
        for k in range(u_seq.shape[-1]):
            z = z @ self.A.T + u_seq[..., k, None] * self.B[:, 0]
            out.append(z @ self.C[0])
        return np.stack(out, -1)


def fit_edmdc(
    Y: np.ndarray,
    U: np.ndarray,
    Y_next: np.ndarray,
    *,
    n_features: int,
    ridge: float,
    y_range: tuple[float, float] = Y_RANGE,
) -> KoopmanModel:
    """EDMD with control: ridge least squares ``[A B] = Z_next [Z; U]^+``.

    With ``Phi = [Z; U]`` (regressors as columns, one per sample) the normal equations
    ``(Phi Phi^T / N + ridge I) W = Phi Z_next^T / N`` are solved after scaling every
    regressor row to unit RMS (the scaling is undone afterwards). The ridge is therefore
    relative: independent of the sample count and of the feature/input units; ``ridge = 0``
    is ordinary least squares. Non-finite samples are dropped.

    Args:
        Y: measurements ``y_k``, any shape (e.g. ``[episodes, T]``).
        U: inputs ``u_k``, same shape.
        Y_next: measurements ``y_{k+1}``, same shape.
        n_features: lifted dimension (see :func:`lift`).
        ridge: Tikhonov weight (>= 0) on the normalised regressors.
        y_range: operating range passed to :func:`lift`.

    Returns:
        The fitted :class:`KoopmanModel` with ``C = e_1``.
    """
    if ridge < 0:
        raise ValueError(f"ridge must be >= 0, got {ridge}")
    y = np.asarray(Y, dtype=np.float64).reshape(-1)
    u = np.asarray(U, dtype=np.float64).reshape(-1)
    y_next = np.asarray(Y_next, dtype=np.float64).reshape(-1)
    if not y.shape == u.shape == y_next.shape:
        raise ValueError(f"Y, U, Y_next sizes differ: {y.shape}, {u.shape}, {y_next.shape}")
    keep = np.isfinite(y) & np.isfinite(u) & np.isfinite(y_next)
    y, u, y_next = y[keep], u[keep], y_next[keep]
    n = int(n_features)
    if y.size < n + 1:
        raise ValueError(f"need at least {n + 1} finite samples, got {y.size}")

    z = lift(y, n, y_range=y_range)  # [N, n]
    z_next = lift(y_next, n, y_range=y_range)
    phi = np.concatenate([z, u[:, None]], axis=1)  # [N, n + 1]
    scale = np.sqrt(np.mean(phi**2, axis=0))
    scale[scale == 0] = 1.0
    phi_s = phi / scale
    gram = phi_s.T @ phi_s / y.size + ridge * np.eye(n + 1)
    rhs = phi_s.T @ z_next / y.size  # [n + 1, n]
    w = np.linalg.solve(gram, rhs) / scale[:, None]  # z_next ~ phi @ w
    A = np.ascontiguousarray(w[:n].T)
    B = np.ascontiguousarray(w[n:].T)
    C = np.zeros((1, n))
    C[0, 0] = 1.0
    return KoopmanModel(A=A, B=B, C=C, y_range=(float(y_range[0]), float(y_range[1])))


def excitation_inputs(
    n_steps: int,
    *,
    u_min: float,
    u_max: float,
    rng: np.random.Generator,
    hold_min: int = 5,
    hold_max: int = 30,
) -> np.ndarray:
    """Random multi-level held input for identification.

    Levels are uniform in ``[u_min, u_max]``; each is held for an integer number of steps
    uniform in ``[hold_min, hold_max]`` (the last hold is truncated at ``n_steps``).

    Args:
        n_steps: signal length.
        u_min: lowest level.
        u_max: highest level.
        rng: numpy random generator (the only source of randomness).
        hold_min: shortest hold (steps, >= 1).
        hold_max: longest hold (steps, >= hold_min).

    Returns:
        ``[n_steps]`` float64 array.
    """
    if n_steps < 0:
        raise ValueError(f"n_steps must be >= 0, got {n_steps}")
    if not 1 <= hold_min <= hold_max:
        raise ValueError(f"need 1 <= hold_min <= hold_max, got {hold_min}, {hold_max}")
    if u_max < u_min:
        raise ValueError(f"need u_min <= u_max, got {u_min}, {u_max}")
    out = np.empty(n_steps, dtype=np.float64)
    k = 0
    while k < n_steps:
        hold = int(rng.integers(hold_min, hold_max + 1))
        out[k : k + hold] = rng.uniform(u_min, u_max)
        k += hold
    return out
