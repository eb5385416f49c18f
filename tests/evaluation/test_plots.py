"""The per-run response figures: a reused figure draws the very pixels of a new one."""

from __future__ import annotations

import pytest

from cps_bench.config.schema import compose, to_object
from cps_bench.evaluation import plots
from cps_bench.evaluation.evaluate import evaluate


@pytest.fixture(scope="module")
def result():
    cfg = to_object(
        compose(
            [
                "controller=pid",
                "algo=none",
                "eval.episodes=3",
                "eval.scenarios=[none,fdi]",
                "eval.heldout=[drift_fast]",
                "eval.timing_steps=5",
            ]
        )  # fmt: skip
    )
    return evaluate(cfg, policy=None, norm_state=None)


def test_a_reused_figure_draws_what_a_new_one_draws(result, tmp_path):
    plots._FIGURES.clear()
    reused = plots.plot_run(result, tmp_path / "reused", "pid")  # none, fdi, drift_fast
    assert [p.name for p in reused] == [
        "response_none.png", "response_fdi.png", "response_drift_fast.png"
    ]  # fmt: skip
    assert len(plots._FIGURES) == 1  # one figure for the three
    for sc in reversed(result.scenarios):  # each drawn alone on a new figure
        plots._FIGURES.clear()
        path = plots.dynamic_response(sc, result, "pid", tmp_path / f"new_{sc.scenario}.png")
        assert (
            path.read_bytes() == (tmp_path / "reused" / f"response_{sc.scenario}.png").read_bytes()
        )


def test_the_rgb_png_is_the_picture_savefig_writes(result, tmp_path):
    """The static part copied and the rest drawn on it give the pixels of savefig's full
    draw; the figure is opaque: savefig's RGBA has alpha 255 everywhere."""
    import io

    import numpy as np
    from PIL import Image

    plots._FIGURES.clear()
    for sc in result.scenarios:  # the first draws the static part, the others reuse it
        path = plots.dynamic_response(sc, result, "pid", tmp_path / f"{sc.scenario}.png")
        ours = np.asarray(Image.open(path))
        buf = io.BytesIO()
        plots._FIGURES[3].fig.savefig(buf, format="png", dpi=plots.DPI)  # a full draw
        theirs = np.asarray(Image.open(buf))
        assert ours.shape[-1] == 3 and theirs.shape[-1] == 4
        assert (theirs[..., 3] == 255).all()
        np.testing.assert_array_equal(ours, theirs[..., :3])
    assert len(plots._FIGURES[3]._backgrounds) == 1  # one episode length: one static part
