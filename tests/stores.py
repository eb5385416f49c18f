"""A fresh tracking store for a test, without paying for MLflow's migrations each time."""

from __future__ import annotations

from pathlib import Path

_TEMPLATE: list[Path] = []


def fresh_store(folder: Path, name: str = "mlflow.db") -> str:
    """The URI of a new, empty tracking store ``folder/name``, migrated: a copy of one store
    created (with MLflow's migrations, about 2 s) once per test process. For the tests whose
    subject is not the store's creation; tests/records/test_tracking.py and the file-lock test of
    tests/records/test_faults.py create theirs."""
    import shutil
    import tempfile

    if not _TEMPLATE:
        from cps_bench.records import tracking

        path = Path(tempfile.mkdtemp(prefix="cps_bench_store_")) / "mlflow.db"
        tracking.init_store(f"sqlite:///{path}")
        _TEMPLATE.append(path)
    folder.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(_TEMPLATE[0], folder / name)
    return f"sqlite:///{folder / name}"
