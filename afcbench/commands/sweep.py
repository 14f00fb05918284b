"""``afcbench sweep``: a batch of offline runs over a grid (and random draws) of scenario keys.

Variants are the Cartesian product of the ``--grid`` lists, crossed with ``--n`` random
points (each ``--random`` key drawn uniformly in ``[lo, hi]`` from ``--seed``). By
default they vary the scenario's base (its ``[[runs]]`` left out); ``--run LABEL``
(repeatable, or ``all``) varies those runs instead, one CSV row per run and variant.
Every variant is validated as a whole scenario before anything runs. See docs/tuning.md.
"""

from __future__ import annotations

import argparse
import csv
import itertools
import math
import re
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from afcbench.batch import Assignment, Variant, describe, make_variant, make_variants, simulate_batch, sweep_sources
from afcbench.batch_metrics import METRICS
from afcbench.commands.simulate import add_scenario_arguments
from afcbench.errors import ScenarioError
from afcbench.progress import ProgressBar
from afcbench.scenario import Scenario, load_scenario, parse_override

__all__ = [
    "RandomRange", "register", "run", "parse_grid", "parse_random", "expand", "rows_of",
    "select_rows", "objective", "add_batch_arguments", "current_value",
]

_PRINTED_ROWS = 50
_OPERATORS: dict[str, Callable[[Any, Any], bool]] = {
    "<=": lambda a, b: a <= b, ">=": lambda a, b: a >= b, "==": lambda a, b: a == b,
    "!=": lambda a, b: a != b, "<": lambda a, b: a < b, ">": lambda a, b: a > b,
}
_FILTER = re.compile(r"^\s*([A-Za-z_][\w.@-]*)\s*(<=|>=|==|!=|<|>)\s*(.+?)\s*$")


@dataclass(frozen=True)
class RandomRange:
    key: str
    lo: float
    hi: float
    integer: bool = False


# -- specs ------------------------------------------------------------------------------


def _split_list(text: str) -> list[str]:
    """Split at commas outside brackets, braces and quotes: ``1,[2,3],"a,b"``."""
    items, depth, quote, current = [], 0, "", []
    for ch in text:
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            items.append("".join(current).strip())
            current = []
            continue
        current.append(ch)
    items.append("".join(current).strip())
    return items


def _key_of(option: str, spec: str) -> tuple[str, str]:
    key, sep, raw = spec.partition("=")
    key = key.strip()
    example = "controller.P=1,2,5" if option == "--grid" else "controller.P=0.5:50"
    if not sep or not key:
        raise ScenarioError(f"{option} {spec!r}: expected KEY={'V1,V2,...' if option == '--grid' else 'LO:HI'}, e.g. {example}")
    if any(not part for part in key.split(".")) or key.split(".")[0] == "runs":
        raise ScenarioError(f"{option} {spec!r}: {key!r} is not a scenario key (dotted, e.g. controller.P)")
    return key, raw.strip()


def parse_grid(spec: str) -> tuple[str, list[Any]]:
    """``"controller.P=1,2,5"`` -> ``("controller.P", [1, 2, 5])``; values read as TOML, else strings."""
    key, raw = _key_of("--grid", spec)
    if not raw:
        raise ScenarioError(f"--grid {spec!r}: empty value list")
    items = _split_list(raw)
    if any(not item for item in items):
        raise ScenarioError(f"--grid {spec!r}: empty value in the list")
    values = [parse_override(f"{key}={item}")[1] for item in items]
    for i, value in enumerate(values):
        if value in values[:i]:
            raise ScenarioError(f"--grid {spec!r}: value {items[i]} is repeated")
    return key, values


def _number(spec: str, text: str) -> float | int:
    value = parse_override(f"x={text}")[1]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ScenarioError(f"--random {spec!r}: {text!r} is not a finite number")
    return value


