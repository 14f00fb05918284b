"""``afcbench record | recover | export | replay | compare``: sessions to MCAP and back.

See ``docs/recording.md``. Every command that reads a recording also reads one cut off
mid-write; the :class:`~afcbench.recording.TruncatedRecordingWarning` it gives is shown
as one line on stderr (:func:`one_line_warnings`).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import faulthandler
import io
import json
import logging
import math
import signal
import sys
import threading
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any, TextIO

from afcbench.errors import RecordingError

__all__ = ["one_line_warnings", "register"]

logger = logging.getLogger(__name__)


@contextlib.contextmanager
def one_line_warnings(command: str) -> Iterator[None]:
    """Show warnings raised in the block as ``afcbench COMMAND: warning: ...`` (one line)."""

    def show(
        message: Warning | str,
        category: type[Warning],
        filename: str,
        lineno: int,
        file: TextIO | None = None,
        line: str | None = None,
    ) -> None:
        text = " ".join(str(message).split())
        print(f"afcbench {command}: warning: {text}", file=file or sys.stderr)

    with warnings.catch_warnings():
        warnings.simplefilter("default")
        warnings.showwarning = show
        yield


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from err
    if not value > 0.0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"{text!r} must be a finite number > 0")
    return value


def _non_negative_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from err
    if not 0.0 <= value < float("inf"):
        raise argparse.ArgumentTypeError(f"{text!r} must be a finite number >= 0")
    return value


def _size(text: str) -> int:
    from afcbench.recording.split import parse_size

    try:
        return parse_size(text)
    except RecordingError as err:
        raise argparse.ArgumentTypeError(str(err)) from err


# -- record ----------------------------------------------------------------------------


def _dump_threads_on_sigusr1() -> bool:
    """``kill -USR1 PID`` prints where every thread of the recorder is (stderr)."""
    try:
        faulthandler.register(signal.SIGUSR1, all_threads=True)
    except (AttributeError, OSError, ValueError, io.UnsupportedOperation):  # no real stderr
        return False
    return True



def _register_record(subparsers: Any) -> None:
    from afcbench.link.factory import add_link_arguments
    from afcbench.node import add_node_arguments

    parser = subparsers.add_parser(
        "record",
        help="record every message of a bench to MCAP",
        description="Record every message of a bench's Zenoh keys into an MCAP file "
        "(SPEC §6 topics, plus /reference). With --transport can, also the raw frames of the bench's "
        "CAN bus on /can/frames and the plant/command they carry. SIGINT/SIGTERM finish the file properly.",
    )
    parser.add_argument("scenario", nargs="?", default=None, metavar="SCENARIO",
                        help="the scenario the bench runs, written into the file's metadata (a file or "
                        "a built-in name; default: none recorded)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="a --set override the bench runs with (repeatable)")
    parser.add_argument("--run", default=None, metavar="LABEL", help="the scenario's [[runs]] entry the bench runs")
    parser.add_argument("--out", required=True, type=Path, metavar="F.mcap", help="the recording to write")
    parser.add_argument("--duration", type=_positive_float, default=None, metavar="S",
                        help="stop after S wall seconds (default: until Ctrl-C / SIGTERM)")
    parser.add_argument("--split-size", type=_size, default=None, metavar="BYTES",
                        help="start a new file F-NNN.mcap after about BYTES (e.g. 100M, 1G)")
    parser.add_argument("--split-time", type=_positive_float, default=None, metavar="SECONDS",
                        help="start a new file F-NNN.mcap every SECONDS")
    parser.add_argument("--trigger", default=None, metavar="EXPR",
                        help="write only the windows around events, e.g. 'abs(error)>0.05' (see docs/recording.md)")
    parser.add_argument("--pre", type=_non_negative_float, default=None, metavar="S",
                        help="seconds kept before each trigger event (default 2)")
    parser.add_argument("--post", type=_non_negative_float, default=None, metavar="S",
                        help="seconds kept after each trigger event (default 5)")
    parser.add_argument("--queue", type=int, default=100_000, metavar="N",
                        help="messages the receive queue holds before it drops (and counts) (default 100000)")
    add_node_arguments(parser)
    add_link_arguments(parser)
    parser.set_defaults(func=_run_record)


def _scenario_metadata(args: argparse.Namespace) -> dict[str, dict[str, str]]:
    """The scenario's records when one is named (``afcbench up --record`` passes its own)."""
    if args.scenario is None:
        if args.overrides or args.run:
            raise RecordingError("--set and --run need a SCENARIO")
        return {}
    from afcbench.cli_args import scenario_from_args
    from afcbench.commands.simulate import recording_metadata

    scenario, _named = scenario_from_args(args)
    metadata = recording_metadata(scenario, mode="record")
    controller = dataclasses.asdict(scenario.controller)
    controller["lambda"] = controller.pop("lambda_")
    metadata["parameters"] = {
        "source": "scenario",
        "json": json.dumps(controller),
        **{name: repr(value) for name, value in controller.items() if value is not None},
    }
    return metadata


