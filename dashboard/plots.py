"""The live plots (viser's uPlot charts), in the layout of the paper's Fig. 8/9.

Position and reference; the error; the compensation action w beside the nominal u (and
the total input); kc_hat against the true kc; and the loops' latency p99 from
``bench/stats``. One thread calls :meth:`Plots.update` at the refresh rate; each chart
gets at most ``max_points`` points of the sliding window, whatever the loop's rate.

The x axis is time relative to the newest sample (0 = now), over exactly the window:
viser's chart keeps the user's zoom by re-applying the x bounds *relative to the data's
extent* after each update, and on a browser that draws slowly that bookkeeping drifts
when the extent slides (the newest data ended up off the right edge). A fixed extent
[-window, 0] cannot drift; while less than a window of data exists, the oldest sample
is repeated at -window.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import viser
import viser.uplot as uplot

from dashboard.state import BenchModel, StatsPoint, Trace

__all__ = ["Plots", "LATENCY_ROLES"]

LATENCY_ROLES = ("emulator", "controller")
_BLUE, _ORANGE, _GREEN, _RED, _GREY, _PURPLE = (
    "#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#7f7f7f", "#9467bd",
)
_PLOT_HEIGHT = 170


def _series(label: str, stroke: str, *, width: float = 1.5, dash: tuple[float, ...] | None = None) -> uplot.Series:
    series: uplot.Series = {"label": label, "stroke": stroke, "width": width}
    if dash is not None:
        series["dash"] = dash
    return series


_X: uplot.Series = {"label": "t - now [s]"}
LATENCY_SPAN_S = 120.0
_NO_TIME: dict[str, uplot.Scale] = {"x": {"time": False}}


def _pinned(x: np.ndarray, span: float, *series: np.ndarray) -> tuple[np.ndarray, ...]:
    """``(x, *series)`` reaching back to ``-span``: the first sample repeated there if needed."""
    if x[0] <= -span:
        return (x, *series)
    return (np.concatenate(([-span], x)), *(np.concatenate((s[:1], s)) for s in series))


def _hold(points: Sequence[StatsPoint], x: np.ndarray, field: str) -> np.ndarray:
    """``field`` of the newest report at or before each ``x`` (the first one before it)."""
    if not points:
        return np.zeros_like(x)
    times = np.array([p.received for p in points])
    values = np.array([float(getattr(p.stats, field)) for p in points])
    index = np.clip(np.searchsorted(times, x, side="right") - 1, 0, len(points) - 1)
    return values[index]


class Plots:
    """The charts, added to the current GUI container of ``server``."""

    def __init__(self, server: viser.ViserServer, *, input_unit: str, max_points: int = 400) -> None:
        self.max_points = max_points
        gui = server.gui
        # A chart created with no points never draws the data it is given later (viser
        # 1.1 / uPlot): start each with two placeholder points, replaced by the first frame.
        empty = np.array([0.0, 1.0])
        common = {"scales": _NO_TIME, "height": _PLOT_HEIGHT, "legend": {"show": True}}
        self.position = gui.add_uplot(
            (empty, empty, empty),
            (_X, _series("reference [rad]", _GREY, dash=(6.0, 4.0)), _series("position [rad]", _BLUE)),
            title="Position and reference", **common,
        )
        self.error = gui.add_uplot(
            (empty, empty), (_X, _series("error e [rad]", _RED)), title="Error", **common,
        )
        self.action = gui.add_uplot(
            (empty, empty, empty, empty),
            (
                _X,
                _series(f"nominal u [{input_unit}]", _BLUE),
                _series(f"compensation w [{input_unit}]", _ORANGE, width=2.0),
                _series("total u_c", _GREY, width=1.0, dash=(3.0, 3.0)),
            ),
            title="Compensation action", **common,
        )
        self.kc = gui.add_uplot(
            (empty, empty, empty),
            (_X, _series("kc (true)", _GREY, width=2.0, dash=(6.0, 4.0)), _series("kc_hat", _GREEN, width=2.0)),
            title="Friction estimate", **common,
        )
        self.latency = gui.add_uplot(
            (empty, empty, empty),
            (
                _X,
                _series("emulator p99 [µs]", _PURPLE),
                _series("controller p99 [µs]", _ORANGE),
            ),
            title="Loop latency (bench/stats)", **common,
        )
        self._last_t: float | None = None
        self._last_stats: tuple[float, ...] = ()
        self.frames = 0
        """Chart updates sent (the refresh-rate readout counts these)."""

    def update(self, trace: Trace, model: BenchModel, *, window_s: float) -> None:
        """Send the window ``trace`` (and the stats history) if anything changed; an empty
        trace leaves the charts as they are."""
        newest = float(trace.t[-1]) if len(trace) else None
        if newest is not None and newest != self._last_t:  # (an empty update would blank a chart)
            self._last_t = newest
            view = trace.decimated(self.max_points)
            x = view.t - newest
            self.position.data = _pinned(x, window_s, view.reference, view.position)
            self.error.data = _pinned(x, window_s, view.error)
            self.action.data = _pinned(x, window_s, view.u_nominal, view.compensation, view.u)
            self.kc.data = _pinned(x, window_s, view.kc, view.kc_hat)
            self.frames += 1
        self._update_latency(model)

    def _update_latency(self, model: BenchModel) -> None:
        histories = {role: model.stats_history(role) for role in LATENCY_ROLES}
        stamp = tuple(h[-1].received for h in histories.values() if h)
        if stamp == self._last_stats:
            return
        self._last_stats = stamp
        times = np.unique(np.concatenate([[p.received for p in h] for h in histories.values()] or [[]]))
        if times.size == 0:
            return
        now = float(times[-1])
        times = times[times >= now - LATENCY_SPAN_S]
        self.latency.data = _pinned(
            times - now, LATENCY_SPAN_S,
            *(_hold(histories[role], times, "latency_p99_us") for role in LATENCY_ROLES),
        )