def parse_random(spec: str, *, integer: bool = False) -> RandomRange:
    """``"controller.P=0.5:50"`` -> a uniform range (``integer``: whole numbers lo..hi)."""
    key, raw = _key_of("--random", spec)
    lo_text, sep, hi_text = raw.partition(":")
    if not sep or not lo_text.strip() or not hi_text.strip():
        raise ScenarioError(f"--random {spec!r}: expected KEY=LO:HI, e.g. controller.P=0.5:50")
    lo, hi = _number(spec, lo_text.strip()), _number(spec, hi_text.strip())
    if lo > hi:
        raise ScenarioError(f"--random {spec!r}: lo {lo:g} is greater than hi {hi:g}")
    if integer and not (isinstance(lo, int) and isinstance(hi, int)):
        raise ScenarioError(f"--random {spec!r}: {key} takes whole numbers; give integer bounds")
    return RandomRange(key, float(lo), float(hi), integer)


def current_value(source: Scenario, key: str) -> Any:
    """The value at dotted ``key`` in ``source``'s table, or ``None``."""
    node: Any = source.data
    for part in key.split("."):
        if not isinstance(node, dict) or part not in node:
            return None
        node = node[part]
    return node


def expand(grid: Sequence[tuple[str, Sequence[Any]]], ranges: Sequence[RandomRange], *, n: int, seed: int) -> list[Assignment]:
    """The grid's Cartesian product crossed with ``n`` random points (when there are ranges)."""
    combos = [tuple(zip([k for k, _ in grid], values)) for values in itertools.product(*[v for _, v in grid])]
    points: list[Assignment] = [()]
    if ranges:
        rng = np.random.default_rng(seed)
        points = []
        for _ in range(n):
            points.append(tuple(
                (r.key, int(rng.integers(int(r.lo), int(r.hi) + 1)) if r.integer else float(rng.uniform(r.lo, r.hi)))
                for r in ranges
            ))
    return [combo + point for combo in combos for point in points]


def _check_specs(sources: Sequence[Scenario], grid: Sequence[tuple[str, Sequence[Any]]],
                 ranges: Sequence[RandomRange], specs: dict[str, str]) -> None:
    """Each value alone through the scenario validator, so the error names the spec."""
    keys = [k for k, _ in grid] + [r.key for r in ranges]
    for key in keys:
        if keys.count(key) > 1:
            raise ScenarioError(f"{specs[key]}: {key} is swept twice")
    for source in sources:
        checks = [(key, v) for key, values in grid for v in values]
        checks += [(r.key, int(b) if r.integer else b) for r in ranges for b in (r.lo, r.hi)]
        for key, value in checks:
            try:
                make_variant(source, ((key, value),))
            except ScenarioError as err:
                message = str(err).removeprefix(f"{describe(((key, value),))}: ")
                raise ScenarioError(f"{specs[key]}: {message}") from None


# -- rows ---------------------------------------------------------------------------------


def rows_of(variants: Sequence[Variant], metrics: Sequence[Any], keys: Sequence[str]) -> list[dict[str, Any]]:
    """One flat row per variant: ``variant, run, <keys>, <metrics>, settling_at_*, scheme, samples``."""
    rows = []
    for variant, m in zip(variants, metrics):
        values = dict(variant.assignment)
        flat = m.as_dict()
        row: dict[str, Any] = {"variant": variant.index, "run": variant.run}
        row.update({k: values[k] for k in keys})
        row.update({name: flat[name] for name in METRICS})
        row.update({k: v for k, v in flat.items() if k.startswith("settling_at_")})
        row.update({"scheme": flat["scheme"], "samples": flat["samples"]})
        rows.append(row)
    return rows


def objective(metric: str, value: Any) -> float:
    """What 'better' means for ``metric``: lower, and for final_error a smaller magnitude; nan worst."""
    if not isinstance(value, (int, float)) or isinstance(value, bool) or math.isnan(value):
        return math.inf
    return abs(value) if metric == "final_error" else float(value)


def _check_column(name: str, option: str, keys: Sequence[str]) -> None:
    allowed = ["variant", "run", *keys, *METRICS, "scheme", "samples"]
    if name not in allowed and not name.startswith("settling_at_"):
        raise ScenarioError(f"{option}: unknown column {name!r} (columns: {', '.join(allowed)}, settling_at_<t>)")


