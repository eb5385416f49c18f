"""examples/walkthrough.ipynb: committed without outputs, and it runs (two baselines, one
agent trained at the smoke budget, the report's paired comparison and forest plot)."""

from __future__ import annotations

import csv
from pathlib import Path

import nbformat  # the dev extra: nbformat, nbclient, ipykernel
import pytest

NOTEBOOK = Path(__file__).resolve().parents[1] / "examples" / "walkthrough.ipynb"


def test_committed_without_outputs():
    nb = nbformat.read(NOTEBOOK, as_version=4)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code and all(c.outputs == [] and c.execution_count is None for c in code)
    assert any("parameters" in c.metadata.get("tags", []) for c in code)


@pytest.mark.slow  # three runs of the project (minutes on 2 cores): make test-slow
def test_walkthrough_runs_at_a_tiny_budget(tmp_path, monkeypatch):
    from nbclient import NotebookClient

    out = tmp_path / "walk"
    monkeypatch.setenv("CPS_BENCH_WALKTHROUGH", "tiny")
    monkeypatch.setenv("CPS_BENCH_WALKTHROUGH_DIR", str(out))
    nb = nbformat.read(NOTEBOOK, as_version=4)
    client = NotebookClient(
        nb, timeout=900, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}
    )
    client.execute()  # a failing cell (e.g. the forest numbers' check) raises here
    text = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.outputs)
    assert "configurations: 3" in text and "pid/ppo/exp" in text
    with (out / "report" / "paired.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    assert {r["config"] for r in rows} == {"pid/ppo/exp"}
    assert {(r["comparison"], r["reference"]) for r in rows} == {
        ("fixed start", "pid/none"),
        ("strongest baseline", "pid_simc/none"),
    }
    assert {r["metric"] for r in rows} == {
        "all.mse",
        "all_heldout.mse",
        "all.rei",
        *(f"{sc}.mse" for sc in ("none", "dos", "fdi", "fdi_strong")),
    }
    assert all(r["seeds"] == "0;1" for r in rows)  # two seeds, paired
    for name in ("forest.png", "report/forest.png", "report/dynamic_response.png"):
        assert (out / name).stat().st_size > 0, name
