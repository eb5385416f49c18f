"""Checkpoints are replaced atomically, the previous one is kept, and a corrupt latest one
falls back to it with a warning, or stops with one line naming the file."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from cps_bench.agents.common import (
    CheckpointError,
    atomic_save,
    load_checkpoint,
    previous_checkpoint,
)
from cps_bench.config.schema import load

REPO = Path(__file__).resolve().parents[2]


def _cfg(resume: bool = True):
    return load(["controller=pid", "algo=ppo", f"train.resume={str(resume).lower()}"])


def test_previous_checkpoint_is_kept(tmp_path):
    path = tmp_path / "checkpoint.pt"
    atomic_save({"algo": "ppo", "iteration": 1}, path, keep_previous=True)
    assert not previous_checkpoint(path).exists()
    atomic_save({"algo": "ppo", "iteration": 2}, path, keep_previous=True)
    assert previous_checkpoint(path).name == "checkpoint.prev.pt"
    assert torch.load(path, weights_only=True)["iteration"] == 2
    assert torch.load(previous_checkpoint(path), weights_only=True)["iteration"] == 1
    assert not path.with_name("checkpoint.pt.tmp").exists()


def test_corrupt_latest_resumes_from_the_previous_with_a_warning(tmp_path, capsys):
    path = tmp_path / "checkpoint.pt"
    atomic_save({"algo": "ppo", "iteration": 1}, path, keep_previous=True)
    atomic_save({"algo": "ppo", "iteration": 2}, path, keep_previous=True)
    path.write_bytes(path.read_bytes()[:40])  # truncated, as by a crash mid-write elsewhere
    ckpt = load_checkpoint(path, _cfg())
    assert ckpt["iteration"] == 1
    err = capsys.readouterr().err
    assert err.startswith("warning: train.resume=True is not allowed: ") and str(path) in err
    assert f"resuming from {previous_checkpoint(path)}" in err


def test_corrupt_latest_without_a_previous_names_the_file(tmp_path):
    path = tmp_path / "checkpoint.pt"
    path.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match=f"{path} cannot be read"):
        load_checkpoint(path, _cfg())
    assert load_checkpoint(path, _cfg(resume=False)) is None  # not resuming: not read at all


def test_only_the_previous_left_is_used(tmp_path):
    path = tmp_path / "checkpoint.pt"  # killed between the two renames of atomic_save
    atomic_save({"algo": "ppo", "iteration": 7}, previous_checkpoint(path))
    assert load_checkpoint(path, _cfg())["iteration"] == 7


@pytest.mark.slow  # command-line runs in subprocesses
def test_cli_corrupt_checkpoint_is_one_line_exit_2(tmp_path):
    job = tmp_path / "job"
    job.mkdir()
    (job / "checkpoint.pt").write_bytes(b"\x00" * 64)
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "cps_bench.run",
            "controller=pid",
            "algo=ppo",
            "debug=smoke",
            "train.resume=true",
            f"tracking.uri=sqlite:///{tmp_path}/mlflow.db",
            f"hydra.run.dir={job}",
        ],
        cwd=tmp_path,
        env={**os.environ, "CI": "true", "PYTHONPATH": str(REPO)},
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 2, proc.stderr[-2000:]
    errors = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1, proc.stderr[-2000:]
    assert errors == [
        f"error: train.resume=True is not allowed: {job / 'checkpoint.pt'} cannot be read "
        + errors[0].split("cannot be read ", 1)[1]
    ]
    assert "Traceback" not in proc.stderr
    from mlflow.tracking import MlflowClient

    client = MlflowClient(f"sqlite:///{tmp_path}/mlflow.db")
    runs = [r for e in client.search_experiments() for r in client.search_runs([e.experiment_id])]
    assert runs == []  # the checkpoint is read before any run is created (none left RUNNING)
    assert not (job / "job.json").exists()  # nor a RUNNING state
