"""Algorithm 1 and its baselines: sigma1 (Table II), the update law, the filter, the dead zone."""

from __future__ import annotations


import numpy as np
import pytest
from scipy.integrate import solve_ivp

from afcbench.reference import Reference
from controller import Compensator, CompensatorConfig, ReferenceFilter, Scheme, sgn, sigma1
from plant_emulator import FrictionSchedule, Plant, PlantParameters


@pytest.mark.parametrize(
    ("mode", "velocity", "u", "expected"),
    [
        ("M'1", -0.2, 5.0, -1),
        ("M'2", 0.0, -0.1, -1),
        ("M'3", 0.0, 0.0, 0),
        ("M'4", 0.0, 0.1, 1),
        ("M'5", 0.3, -5.0, 1),
    ],
)
def test_sigma1_modes_of_table_2(mode: str, velocity: float, u: float, expected: int) -> None:
    assert sigma1(velocity, u) == expected, mode
    assert sgn(velocity) == (0 if velocity == 0.0 else expected)


def _config(**changes: object) -> CompensatorConfig:
    base = dict(scheme=Scheme.ADAPTIVE, Ts=1e-3, P=5.0, lambda_=10.0, epsilon=0.0, mass=0.007,
                viscous=0.056, alpha=45.0, filter_reference=False)
    base.update(changes)
    return CompensatorConfig(**base)  # type: ignore[arg-type]


def test_adaptive_pushes_at_rest_where_sgn_does_not() -> None:
    """At rest with an error, S_new adapts and compensates; S_old stays at w = 0."""
    for scheme, moves in ((Scheme.ADAPTIVE, True), (Scheme.SGN, False)):
        c = Compensator(_config(scheme=scheme), reference=Reference([[0.0, 0.1]]))
        for k in range(100):
            c.step(k * 1e-3, 0.0, 0.0)
        assert (c.kc_hat > 0.0) is moves
        assert (c.compensation > 0.0) is moves
        assert c.u == pytest.approx(c.u_nominal + c.compensation)


def test_trapezoidal_update_law() -> None:
    """kc_hat[k] = kc_hat[k-1] + Ts/2 (rate[k-1] + rate[k]) with rate = P sigma1 (e' + lambda e)."""
    c = Compensator(_config(), reference=Reference([[0.0, 0.2]]))
    expected = 0.0
    previous_rate = 0.0
    for k in range(50):
        position = 0.001 * k
        velocity = 0.05 if k % 7 else 0.0
        c.step(k * 1e-3, position, velocity)
        e = 0.2 - position
        u = c.u_nominal
        rate = 5.0 * sigma1(velocity, u) * (-velocity + 10.0 * e)
        expected = max(0.0, expected + 0.5e-3 * (previous_rate + rate))
        previous_rate = rate
        assert c.kc_hat == pytest.approx(expected, abs=1e-15)


def test_kc_hat_never_negative() -> None:
    c = Compensator(_config(P=1e4), reference=Reference([[0.0, 0.0]]))
    for k in range(200):
        c.step(k * 1e-3, 0.0, 0.3)  # moving forward past the reference: rate < 0
        assert c.kc_hat >= 0.0
    assert c.kc_hat == 0.0


def test_dead_zone_freezes_adaptation_and_compensation() -> None:
    c = Compensator(_config(epsilon=0.01, kc_hat0=3.0), reference=Reference([[0.0, 1.0]]))
    c.step(0.0, 0.995, 0.0)
    assert c.compensation == 0.0 and c.sigma == 0 and c.kc_hat == 3.0
    c.step(1e-3, 0.98, 0.0)  # outside the zone
    assert c.compensation > 0.0 and c.sigma == 1
    # Not on a moving reference: the dead zone needs q_d' == 0.
    moving = Compensator(_config(epsilon=0.01, kc_hat0=3.0), reference=Reference([[0.0, 1.0], [10.0, 2.0]]))
    moving.step(0.0, 0.999, 0.1)
    assert moving.compensation == pytest.approx(3.0, abs=1e-3)
    assert moving.sigma == 1


def test_nominal_law_gains_from_poles() -> None:
    kp, kd, ki = _config().gains
    assert kp == pytest.approx(0.007 * 450.0)
    assert kd == pytest.approx(0.007 * 55.0 - 0.056)
    c = Compensator(_config(scheme=Scheme.NONE), reference=Reference([[0.0, 0.0], [1.0, 1.0]]))
    c.step(0.5, 0.4, 0.9)
    assert c.u_nominal == pytest.approx(kp * 0.1 + kd * (1.0 - 0.9) + 0.056 * 1.0)
    complex_poles = _config(alpha=None, omega=30.0, zeta=0.9)
    assert complex_poles.poles == pytest.approx((54.0, 900.0))


