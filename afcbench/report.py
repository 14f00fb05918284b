"""Paper-style figures of recordings (like Figs. 3 and 6 of Verbert, Tóth & Babuška).

Four panels share the time axis: position and reference, tracking error, compensation
action ``w`` (with ``u_nominal`` lighter), and ``kc_hat`` against the true ``kc``. Every
run of every file is overlaid in its own colour. ``afcbench report`` is the CLI front.
"""

from __future__ import annotations

import argparse
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from afcbench.errors import RecordingError
from afcbench.keys import Key
from afcbench.recording import Recording, open_recording

if TYPE_CHECKING:  # matplotlib is imported when a figure is drawn, not by every afcbench command
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = ["downsample", "figure", "make_report", "register", "run"]

logger = logging.getLogger(__name__)

MAX_POINTS = 20_000
DPI = 120
_STATE = Key.STATE.topic
_TELEMETRY = Key.TELEMETRY.topic
_DASHED: dict[str, object] = {"color": "black", "linestyle": "--", "linewidth": 1.0}
_LIGHT: dict[str, object] = {"linewidth": 0.8, "alpha": 0.35}

Signal = tuple[np.ndarray, np.ndarray]


@dataclass(frozen=True)
class _Run:
    """The signals of one run of one file that the figure needs."""

    stem: str
    label: str
    state: dict[str, np.ndarray] | None
    telemetry: dict[str, np.ndarray] | None


def downsample(x: np.ndarray, y: np.ndarray, max_points: int = MAX_POINTS) -> Signal:
    """At most about ``max_points`` samples of ``(x, y)``, keeping the minimum and maximum
    of each bucket (and the first and last sample) so that spikes stay visible."""
    n = len(x)
    if n <= max_points:
        return x, y
    buckets = max(max_points // 2 - 1, 1)
    size = n // buckets
    end = buckets * size
    low = np.where(np.isnan(y), np.inf, y)  # NaN never wins a bucket
    high = np.where(np.isnan(y), -np.inf, y)
    starts = np.arange(buckets) * size
    picks = [
        starts + low[:end].reshape(buckets, size).argmin(axis=1),
        starts + high[:end].reshape(buckets, size).argmax(axis=1),
        np.array([0, n - 1]),
    ]
    if end < n:
        picks.append(end + np.array([low[end:].argmin(), high[end:].argmax()]))
    index = np.unique(np.concatenate(picks))
    return x[index], y[index]


def _label(recording: Recording, run_name: str) -> str:
    stem = recording.path.stem
    return f"{stem} [{run_name}]" if run_name else stem


def _runs(recordings: Sequence[Recording | str | Path]) -> list[_Run]:
    runs: list[_Run] = []
    for item in recordings:
        recording = item if isinstance(item, Recording) else open_recording(item)
        for run_name in recording.runs:
            topics = recording.topics(run_name)
            state = recording.arrays(_STATE, run=run_name) if _STATE in topics else None
            telemetry = (
                recording.arrays(_TELEMETRY, run=run_name) if _TELEMETRY in topics else None
            )
            if state is None and telemetry is None:
                logger.warning(
                    "%s run %r has neither %s nor %s: left out",
                    recording.path, run_name, _STATE, _TELEMETRY,
                )
                continue
            scenario = recording.metadata.get("scenario", {}).get("name")
            title = f"{scenario} ({recording.path.name})" if scenario else recording.path.stem
            runs.append(_Run(title, _label(recording, run_name), state, telemetry))
    if not runs:
        raise RecordingError(f"no run with {_STATE} or {_TELEMETRY} in the recordings given")
    return runs


def _signal(arrays: dict[str, np.ndarray] | None, field: str, max_points: int) -> Signal | None:
    if arrays is None or field not in arrays or "t" not in arrays:
        return None
    return downsample(arrays["t"], arrays[field].astype(np.float64), max_points)


def _same(a: Signal, b: Signal) -> bool:
    return (
        len(a[0]) == len(b[0])
        and np.allclose(a[0], b[0])
        and np.allclose(a[1], b[1], equal_nan=True)
    )


def _draw_dashed(ax: Axes, curves: list[tuple[Signal, str, str]], label: str) -> None:
    """Dashed ground-truth curves (reference, true kc), each distinct one once: the first
    in black, any that differ from it in their run's colour."""
    drawn: list[Signal] = []
    for signal, color, run_label in curves:
        if any(_same(signal, other) for other in drawn):
            continue
        if drawn:
            ax.plot(*signal, **{**_DASHED, "color": color}, label=f"{label} ({run_label})")
        else:
            ax.plot(*signal, **_DASHED, label=label)
        drawn.append(signal)


def _style_legend(ax: Axes, entries: list[tuple[str, dict[str, object]]]) -> None:
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], label=label, **style) for label, style in entries]
    ax.legend(handles=handles, loc="upper right", fontsize="small")


