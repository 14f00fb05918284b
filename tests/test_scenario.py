"""Scenario files: validation that names the key, overrides, runs, built-ins."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from afcbench.errors import ScenarioError
from afcbench.scenario import builtin_scenarios, load_scenario, parse_override

GOOD = """
duration = 5.0
[plant]
model = "servo"
[friction]
kc = 4.0
[reference]
points = [[0, 0], [1, 0], [1, 1]]
[controller]
scheme = "adaptive"
Ts = 0.001
alpha = 30.0
lambda = 15.0
P = 2.0
epsilon = 0.01
"""


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "s.toml"
    path.write_text(text)
    return path


def test_good_file_loads_with_defaults(tmp_path: Path) -> None:
    s = load_scenario(_write(tmp_path, GOOD))
    assert s.plant.km == 17.8 and s.plant.tau == 0.124 and s.plant.u_limit is None
    assert s.friction.kc == ((0.0, 4.0),)
    assert s.controller.poles == (45.0, 450.0)
    assert s.sensor.noise_std == 0.0
    assert s.runs() == [s]


@pytest.mark.parametrize(
    ("change", "key"),
    [
        (lambda t: t.replace('Ts = 0.001', 'Ts = -0.001'), "controller.Ts"),
        (lambda t: t.replace('scheme = "adaptive"', 'scheme = "magic"'), "controller.scheme"),
        (lambda t: t.replace('P = 2.0', 'P = "two"'), "controller.P"),
        (lambda t: t.replace('duration = 5.0\n', ''), "duration"),
        (lambda t: t.replace('kc = 4.0', 'kc = -4.0'), "friction.kc"),
        (lambda t: t.replace('kc = 4.0', 'kc = [[0, 4], [2, -1]]'), "friction.kc[1][1]"),
        (lambda t: t.replace('model = "servo"', 'model = "servo"\nkm = 0'), "plant.km"),
        (lambda t: t.replace('model = "servo"', 'model = "servo"\nm = 0.1'), "plant.m"),
        (lambda t: t.replace('model = "servo"', 'model = "servo"\nkmm = 1'), "plant.kmm"),
        (lambda t: t.replace('points = [[0, 0], [1, 0], [1, 1]]', 'points = [[1, 0], [0, 1]]'), "reference.points[1]"),
        (lambda t: t.replace('alpha = 30.0\n', ''), "controller.alpha"),
        (lambda t: t + '[sensor]\ndelay = 1.5\n', "sensor.delay"),
        (lambda t: t + '[[runs]]\ncontroller.P = -1\n', "runs[0]"),
        (lambda t: t + 'colour = "red"\n', "colour"),
    ],
)
def test_bad_files_name_the_key(tmp_path: Path, change, key: str) -> None:
    with pytest.raises(ScenarioError) as info:
        load_scenario(_write(tmp_path, change(GOOD)))
    assert key in str(info.value)


def test_not_toml_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario(_write(tmp_path, "duration = = 3"))
    with pytest.raises(ScenarioError, match="does not exist"):
        load_scenario(tmp_path / "missing.toml")
    with pytest.raises(ScenarioError, match="no built-in scenario named 'paper-fig99'"):
        load_scenario("paper-fig99")


def test_overrides_parse_toml_values() -> None:
    assert parse_override("controller.P=5") == ("controller.P", 5)
    assert parse_override("controller.scheme=sgn") == ("controller.scheme", "sgn")
    assert parse_override('friction.kc=[[0, 1], [2, 3]]') == ("friction.kc", [[0, 1], [2, 3]])
    with pytest.raises(ScenarioError):
        parse_override("controller.P")


def test_overrides_win_over_runs() -> None:
    s = load_scenario("paper-fig6", overrides=["controller.P=7", "controller.scheme=sgn"])
    assert [r.controller.P for r in s.runs()] == [7.0, 7.0]
    assert all(r.controller.scheme == "sgn" for r in s.runs())
    with pytest.raises(ScenarioError, match="controller.Ts"):
        load_scenario("paper-fig6", overrides=["controller.Ts=0"])


def test_runs_expand_with_labels() -> None:
    runs = load_scenario("paper-fig6").runs()
    assert [r.label for r in runs] == ["P = 2", "P = 5"]
    assert [r.controller.P for r in runs] == [2.0, 5.0]
    assert all(r.friction.kc == ((0.0, 4.0), (10.5, 6.0), (18.0, 2.0)) for r in runs)


def test_builtins_are_listed() -> None:
    names = builtin_scenarios()
    for name in ("paper-fig3", "paper-fig4", "paper-fig6", "paper-fig7", "paper-fig11", "servo-bench"):
        assert name in names and names[name]


def test_cli_bad_scenario_one_line_and_nonzero_exit(tmp_path: Path) -> None:
    path = _write(tmp_path, GOOD.replace('Ts = 0.001', 'Ts = -1.0'))
    result = subprocess.run([sys.executable, "-m", "afcbench.cli", "simulate", str(path)],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode != 0
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "controller.Ts" in lines[0] and "Traceback" not in result.stderr