def test_parameter_change_between_samples_keeps_state() -> None:
    c = Compensator(_config(filter_reference=True), reference=Reference([[0.0, 0.0], [0.0, 1.0]]))
    for k in range(30):
        c.step(k * 1e-3, 0.0, 0.0)
    kc_hat, filtered = c.kc_hat, c.reference_filtered
    c.set_params(scheme="sgn", P=50.0, lambda_=20.0, epsilon=0.02)
    c.step(30e-3, 0.0, 0.0)
    assert c.kc_hat == pytest.approx(kc_hat, abs=1e-12)  # sgn at rest: no rate, no jump
    assert abs(c.reference_filtered - filtered) < 0.05  # the filter moves on, it does not restart
    with pytest.raises(ValueError):
        c.set_params(gain=3.0)


@pytest.mark.parametrize("points", [
    [[0.0, 0.0], [0.0, 1.0]],                           # a step
    [[0.0, 0.0], [0.3, 0.6], [0.5, 0.6], [0.9, -0.2]],  # ramps and a hold, breakpoints on samples
])
def test_reference_filter_is_exact(points: list[list[float]]) -> None:
    """The discretised eq. (48) matches the continuous filter at every sample to 1e-9."""
    a1, a0, Ts, n = 45.0, 450.0, 1e-2, 100
    reference = Reference(points)
    flt = ReferenceFilter(a1=a1, a0=a0, Ts=Ts, reference=0.0, slope=0.0)
    z = np.array([0.0, 0.0])
    for k in range(n):
        assert flt.output == pytest.approx(z[0], abs=1e-9)
        assert flt.velocity == pytest.approx(z[1], abs=1e-9)
        t0 = k * Ts
        r0, dr = reference.at(t0)  # one linear piece of the reference over the sample

        def rhs(t: float, y: np.ndarray, r0: float = r0, dr: float = dr, t0: float = t0) -> list[float]:
            r = r0 + dr * (t - t0)
            return [y[1], -a0 * y[0] - a1 * y[1] + a0 * r + a1 * dr]

        z = solve_ivp(rhs, (t0, t0 + Ts), z, method="DOP853", rtol=1e-13, atol=1e-14).y[:, -1]
        flt.advance(r0, dr)


def test_integral_scheme_removes_offset_slowly() -> None:
    c = Compensator(_config(scheme=Scheme.INTEGRAL, ki=2.0), reference=Reference([[0.0, 0.1]]))
    for k in range(1000):
        c.step(k * 1e-3, 0.0, 0.0)
    # integral of e = 0.1 over 0.999 s, trapezoid from a zero start
    assert c.compensation == pytest.approx(2.0 * 0.1 * (0.999 + 0.0005), rel=1e-9)
    assert c.kc_hat == 0.0


def test_lyapunov_function_does_not_increase_in_same_mode() -> None:
    """Eq. (25) along a sliding trajectory (sigma1 = sigma0 = 1 throughout), eq. (35)."""
    m, b, alpha, lam, P, kc = 0.007, 0.056, 45.0, 10.0, 5.0, 2.0
    Ts = 1e-5
    config = CompensatorConfig(scheme=Scheme.ADAPTIVE, Ts=Ts, P=P, lambda_=lam, epsilon=0.0, mass=m,
                               viscous=b, alpha=alpha, filter_reference=False, kc_hat0=1.7)
    slope = 2.0
    reference = Reference([[0.0, 0.05], [10.0, 0.05 + 10.0 * slope]])  # a ramp: x_d'' = 0
    c = Compensator(config, reference=reference)
    plant = Plant(PlantParameters.mass(m=m, b=b), friction=FrictionSchedule(kc), velocity=slope)
    M = np.array([[0.5 * (lam**2 + 2 * alpha * lam), 0.5 * lam, 0.0], [0.5 * lam, 0.5, 0.0], [0.0, 0.0, 1 / (2 * P * m)]])
    values = []
    for k in range(20_000):
        t = k * Ts
        u = c.step(t, plant.position, plant.velocity)
        r, dr = reference.at(t)
        x = np.array([r - plant.position, dr - plant.velocity, kc - c.kc_hat])
        values.append(float(x @ M @ x))
        assert plant.velocity > 0.0  # same mode all along
        plant.advance(t + Ts, u)
    values = np.array(values)
    increase = np.max(np.diff(values))
    assert values[-1] < 0.5 * values[0]  # it converges
    assert increase <= 1e-6 * values[0]  # non-increasing up to discretisation
