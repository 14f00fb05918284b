"""``afcbench tune``: propose values of a few scenario keys that lower a metric, and write them.

The search is a grid refinement, which suits the batch engine (each round is one batch):
a ``--points``-per-key grid over the bounds (log-spaced when ``lo > 0``), then
``--iterations - 1`` rounds of a finer grid around the best point so far (one grid
spacing either side, within the bounds). The scenario's own values are evaluated in the
first round too, so the proposal is never worse than the start. Values are rounded to
four significant digits before they are run, so what is written is what was measured.
"""

from __future__ import annotations

import argparse
import itertools
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from afcbench.batch import Assignment, describe, make_variant, make_variants, simulate_batch, sweep_sources
from afcbench.batch_metrics import METRICS
from afcbench.commands.simulate import add_scenario_arguments
from afcbench.commands.sweep import add_batch_arguments, current_value, objective
from afcbench.errors import ScenarioError
from afcbench.progress import ProgressBar
from afcbench.scenario import Scenario, load_scenario, parse_override
from afcbench.toml_writer import dumps

__all__ = ["register", "run", "search", "parse_bounds"]

_DEFAULT_SPAN = 10.0  # without --bounds: value/10 .. value*10


def _round(value: float) -> float:
    return float(f"{value:.4g}")


def parse_bounds(specs: list[str], keys: list[str]) -> dict[str, tuple[float, float]]:
    """``["controller.P=0.5:50,controller.lambda=2:40"]`` -> ``{key: (lo, hi)}``."""
    bounds: dict[str, tuple[float, float]] = {}
    for spec in (item for text in specs for item in text.split(",") if item.strip()):
        key, sep, raw = spec.partition("=")
        key = key.strip()
        lo_text, colon, hi_text = raw.partition(":")
        if not sep or not colon:
            raise ScenarioError(f"--bounds {spec!r}: expected KEY=LO:HI, e.g. controller.P=0.5:50")
        if key not in keys:
            raise ScenarioError(f"--bounds {spec!r}: {key} is not one of --over ({', '.join(keys)})")
        lo, hi = (parse_override(f"x={t.strip()}")[1] for t in (lo_text, hi_text))
        if any(isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) for v in (lo, hi)):
            raise ScenarioError(f"--bounds {spec!r}: LO and HI must be finite numbers")
        if not lo < hi:
            raise ScenarioError(f"--bounds {spec!r}: lo {lo:g} must be less than hi {hi:g}")
        bounds[key] = (float(lo), float(hi))
    return bounds


def _axis(lo: float, hi: float, points: int) -> list[float]:
    values = np.geomspace(lo, hi, points) if lo > 0.0 else np.linspace(lo, hi, points)
    return sorted({_round(float(v)) for v in values})


def _around(value: float, lo: float, hi: float, spacing: float, log: bool) -> tuple[float, float]:
    if log:
        return max(lo, value / spacing), min(hi, value * spacing)
    return max(lo, value - spacing), min(hi, value + spacing)


