"""The ``cps-bench`` console command: one entry point for the five command lines.

``cps-bench <command> [arguments]``:

* ``run`` — a run or a Hydra multirun sweep (also ``python -m cps_bench.run``);
* ``evaluate`` — evaluate a finished job again (:mod:`cps_bench.runner.reevaluate`);
* ``report`` — the report of a sweep directory (also ``python -m cps_bench.report``);
* ``sync`` — copy finished jobs into an MLflow store (:mod:`cps_bench.runner.sync`);
* ``ui`` — the MLflow UI on a store (:mod:`cps_bench.runner.ui`).
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence

COMMANDS: dict[str, tuple[str, str]] = {
    "run": ("cps_bench.run", "a run, or a sweep with -m (Hydra overrides: key=value)"),
    "evaluate": (
        "cps_bench.runner.reevaluate",
        "evaluate a finished job again: <job dir> [overrides]",
    ),
    "report": ("cps_bench.report.build", "the report of a sweep directory"),
    "sync": ("cps_bench.runner.sync", "copy finished job directories into an MLflow store"),
    "ui": ("cps_bench.runner.ui", "the MLflow UI on a store, at the runs of the latest sweep"),
}

USAGE = "usage: cps-bench <command> [arguments]   (cps-bench <command> --help)\n\ncommands:\n" + (
    "\n".join(f"  {name:<9} {what}" for name, (_, what) in COMMANDS.items())
)


def _entry(module: str) -> Callable[[list[str]], object]:
    import importlib

    mod = importlib.import_module(module)
    if module == "cps_bench.run":

        def run(argv: list[str]) -> object:
            sys.argv = ["cps-bench run", *argv]
            return mod.cli()

        return run
    if module == "cps_bench.runner.reevaluate":
        return mod.cli
    return mod.main


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help"):
        print(USAGE)
        return 0 if args else 2
    name, rest = args[0], args[1:]
    if name not in COMMANDS:
        print(f"error: unknown command {name!r}; one of {', '.join(COMMANDS)}", file=sys.stderr)
        return 2
    result = _entry(COMMANDS[name][0])(rest)
    return int(result) if isinstance(result, int) else 0


if __name__ == "__main__":
    sys.exit(main())
