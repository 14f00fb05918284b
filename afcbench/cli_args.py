"""Command-line options that several commands share (scenario selection)."""

from __future__ import annotations

import argparse

from afcbench.errors import ScenarioError
from afcbench.scenario import Scenario, load_scenario

__all__ = ["DEFAULT_BENCH_SCENARIO", "add_scenario_arguments", "scenario_from_args", "select_run"]

DEFAULT_BENCH_SCENARIO = "servo-bench"


def add_scenario_arguments(parser: argparse.ArgumentParser, *, optional: bool = False, runs: bool = False) -> None:
    """``SCENARIO``, ``--set key=value`` and (with ``runs``) ``--run LABEL``."""
    if optional:
        parser.add_argument("scenario", nargs="?", default=None, metavar="SCENARIO",
                            help=f"a scenario file or a built-in name (default: {DEFAULT_BENCH_SCENARIO}, "
                            "repeating until stopped)")
    else:
        parser.add_argument("scenario", metavar="SCENARIO", help="a scenario file or a built-in name (e.g. paper-fig6)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a scenario key by dotted path, e.g. controller.scheme=sgn (repeatable)")
    if runs:
        parser.add_argument("--run", default=None, metavar="LABEL",
                            help="which [[runs]] entry of the scenario (default: the first)")


def select_run(scenario: Scenario, label: str | None) -> Scenario:
    """One run of ``scenario``: the one labelled ``label``, or the first."""
    runs = scenario.runs()
    if label is None:
        return runs[0]
    for run in runs:
        if run.label == label:
            return run
    labels = ", ".join(repr(r.label) for r in runs) or "(none)"
    raise ScenarioError(f"scenario {scenario.name} has no run labelled {label!r} (runs: {labels})")


def scenario_from_args(args: argparse.Namespace) -> tuple[Scenario, bool]:
    """The run to use and whether the user named a scenario (then its duration ends the run)."""
    name = getattr(args, "scenario", None)
    scenario = load_scenario(name or DEFAULT_BENCH_SCENARIO, overrides=getattr(args, "overrides", []))
    return select_run(scenario, getattr(args, "run", None)), name is not None
