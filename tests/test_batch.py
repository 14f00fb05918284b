"""The batch engine against the scalar controller and plant, run by run and sample by sample."""

from __future__ import annotations

import math
import zlib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from afcbench.batch import make_variants, simulate_batch, sweep_sources
from afcbench.batch_metrics import reference_steps
from afcbench.scenario import Scenario, load_scenario
from afcbench.simulate import build_loop, simulate_run
from plant_emulator import FrictionSchedule, Plant, PlantParameters
from plant_emulator.batch import FrictionScheduleBatch, PlantBatch

TOLERANCE = 1e-9  # equal bit for bit where the exponentials are math's (see plant_emulator/batch.py)
SCHEMES = ("adaptive", "sgn", "none", "integral")


def _scalar_trace(scenario: Scenario) -> dict[str, np.ndarray]:
    """Every sample of the scalar loop, as simulate_run drives it."""
    emulated, controller = build_loop(scenario)
    plant = emulated.plant
    Ts = scenario.controller.Ts
    n = int(round(scenario.duration / Ts))
    out = {name: np.empty(n + 1) for name in ("position", "velocity", "kc_hat", "u", "kc")}
    for k in range(n + 1):
        position, velocity = emulated.sample()
        u = controller.step(k * Ts, position, velocity)
        for name, value in (("position", plant.position), ("velocity", plant.velocity),
                            ("kc_hat", controller.kc_hat), ("u", u), ("kc", plant.friction_level)):
            out[name][k] = value
        if k < n:
            plant.advance((k + 1) * Ts, u)
    return out


def _random_assignments(rng: np.random.Generator, count: int, extra: list[tuple[str, object]]) -> list[tuple]:
    result = []
    for i in range(count):
        result.append((
            ("controller.scheme", SCHEMES[i % len(SCHEMES)]),
            ("controller.P", float(rng.uniform(0.5, 20.0))),
            ("controller.lambda", float(rng.uniform(5.0, 30.0))),
            *extra[i % len(extra)],
        ))
    return result


# Each case: one vector of variants mixing schemes and settings that may differ inside it.
CASES = {
    # the servo: friction steps at times that fall inside a sample, saturation on some runs,
    # and a different motor (another damping) in the same vector
    "servo": ("paper-fig6", [("duration", 4.0), ("friction.kc", [[0.0, 4.0], [1.53337, 6.0], [3.20004, 2.0]])],
              [[], [("plant.u_limit", 12.0)], [("plant.tau", 0.08), ("plant.u_limit", 15.0)], [("controller.filter_reference", False)]]),
    # the mass of eq. (1): a kc step, and one run without viscous friction (b = 0, a parabola)
    "mass": ("paper-fig4", [("duration", 5.5)],
             [[], [("plant.b", 0.0)], [("controller.epsilon", 0.01)], [("friction.kc", 4.0)]]),
    # the Dynamixel: saturation at 1, encoder quantisation with seeded noise, difference and delay
    "dynamixel": ("paper-fig11", [("duration", 20.0)],
                  [[], [("sensor.velocity", "difference"), ("sensor.seed", 3)], [("sensor.delay", 2), ("sensor.noise_std", 0.0)],
                   [("sensor.quantization", 0.0), ("sensor.noise_std", 0.003), ("sensor.seed", 5)]]),
}


@pytest.fixture(scope="module", params=sorted(CASES))
def case(request: pytest.FixtureRequest) -> tuple[list[Scenario], object]:
    name, overrides, extras = CASES[request.param]
    rng = np.random.default_rng(zlib.crc32(request.param.encode()))
    base = load_scenario(name, overrides=overrides)
    variants = make_variants(sweep_sources(base), _random_assignments(rng, 12, extras))
    scenarios = [v.scenario for v in variants]
    sample = sorted(rng.choice(len(scenarios), size=4, replace=False).tolist())
    sample = sorted(set(sample) | {0, 1, 2, 3})  # every scheme at least once
    return scenarios, (sample, simulate_batch(scenarios, trace=sample))


def test_batch_follows_the_scalar_loop_sample_by_sample(case) -> None:
    scenarios, (sample, result) = case
    for i in sample:
        scalar = _scalar_trace(scenarios[i])
        batch = result.traces[i]
        for name in ("position", "velocity", "kc_hat", "u"):
            difference = np.max(np.abs(getattr(batch, name) - scalar[name]))
            assert difference <= TOLERANCE, f"run {i} ({scenarios[i].controller.scheme}): {name} off by {difference:g}"


def test_batch_metrics_equal_simulate_run(case) -> None:
    scenarios, (sample, result) = case
    for i in sample[:4]:
        summary = simulate_run(scenarios[i])
        metrics = result.metrics[i]
        assert metrics.samples == summary.samples
        for name in ("iae", "ise", "final_error", "max_abs_error", "final_kc_hat", "final_kc"):
            assert getattr(metrics, name) == pytest.approx(getattr(summary, name), rel=1e-12, abs=1e-12), name