def _run_record(args: argparse.Namespace) -> int:
    from afcbench.link.factory import Transport, can_bus_config, check_link_arguments
    from afcbench.node import stop_on_signals
    from afcbench.recording.recorder import Recorder, RecorderOptions
    from afcbench.zenoh_config import Mode, config_from_args, open_session

    if args.trigger is None and (args.pre is not None or args.post is not None):
        raise RecordingError("--pre and --post need --trigger")
    if args.queue < 1:
        raise RecordingError(f"--queue must be >= 1, got {args.queue}")
    check_link_arguments(args)
    options = RecorderOptions(
        out=args.out,
        bench=args.bench,
        duration_s=args.duration,
        split_size=args.split_size,
        split_time_s=args.split_time,
        trigger=args.trigger,
        pre_s=2.0 if args.pre is None else args.pre,
        post_s=5.0 if args.post is None else args.post,
        queue_capacity=args.queue,
        metadata=_scenario_metadata(args),
        can_bus=can_bus_config(args) if Transport(args.transport) is Transport.CAN else None,
    )
    config = config_from_args(args, Mode.CLIENT)
    stop = threading.Event()
    with stop_on_signals(stop):
        session = open_session(config)
        dump = _dump_threads_on_sigusr1()
        try:
            recorder = Recorder(session, options)

            def ready(paths: list[Path]) -> None:
                print(f"afcbench record: recording bench {args.bench} into {paths[0]} "
                      "(Ctrl-C to stop)", file=sys.stderr, flush=True)

            summary = recorder.run(stop, ready=ready)
        finally:
            session.close()
            if dump:
                faulthandler.unregister(signal.SIGUSR1)
    lost = sum(summary.gaps.values())
    dropped = sum(summary.dropped.values())
    rejected = sum(sum(kinds.values()) for kinds in summary.rejected.values())
    rate = sum(summary.received.values()) / summary.duration_s if summary.duration_s > 0 else 0.0
    files = ", ".join(str(path) for path in summary.paths)
    print(
        f"afcbench record: wrote {summary.total} messages in {summary.duration_s:.1f} s "
        f"({rate:.0f}/s received) to {files}; gaps {lost}, dropped {dropped}, rejected {rejected}",
        file=sys.stderr,
    )
    return 0


# -- recover ---------------------------------------------------------------------------


def _register_recover(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "recover",
        help="make a recording cut off mid-write whole and indexed",
        description="Copy every complete record of a cut-off MCAP file into a finished, indexed one.",
    )
    parser.add_argument("broken", type=Path, metavar="BROKEN.mcap")
    parser.add_argument("--out", required=True, type=Path, metavar="FIXED.mcap")
    parser.set_defaults(func=_run_recover)


def _run_recover(args: argparse.Namespace) -> int:
    from afcbench.recording.recover import recover

    result = recover(args.broken, args.out)
    state = "was cut off" if result.was_truncated else "was complete"
    print(
        f"afcbench recover: {args.broken} {state}: {sum(result.messages.values())} messages "
        f"({result.bytes_read} of {result.bytes_total} bytes whole) written to {args.out}",
        file=sys.stderr,
    )
    return 0


# -- export ----------------------------------------------------------------------------


def _register_export(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "export",
        help="one CSV per topic (and run) of a recording; its CAN frames as a CAN log",
        description="Export a recording to CSV (one file per topic and run, flat columns) and/or its "
        "/can/frames (recorded with --transport can) to a python-can .asc or .blf log.",
    )
    parser.add_argument("recording", type=Path, metavar="F.mcap")
    parser.add_argument("--csv", type=Path, default=None, metavar="DIR",
                        help="folder for the CSV files (needed unless --can-log is given)")
    parser.add_argument("--can-log", type=Path, default=None, metavar="F.asc|F.blf",
                        help="write the recording's /can/frames to this Vector ASC or BLF log")
    parser.add_argument("--run", action="append", default=None, metavar="LABEL",
                        help="only this run (repeatable; default: every run)")
    parser.set_defaults(func=_run_export)


def _run_export(args: argparse.Namespace) -> int:
    from afcbench.recording import open_recording
    from afcbench.recording.export import export_can_log, export_csv

    if args.csv is None and args.can_log is None:
        raise RecordingError("say what to export: --csv DIR and/or --can-log F.asc|F.blf")
    with one_line_warnings("export"):
        recording = open_recording(args.recording)
        if args.can_log is not None:
            frames = export_can_log(recording, args.can_log, runs=args.run)
        files = export_csv(recording, args.csv, runs=args.run) if args.csv is not None else []
    if args.can_log is not None:
        print(f"{args.can_log}\t{frames} frames")
    for exported in files:
        print(f"{exported.path}\t{exported.rows} rows")
    return 0


# -- replay ----------------------------------------------------------------------------


def _register_replay(subparsers: Any) -> None:
    from afcbench.node import add_node_arguments

    parser = subparsers.add_parser(
        "replay",
        help="republish a recording on Zenoh so the dashboard shows it",
        description="Republish a recording on a bench's keys in its own timing. Refused on a "
        "bench where an emulator or controller is alive.",
    )
    parser.add_argument("recording", type=Path, metavar="F.mcap")
    parser.add_argument("--speed", type=_positive_float, default=1.0, metavar="X",
                        help="time scale: 2 replays twice as fast (default 1)")
    parser.add_argument("--loop", action="store_true", help="start again at the end, until stopped")
    parser.add_argument("--run", default=None, metavar="LABEL", help="the run of a multi-run file (default: the first)")
    add_node_arguments(parser)
    parser.set_defaults(func=_run_replay)