def search(
    source: Scenario, *, keys: list[str], bounds: dict[str, tuple[float, float]], metric: str,
    points: int, iterations: int, jobs: int = 1, progress: Any = None,
) -> tuple[dict[Assignment, float], Assignment]:
    """Every point evaluated (``assignment -> objective``) and the best; ``()`` is the start."""
    start = {k: current_value(source, k) for k in keys}
    evaluated: dict[Assignment, float] = {}
    box = dict(bounds)
    best: Assignment = ()
    for round_ in range(iterations):
        axes = {k: _axis(*box[k], points) for k in keys}
        grid = [tuple(zip(keys, values)) for values in itertools.product(*axes.values())]
        fresh = [a for a in ([()] if round_ == 0 else []) + grid if a not in evaluated]
        if fresh:
            variants = make_variants([source], fresh)
            report = (lambda label, f, r=round_: progress(f"tune round {r + 1}/{iterations}", f)) if progress else None
            result = simulate_batch([v.scenario for v in variants], jobs=jobs, progress=report)
            for assignment, m in zip(fresh, result.metrics):
                evaluated[assignment] = objective(metric, getattr(m, metric))
        best = min(evaluated, key=lambda a: evaluated[a])
        centre = dict(best) if best else start
        for k in keys:
            lo, hi = bounds[k]
            value = centre.get(k)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                continue
            log = lo > 0.0
            values = axes[k]
            spacing = (values[1] / values[0] if log else values[1] - values[0]) if len(values) > 1 else 1.0
            box[k] = _around(min(max(float(value), lo), hi), lo, hi, spacing, log)
    return evaluated, best


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "tune", help="propose values of scenario keys that lower a metric; write a scenario with them",
        description="Grid-refinement search with the batch engine over --over keys within --bounds.",
    )
    add_scenario_arguments(parser)
    parser.add_argument("--metric", default="iae", help=f"what to lower: {', '.join(METRICS)} (default iae)")
    parser.add_argument("--over", required=True, metavar="KEY,KEY", help="the keys to tune, e.g. controller.P,controller.lambda")
    parser.add_argument("--bounds", action="append", default=[], metavar="KEY=LO:HI,...",
                        help=f"search range per key (default: value/{_DEFAULT_SPAN:g} .. value*{_DEFAULT_SPAN:g})")
    parser.add_argument("--points", type=int, default=5, metavar="N", help="grid points per key and round (default 5)")
    parser.add_argument("--iterations", type=int, default=3, metavar="N", help="rounds of refinement (default 3)")
    parser.add_argument("--out", type=Path, metavar="FILE.toml", help="the tuned scenario (default: NAME-tuned.toml here)")
    add_batch_arguments(parser, runs_help="tune this [[runs]] entry (its table merged in) instead of the base scenario")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.points < 2 or args.iterations < 1 or args.jobs < 1:
        raise ScenarioError("--points must be >= 2, --iterations and --jobs >= 1")
    if args.metric not in METRICS:
        raise ScenarioError(f"--metric {args.metric!r}: unknown metric (metrics: {', '.join(METRICS)})")
    scenario = load_scenario(args.scenario, overrides=args.overrides)
    sources = sweep_sources(scenario, args.runs)
    if len(sources) != 1:
        raise ScenarioError("tune works on one run: give at most one --run LABEL (not 'all')")
    source = sources[0]
    keys = [k.strip() for k in args.over.split(",") if k.strip()]
    if not keys or len(set(keys)) != len(keys):
        raise ScenarioError(f"--over {args.over!r}: expected distinct keys, e.g. controller.P,controller.lambda")
    bounds = parse_bounds(args.bounds, keys)
    for key in keys:
        current = current_value(source, key)
        if key not in bounds:
            if isinstance(current, bool) or not isinstance(current, (int, float)) or current <= 0:
                raise ScenarioError(f"--over {key}: no positive value in the scenario to search around; give --bounds {key}=LO:HI")
            bounds[key] = (current / _DEFAULT_SPAN, current * _DEFAULT_SPAN)
        for value in bounds[key]:
            make_variant(source, ((key, _round(value)),))  # the validator's word on the range, before running
    progress = None if args.no_progress else ProgressBar()
    evaluated, best = search(source, keys=keys, bounds=bounds, metric=args.metric, points=args.points,
                             iterations=args.iterations, jobs=args.jobs, progress=progress)
    before, after = evaluated[()], evaluated[best]
    chosen = dict(best)
    for key in keys:
        old, new = current_value(source, key), chosen.get(key, current_value(source, key))
        edge = {bounds[key][0]: "  (at the lower bound)", bounds[key][1]: "  (at the upper bound)"}.get(new, "")
        print(f"{key:<24} {old!s:>10} -> {new!s}{edge}")
    print(f"{args.metric:<24} {before:>10.6g} -> {after:.6g}  ({len(evaluated)} runs)")

    tuned = make_variant(source, best)
    data = dict(tuned.data)
    data["name"] = f"{scenario.name}-tuned"
    note = f"Tuned by afcbench tune for {args.metric} ({before:.4g} -> {after:.4g}): {describe(best)}."
    data["description"] = f"{data.get('description', '').strip()}\n\n{note}".strip()
    out = args.out or Path(f"{scenario.name}-tuned.toml")
    out.write_text(dumps(data), encoding="utf-8")
    load_scenario(out)  # what was written must load as it is
    print(f"wrote {out}", file=sys.stderr)
    return 0