def test_metrics_from_their_definitions(case) -> None:
    """stuck_time, kc_hat_error and settling recomputed from the scalar trace, by brute force."""
    scenarios, (sample, result) = case
    i = sample[0]
    scenario = scenarios[i]
    scalar = _scalar_trace(scenario)
    Ts = scenario.controller.Ts
    n = len(scalar["u"]) - 1
    metrics = result.metrics[i]
    held = (scalar["velocity"][:n] == 0.0) & (np.abs(scalar["u"][:n]) <= scalar["kc"][:n])
    assert metrics.stuck_time == pytest.approx(held.sum() * Ts, rel=1e-12)
    moving = scalar["velocity"] != 0.0
    assert metrics.kc_hat_error == pytest.approx(np.mean(np.abs(scalar["kc_hat"] - scalar["kc"])[moving]), rel=1e-9)
    error = result.traces[i].error
    t = np.arange(n + 1) * Ts
    for step, (time, settling) in zip(reference_steps(scenario.reference.points, repeat=False, duration=scenario.duration),
                                      metrics.settling):
        band = max(0.02 * abs(step.height), scenario.controller.epsilon)
        window = (t >= step.time) & (t < step.hold_end)
        outside = np.flatnonzero(window & (np.abs(error) > band))
        if not outside.size:
            expected = t[window][0] - step.time
        elif outside[-1] == np.flatnonzero(window)[-1]:
            expected = math.inf
        else:
            expected = t[outside[-1] + 1] - step.time
        assert settling == pytest.approx(expected, abs=1e-12), f"step at {time}"


def test_groups_keep_the_order_and_workers_agree() -> None:
    """Different Ts or durations make separate vectors; jobs=2 over small chunks gives the same."""
    base = load_scenario("paper-fig3", overrides=[("duration", 1.0)])
    assignments = [(("controller.Ts", Ts), ("controller.P", P)) for Ts in (1e-4, 2e-4) for P in (1.0, 5.0, 9.0)]
    assignments.append((("duration", 0.5), ("controller.P", 5.0)))
    scenarios = [v.scenario for v in make_variants(sweep_sources(base), assignments)]
    alone = [simulate_run(s) for s in scenarios]
    one = simulate_batch(scenarios)
    two = simulate_batch(scenarios, jobs=2, max_vector=2)
    assert one.vectors == 3 and two.vectors == 5
    for s, a, b in zip(alone, one.metrics, two.metrics):
        assert (a.iae, a.samples) == (s.iae, s.samples) == (b.iae, b.samples)


def test_reference_steps_of_paper_fig6() -> None:
    points = load_scenario("paper-fig6").reference.points
    steps = [(s.time, s.height, s.hold_end) for s in reference_steps(points, repeat=False, duration=26.0)]
    assert steps == [(1.0, 2.0, 4.0), (15.0, -1.5, 17.0), (23.0, 1.5, math.inf)]
    repeated = reference_steps([[0, 0], [1, 0], [1, 1], [2, 1]], repeat=True, duration=5.0)
    assert [(s.time, s.height) for s in repeated[:3]] == [(1.0, 1.0), (2.0, -1.0), (3.0, 1.0)]


# -- the plant alone: every event against the scalar plant -----------------------------------

_state = st.tuples(
    st.floats(-1.0, 1.0),                                   # position
    st.one_of(st.just(0.0), st.floats(-3.0, 3.0)),           # velocity: often at rest
    st.floats(-20.0, 20.0),                                  # u
    st.floats(0.0, 10.0),                                    # kc
    st.sampled_from([(17.8 / 0.124, 1 / 0.124), (1 / 0.007, 8.0), (2.0, 0.0), (715.0, 90.9)]),  # gain, damping
)


@settings(max_examples=150, deadline=None)
@given(states=st.lists(_state, min_size=1, max_size=12), h=st.floats(1e-6, 0.05), u_limit=st.sampled_from([None, 8.0]))
def test_plant_batch_advance_equals_the_scalar_plant(states, h, u_limit) -> None:
    """Stiction, break-away, a stop inside the step: per body as the scalar plant, to 1e-12."""
    parameters = [PlantParameters(gain=g, damping=d, u_limit=u_limit) for *_, (g, d) in states]
    batch = PlantBatch(parameters, friction=FrictionScheduleBatch([kc for *_, kc, _ in states]),
                       position=[s[0] for s in states], velocity=[s[1] for s in states])
    batch.advance(h, np.array([s[2] for s in states]))
    for i, (x, v, u, kc, _) in enumerate(states):
        plant = Plant(parameters[i], friction=FrictionSchedule(kc), position=x, velocity=v)
        plant.advance(h, u)
        assert batch.position[i] == pytest.approx(plant.position, abs=1e-12)
        assert batch.velocity[i] == pytest.approx(plant.velocity, abs=1e-12)
        if v == 0.0 and abs(plant.saturate(u)) <= kc:
            assert (batch.position[i], batch.velocity[i]) == (x, 0.0)  # held exactly


def test_friction_steps_split_each_loop_where_its_own_step_is() -> None:
    schedules = [[[0.0, 1.0], [0.00015, 3.0]], 2.0, [[0.0, 0.5], [0.00012, 0.7], [0.00012, 9.0], [0.00018, 1.0]]]
    friction = FrictionScheduleBatch(schedules)
    assert friction.level_at(0.00012).tolist() == [1.0, 2.0, 9.0]
    assert friction.next_change_after(0.0001) == 0.00012
    assert friction.breakpoints(0.0001, 0.0002).tolist() == [[0.00015, 0.0002], [0.0002, 0.0002], [0.00012, 0.00018]]
    parameters = [PlantParameters.servo(km=17.8, tau=0.124)] * 3
    batch = PlantBatch(parameters, friction=friction, position=[0.0] * 3, velocity=[0.5, 0.0, -0.2])
    scalars = [Plant(p, friction=FrictionSchedule(s), velocity=v) for p, s, v in zip(parameters, schedules, [0.5, 0.0, -0.2])]
    for k in range(4):
        u = np.array([2.5, 2.1, -0.8])
        batch.advance((k + 1) * 1e-4, u)
        for i, plant in enumerate(scalars):
            plant.advance((k + 1) * 1e-4, float(u[i]))
            assert (batch.position[i], batch.velocity[i]) == pytest.approx((plant.position, plant.velocity), abs=1e-15)
    assert batch.friction_level.tolist() == [3.0, 2.0, 1.0]
