"""Reference computations on a fitted :class:`~cps_bench.controllers.koopman.KoopmanModel`.

The package predicts with :meth:`KoopmanModel.rollout` (the MPC's free run); the tests
check it, and the fit, against the one-step prediction and the spectrum written out here.
"""

from __future__ import annotations

import numpy as np

from cps_bench.controllers.koopman import KoopmanModel


def predict_one(model: KoopmanModel, y: np.ndarray | float, u: np.ndarray | float) -> np.ndarray:
    """One-step prediction ``C (A lift(y) + B u)``, with the broadcast shape of ``y`` and ``u``."""
    z = model.lift(y)
    u = np.asarray(u, dtype=np.float64)
    z_next = z @ model.A.T + u[..., None] * model.B[:, 0]
    return z_next @ model.C[0]


def spectral_radius(model: KoopmanModel) -> float:
    """Largest ``|eigenvalue|`` of ``A``."""
    return float(np.abs(np.linalg.eigvals(model.A)).max())
