"""``afcbench sweep`` / ``afcbench tune`` through the real CLI, and the pieces behind them."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from afcbench.batch import make_variants, simulate_batch, sweep_sources
from afcbench.cli import main
from afcbench.commands.sweep import expand, parse_grid, parse_random, select_rows
from afcbench.errors import ScenarioError
from afcbench.scenario import builtin_scenarios, load_scenario, parse_scenario
from afcbench.simulate import simulate
from afcbench.toml_writer import dumps

ROOT = Path(__file__).resolve().parent.parent


def _cli(*words: str, cwd: Path | None = None) -> subprocess.Popen[str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.Popen([sys.executable, "-m", "afcbench.cli", *words], cwd=cwd or ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _finish(process: subprocess.Popen[str], timeout: float = 120.0) -> tuple[int, str, str]:
    out, err = process.communicate(timeout=timeout)
    return process.returncode, out, err


# -- the paper's ordering -----------------------------------------------------------------

def test_sweep_over_P_reproduces_the_paper_ordering() -> None:
    """Fig. 6: a larger adaptation gain P converges faster (kc_hat reaches kc sooner, lower IAE)."""
    base = load_scenario("paper-fig6", overrides=[("duration", 8.0)])
    gains = (1.0, 2.0, 5.0, 10.0)
    variants = make_variants(sweep_sources(base), [(("controller.P", P),) for P in gains])
    result = simulate_batch([v.scenario for v in variants], trace=range(len(gains)))
    iae = [m.iae for m in result.metrics]
    reach = [float(t.t[np.argmax(t.kc_hat >= 0.9 * 4.0)]) for t in result.traces.values()]
    settling = [m.settling_time for m in result.metrics]
    assert iae == sorted(iae, reverse=True) and len(set(iae)) == len(iae), iae
    assert reach == sorted(reach, reverse=True) and reach[0] > reach[-1] + 0.2, reach
    assert settling == sorted(settling, reverse=True), settling


# -- bad specs: one clear line, non-zero exit, before anything runs ---------------------------

BAD = {
    "unknown key": (["--grid", "controller.Pp=1,2"], "controller.Pp: unknown key"),
    "not a number": (["--grid", "controller.P=1,abc"], "controller.P: expected a number, got 'abc'"),
    "empty list": (["--grid", "controller.P="], "empty value list"),
    "lo > hi": (["--random", "controller.P=5:1"], "lo 5 is greater than hi 1"),
    "validator": (["--grid", "controller.Ts=1e-4,-1"], "controller.Ts: must be > 0"),
}


@pytest.fixture(scope="module")
def bad_runs() -> dict[str, tuple[int, str, str]]:
    """All the bad invocations at once (in parallel), on the full 26 s scenario: a late check would show."""
    processes = {name: _cli("sweep", "paper-fig6", *words) for name, (words, _) in BAD.items()}
    return {name: _finish(p, timeout=60.0) for name, p in processes.items()}


@pytest.mark.parametrize("name", sorted(BAD))
def test_bad_specs_fail_with_one_clear_line(bad_runs, name: str) -> None:
    code, out, err = bad_runs[name]
    assert code != 0
    assert out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("afcbench sweep: error: ") and BAD[name][1] in lines[0], lines[0]


@pytest.mark.parametrize(("words", "message"), [
    (["--grid", "controller.P"], "expected KEY=V1,V2"),
    (["--grid", "controller.P=1,,2"], "empty value in the list"),
    (["--grid", "controller.P=1", "--run", "P = 3"], "no such run"),
    (["--grid", "plant.m=1"], "does not apply to model 'servo'"),
    (["--grid", "controller.scheme=adaptive,bogus"], "unknown value 'bogus'"),
    (["--random", "controller.P=a:1"], "'a' is not a finite number"),
    (["--grid", "controller.P=1", "--png", "x.png"], "--png needs exactly two --grid keys"),
    (["--grid", "controller.P=1", "--sort", "speed"], "unknown column 'speed'"),
    (["--grid", "controller.P=1", "--filter", "iae<<3"], "iae is a number"),
    (["--grid", "controller.P=1", "--grid", "controller.P=2"], "swept twice"),
    (["--grid", "controller.P=1", "--n", "3"], "needs --random"),
    (["--grid", "controller.omega=30"], "give either alpha"),
    ([], "nothing to sweep"),
])
def test_more_bad_specs_in_process(capsys: pytest.CaptureFixture[str], words: list[str], message: str) -> None:
    assert main(["sweep", "paper-fig6", *words]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err


# -- the sweep's rows against single simulate runs ------------------------------------------

def test_sweep_csv_agrees_with_simulate_summaries(tmp_path: Path) -> None:
    csv_path, png_path = tmp_path / "sweep.csv", tmp_path / "heat.png"
    sweep = _cli("sweep", "paper-fig6", "--set", "duration=3", "--grid", "controller.P=2,5", "--grid", "controller.lambda=10,15",
                 "--out", str(csv_path), "--png", str(png_path), "--sort", "iae")
    single = _cli("simulate", "paper-fig6", "--set", "duration=3", "--set", "controller.P=5",
                  "--set", "controller.lambda=10", "--summary", "-")
    code, out, err = _finish(sweep)
    assert code == 0, err
    rows = list(csv.DictReader(csv_path.open(encoding="utf-8")))
    assert len(rows) == 4
    assert list(rows[0])[:4] == ["variant", "run", "controller.P", "controller.lambda"]
    assert [float(r["iae"]) for r in rows] == sorted(float(r["iae"]) for r in rows)
    assert png_path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    code, out, err = _finish(single)
    assert code == 0, err
    summaries = {(5.0, 10.0): json.loads(out)}
    in_process = simulate(load_scenario("paper-fig6", overrides=["duration=3", "controller.P=2", "controller.lambda=15"]))
    summaries[(2.0, 15.0)] = in_process[0].as_dict()
    for (P, lam), summary in summaries.items():
        row = next(r for r in rows if (float(r["controller.P"]), float(r["controller.lambda"])) == (P, lam))
        for name in ("iae", "ise", "final_error", "max_abs_error", "final_kc_hat"):
            assert float(row[name]) == pytest.approx(summary[name], rel=1e-12), name


def test_sweep_of_every_run_matches_simulate(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """--run all varies each [[runs]] entry: with lambda at its value, the rows are simulate's runs."""
    out = tmp_path / "runs.csv"
    assert main(["sweep", "paper-fig6", "--set", "duration=2", "--run", "all", "--grid", "controller.lambda=15",
                 "--grid", "controller.alpha=30", "--out", str(out), "--png", str(tmp_path / "h.png"), "--no-progress"]) == 0
    rows = {r["run"]: r for r in csv.DictReader(out.open(encoding="utf-8"))}
    for summary in simulate(load_scenario("paper-fig6", overrides=[("duration", 2)])):
        assert float(rows[summary.label]["iae"]) == summary.iae
    assert "P = 5" in capsys.readouterr().out


