"""The eager floor of the environment's step: torch calls per step times the cheapest call.

Counts the torch calls of one ``step_and_maybe_reset`` of ``bench_env.py``'s environment
(RL-PID, lossy channel, the training attack mix, ``lya``; shortcuts on) with a
``TorchFunctionMode``, grouped by the component function that makes them, and times the
cheapest calls there are on float32 tensors of the batch size, against numpy's ``x * y`` on
float64, interleaved, CPU time, medians: ``x * y``, ``x + y``, ``-x`` and a view
(``unsqueeze``). The computing calls times the cheapest of the three, plus the view calls
(``VIEWS``) times the view's cost (metadata reads, ``METADATA``, at no cost), is a lower
bound on the eager step's torch calls, whatever they compute; it is set beside the
numpy kernel's whole step (``experiments/numpy_env.py``) and the environment target
(at most 2× the kernel's time at 16 episodes).

    python experiments/op_floor.py --out experiments/results/op_floor.json
"""

from __future__ import annotations

import collections
import json
import sys
import traceback
from pathlib import Path

import numpy as np
import torch
from torch.overrides import TorchFunctionMode

from cps_bench.assembly import make_env
from cps_bench.config import load

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from experiments.bench_common import interleaved_cpu_ms, size_parser  # noqa: E402
from experiments.bench_env import kernel_stepper, stepper  # noqa: E402
from experiments.numpy_env import PAPER_TASK, CPSKernel  # noqa: E402

OVERRIDES = ["controller=pid", "reward=lya", "channel=lossy", *PAPER_TASK]


# calls that read metadata or a Python value (counted at no cost) and calls that return a
# view (counted at a view's cost); the rest compute
METADATA = frozenset(["__get__", "__bool__", "dim", "size", "item"])
VIEWS = frozenset(
    ["__getitem__", "unsqueeze", "reshape", "view", "select", "narrow", "unbind", "detach"]
    + ["t", "permute", "expand", "expand_as", "squeeze"]
)


class _Count(TorchFunctionMode):
    """Counts torch calls by the innermost cps_bench, TorchRL or tensordict function, and
    the view calls among them (:data:`VIEWS`)."""

    def __init__(self):
        super().__init__()
        self.calls: collections.Counter = collections.Counter()
        self.views = self.metadata = 0

    def __torch_function__(self, func, types, args=(), kwargs=None):
        name = getattr(func, "__name__", "")
        self.views += name in VIEWS
        self.metadata += name in METADATA
        frames = traceback.extract_stack(limit=8)[:-1]
        where = next(
            (
                f"{Path(f.filename).parent.name}/{Path(f.filename).name}:{f.name}"
                for f in reversed(frames)
                if any(p in f.filename for p in ("cps_bench", "torchrl", "tensordict"))
            ),
            "other",
        )
        self.calls[where] += 1
        return func(*args, **(kwargs or {}))


def count_calls(cfg, num_envs: int, steps: int = 100) -> tuple[float, dict]:
    torch.manual_seed(0)
    env = make_env(cfg, num_envs, attacks=cfg.train.attacks)
    actions = [env.action_spec.rand() for _ in range(8)]
    f = stepper(env, actions)
    for _ in range(2 * cfg.episode.steps):  # past a reset: the steady step
        f()
    mode = _Count()
    with mode:
        for _ in range(steps):
            f()
    total = sum(mode.calls.values()) / steps
    kinds = {"views": mode.views / steps, "metadata": mode.metadata / steps}
    return total, kinds, {k: v / steps for k, v in mode.calls.most_common()}


def floor_row(cfg, num_envs: int, calls: float, kinds: dict, min_time: float, rounds: int):
    x, y = torch.rand(num_envs), torch.rand(num_envs)
    xn, yn = x.double().numpy(), y.double().numpy()
    kern = CPSKernel(cfg, num_envs, list(cfg.train.attacks))
    kern.reset()
    torch.manual_seed(0)
    probe = make_env(cfg, num_envs, attacks=cfg.train.attacks)
    actions = [probe.action_spec.rand().numpy().astype(np.float64) for _ in range(8)]

    def batch(fn):  # 100 calls a sample, so the loop's own cost stays small
        def run():
            for _ in range(100):
                fn()

        return run

    fns = {
        "torch_mul": batch(lambda: x * y),
        "torch_add": batch(lambda: x + y),
        "torch_neg": batch(lambda: x.neg()),
        "torch_unsqueeze": batch(lambda: x.unsqueeze(0)),
        "numpy_mul": batch(lambda: xn * yn),
        "numpy_kernel_step": kernel_stepper(kern, actions),
    }
    ms, _ = interleaved_cpu_ms(fns, min_time=min_time, rounds=rounds, calibrate="torch_mul")
    us = {k: v * 10 for k, v in ms.items()}  # ms per 100 calls -> µs per call
    row = {
        "num_envs": num_envs,
        "torch_calls_per_step": calls,
        "view_calls_per_step": kinds["views"],
        "metadata_calls_per_step": kinds["metadata"],
        **{f"{k}_us": us[k] for k in fns if k != "numpy_kernel_step"},
        "numpy_kernel_step_ms": ms["numpy_kernel_step"],
    }
    # each computing call costs at least the cheapest of mul, add, neg; each view a view
    compute_floor = min(us["torch_mul"], us["torch_add"], us["torch_neg"])
    views, compute = kinds["views"], calls - kinds["views"] - kinds["metadata"]
    row["compute_calls_per_step"] = compute
    row["eager_floor_ms"] = (compute * compute_floor + views * us["torch_unsqueeze"]) / 1e3
    row["floor_over_kernel_time"] = row["eager_floor_ms"] / row["numpy_kernel_step_ms"]
    return row


def main() -> None:
    ap = size_parser(__doc__, min_time=2.0, rounds=7)
    args = ap.parse_args()
    torch.set_num_threads(1)
    cfg = load(OVERRIDES)
    rows = []
    for size in (int(s) for s in args.sizes.split(",")):
        calls, kinds, by_function = count_calls(cfg, size)
        row = floor_row(cfg, size, calls, kinds, args.min_time, args.rounds)
        row["calls_by_function"] = by_function
        rows.append(row)
        print(
            f"{size:>5} envs: {calls:.0f} torch calls a step ({row['compute_calls_per_step']:.0f} "
            f"compute, {kinds['views']:.0f} views, {kinds['metadata']:.0f} metadata); x*y "
            f"{row['torch_mul_us']:.2f} µs, x+y {row['torch_add_us']:.2f}, -x "
            f"{row['torch_neg_us']:.2f}, a view {row['torch_unsqueeze_us']:.2f} (numpy x*y "
            f"{row['numpy_mul_us']:.2f}); eager floor {row['eager_floor_ms']:.3f} ms "
            f"= {row['floor_over_kernel_time']:.2f}x the numpy kernel's step "
            f"({row['numpy_kernel_step_ms']:.3f} ms)",
            flush=True,
        )
    top = list(rows[0]["calls_by_function"].items())[:8]
    print("calls a step by function (first size): " + ", ".join(f"{k} {v:.0f}" for k, v in top))
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        out = {"task": OVERRIDES, "torch": torch.__version__, "threads": 1, "rows": rows}
        args.out.write_text(json.dumps(out, indent=2) + "\n")
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
