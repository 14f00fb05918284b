"""The exact hybrid friction plant: Table I modes, stiction, break-away, reversals."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from plant_emulator import FrictionSchedule, Plant, PlantParameters, friction_force, sigma0

SERVO = PlantParameters.servo(km=17.8, tau=0.124)
MASS = PlantParameters.mass(m=0.007, b=0.056)
FREE_MASS = PlantParameters.mass(m=0.5, b=0.0)


# -- Table I: the five modes of sigma0 --------------------------------------------------

@pytest.mark.parametrize(
    ("mode", "velocity", "u", "expected"),
    [
        ("M1 sliding backward", -0.3, 10.0, -1.0),
        ("M2 break-away backward", 0.0, -4.5, -1.0),
        ("M3 stiction", 0.0, 2.0, 0.5),
        ("M3 stiction at the bound", 0.0, -4.0, -1.0),
        ("M4 break-away forward", 0.0, 4.5, 1.0),
        ("M5 sliding forward", 0.2, -10.0, 1.0),
    ],
)
def test_sigma0_modes_of_table_1(mode: str, velocity: float, u: float, expected: float) -> None:
    assert sigma0(velocity, u, 4.0) == expected, mode


def test_friction_force_balances_input_at_rest() -> None:
    assert friction_force(0.0, 3.9, 4.0) == 3.9
    assert friction_force(0.0, 4.1, 4.0) == 4.0
    assert friction_force(-1e-12, 0.0, 4.0) == -4.0


# -- stiction ----------------------------------------------------------------------------

def test_rest_is_held_exactly_over_1e5_steps() -> None:
    plant = Plant(SERVO, friction=FrictionSchedule(4.0), position=0.25)
    Ts = 1e-4
    for k in range(100_000):
        u = 4.0 * math.sin(0.001 * k)  # |u| <= kc, changing every step
        plant.advance((k + 1) * Ts, u)
        assert plant.velocity == 0.0
    assert plant.position == 0.25  # bit for bit
    assert plant.stuck


@settings(max_examples=200, deadline=None)
@given(
    kc=st.floats(min_value=0.0, max_value=50.0),
    fraction=st.floats(min_value=-1.0, max_value=1.0),
    h=st.floats(min_value=1e-6, max_value=1.0),
    position=st.floats(min_value=-100.0, max_value=100.0),
)
def test_stiction_holds_for_every_input_within_kc(kc: float, fraction: float, h: float, position: float) -> None:
    for parameters in (SERVO, MASS, FREE_MASS):
        plant = Plant(parameters, friction=FrictionSchedule(kc), position=position)
        plant.advance(h, fraction * kc)
        assert plant.position == position and plant.velocity == 0.0


@pytest.mark.parametrize("parameters", [SERVO, MASS, FREE_MASS], ids=["servo", "mass", "undamped mass"])
@pytest.mark.parametrize("direction", [1.0, -1.0])
def test_breaks_away_only_when_input_exceeds_kc(parameters: PlantParameters, direction: float) -> None:
    plant = Plant(parameters, friction=FrictionSchedule(4.0))
    plant.advance(0.01, direction * 4.0)
    assert plant.velocity == 0.0 and plant.position == 0.0
    plant.advance(0.02, direction * 4.001)
    assert plant.velocity * direction > 0.0
    assert plant.position * direction > 0.0


# -- exact motion -----------------------------------------------------------------------

def _sliding(parameters: PlantParameters, x0: float, v0: float, drive: float, t: float) -> tuple[float, float]:
    """Closed form of v' = drive - damping*v from (x0, v0)."""
    c = parameters.damping
    if c == 0.0:
        return x0 + v0 * t + 0.5 * drive * t * t, v0 + drive * t
    v_inf = drive / c
    return x0 + v_inf * t + (v0 - v_inf) * (1.0 - math.exp(-c * t)) / c, v_inf + (v0 - v_inf) * math.exp(-c * t)


