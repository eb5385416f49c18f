"""Figures of one run: the dynamic response per scenario (matplotlib, Agg backend).

Every job draws one figure per scenario (13 in the paper study), so the layout is fixed
margins in inches (:func:`_fixed_layout`) rather than ``tight_layout``, which draws the
figure once more to measure its text: a third of the drawing time of a figure
(measured in docs/history.md); and a process draws every response
figure of a layout on one reused :class:`ResponseFigure` (its axes and tick objects made
once): 0.31 → 0.24 s of CPU a figure, the same pixels; PNG compression level 1 instead of
6: 0.24 → 0.20 s, the files 14 % larger. The axis labels sit at fixed places (matplotlib
otherwise measures every tick label to place them) and the PNG is written as RGB from the
canvas (the figure is opaque: the alpha channel savefig writes is 255 everywhere; PNG
filtering and compression are a sixth of a figure's time, a quarter less on three channels).
What every scenario of an episode length shares (the backgrounds and the x axes) is drawn
once and copied; the rest is drawn on it artist by artist in a full draw's order
(:meth:`ResponseFigure._draw`), the pixels of a full draw.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from PIL import Image  # noqa: E402

from cps_bench.evaluation.evaluate import EvalResult, ScenarioResult  # noqa: E402
from cps_bench.records import atomic  # noqa: E402


def _shade(ax, window: tuple[int, int], Ts: float, label: str | None = None) -> None:
    ax.axvspan(window[0] * Ts, window[1] * Ts, color="tab:red", alpha=0.12, lw=0, label=label)


DPI = 110
_AXES_WIDTH_IN = 8 * (0.985 - 0.085)  # the axes' width: figure width x (right - left)


def _fixed_layout(fig, height_in: float) -> None:
    """Margins for the response figure: room for the title, tick labels and the x label."""
    fig.subplots_adjust(
        left=0.085, right=0.985, top=1 - 0.42 / height_in, bottom=0.5 / height_in, hspace=0.12
    )


class ResponseFigure:
    """The response figure of one layout (2 rows, or 3 with parameters), drawn again per scenario.

    Creating the axes and their tick objects is a third of a figure's drawing time and the
    same for every scenario (the time axis is the episode's), so the figure is made once per
    layout and process; :meth:`clear` removes the previous scenario's data, legends and
    limits before the next is drawn.
    """

    def __init__(self, n_rows: int):
        self.height = 2.2 * n_rows + 0.6
        self.fig, axes = plt.subplots(n_rows, 1, figsize=(8, self.height), sharex=True, dpi=DPI)
        self.axes = list(axes)
        _fixed_layout(self.fig, self.height)
        for ax, label in zip(self.axes, ("output", "u", "parameters"), strict=False):
            ax.set_ylabel(label)
            # 0.16 in from the figure's left edge, left of tick labels up to ~0.45 in wide
            ax.yaxis.set_label_coords(-0.52 / _AXES_WIDTH_IN, 0.5)
        ax = self.axes[-1]
        ax.set_xlabel("t [s]")
        ax_height = ax.get_position().height * self.height
        ax.xaxis.set_label_coords(0.5, -0.34 / ax_height)  # below the tick labels
        self._backgrounds: dict[tuple, object] = {}  # x limits -> the static pixels

    def _dynamic(self, ax) -> list:
        """What changes between scenarios in ``ax``, in the order ``Axes.draw`` draws it
        (by zorder, ties in child order): the data, the y axis, the spines, the legend.
        Not: the background patch, the x axis (its limits are the episode's), the titles."""
        static = {ax.patch, ax.xaxis, ax.title, ax._left_title, ax._right_title}
        return sorted((a for a in ax.get_children() if a not in static), key=lambda a: a.zorder)

    def _draw(self) -> None:
        """Draw the figure: the static part (figure and axes backgrounds, x axes, the same
        for every scenario of an episode length) from a copy made once per x limits, then
        the rest, artist by artist, in the order a full draw takes; the pixels of a full
        draw (``tests/evaluation/test_plots.py``), in three quarters of its time."""
        canvas = self.fig.canvas
        key = tuple(ax.get_xlim() for ax in self.axes)
        for ax in self.axes:
            ax.get_ylim()  # autoscaled limits in force before drawing artist by artist
        dynamic = [a for ax in self.axes for a in self._dynamic(ax)]
        title = self.fig._suptitle
        if key not in self._backgrounds:
            hidden = [a for a in [*dynamic, title] if a is not None and a.get_visible()]
            for a in hidden:
                a.set_visible(False)
            canvas.draw()
            self._backgrounds[key] = canvas.copy_from_bbox(self.fig.bbox)
            for a in hidden:
                a.set_visible(True)
        canvas.restore_region(self._backgrounds[key])
        renderer = canvas.get_renderer()
        for a in dynamic:
            a.draw(renderer)
        if title is not None:
            title.draw(renderer)

    def save(self, path: Path) -> None:
        """The figure as an RGB PNG (zlib level 1: encoding is a sixth of a figure's time at
        the default level 6, the file 14 % larger)."""
        self._draw()
        rgba = np.asarray(self.fig.canvas.buffer_rgba())
        with atomic.replacing(path) as tmp:
            Image.fromarray(np.ascontiguousarray(rgba[..., :3])).save(
                tmp, format="png", compress_level=1
            )

    def clear(self) -> None:
        for ax in self.axes:
            for artist in [*ax.lines, *ax.collections, *ax.patches]:
                artist.remove()
            if ax.get_legend() is not None:
                ax.get_legend().remove()
            ax.ignore_existing_data_limits = True
            ax.set_autoscale_on(True)
            ax.set_prop_cycle(None)  # the colours of a new figure

    def autoscale(self, bands: list[tuple[int, np.ndarray, np.ndarray]]) -> None:
        """Limits from the new lines and patches, and the bands (collections do not count)."""
        for i, ax in enumerate(self.axes):
            ax.relim()
            for j, x, y in bands:
                if j == i:
                    ax.update_datalim(np.column_stack([x, y]))
            ax.autoscale_view()


_FIGURES: dict[int, ResponseFigure] = {}


def _figure(n_rows: int) -> ResponseFigure:
    if n_rows not in _FIGURES:
        _FIGURES[n_rows] = ResponseFigure(n_rows)
    fig = _FIGURES[n_rows]
    fig.clear()
    return fig


def dynamic_response(res: ScenarioResult, result: EvalResult, title: str, path: Path) -> Path:
    """y, y_meas and r over time (episode 0, band = min/max over episodes), u, parameters."""
    a, Ts = res.arrays, result.Ts
    E, N = a["y"].shape
    t = np.arange(N) * Ts
    rf = _figure(3 if res.param_names else 2)
    axes, bands = rf.axes, []
    ax = axes[0]
    window = (int(a["k_a"][0]), int(a["k_b"][0])) if res.scenario != "none" else None
    if window:
        _shade(ax, window, Ts, f"{res.scenario} attack")
    y_lo, y_hi = a["y"].min(0), a["y"].max(0)
    ax.fill_between(t, y_lo, y_hi, color="tab:blue", alpha=0.15, lw=0,
                    label=f"y range ({E} episodes)")  # fmt: skip
    bands += [(0, t, y_lo), (0, t, y_hi)]
    ax.plot(t, a["y_meas"][0], color="tab:orange", lw=0.8, alpha=0.8, label="y_meas (ep. 0)")
    ax.plot(t, a["y"][0], color="tab:blue", lw=1.4, label="y (ep. 0)")
    ax.plot(t, a["r"][0], "k--", lw=1.0, label="r")
    if "alarm" in a and a["alarm"][0].any():  # the detector's alarm (episode 0) along the bottom
        on = a["alarm"][0] > 0
        lo = float(np.nanmin(a["y"][0]))
        ax.fill_between(t, lo - 0.15, lo - 0.05, where=on, color="tab:purple", lw=0, label="alarm")
        bands.append((0, t, np.full(N, lo - 0.15)))
    ax.legend(loc="lower right", fontsize=7, ncol=2)
    ax = axes[1]
    if window:
        _shade(ax, window, Ts)
    ax.plot(t, a["u"][0], color="tab:green", lw=1.0)
    if res.param_names:
        ax = axes[2]
        if window:
            _shade(ax, window, Ts)
        for i, name in enumerate(res.param_names):
            ax.plot(t, a["params"][0, :, i], lw=1.0, label=name)
        ax.legend(loc="upper right", fontsize=7, ncol=len(res.param_names))
    rf.autoscale(bands)
    rf.fig.suptitle(f"{title} — scenario {res.scenario}", fontsize=10)
    rf.save(path)
    return path


def plot_run(result: EvalResult, out_dir: Path, title: str) -> list[Path]:
    """One ``response_<scenario>.png`` per scenario into ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    return [
        dynamic_response(res, result, title, out_dir / f"response_{res.scenario}.png")
        for res in result.scenarios
    ]
