"""Comparing nested results (state dicts, checkpoints) path by path."""

from __future__ import annotations

import torch


def tree_diff(a, b, path: str = "", *, ordered: bool = False) -> list[str]:
    """The paths where two nested structures (dicts, lists, tuples, tensors, plain values)
    differ; tensors are equal with the same dtype and ``torch.equal``. ``ordered``: a dict's
    keys must also come in the same order."""
    if isinstance(a, torch.Tensor):
        same = isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b)
        return [] if same else [path]
    if isinstance(a, dict):
        if not isinstance(b, dict) or set(a) != set(b):
            return [f"{path}: keys {sorted(map(str, set(a) ^ set(b or {})))}"]
        if ordered and list(a) != list(b):
            return [f"{path}: key order"]
        return [d for k in a for d in tree_diff(a[k], b[k], f"{path}/{k}", ordered=ordered)]
    if isinstance(a, (list, tuple)):
        if not isinstance(b, (list, tuple)) or len(a) != len(b):
            return [f"{path}: length"]
        return [
            d
            for i, (x, y) in enumerate(zip(a, b))
            for d in tree_diff(x, y, f"{path}[{i}]", ordered=ordered)
        ]
    return [] if a == b else [f"{path}: {a!r} != {b!r}"]