# -- tune -------------------------------------------------------------------------------------

def test_tune_writes_a_loadable_scenario_that_is_no_worse(tmp_path: Path) -> None:
    out = tmp_path / "tuned.toml"
    code, stdout, err = _finish(_cli(
        "tune", "paper-fig6", "--set", "duration=2", "--metric", "iae", "--over", "controller.P,controller.lambda",
        "--bounds", "controller.P=0.5:20,controller.lambda=5:30", "--points", "3", "--iterations", "2",
        "--out", str(out),
    ))
    assert code == 0, err
    tuned = load_scenario(out)
    assert not tuned.run_tables and tuned.name == "paper-fig6-tuned"
    assert 0.5 <= tuned.controller.P <= 20 and 5 <= tuned.controller.lambda_ <= 30
    before = simulate(load_scenario("paper-fig6", overrides=[("duration", 2)]).runs()[0])[0].iae
    after = simulate(tuned)[0].iae
    assert after <= before
    assert f"{after:.6g}" in stdout and f"{before:.6g}" in stdout


def test_tune_rejects_bad_bounds(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["tune", "paper-fig6", "--over", "controller.P", "--bounds", "controller.P=5:1"]) == 2
    assert main(["tune", "paper-fig6", "--over", "controller.kp"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "lo 5 must be less than hi 1" in err[0] and "give --bounds controller.kp" in err[1]


# -- the pieces ---------------------------------------------------------------------------------

def test_grid_values_and_random_points() -> None:
    assert parse_grid("friction.kc=[[0,4],[10,6]], 3.5") == ("friction.kc", [[[0, 4], [10, 6]], 3.5])
    assert parse_grid("controller.scheme=adaptive,sgn") == ("controller.scheme", ["adaptive", "sgn"])
    with pytest.raises(ScenarioError, match="repeated"):
        parse_grid("controller.P=1,1")
    points = expand([("controller.P", [1, 2])], [parse_random("sensor.delay=0:3", integer=True)], n=4, seed=7)
    assert len(points) == 8 and points == expand([("controller.P", [1, 2])], [parse_random("sensor.delay=0:3", integer=True)], n=4, seed=7)
    assert all(isinstance(dict(p)["sensor.delay"], int) and 0 <= dict(p)["sensor.delay"] <= 3 for p in points)


def test_sort_and_filter_rows() -> None:
    rows = [{"run": "base", "controller.P": p, "iae": iae, "final_error": fe}
            for p, iae, fe in ((1, 0.3, -0.2), (2, 0.1, 0.05), (3, float("nan"), 0.1))]
    assert [r["controller.P"] for r in select_rows(rows, sort="iae", filters=[], keys=["controller.P"])] == [2, 1, 3]
    assert [r["controller.P"] for r in select_rows(rows, sort="-iae", filters=[], keys=["controller.P"])] == [1, 2, 3]
    assert [r["controller.P"] for r in select_rows(rows, sort="final_error", filters=[], keys=["controller.P"])] == [2, 3, 1]
    kept = select_rows(rows, sort=None, filters=["iae<0.5", "controller.P>=2"], keys=["controller.P"])
    assert [r["controller.P"] for r in kept] == [2]


_toml_values = st.recursive(
    st.one_of(st.booleans(), st.integers(-2**63, 2**63 - 1), st.floats(allow_nan=False),
              st.text(st.characters(exclude_categories=("Cs",)))),
    lambda inner: st.lists(inner, max_size=4),
    max_leaves=8,
)
_toml_tables = st.recursive(
    st.dictionaries(st.text(min_size=1, max_size=8), _toml_values, max_size=4),
    lambda inner: st.dictionaries(st.text(min_size=1, max_size=8), st.one_of(inner, st.lists(inner, min_size=1, max_size=2)), max_size=3),
    max_leaves=10,
)


@settings(max_examples=60, deadline=None)
@given(table=_toml_tables)
def test_toml_writer_round_trips(table: dict) -> None:
    assert tomllib.loads(dumps(table)) == table


@pytest.mark.parametrize("name", sorted(builtin_scenarios()))
def test_builtin_scenarios_round_trip_through_the_writer(name: str) -> None:
    scenario = load_scenario(name)
    text = dumps(scenario.to_toml_dict())
    again = parse_scenario(tomllib.loads(text), source=name)
    assert again.to_toml_dict() == scenario.to_toml_dict()
    assert [r.controller for r in again.runs()] == [r.controller for r in scenario.runs()]


def test_bench_sweep_prints_both_rates(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "sweep", "--variants", "6", "--duration", "0.2"]) == 0
    figures = json.loads(capsys.readouterr().out)
    assert figures["variants"] == 6 and figures["batch_run_steps_per_s"] > 0 and figures["scalar_steps_per_s"] > 0
    assert figures["first_variant_iae_batch"] == figures["first_variant_iae_scalar"]
    assert figures["ratio"] == pytest.approx(figures["batch_run_steps_per_s"] / figures["scalar_steps_per_s"], rel=0.01)