def _fit_limits(ax: Axes, values: list[np.ndarray]) -> None:
    """Fit the y-range to all of w and the bulk of u_nominal: the nominal PD's spikes at
    reference steps are clipped rather than squashing w into a flat line."""
    if not values:
        return
    joined = np.concatenate(values)
    finite = joined[np.isfinite(joined)]
    if finite.size == 0 or finite.min() == finite.max():
        return
    low, high = finite.min(), finite.max()
    margin = 0.08 * (high - low)
    ax.set_ylim(low - margin, high + margin)


def figure(
    recordings: Sequence[Recording | str | Path],
    *,
    title: str | None = None,
    max_points: int = MAX_POINTS,
) -> Figure:
    """The four-panel figure of every run in ``recordings`` (objects or paths)."""
    runs = _runs(recordings)
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10.0, 9.0), dpi=DPI, layout="constrained")
    axes = fig.subplots(4, 1, sharex=True)
    position_ax, error_ax, compensation_ax, kc_ax = axes
    references: list[tuple[Signal, str, str]] = []
    true_kcs: list[tuple[Signal, str, str]] = []
    inputs: list[np.ndarray] = []  # what the input panel's limits must show
    for index, one in enumerate(runs):
        color = f"C{index % 10}"
        if (position := _signal(one.state, "position", max_points)) is not None:
            position_ax.plot(*position, color=color, linewidth=1.2, label=one.label)
        if (error := _signal(one.telemetry, "error", max_points)) is not None:
            error_ax.plot(*error, color=color, linewidth=1.0)
        if (nominal := _signal(one.telemetry, "u_nominal", max_points)) is not None:
            compensation_ax.plot(*nominal, color=color, **_LIGHT)
            inputs.append(np.nanpercentile(nominal[1], [1.0, 99.0]))
        if (compensation := _signal(one.telemetry, "compensation", max_points)) is not None:
            compensation_ax.plot(*compensation, color=color, linewidth=1.2)
            inputs.append(compensation[1])
        if (kc_hat := _signal(one.telemetry, "kc_hat", max_points)) is not None:
            kc_ax.plot(*kc_hat, color=color, linewidth=1.2)
        if (reference := _signal(one.telemetry, "reference", max_points)) is not None:
            references.append((reference, color, one.label))
        if (true_kc := _signal(one.state, "friction_level", max_points)) is not None:
            true_kcs.append((true_kc, color, one.label))
    _draw_dashed(position_ax, references, "reference")
    _draw_dashed(kc_ax, true_kcs, "true kc")
    _fit_limits(compensation_ax, inputs)

    for ax in axes:
        ax.grid(True, linewidth=0.4, alpha=0.5)
        if not ax.lines:
            ax.text(0.5, 0.5, "no data", transform=ax.transAxes, ha="center", color="0.5")
    error_ax.axhline(0.0, color="0.6", linewidth=0.6)
    position_ax.set_ylabel("position [rad]")
    error_ax.set_ylabel("error = ref − pos [rad]")
    compensation_ax.set_ylabel("input")
    kc_ax.set_ylabel("kc_hat, kc")
    kc_ax.set_xlabel("time [s]")
    if position_ax.get_legend_handles_labels()[0]:
        position_ax.legend(loc="best", fontsize="small", ncol=min(3, len(runs) + 1))
    solid = {"color": "0.2", "linewidth": 1.2}
    light = {"color": "0.2", **_LIGHT}
    _style_legend(compensation_ax, [("compensation w", solid), ("u_nominal", light)])
    _style_legend(kc_ax, [("kc_hat", solid), ("true kc", _DASHED)])
    fig.suptitle(title or ", ".join(dict.fromkeys(one.stem for one in runs)))
    return fig


def make_report(
    recordings: Sequence[Recording | str | Path],
    out_png: str | Path,
    *,
    title: str | None = None,
) -> Path:
    """Draw :func:`figure` of ``recordings`` and save it as PNG at ``out_png``."""
    out = Path(out_png)
    fig = figure(recordings, title=title)
    try:
        fig.savefig(out, dpi=DPI, format="png")
    except OSError as err:
        raise RecordingError(f"cannot write figure {out}: {err}") from err
    logger.info("wrote %s", out)
    return out


def register(
    subparsers: argparse._SubParsersAction[argparse.ArgumentParser],
) -> argparse.ArgumentParser:
    """Add ``afcbench report F.mcap [F2.mcap ...] --out fig.png [--title T]``."""
    parser = subparsers.add_parser(
        "report",
        help="paper-style figure: position & reference, error, compensation, kc_hat vs kc",
        description=__doc__.splitlines()[0],
    )
    parser.add_argument(
        "recordings", nargs="+", type=Path, metavar="F.mcap", help="recordings to overlay"
    )
    parser.add_argument(
        "--out", required=True, type=Path, metavar="fig.png", help="PNG file to write"
    )
    parser.add_argument("--title", default=None, help="figure title (default: the file names)")
    parser.set_defaults(func=run)
    return parser


def run(args: argparse.Namespace) -> int:
    """Run ``afcbench report``; errors raise :class:`RecordingError`."""
    make_report(args.recordings, args.out, title=args.title)
    return 0
