"""The paper's closed-loop results, offline, on the real simulate path."""

from __future__ import annotations

from pathlib import Path

import pytest

from afcbench.scenario import load_scenario
from afcbench.simulate import build_loop, simulate

HOLDS = Path(__file__).parent / "scenarios" / "servo-holds.toml"
HOLD_ENDS = (5.999, 11.999, 19.999, 25.999, 29.999)  # just before the reference moves again
RAMP_ENDS = (9.999, 15.999, 22.999)                    # just before a ramp stops


def _trace(scheme: str) -> dict[float, tuple[float, float, float, float]]:
    """(error, kc_hat, kc, kp) at the marked instants of the servo-holds scenario."""
    scenario = load_scenario(HOLDS, overrides=[f'controller.scheme="{scheme}"'])
    emulated, controller = build_loop(scenario)
    plant = emulated.plant
    Ts = scenario.controller.Ts
    marks = {int(round(t / Ts)): t for t in HOLD_ENDS + RAMP_ENDS}
    n = int(round(scenario.duration / Ts))
    kp = controller.config.gains[0]
    trace = {}
    for k in range(n + 1):
        position, velocity = emulated.sample()
        u = controller.step(k * Ts, position, velocity)
        if k in marks:
            trace[marks[k]] = (controller.reference - plant.position, controller.kc_hat, plant.friction_level, kp)
        if k < n:
            plant.advance((k + 1) * Ts, u)
    return trace


@pytest.fixture(scope="module")
def traces() -> dict[str, dict[float, tuple[float, float, float, float]]]:
    return {scheme: _trace(scheme) for scheme in ("adaptive", "sgn", "none")}


def test_adaptive_ends_every_hold_inside_the_dead_zone(traces) -> None:
    epsilon = 0.01
    for t in HOLD_ENDS:
        error = traces["adaptive"][t][0]
        assert abs(error) <= epsilon * (1 + 1e-4), f"t = {t}: |e| = {abs(error)}"


def test_adaptive_kc_hat_within_5_percent_after_motion(traces) -> None:
    for t in RAMP_ENDS:
        _, kc_hat, kc, _ = traces["adaptive"][t]
        assert kc_hat == pytest.approx(kc, rel=0.05), f"t = {t}"


@pytest.mark.parametrize("scheme", ["sgn", "none"])
def test_baselines_keep_the_error_friction_predicts(traces, scheme: str) -> None:
    """At rest the body stops anywhere |kp e| <= kc: an error up to kc/kp stays."""
    errors = []
    for t in HOLD_ENDS:
        error, _, kc, kp = traces[scheme][t]
        assert 0.01 < abs(error) <= kc / kp + 1e-9, f"{scheme} t = {t}: e = {error}, kc/kp = {kc / kp}"
        errors.append(abs(error))
    assert max(errors) > 0.5  # a large steady-state error somewhere, as in the paper's Fig. 8


def test_paper_fig3_new_scheme_moves_long_before_old() -> None:
    scenario = load_scenario("paper-fig3")
    starts = {}
    for run in scenario.runs():
        emulated, controller = build_loop(run)
        plant = emulated.plant
        Ts = run.controller.Ts
        for k in range(int(12.0 / Ts)):
            position, velocity = emulated.sample()
            u = controller.step(k * Ts, position, velocity)
            plant.advance((k + 1) * Ts, u)
            if plant.position > 1e-3:
                starts[run.controller.scheme] = k * Ts
                break
    assert starts["adaptive"] < 1.5
    assert starts["sgn"] > 9.0  # when kp*e alone reaches kc = 8, as the paper says (t ~ 10)


def test_paper_fig6_larger_P_converges_faster() -> None:
    summaries = simulate(load_scenario("paper-fig6"))
    by_label = {s.label: s for s in summaries}
    assert by_label["P = 5"].iae < by_label["P = 2"].iae
    for s in summaries:
        assert abs(s.final_error) <= 0.01 * (1 + 1e-4)
        assert s.final_kc == 2.0


def test_paper_fig11_compensator_beats_pd_on_the_dynamixel() -> None:
    summaries = {s.scheme: s for s in simulate(load_scenario("paper-fig11"))}
    assert summaries["adaptive"].iae < 0.5 * summaries["none"].iae


@pytest.mark.parametrize("name", ["paper-fig3", "paper-fig4", "paper-fig6", "paper-fig7", "paper-fig11", "servo-bench"])
def test_builtin_scenarios_run(name: str) -> None:
    """Every built-in scenario is a smoke test: it loads, runs (shortened) and stays finite."""
    scenario = load_scenario(name, overrides=[("duration", 2.0)])
    for summary in simulate(scenario):
        assert summary.samples > 100
        assert summary.max_abs_error < 10.0
