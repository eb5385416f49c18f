"""Force failed MPC solves: corrupt the candidate of one solver path by monkeypatching.

Every path of :class:`~cps_bench.controllers.mpc_qp.MPCQP` computes a candidate solution
and then verifies it (KKT); corrupting the candidate is how a test makes a path fail:

* ``"fast"``: :meth:`MPCQP._fast_candidate` (1-d array),
* ``"batch"``: the ``u`` [B, Nu] tensor of :meth:`MPCQP._batch_core`,
* ``"clarabel"``: :meth:`MPCQP._polish` of Clarabel's solution (1-d array).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import pytest

from cps_bench.controllers.mpc_qp import MPCQP

METHODS = {"fast": "_fast_candidate", "batch": "_batch_core", "clarabel": "_polish"}


def corrupt(mp: pytest.MonkeyPatch, qp: MPCQP, stage: str, fn: Callable[[Any], Any]) -> None:
    """Replace ``stage``'s candidate ``u`` by ``fn(u)`` on ``qp`` until ``mp`` is undone."""
    original = getattr(qp, METHODS[stage])

    if stage == "batch":

        def patched(*args: Any) -> Any:
            u, *rest = original(*args)
            return (fn(u), *rest)

    else:

        def patched(*args: Any) -> Any:
            u = original(*args)
            return None if u is None else fn(u)

    mp.setattr(qp, METHODS[stage], patched)


def corrupt_all(mp: pytest.MonkeyPatch, qp: MPCQP, fn: Callable[[Any], Any]) -> None:
    """Every path's candidate becomes ``fn(u)``."""
    for stage in METHODS:
        corrupt(mp, qp, stage, fn)
