"""The live plots (viser's uPlot charts), in the layout of the paper's Fig. 8/9.

Position and reference; the error; the compensation action w beside the nominal u (and
the total input); kc_hat against the true kc; and the loops' latency p99 from
``bench/stats``. One thread calls :meth:`Plots.update` at the refresh rate; each chart
gets at most ``max_points`` points of the sliding window, whatever the loop's rate.

The x axis is time relative to the newest sample (0 = now), over exactly the window:
viser's chart keeps the user's zoom by re-applying the x bounds *relative to the data's
extent* after each update, and on a browser that draws slowly that bookkeeping drifts
when the extent slides (the newest data ended up off the right edge). A fixed extent
[-window, 0] cannot drift, so each chart keeps one extent for its life (a new window
builds new charts), to the last bit (:func:`_pinned`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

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
    """``(x, *series)`` over exactly ``[-span, x[-1]]``: samples at or before ``-span``
    are dropped, and the newest of them (else the first sample) is repeated at ``-span``.

    The extent must be the same on every update, to the last bit: viser's chart re-applies
    its x bounds whenever the data's extent changes, and a slow browser drifts doing it
    (the curves slid off the chart, which then fitted its y axis to the one point left in
    view). A sample a rounding error older than ``-span`` was enough to move the extent.
    """
    start = int(np.searchsorted(x, -span, side="right"))  # the first sample after -span
    held = max(start - 1, 0)
    return (np.concatenate(([-span], x[start:])), *(np.concatenate((s[held : held + 1], s[start:])) for s in series))


def _hold(points: Sequence[StatsPoint], x: np.ndarray, field: str) -> np.ndarray:
    """``field`` of the newest report at or before each ``x`` (the first one before it)."""
    if not points:
        return np.zeros_like(x)
    times = np.array([p.received for p in points])
    values = np.array([float(getattr(p.stats, field)) for p in points])
    index = np.clip(np.searchsorted(times, x, side="right") - 1, 0, len(points) - 1)
    return values[index]


class Plots:
    """The charts, in the GUI container ``container`` (a tab of a panel) of ``server``.

    The x extent of each chart is fixed for its lifetime, from its placeholder data on:
    :meth:`set_window` rebuilds the charts rather than changing it (see the module doc).
    """

    def __init__(
        self,
        server: viser.ViserServer,
        *,
        container: Any,
        input_unit: str,
        window_s: float,
        max_points: int = 400,
    ) -> None:
        self.max_points = max_points
        self._server = server
        self._container = container
        self._input_unit = input_unit
        self.window_s = window_s
        self._charts: list[viser.GuiUplotHandle] = []
        self._last_t: float | None = None
        self._last_stats: tuple[float, ...] = ()
        self.frames = 0
        """Chart updates sent (the refresh-rate readout counts these)."""
        self._build()

    def _build(self) -> None:
        # A chart created with no points never draws the data it is given later (viser
        # 1.1 / uPlot), and one whose x extent changes may drift: start each with two
        # placeholder points spanning exactly the extent its data will have.
        gui = self._server.gui
        unit = self._input_unit

        def chart(title: str, span: float, *series: uplot.Series) -> viser.GuiUplotHandle:
            x = np.array([-span, 0.0])
            data = (x, *(np.zeros(2) for _ in series))
            return gui.add_uplot(data, (_X, *series), title=title, scales=_NO_TIME, height=_PLOT_HEIGHT,
                                 legend={"show": True})

        w = self.window_s
        with self._container:
            self.position = chart("Position and reference", w, _series("reference [rad]", _GREY, dash=(6.0, 4.0)),
                                  _series("position [rad]", _BLUE))
            self.error = chart("Error", w, _series("error e [rad]", _RED))
            self.action = chart("Compensation action", w, _series(f"nominal u [{unit}]", _BLUE),
                                _series(f"compensation w [{unit}]", _ORANGE, width=2.0),
                                _series("total u_c", _GREY, width=1.0, dash=(3.0, 3.0)))
            self.kc = chart("Friction estimate", w, _series("kc (true)", _GREY, width=2.0, dash=(6.0, 4.0)),
                            _series("kc_hat", _GREEN, width=2.0))
            self.latency = chart("Loop latency (bench/stats)", LATENCY_SPAN_S, _series("emulator p99 [µs]", _PURPLE),
                                 _series("controller p99 [µs]", _ORANGE))
        self._charts = [self.position, self.error, self.action, self.kc, self.latency]
        self._last_t = None
        self._last_stats = ()

    def set_window(self, window_s: float) -> None:
        """Show ``window_s`` seconds from now on (the charts are rebuilt)."""
        if window_s == self.window_s:
            return
        for handle in self._charts:
            handle.remove()
        self.window_s = window_s
        self._build()

    def update(self, trace: Trace, model: BenchModel) -> None:
        """Send the window ``trace`` (and the stats history) if anything changed; an empty
        trace leaves the charts as they are."""
        newest = float(trace.t[-1]) if len(trace) else None
        if newest is not None and newest != self._last_t:  # (an empty update would blank a chart)
            self._last_t = newest
            view = trace.decimated(self.max_points)
            x, w = view.t - newest, self.window_s
            self.position.data = _pinned(x, w, view.reference, view.position)
            self.error.data = _pinned(x, w, view.error)
            self.action.data = _pinned(x, w, view.u_nominal, view.compensation, view.u)
            self.kc.data = _pinned(x, w, view.kc, view.kc_hat)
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
