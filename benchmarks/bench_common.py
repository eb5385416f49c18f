"""What the training benchmarks share (bench_ppo.py, bench_ddpg.py): the summary of their
repeats, env-steps/s and the ratios to ours."""

from __future__ import annotations

import statistics


def summarise(times: dict[str, list[tuple[float, float]]], frames: int) -> dict:
    """Env-steps/s per variant from the medians of wall and CPU time, and ratios to ours.

    ``times[variant]`` holds one ``(wall_s, cpu_s)`` per repeat. The CPU time
    (``time.process_time``, one torch thread) is what a run costs whatever else the machine
    runs; the wall time is what a user waits on an idle machine. ``ratio_torchrl_over_<v>``
    > 1 means ours is faster.
    """
    out: dict = {}
    for v, ts in times.items():
        out[f"{v}_steps_per_s"] = frames / statistics.median(t[0] for t in ts)
        out[f"{v}_cpu_steps_per_s"] = frames / statistics.median(t[1] for t in ts)
    if "torchrl" in times:
        for v in times:
            if v != "torchrl" and not v.startswith("torchrl_"):
                for kind in ("", "cpu_"):
                    out[f"ratio_{kind}torchrl_over_{v}"] = (
                        out[f"torchrl_{kind}steps_per_s"] / out[f"{v}_{kind}steps_per_s"]
                    )
    out["times_s"] = {v: [t[0] for t in ts] for v, ts in times.items()}
    out["cpu_s"] = {v: [t[1] for t in ts] for v, ts in times.items()}
    return out
