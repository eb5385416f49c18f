"""``hydra/launcher=slurm`` against a real one-node SLURM cluster (started by the fixture)."""

from __future__ import annotations

import pytest

from tests.runner.test_sweep import runs_by_status, sweep
from tests.slurm_cluster import missing, start_cluster

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    reason = missing()
    if reason is not None:
        pytest.skip(reason)
    c = start_cluster(tmp_path_factory.mktemp("slurm"))
    yield c
    c.stop()


def test_two_jobs_through_slurm(cluster, tmp_path):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    proc = sweep(
        "controller=pid,mpc",
        "algo=none",
        "eval.episodes=1",
        "hydra/launcher=slurm",
        f"tracking.uri={uri}",
        f"hydra.sweep.dir={tmp_path}/sweep",
        cwd=tmp_path,
        env_extra=cluster.env,
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:] + cluster.logs()
    assert "2/2 jobs finished" in proc.stdout
    _, parents, children = runs_by_status(uri)
    assert [p.info.status for p in parents] == ["FINISHED"]
    assert sorted(r.info.status for r in children) == ["FINISHED", "FINISHED"]
    assert all(r.data.tags["mlflow.parentRunId"] == parents[0].info.run_id for r in children)
    # the jobs ran as SLURM jobs: submitit's per-job logs carry their SLURM job ids
    logs = sorted(p.name for p in (tmp_path / "sweep" / ".submitit").glob("*/*_log.out"))
    assert len(logs) == 2, logs