def _run_replay(args: argparse.Namespace) -> int:
    from afcbench.node import stop_on_signals
    from afcbench.recording import open_recording
    from afcbench.recording.replay import replay
    from afcbench.zenoh_config import Mode, config_from_args, open_session

    with one_line_warnings("replay"):
        recording = open_recording(args.recording)
    config = config_from_args(args, Mode.CLIENT)
    stop = threading.Event()
    with stop_on_signals(stop):
        session = open_session(config)
        try:
            def ready() -> None:
                run = args.run if args.run is not None else recording.runs[0]
                label = f" run {run!r}" if run else ""
                print(f"afcbench replay: replaying {args.recording}{label} on bench {args.bench} "
                      f"at x{args.speed:g}", file=sys.stderr, flush=True)

            summary = replay(session, recording, bench=args.bench, run=args.run, speed=args.speed,
                             loop=args.loop, stop_event=stop, ready=ready)
        finally:
            session.close()
    print(f"afcbench replay: published {summary.messages} messages in {summary.passes} pass(es), "
          f"{summary.duration_s:.1f} s", file=sys.stderr)
    return 0


# -- compare ---------------------------------------------------------------------------


def _register_compare(subparsers: Any) -> None:
    from afcbench.recording.compare import DEFAULT_ATOL, DEFAULT_TOLERANCE

    parser = subparsers.add_parser(
        "compare",
        help="metrics of two recordings side by side; exit 1 when B is worse than A",
        description="Print iae, ise, max |e|, final error and final |kc_hat - kc| of A and B. Exit 1 "
        "when B is worse than A on any of them: m_B - m_A > tolerance * |m_A| + atol.",
    )
    parser.add_argument("a", type=Path, metavar="A.mcap", help="the reference recording")
    parser.add_argument("b", type=Path, metavar="B.mcap", help="the recording judged against A")
    parser.add_argument("--tolerance", type=_non_negative_float, default=DEFAULT_TOLERANCE, metavar="X",
                        help=f"relative tolerance (default {DEFAULT_TOLERANCE})")
    parser.add_argument("--atol", type=_non_negative_float, default=DEFAULT_ATOL, metavar="X",
                        help=f"absolute tolerance on top (default {DEFAULT_ATOL:g})")
    parser.add_argument("--run", action="append", default=None, metavar="LABEL",
                        help="the run to compare: once for both files, twice for A's then B's")
    parser.add_argument("--json", action="store_true", help="print the comparison as JSON")
    parser.set_defaults(func=_run_compare)


def _format(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.6g}"


def _run_compare(args: argparse.Namespace) -> int:
    from afcbench.recording import open_recording
    from afcbench.recording.compare import METRICS, compare_runs, metrics_of, pair_runs

    with one_line_warnings("compare"):
        a, b = open_recording(args.a), open_recording(args.b)
    units = dict(METRICS)
    pairs = [
        (run_a, run_b, compare_runs(metrics_of(a, run_a), metrics_of(b, run_b),
                                    tolerance=args.tolerance, atol=args.atol))
        for run_a, run_b in pair_runs(a, b, args.run)
    ]
    rows = [row for _a, _b, comparisons in pairs for row in comparisons]
    worse = any(row.worse for row in rows)
    if args.json:
        print(json.dumps({
            "a": str(args.a), "b": str(args.b), "tolerance": args.tolerance, "atol": args.atol,
            "worse": worse,
            "metrics": [dataclasses.asdict(row) | {"change": row.change} for row in rows],
        }, indent=2))
        return 1 if worse else 0
    print(f"B is worse on a metric when m_B - m_A > {args.tolerance:g} * |m_A| + {args.atol:g}")
    for run_a, run_b, comparisons in pairs:
        print(f"\nA = {args.a}" + (f" [{run_a}]" if run_a else ""))
        print(f"B = {args.b}" + (f" [{run_b}]" if run_b else ""))
        print(f"{'metric':<28} {'A':>13} {'B':>13} {'change':>10}  verdict")
        for row in comparisons:
            change = row.change
            change_text = "n/a" if change is None else ("inf" if math.isinf(change) else f"{change:+.2%}")
            verdict = "WORSE" if row.worse else ("-" if row.a is None or row.b is None else "ok")
            metric = f"{row.metric} [{units[row.metric]}]"
            print(f"{metric:<28} {_format(row.a):>13} {_format(row.b):>13} {change_text:>10}  {verdict}")
    print("\nB is worse than A" if worse else "\nB is not worse than A")
    return 1 if worse else 0


def register(subparsers: Any) -> None:
    """Add record, recover, export, replay and compare to the CLI."""
    _register_record(subparsers)
    _register_recover(subparsers)
    _register_export(subparsers)
    _register_replay(subparsers)
    _register_compare(subparsers)
