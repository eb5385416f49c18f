"""The pinned KPIs of the baselines and of two smoke training runs hold (tests/pins/).

A refactor must not change results. The comparison is to a relative 1e-12 (absolute
1e-12 near zero): only a different float summation order in a reduction could
legitimately move the last bits. The training pins compare to a relative 1e-4 (absolute
1e-8): their float32 matmuls run different kernels on different CPUs (seen: up to 1.8e-5
relative after a smoke run on an AMD EPYC without AVX-512 against the machine the pins were
made on; every value of a changed algorithm moves by orders of magnitude more). A change of results by design regenerates the pins
(``python tests/pins/make_pins.py``) in a commit that says why.
"""

from __future__ import annotations

import json
import math

import pytest

from tests.pins.make_pins import (
    BASELINES,
    LITERAL,
    PINS,
    PINS_LITERAL,
    TRAINED,
    baseline_pins,
    train_pins,
)

# The fast suite (make test) pins one or two configurations of each kind; the others run in
# make test-slow (a refactor runs both).
FAST_BASELINES, FAST_LITERAL, FAST_TRAINED = ("pid",), (), (("pid", "ppo"),)


def _cases(values, fast):
    return [v if v in fast else pytest.param(*(v if isinstance(v, tuple) else (v,)),
                                             marks=pytest.mark.slow) for v in values]  # fmt: skip


REL = ABS = 1e-12
TRAIN_REL, TRAIN_ABS = 1e-4, 1e-8  # float32 kernels differ across CPUs (module docstring)
PINNED = json.loads(PINS.read_text())
# The paper's literal setup (experiment=paper_literal): its results stay as committed.
PINNED_LITERAL = json.loads(PINS_LITERAL.read_text())
# KPIs renamed by design since the pins were taken (none since they were re-made with the
# benchmark task of one random stream per component): ``{pinned name: current name}``.
RENAMED: dict[str, str] = {}


def _compare(got, want, path: str = "", rel: float = REL, abs_: float = ABS) -> list[str]:
    if isinstance(want, dict):
        assert isinstance(got, dict), path
        # a pin taken before a rename compares its old key with the new name
        names = {
            k: RENAMED[k] if RENAMED.get(k) in got and RENAMED[k] not in want else k for k in want
        }
        missing = sorted(k for k, n in names.items() if n not in got)
        bad = [f"{path}: pinned keys missing {missing}"] if missing else []
        for k, n in names.items():
            if n in got:
                bad += _compare(got[n], want[k], f"{path}/{n}", rel, abs_)
        return bad
    if isinstance(want, list):
        if len(got) != len(want):
            return [f"{path}: length {len(got)} != {len(want)}"]
        return [
            b
            for i, (g, w) in enumerate(zip(got, want))
            for b in _compare(g, w, f"{path}[{i}]", rel, abs_)
        ]
    if isinstance(want, float) and math.isnan(want):
        return [] if math.isnan(got) else [f"{path}: {got!r} != nan"]
    if isinstance(want, float):
        ok = math.isclose(got, want, rel_tol=rel, abs_tol=abs_)
        return [] if ok else [f"{path}: {got!r} != {want!r}"]
    return [] if got == want else [f"{path}: {got!r} != {want!r}"]


@pytest.mark.parametrize("controller", _cases(BASELINES, FAST_BASELINES))
def test_baseline_kpis_are_pinned(controller):
    bad = _compare(baseline_pins(controller), PINNED[f"baseline/{controller}"])
    assert not bad, "\n".join(bad[:20])


@pytest.mark.parametrize(("controller", "algo"), _cases(TRAINED, FAST_TRAINED))
def test_smoke_training_is_pinned(controller, algo):
    got = train_pins(controller, algo)
    bad = _compare(got, PINNED[f"train/{controller}_{algo}"], rel=TRAIN_REL, abs_=TRAIN_ABS)
    assert not bad, "\n".join(bad[:20])


@pytest.mark.parametrize("controller", _cases(BASELINES, FAST_LITERAL))
def test_paper_literal_baselines_are_pinned(controller):
    bad = _compare(baseline_pins(controller, LITERAL), PINNED_LITERAL[f"baseline/{controller}"])
    assert not bad, "\n".join(bad[:20])


@pytest.mark.slow  # the default setup's training pins run in make test
@pytest.mark.parametrize(("controller", "algo"), TRAINED)
def test_paper_literal_training_is_pinned(controller, algo):
    got = train_pins(controller, algo, LITERAL)
    want = PINNED_LITERAL[f"train/{controller}_{algo}"]
    bad = _compare(got, want, rel=TRAIN_REL, abs_=TRAIN_ABS)
    assert not bad, "\n".join(bad[:20])


def test_the_comparison_can_fail():
    want = PINNED["baseline/pid"]
    got = json.loads(json.dumps(want))
    got["all"]["mse"] *= 1 + 1e-9
    assert _compare(got, want) == [f"/all/mse: {got['all']['mse']!r} != {want['all']['mse']!r}"]


def test_the_training_comparison_can_fail():
    want = PINNED["train/pid_ppo"]
    got = json.loads(json.dumps(want))
    got["kpis"]["all"]["mse"] *= 1 + 1e-3
    bad = _compare(got, want, rel=TRAIN_REL, abs_=TRAIN_ABS)
    assert bad == [
        f"/kpis/all/mse: {got['kpis']['all']['mse']!r} != {want['kpis']['all']['mse']!r}"
    ]
