"""Where a compiled step's time goes on this CPU: ``torch.compile``'s call against eager, and
its C++ kernels.

``bench_fused_step.py`` finds that the fused step, compiled to one graph and one kernel, still
costs 0.2 ms a call at 16 episodes and 0.5 ms at 4,096. This script splits that time. One
torch thread, CPU time, medians of interleaved blocks (``interleaved_cpu_ms``); a kernel's
own time comes from inductor's kernel profile (``cpp.enable_kernel_profile``: the profiler
sees each generated kernel as one event).

* ``plant``: the plant part of the fused step (``x = a * x + b * clamp(u)``, the step counter
  ``k + 1`` and the last-step flag ``k >= N``) as a function of five tensors, eager and
  compiled (``torch.compile``: one graph, one kernel) and compiled ahead of time
  (``torch.export`` and AOTInductor, called through the package's loader, as
  ``bench_fused_step.aot_fused_step`` does). The compiled call is split into its kernel and
  the rest (dynamo's guards, the wrapper, the output buffers). Three variants locate the
  kernel's cost: ``no_flag`` (the same without the flag, an int64 comparison stored as
  bool), ``uint8_flag`` (the flag stored as uint8) and ``int32`` (the counter in int32).
* ``sections``: the fused step compiled with a graph break between its parts
  (``bench_fused_step.SECTIONS``: one kernel each), every part's kernel time, and the one
  kernel of the whole step compiled without breaks.

    python experiments/compile_probe.py --out experiments/results/compile_probe.json
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

import torch
import torch._inductor.config as inductor_config
from torch.profiler import ProfilerActivity, profile

from cps_bench.assembly import make_env
from cps_bench.config import load

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from experiments.bench_common import interleaved_cpu_ms, size_parser  # noqa: E402
from experiments.bench_fused_step import (  # noqa: E402
    OVERRIDES,
    SECTIONS,
    FusedRunner,
    draw,
    make_fused_step,
)

N_STEPS = 300  # the episode length the flag compares with (the benchmark task's)


def plant_full(a, b, x, u, k):
    x = a * x + b * u.clamp(0.0, 10.0)
    k = k + 1
    return x, k, k >= N_STEPS


def plant_no_flag(a, b, x, u, k):
    return a * x + b * u.clamp(0.0, 10.0), k + 1


def plant_uint8_flag(a, b, x, u, k):
    x = a * x + b * u.clamp(0.0, 10.0)
    k = k + 1
    return x, k, (k >= N_STEPS).to(torch.uint8)


PLANTS = {
    "full": (plant_full, torch.int64),
    "no_flag": (plant_no_flag, torch.int64),
    "uint8_flag": (plant_uint8_flag, torch.int64),
    "int32": (plant_full, torch.int32),
}


def aot(f, args: list, directory: str):
    """``f`` compiled ahead of time for ``args``' shapes, as a call of the package's loader
    on a list of tensors."""

    class F(torch.nn.Module):
        def forward(self, *a):
            return f(*a)

    path = str(Path(directory) / f"{f.__name__}_{args[0].numel()}_{args[-1].dtype}.pt2")
    package = torch._inductor.aoti_compile_and_package(
        torch.export.export(F(), tuple(args)), package_path=path
    )
    return torch._inductor.aoti_load_package(package).loader.run


def kernel_us(fn, *, calls: int = 300) -> list[tuple[str, float]]:
    """``[(kernel name, CPU µs a call)]`` of the generated kernels that ``fn()`` runs, in the
    order they run (``fn`` compiled with the kernel profile on)."""
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(calls):
            fn()
    events = [e for e in prof.events() if "cpp_fused" in e.name]
    first: dict[str, int] = {}
    total: dict[str, float] = {}
    for i, e in enumerate(events):
        first.setdefault(e.name, i)
        total[e.name] = total.get(e.name, 0.0) + e.cpu_time_total
    return [(name, total[name] / calls) for name in sorted(first, key=first.get)]


def probe_plant(size: int, min_time: float, rounds: int, directory: str) -> dict:
    row: dict = {}
    fns = {}
    for name, (f, kdtype) in PLANTS.items():
        g = torch.Generator().manual_seed(0)
        args = [torch.rand(size, generator=g) for _ in range(4)]
        args.append(torch.randint(0, N_STEPS, (size,), generator=g, dtype=kdtype))
        compiled = torch.compile(f, fullgraph=True, dynamic=False)
        ahead = aot(f, args, directory)
        for got, got_aot, want in zip(compiled(*args), ahead(args), f(*args)):
            assert torch.equal(got, want), f"the compiled {name} differs from eager"
            assert torch.equal(got_aot, want), f"the ahead-of-time {name} differs from eager"
        fns[f"{name}_eager"] = lambda f=f, args=args: f(*args)
        fns[f"{name}_compiled"] = lambda c=compiled, args=args: c(*args)
        fns[f"{name}_aot"] = lambda r=ahead, args=args: r(args)
    ms, _ = interleaved_cpu_ms(fns, min_time=min_time, rounds=rounds, calibrate="full_eager")
    for name in PLANTS:
        kernels = kernel_us(fns[f"{name}_compiled"])
        k_us = sum(us for _, us in kernels)
        row[name] = {
            "eager_us": ms[f"{name}_eager"] * 1e3,
            "compiled_us": ms[f"{name}_compiled"] * 1e3,
            "aot_us": ms[f"{name}_aot"] * 1e3,
            "kernel_us": k_us,
            "rest_us": ms[f"{name}_compiled"] * 1e3 - k_us,
            "kernels": len(kernels),
        }
    return row


def probe_sections(cfg, size: int) -> dict:
    torch.manual_seed(0)
    env = make_env(cfg, size, attacks=cfg.train.attacks)
    actions = [env.action_spec.rand() for _ in range(8)]
    out: dict = {}
    for name, sections in (("whole", False), ("sections", True)):
        fn = torch.compile(make_fused_step(env, sections=sections), fullgraph=not sections)
        run = FusedRunner(env, fn, actions)
        for _ in range(20):
            run()
        args = (run.fixed, run.state, *draw(run.gen, run.B, run.S), actions[0])
        out[name] = kernel_us(lambda fn=fn, args=args: fn(*args))
    parts = out["sections"]
    if len(parts) != len(SECTIONS):  # a part with no kernel, or split in two: names only
        return {"whole_kernel_us": sum(u for _, u in out["whole"]), "kernels": parts}
    return {
        "whole_kernel_us": sum(u for _, u in out["whole"]),
        "section_kernel_us": {s: us for s, (_, us) in zip(SECTIONS, parts)},
        "sum_of_sections_us": sum(us for _, us in parts),
    }


def main() -> None:
    ap = size_parser(__doc__, min_time=1.0, rounds=7)
    args = ap.parse_args()
    torch.set_num_threads(1)
    inductor_config.cpp.enable_kernel_profile = True
    cfg = load(OVERRIDES)
    t0 = time.perf_counter()
    rows = []
    directory = tempfile.TemporaryDirectory(prefix="cps_bench_probe_")
    for size in (int(s) for s in args.sizes.split(",")):
        plant = probe_plant(size, args.min_time, args.rounds, directory.name)
        row = {"num_envs": size, "plant": plant}
        for name, r in row["plant"].items():
            print(
                f"{size:>6} envs, plant {name:8s} eager {r['eager_us']:6.1f} µs, compiled "
                f"{r['compiled_us']:6.1f} µs (kernel {r['kernel_us']:5.1f}, the rest "
                f"{r['rest_us']:5.1f}), ahead of time {r['aot_us']:6.1f} µs",
                flush=True,
            )
        row["fused_step"] = probe_sections(cfg, size)
        fs = row["fused_step"]
        parts = fs.get("section_kernel_us", {})
        cells = ", ".join(f"{k} {v:.1f}" for k, v in parts.items()) or str(fs["kernels"])
        print(
            f"{size:>6} envs, fused step: one kernel {fs['whole_kernel_us']:.1f} µs; "
            f"by part (µs): {cells}",
            flush=True,
        )
        rows.append(row)
    directory.cleanup()
    out = {"torch": torch.__version__, "threads": 1, "total_s": time.perf_counter() - t0}
    out["rows"] = rows
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(out, indent=2) + "\n")
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