def _parse_filter(text: str, keys: Sequence[str]) -> Callable[[dict[str, Any]], bool]:
    match = _FILTER.match(text)
    if match is None:
        raise ScenarioError(f"--filter {text!r}: expected COLUMN OP VALUE with OP one of < <= > >= == !=, e.g. 'iae<0.5'")
    name, op, raw = match.groups()
    _check_column(name, f"--filter {text!r}", keys)
    value = parse_override(f"x={raw}")[1]
    numeric = name in METRICS or name in ("variant", "samples") or name.startswith("settling_at_")
    if numeric and (isinstance(value, bool) or not isinstance(value, (int, float))):
        raise ScenarioError(f"--filter {text!r}: {name} is a number; {raw!r} is not")
    compare = _OPERATORS[op]

    def keep(row: dict[str, Any]) -> bool:
        have = row.get(name)
        try:
            return have is not None and bool(compare(have, value))
        except TypeError:
            return False

    return keep


def select_rows(rows: list[dict[str, Any]], *, sort: str | None, filters: Sequence[str], keys: Sequence[str]) -> list[dict[str, Any]]:
    """Rows passing every filter, best first by ``sort`` (``-name``: largest first)."""
    for f in [_parse_filter(text, keys) for text in filters]:
        rows = [r for r in rows if f(r)]
    if sort:
        descending = sort.startswith("-")
        name = sort.lstrip("-")
        _check_column(name, f"--sort {sort!r}", keys)

        def rank(row: dict[str, Any]) -> tuple[int, Any]:
            value = row.get(name)
            if isinstance(value, str):
                return (0, value)
            score = objective(name, value)
            return (1, -score if descending and math.isfinite(score) else score)

        rows = sorted(rows, key=rank)
    return rows


def _write_csv(path: Path, rows: Sequence[dict[str, Any]]) -> None:
    columns = list(dict.fromkeys(name for row in rows for name in row))
    with path.open("w", newline="", encoding="utf-8") as handle:
        writer = csv.DictWriter(handle, fieldnames=columns)
        writer.writeheader()
        for row in rows:
            writer.writerow({k: repr(v) if isinstance(v, float) else v for k, v in row.items()})


def _print_table(rows: Sequence[dict[str, Any]], keys: Sequence[str], *, runs: int, out: Path | None) -> None:
    columns = (["run"] if runs > 1 else []) + list(keys) + [m for m in METRICS if m != "final_kc"]
    shown = rows if len(rows) <= _PRINTED_ROWS else rows[:20]
    cells = [[f"{r[c]:.6g}" if isinstance(r[c], float) else str(r[c]) for c in columns] for r in shown]
    widths = [max(len(c), *(len(row[i]) for row in cells)) if cells else len(c) for i, c in enumerate(columns)]
    print("  ".join(c.rjust(w) for c, w in zip(columns, widths)))
    for row in cells:
        print("  ".join(v.rjust(w) for v, w in zip(row, widths)))
    if len(shown) < len(rows):
        print(f"... {len(rows) - len(shown)} more rows" + (f" in {out}" if out else ""))


# -- the command --------------------------------------------------------------------------