@pytest.mark.parametrize("parameters", [SERVO, MASS, FREE_MASS], ids=["servo", "mass", "undamped mass"])
def test_velocity_reversal_inside_one_step_matches_closed_form(parameters: PlantParameters) -> None:
    """Moving forward, a strong backward input: stop inside the step, then slide back."""
    kc, u, v0 = 2.0, -7.0, 0.8
    h = 0.05
    gain, c = parameters.gain, parameters.damping
    # Phase 1: forward sliding with friction +kc until v = 0.
    drive1 = gain * (u - kc)
    if c == 0.0:
        t_stop = -v0 / drive1
    else:
        v_inf = drive1 / c
        t_stop = math.log((v0 - v_inf) / -v_inf) / c
    assert 0.0 < t_stop < h
    x1, v1 = _sliding(parameters, 0.0, v0, drive1, t_stop)
    assert abs(v1) < 1e-9
    # Phase 2: |u| > kc, so it breaks away backward with friction -kc.
    x2, v2 = _sliding(parameters, x1, 0.0, gain * (u + kc), h - t_stop)

    plant = Plant(parameters, friction=FrictionSchedule(kc), velocity=v0)
    plant.advance(h, u)
    assert plant.position == pytest.approx(x2, abs=1e-9)
    assert plant.velocity == pytest.approx(v2, abs=1e-9)
    assert plant.velocity < 0.0


def test_stops_inside_a_step_and_sticks() -> None:
    """Sliding into |u| <= kc: stops at the crossing and stays there exactly."""
    plant = Plant(SERVO, friction=FrictionSchedule(4.0), velocity=0.5)
    plant.advance(0.2, 1.0)
    drive = SERVO.gain * (1.0 - 4.0)
    v_inf = drive / SERVO.damping
    t_stop = math.log((0.5 - v_inf) / -v_inf) / SERVO.damping
    x_stop, _ = _sliding(SERVO, 0.0, 0.5, drive, t_stop)
    assert plant.velocity == 0.0
    assert plant.position == pytest.approx(x_stop, abs=1e-12)
    held = plant.position
    plant.advance(1.0, -3.0)
    assert plant.position == held


def test_one_large_step_equals_many_small_steps() -> None:
    """Event location, not step size, decides the motion."""
    program = [(0.0, 6.0), (0.3, -1.0), (0.9, -6.5), (1.4, 2.0)]
    coarse = Plant(SERVO, friction=FrictionSchedule(4.0))
    fine = Plant(SERVO, friction=FrictionSchedule(4.0))
    for (t0, u), (t1, _) in zip(program, program[1:] + [(2.0, 0.0)]):
        coarse.advance(t1, u)
        n = 1000
        for i in range(1, n + 1):
            fine.advance(t0 + (t1 - t0) * i / n, u)
    assert fine.position == pytest.approx(coarse.position, abs=1e-9)
    assert fine.velocity == pytest.approx(coarse.velocity, abs=1e-9)


def test_friction_steps_are_events_inside_a_step() -> None:
    """kc drops from 6 to 2 at t = 0.05 inside one 0.1 s step: break-away at exactly 0.05."""
    plant = Plant(SERVO, friction=FrictionSchedule([[0.0, 6.0], [0.05, 2.0]]))
    plant.advance(0.1, 4.0)
    x, v = _sliding(SERVO, 0.0, 0.0, SERVO.gain * (4.0 - 2.0), 0.05)
    assert plant.position == pytest.approx(x, abs=1e-12)
    assert plant.velocity == pytest.approx(v, abs=1e-12)


def test_friction_lever_changes_level_from_now() -> None:
    schedule = FrictionSchedule([[0.0, 4.0], [10.0, 6.0]])
    schedule.set_level(1.5, at=3.0)
    assert schedule.level_at(2.9) == 4.0
    assert schedule.level_at(3.0) == 1.5
    assert schedule.level_at(20.0) == 1.5
    with pytest.raises(ValueError):
        schedule.set_level(-1.0, at=4.0)
    with pytest.raises(ValueError):
        schedule.set_level(math.nan, at=4.0)


def test_input_saturation() -> None:
    plant = Plant(PlantParameters.servo(km=7.87, tau=0.011, u_limit=1.0), friction=FrictionSchedule(0.0))
    plant.advance(1.0, 50.0)
    assert plant.u == 1.0
    assert plant.velocity == pytest.approx(7.87, rel=1e-6)  # km * u_limit at steady state
