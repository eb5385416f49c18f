"""Test-only Hydra callbacks, put on a command line by the tests (never by the project).

``+hydra.callbacks.crash._target_=tests.hooks.CrashJob +hydra.callbacks.crash.job=1``
makes job 1 of a sweep raise after its training phase, in whichever process the
launcher runs it (the callback runs there; ``tests`` must be on ``PYTHONPATH``).
"""

from __future__ import annotations

from typing import Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig


class CrashJob(Callback):
    """Job number ``job`` raises ``RuntimeError("forced crash of job <job>")`` in evaluation."""

    def __init__(self, job: int) -> None:
        self.job = int(job)
        self._original = None

    def on_job_start(self, config: DictConfig, **kwargs: Any) -> None:
        import cps_bench.evaluation.evaluate as evaluate

        if int(config.hydra.job.num) != self.job:
            return
        self._original = evaluate.evaluate

        def crash(*args: Any, **kw: Any) -> None:
            raise RuntimeError(f"forced crash of job {self.job}")

        evaluate.evaluate = crash

    def on_job_end(self, config: DictConfig, job_return: Any, **kwargs: Any) -> None:
        import cps_bench.evaluation.evaluate as evaluate

        if self._original is not None:
            evaluate.evaluate, self._original = self._original, None


class FillDisk(Callback):
    """The job's disk fills up as it writes ``eval/trajectories.csv``: a ballast file next to
    the job's folder takes all but ``leave_kb`` of the free space first (a real full disk:
    the folder must be on a small file system, e.g. a tmpfs)."""

    def __init__(self, leave_kb: int = 16) -> None:
        self.leave = int(leave_kb) * 1024

    def on_job_start(self, config: DictConfig, **kwargs: Any) -> None:
        import shutil
        from pathlib import Path

        import cps_bench.evaluation.evaluate as evaluate

        original = evaluate.write_trajectories
        ballast = Path(str(config.hydra.runtime.output_dir)).parent / "ballast.bin"

        def fill_then_write(result, out_dir):
            free = shutil.disk_usage(out_dir).free
            with ballast.open("wb") as f:
                f.write(b"\0" * max(0, free - self.leave))
            return original(result, out_dir)

        evaluate.write_trajectories = fill_then_write
