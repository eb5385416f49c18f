"""The paper study's grid: seeds 0-4, 16 evaluation episodes, the SIMC PID among the baselines."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

from omegaconf import OmegaConf

from cps_bench.config import load
from hydra_plugins.cps_bench_sweeper.grids import expand_grids

PAPER = Path(__file__).resolve().parents[1] / "conf" / "experiment" / "paper.yaml"


def _jobs() -> list[dict[str, str]]:
    # the grids name their choices through the registry (the cps_bench.choices resolver)
    grids = OmegaConf.to_container(OmegaConf.load(PAPER).hydra.sweeper.grids, resolve=True)
    return [dict(o.split("=", 1) for o in job) for job in expand_grids([], grids)]


def test_paper_grid_seeds_and_baselines():
    jobs = _jobs()
    assert len(jobs) == 2 * 2 * 4 * 5 + 4 * 5 + 5  # 80 trained, 20 + 5 baselines
    assert Counter(j["seed"] for j in jobs) == {str(s): 21 for s in range(5)}
    simc = [j for j in jobs if j.get("controller.tuning") == "simc"]
    assert len(simc) == 5 and all(j["controller"] == "pid" and j["algo"] == "none" for j in simc)


def test_paper_job_composes_with_16_episodes():
    job = next(j for j in _jobs() if j.get("controller.tuning") == "simc")
    cfg = load(["experiment=paper", *(f"{k}={v}" for k, v in job.items())])
    assert cfg.controller.tuning == "simc" and cfg.eval.episodes == 16
    assert load(["experiment=paper"]).eval.episodes >= 16
