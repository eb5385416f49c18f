"""What TorchRL's own ``env.compile()`` does to the environment's step: graphs, equality, time.

TorchRL 0.15 compiles ``step_and_maybe_reset`` with ``torch.compile`` on request
(``env.compile(warmup=4)``, or ``compile={"warmup": 4}`` at construction). ``CPSEnv``
refuses that; this script measures why, by calling TorchRL's method past the refusal
(``TransformedEnv.compile(env, ...)``) on ``bench_env.py``'s environment (RL-PID, lossy
channel, the training attack mix, ``lya``), with the shortcuts on and off:

* the compile: wall time of the first steps, the number of graphs and of graph breaks
  (``torch._dynamo``'s counters) and their reasons;
* equality: stepped beside an eager env of the same seed with the same actions over two
  episodes, the first step at which an entry differs and which entries;
* time: CPU ms per step of the compiled and the eager env, interleaved blocks, medians;
* the cause of the difference, reduced to two cases of lost state under ``torch.compile``
  (what the running normaliser does): a Python float attribute incremented every call and
  used in the tensor arithmetic (its count, ``_n``; after the recompile that makes it
  dynamic the increments are lost and the output differs), and an in-place ``add_`` on a
  registered 0-dim float64 buffer (its ``count`` buffer; lost from the first call), the
  latter against a float32 and a 1-element float64 buffer.

    python experiments/bench_env_compile.py --out experiments/results/bench_env_compile.json
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import torch
import torch._dynamo
from torch import nn
from torchrl.envs import TransformedEnv

from cps_bench.assembly import make_env
from cps_bench.config import load

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from experiments.bench_common import interleaved_cpu_ms, size_parser  # noqa: E402
from experiments.bench_env import stepper  # noqa: E402
from experiments.numpy_env import PAPER_TASK  # noqa: E402

OVERRIDES = ["controller=pid", "reward=lya", "channel=lossy", *PAPER_TASK]


def first_difference(env, ref, actions, steps: int) -> dict:
    """Step both with the same actions; the first step whose output differs, and where."""
    ta, tb = env.reset(), ref.reset()
    for i in range(steps):
        ta.set("action", actions[i & 7])
        tb.set("action", actions[i & 7])
        (oa, ta), (ob, tb) = env.step_and_maybe_reset(ta), ref.step_and_maybe_reset(tb)
        keys = list(oa.keys(True, True))
        if keys != list(ob.keys(True, True)):
            return {"first_differing_step": i, "entries": ["<keys>"]}
        bad = [k for k in keys if not torch.equal(oa.get(k), ob.get(k))]
        if bad:
            return {"first_differing_step": i, "entries": [str(k) for k in bad]}
    return {"first_differing_step": None, "entries": []}


def one_case(cfg, num_envs: int, shortcuts: bool, min_time: float, rounds: int) -> dict:
    torch._dynamo.reset()
    torch._dynamo.utils.counters.clear()
    torch.manual_seed(0)
    envs = [make_env(cfg, num_envs, attacks=cfg.train.attacks) for _ in range(4)]
    for e in envs:
        e.shortcuts = shortcuts
    actions = [envs[0].action_spec.rand() for _ in range(8)]
    compiled, ref, timed_compiled, timed_eager = envs
    t0 = time.perf_counter()
    TransformedEnv.compile(compiled, warmup=4)  # past CPSEnv's refusal
    row = {"num_envs": num_envs, "shortcuts": shortcuts}
    row.update(first_difference(compiled, ref, actions, 2 * cfg.episode.steps + 7))
    row["check_s"] = time.perf_counter() - t0  # includes compiling
    c = torch._dynamo.utils.counters
    row["unique_graphs"] = int(c["stats"]["unique_graphs"])
    row["graph_breaks"] = int(sum(c["graph_break"].values()))
    row["graph_break_reasons"] = sorted({r.splitlines()[0][:120] for r in c["graph_break"]})
    TransformedEnv.compile(timed_compiled, warmup=4)
    fns = {"compiled": stepper(timed_compiled, actions), "eager": stepper(timed_eager, actions)}
    ms, row["steps_per_block"] = interleaved_cpu_ms(
        fns, min_time=min_time, rounds=rounds, calibrate="eager"
    )
    for name, t in ms.items():
        row[f"{name}_cpu_ms_per_step"] = t
    row["compiled_over_eager_time"] = row["compiled_cpu_ms_per_step"] / row["eager_cpu_ms_per_step"]
    return row


class _Counter(nn.Module):
    def __init__(self, shape, dtype):
        super().__init__()
        self.register_buffer("count", torch.zeros(shape, dtype=dtype))

    def forward(self, x):
        self.count.add_(x.shape[-1])
        return x * 2


def buffer_update_cases() -> list[dict]:
    """``count.add_(16)`` four times, eager against compiled, for three buffer kinds."""
    out = []
    for shape, dtype in (((), torch.float64), ((), torch.float32), ((1,), torch.float64)):
        torch._dynamo.reset()
        eager, comp = _Counter(shape, dtype), _Counter(shape, dtype)
        f = torch.compile(comp)
        for _ in range(4):
            x = torch.randn(4, 16)
            eager(x), f(x)
        out.append(
            {
                "buffer": f"{list(shape)} {str(dtype).removeprefix('torch.')}",
                "eager": float(eager.count.reshape(-1)[0]),
                "compiled": float(comp.count.reshape(-1)[0]),
            }
        )
    return out


class _FloatCount(nn.Module):
    def __init__(self):
        super().__init__()
        self.n = 0.0

    def forward(self, x):
        self.n += x.shape[-1]
        return x / self.n


def float_attribute_case(calls: int = 6) -> dict:
    """``n += 16`` then ``x / n`` per call, eager against compiled: ``n`` after each call and
    the first call whose output differs."""
    torch._dynamo.reset()
    eager, comp = _FloatCount(), _FloatCount()
    f = torch.compile(comp)
    first, ns = None, []
    for i in range(calls):
        x = torch.randn(4, 16)
        if not torch.equal(f(x), eager(x)) and first is None:
            first = i
        ns.append([eager.n, comp.n])
    return {"n_eager_compiled_per_call": ns, "first_differing_call": first}


def main() -> None:
    ap = size_parser(__doc__, min_time=2.0, rounds=5)
    args = ap.parse_args()
    torch.set_num_threads(1)
    cfg = load(OVERRIDES)
    rows = []
    for size in (int(s) for s in args.sizes.split(",")):
        for shortcuts in (True, False):
            r = one_case(cfg, size, shortcuts, args.min_time, args.rounds)
            rows.append(r)
            print(
                f"{size:>5} envs, shortcuts {'on ' if shortcuts else 'off'}: "
                f"{r['unique_graphs']} graphs, {r['graph_breaks']} breaks, compile+check "
                f"{r['check_s']:.1f} s; first differing step {r['first_differing_step']} "
                f"{r['entries']}; CPU ms a step compiled {r['compiled_cpu_ms_per_step']:.3f}, "
                f"eager {r['eager_cpu_ms_per_step']:.3f} "
                f"({r['compiled_over_eager_time']:.2f}x the time)",
                flush=True,
            )
    floats = float_attribute_case()
    print(f"n += 16 per call, eager/compiled: {floats['n_eager_compiled_per_call']}; first "
          f"differing output at call {floats['first_differing_call']}")  # fmt: skip
    buffers = buffer_update_cases()
    for b in buffers:
        print(f"count.add_(16) x4 on a {b['buffer']} buffer: eager {b['eager']}, "
              f"compiled {b['compiled']}")  # fmt: skip
    out = {
        "task": OVERRIDES,
        "torch": torch.__version__,
        "threads": 1,
        "rows": rows,
        "float_attribute": floats,
        "buffer_update": buffers,
    }
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(out, indent=2) + "\n")
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