def add_batch_arguments(parser: argparse.ArgumentParser, *, runs_help: str) -> None:
    """``--run``, ``--jobs`` and ``--no-progress`` (sweep and tune)."""
    parser.add_argument("--run", dest="runs", action="append", default=[], metavar="LABEL", help=runs_help)
    parser.add_argument("--jobs", type=int, default=1, metavar="J", help="worker processes (default 1)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar even on a terminal")


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "sweep", help="batch of offline runs with metrics per combination of scenario keys",
        description="Run every combination of --grid values (and --n random --random draws) of a scenario "
                    "with the batch engine; one CSV row of metrics per variant.",
    )
    add_scenario_arguments(parser)
    parser.add_argument("--grid", action="append", default=[], metavar="KEY=V1,V2,...", help="values of a key (repeatable)")
    parser.add_argument("--random", action="append", default=[], metavar="KEY=LO:HI", help="a key drawn uniformly (repeatable)")
    parser.add_argument("--n", type=int, default=None, metavar="N", help="random points (default 10 with --random)")
    parser.add_argument("--seed", type=int, default=0, metavar="S", help="seed of the random points (default 0)")
    parser.add_argument("--out", type=Path, metavar="FILE.csv", help="write the rows to this CSV file")
    parser.add_argument("--png", type=Path, metavar="FILE.png", help="heat map of the --sort metric (default iae) over the two --grid keys")
    parser.add_argument("--sort", metavar="METRIC", help=f"best first by this column (--sort=-NAME: largest first); metrics: {', '.join(METRICS)}")
    parser.add_argument("--filter", dest="filters", action="append", default=[], metavar="EXPR",
                        help="keep rows where EXPR holds, e.g. 'iae<0.5' (repeatable)")
    add_batch_arguments(parser, runs_help="vary this [[runs]] entry instead of the base scenario (repeatable; 'all': every run)")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.jobs < 1:
        raise ScenarioError(f"--jobs must be >= 1, got {args.jobs}")
    if args.n is not None and args.n < 1:
        raise ScenarioError(f"--n must be >= 1, got {args.n}")
    if args.n is not None and not args.random:
        raise ScenarioError("--n is the number of random points: it needs --random KEY=LO:HI")
    scenario = load_scenario(args.scenario, overrides=args.overrides)
    sources = sweep_sources(scenario, args.runs)
    grid = [parse_grid(spec) for spec in args.grid]
    specs = {key: f"--grid {spec}" for (key, _), spec in zip(grid, args.grid)}
    ranges = []
    for spec in args.random:
        key = spec.partition("=")[0].strip()
        current = current_value(sources[0], key)
        ranges.append(parse_random(spec, integer=isinstance(current, int) and not isinstance(current, bool)))
        specs[key] = f"--random {spec}"
    if not grid and not ranges:
        raise ScenarioError("nothing to sweep: give --grid KEY=V1,V2,... and/or --random KEY=LO:HI")
    keys = [k for k, _ in grid] + [r.key for r in ranges]
    if args.png is not None and (len(grid) != 2 or ranges):
        raise ScenarioError(f"--png needs exactly two --grid keys and no --random (got {len(grid)} --grid, {len(ranges)} --random)")
    metric = (args.sort or "iae").lstrip("-")  # what the heat map shows
    if metric not in METRICS and not metric.startswith("settling_at_"):
        metric = "iae"
    for text in ([args.sort] if args.sort else []):
        _check_column(text.lstrip("-"), f"--sort {text!r}", keys)
    _check_specs(sources, grid, ranges, specs)
    for text in args.filters:
        _parse_filter(text, keys)
    variants = make_variants(sources, expand(grid, ranges, n=args.n or 10, seed=args.seed))

    progress = None if args.no_progress else ProgressBar()
    result = simulate_batch([v.scenario for v in variants], jobs=args.jobs, progress=progress)
    rows = select_rows(rows_of(variants, result.metrics, keys), sort=args.sort, filters=args.filters, keys=keys)
    _print_table(rows, keys, runs=len(sources), out=args.out)
    print(
        f"{len(variants)} runs in {result.vectors} vector(s), {result.wall_time_s:.1f} s "
        f"({result.run_steps_per_s / 1e6:.2f} M run-steps/s); {len(rows)} rows after filters",
        file=sys.stderr,
    )
    if args.out is not None:
        _write_csv(args.out, rows)
        print(f"wrote {args.out}", file=sys.stderr)
    if args.png is not None:
        from afcbench.heatmap import write_heatmap

        write_heatmap(args.png, rows, x_key=grid[0][0], y_key=grid[1][0], metric=metric,
                      title=scenario.name, unit=METRICS[metric][1] if metric in METRICS else "s")
        print(f"wrote {args.png}", file=sys.stderr)
    return 0
