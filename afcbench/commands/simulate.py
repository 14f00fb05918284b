"""``afcbench simulate``: offline runs of a scenario, to MCAP and a JSON summary."""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path
from typing import Any

from afcbench import __version__
from afcbench.cli_args import add_scenario_arguments
from afcbench.progress import ProgressBar
from afcbench.scenario import Scenario, load_scenario
from afcbench.simulate import simulate

__all__ = ["add_scenario_arguments", "register", "run", "recording_metadata"]


def recording_metadata(scenario: Scenario, *, mode: str) -> dict[str, dict[str, str]]:
    """The MCAP metadata records: the scenario as TOML-ready JSON, host and versions."""
    import mcap
    import msgspec
    import numpy

    return {
        "scenario": {
            "name": scenario.name,
            "source": scenario.source,
            "json": json.dumps(scenario.to_toml_dict()),
            "overrides": json.dumps([[k, v] for k, v in scenario.overrides]),
        },
        "afcbench": {
            "version": __version__,
            "mode": mode,
            "host": platform.node(),
            "python": platform.python_version(),
            "numpy": numpy.__version__,
            "mcap": getattr(mcap, "__version__", "unknown"),
            "msgspec": msgspec.__version__,
            "created_unix_ns": str(time.time_ns()),
        },
    }


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "simulate", help="offline run of a scenario (faster than real time)",
        description="Run a scenario offline with the same controller and plant code as the bench.",
    )
    add_scenario_arguments(parser)
    parser.add_argument("--out", type=Path, help="write every sample to this MCAP file")
    parser.add_argument("--summary", type=Path, help="write the metrics of each run to this JSON file ('-': stdout)")
    parser.add_argument("--decimate", type=int, default=1, metavar="N", help="record one sample in N (default 1)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar even on a terminal")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from afcbench.errors import ScenarioError

    if args.decimate < 1:
        raise ScenarioError(f"--decimate must be >= 1, got {args.decimate}")
    scenario = load_scenario(args.scenario, overrides=args.overrides)
    progress = None if args.no_progress else ProgressBar()
    started = time.perf_counter()
    if args.out is not None:
        from afcbench.recording import RecordingWriter

        with RecordingWriter(args.out, metadata=recording_metadata(scenario, mode="simulate")) as writer:
            summaries = simulate(scenario, sink=writer, decimate=args.decimate, progress=progress)
    else:
        summaries = simulate(scenario, progress=progress)
    wall = time.perf_counter() - started
    result = {
        "scenario": scenario.name,
        "wall_time_s": wall,
        "runs": [s.as_dict() for s in summaries],
    }
    # The first run's metrics also at the top level, for scripts that run one scenario.
    first = summaries[0].as_dict()
    for key in ("iae", "ise", "final_error", "max_abs_error", "final_kc_hat"):
        result[key] = first[key]
    for s in summaries:
        print(
            f"{s.label:<24} iae {s.iae:9.4f} rad*s  final error {s.final_error:+.4f} rad  "
            f"max |e| {s.max_abs_error:.4f} rad  kc_hat {s.final_kc_hat:.3f} (kc {s.final_kc:.3f})  "
            f"{s.steps_per_s / 1e3:.0f} k steps/s",
            file=sys.stderr,
        )
    if args.out is not None:
        print(f"wrote {args.out}", file=sys.stderr)
    if args.summary is not None:
        text = json.dumps(result, indent=2)
        if str(args.summary) == "-":
            print(text)
        else:
            args.summary.write_text(text + "\n", encoding="utf-8")
    return 0
