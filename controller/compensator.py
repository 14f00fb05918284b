"""Algorithm 1 of the paper and its baselines, as a pure, clock-free object.

:class:`Compensator` takes one measurement per sample (time, position, velocity) and
returns the total input ``u_c``. It does no I/O and never sleeps: offline runs, the
real-time controller process, the lockstep bench and the tests all drive this object.

Schemes (SPEC §2):

- ``adaptive``: ``w = kc_hat * sigma1(velocity, u)`` (eq. 8-9), ``kc_hat`` from the
  update law (eq. 10) integrated with the trapezoidal rule (eq. 43), the dead zone of
  Algorithm 1 and ``kc_hat >= 0``;
- ``sgn``: the same with ``sgn(velocity)`` (eq. 42), the paper's S_old;
- ``integral``: the nominal PD plus integral action ``w = ki * integral(e)``;
- ``none``: the nominal controller alone.

The nominal law is ``u = kp*e + kd*e' + b*q_d'`` on the raw reference (eq. 5/47); the
compensator's errors use the reference filtered by eq. (48) when ``filter_reference``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from enum import Enum
from typing import Any

from afcbench.messages import PlantCommand, Telemetry
from afcbench.reference import Reference
from afcbench.scenario import Scenario, nominal_poles
from controller.reference_filter import ReferenceFilter

__all__ = ["Compensator", "CompensatorConfig", "Scheme", "sigma1", "sgn"]


class Scheme(str, Enum):
    ADAPTIVE = "adaptive"
    SGN = "sgn"
    INTEGRAL = "integral"
    NONE = "none"


def sigma1(velocity: float, u: float) -> int:
    """The compensator's signum, eq. (8): not zero at rest while the controller pushes."""
    if velocity > 0.0:
        return 1
    if velocity < 0.0:
        return -1
    if u > 0.0:
        return 1
    if u < 0.0:
        return -1
    return 0


def sgn(velocity: float) -> int:
    """The standard signum, eq. (42): zero at rest whatever the controller does."""
    return (velocity > 0.0) - (velocity < 0.0)


@dataclass(frozen=True, kw_only=True)
class CompensatorConfig:
    """Everything the controller knows: tuning, sample period and the nominal model.

    Poles: real ``-alpha, -lambda`` (then ``a1 = alpha + lambda``, ``a0 = alpha*lambda``)
    or complex from ``omega``/``zeta`` (then lambda is only the update law's).
    ``kp``/``kd`` default to ``m*a0`` and ``m*a1 - b`` (eq. 5) when ``None``.
    """

    scheme: Scheme
    Ts: float
    P: float
    lambda_: float
    epsilon: float
    mass: float
    viscous: float
    alpha: float | None = None
    omega: float | None = None
    zeta: float | None = None
    kp: float | None = None
    kd: float | None = None
    ki: float | None = None
    u_limit: float | None = None
    filter_reference: bool = True
    kc_hat0: float = 0.0

    @classmethod
    def from_scenario(cls, scenario: Scenario) -> CompensatorConfig:
        c = scenario.controller
        return cls(
            scheme=Scheme(c.scheme), Ts=c.Ts, P=c.P, lambda_=c.lambda_, epsilon=c.epsilon,
            mass=scenario.plant.mass, viscous=scenario.plant.viscous,
            alpha=c.alpha, omega=c.omega, zeta=c.zeta, kp=c.kp, kd=c.kd, ki=c.ki,
            u_limit=scenario.plant.u_limit, filter_reference=c.filter_reference, kc_hat0=c.kc_hat0,
        )

    @property
    def poles(self) -> tuple[float, float]:
        """``(a1, a0)`` of the desired closed loop ``s^2 + a1 s + a0``."""
        return nominal_poles(alpha=self.alpha, lambda_=self.lambda_, omega=self.omega, zeta=self.zeta)

    @property
    def gains(self) -> tuple[float, float, float]:
        """``(kp, kd, ki)`` in force."""
        a1, a0 = self.poles
        kp = self.mass * a0 if self.kp is None else self.kp
        kd = self.mass * a1 - self.viscous if self.kd is None else self.kd
        # Default integral gain: a third-order loop s^3 + a1 s^2 + a0 s + ki/m that stays
        # well damped (Routh: ki/m < a1*a0); lambda/2 of kp is a quarter of that bound or less.
        ki = 0.5 * kp * self.lambda_ if self.ki is None else self.ki
        return kp, kd, ki


_ADAPTIVE, _SGN, _INTEGRAL, _NONE = 0, 1, 2, 3
_SCHEME_CODE = {Scheme.ADAPTIVE: _ADAPTIVE, Scheme.SGN: _SGN, Scheme.INTEGRAL: _INTEGRAL, Scheme.NONE: _NONE}


class Compensator:
    """The controller of one loop: nominal PD plus the chosen friction compensation.

    After each :meth:`step` the attributes ``reference``, ``reference_filtered``,
    ``error``, ``u_nominal``, ``compensation``, ``u``, ``kc_hat``, ``sigma`` and ``t``
    describe that sample (SPEC §4 ``controller/telemetry``).
    """

    __slots__ = (
        "config", "_reference", "_filter", "_code", "_kp", "_kd", "_ki", "_P", "_lambda",
        "_epsilon", "_Ts", "_viscous", "_u_limit", "_filtered", "_kc_hat_rate", "_integral",
        "_error_previous", "_started",
        "t", "reference", "reference_filtered", "error", "u_nominal", "compensation", "u",
        "kc_hat", "sigma",
    )

    def __init__(self, config: CompensatorConfig, *, reference: Reference) -> None:
        self.config = config
        self._reference = reference
        a1, a0 = config.poles
        r0, dr0 = reference.at(reference.start)
        self._filter = ReferenceFilter(a1=a1, a0=a0, Ts=config.Ts, reference=r0, slope=dr0)
        self._kc_hat_rate = 0.0
        self._integral = 0.0
        self._error_previous = 0.0
        self._started = False
        self.kc_hat = config.kc_hat0
        self.t = 0.0
        self.reference = r0
        self.reference_filtered = r0
        self.error = 0.0
        self.u_nominal = 0.0
        self.compensation = 0.0
        self.u = 0.0
        self.sigma = 0
        self._apply(config)

    def _apply(self, config: CompensatorConfig) -> None:
        self.config = config
        self._code = _SCHEME_CODE[config.scheme]
        self._kp, self._kd, self._ki = config.gains
        self._P = config.P
        self._lambda = config.lambda_
        self._epsilon = config.epsilon
        self._Ts = config.Ts
        self._viscous = config.viscous
        self._u_limit = config.u_limit
        self._filtered = config.filter_reference
        a1, a0 = config.poles
        self._filter.set_poles(a1=a1, a0=a0)

    # -- changes between two samples -----------------------------------------------------

    def set_params(self, **changes: Any) -> None:
        """Change any of ``scheme, P, lambda_, epsilon, kp, kd, ki`` for the next sample.

        The state (kc_hat, the filter, the integral) is kept: no jump.
        """
        allowed = {"scheme", "P", "lambda_", "epsilon", "kp", "kd", "ki"}
        unknown = set(changes) - allowed
        if unknown:
            raise ValueError(f"unknown controller parameter(s): {', '.join(sorted(unknown))}")
        if "scheme" in changes:
            changes["scheme"] = Scheme(changes["scheme"])
            if changes["scheme"] is not self.config.scheme:
                self._kc_hat_rate = 0.0  # a fresh trapezoid after a scheme change
        self._apply(replace(self.config, **changes))

    def set_reference(self, reference: Reference) -> None:
        """Follow ``reference`` from the next sample on (the filter state carries over)."""
        self._reference = reference

    # -- the sample ----------------------------------------------------------------------

    def step(self, t: float, position: float, velocity: float) -> float:
        """Algorithm 1 at sample time ``t``; returns the total input (saturated)."""
        r, dr = self._reference.at(t)
        if self._filtered:
            flt = self._filter
            if not self._started:
                flt.reset(r, dr)
            rf = flt.output
            drf = flt.velocity
            flt.advance(r, dr)
        else:
            rf, drf = r, dr
        self._started = True
        e = r - position
        u_nom = self._kp * e + self._kd * (dr - velocity) + self._viscous * dr
        code = self._code
        sigma = 0
        w = 0.0
        if code <= _SGN:
            if code == _ADAPTIVE:
                sigma = sigma1(velocity, u_nom)
            else:
                sigma = (velocity > 0.0) - (velocity < 0.0)
            ef = rf - position
            if dr == 0.0 and -self._epsilon < ef < self._epsilon:
                rate = 0.0
                dead = True
            else:
                rate = self._P * sigma * ((drf - velocity) + self._lambda * ef)
                dead = False
            kc_hat = self.kc_hat + 0.5 * self._Ts * (self._kc_hat_rate + rate)
            self.kc_hat = kc_hat if kc_hat > 0.0 else 0.0
            self._kc_hat_rate = rate
            if dead:
                sigma = 0
            else:
                w = self.kc_hat * sigma
        elif code == _INTEGRAL:
            u_unsat = u_nom + self._ki * self._integral
            limit = self._u_limit
            winding = limit is not None and abs(u_unsat) >= limit and u_unsat * e > 0.0
            if not winding:
                self._integral += 0.5 * self._Ts * (self._error_previous + e)
            w = self._ki * self._integral
        self._error_previous = e
        u = u_nom + w
        limit = self._u_limit
        if limit is not None:
            if u > limit:
                u = limit
            elif u < -limit:
                u = -limit
        self.t = t
        self.reference = r
        self.reference_filtered = rf
        self.error = e
        self.u_nominal = u_nom
        self.compensation = w
        self.sigma = sigma
        self.u = u
        return u

    # -- messages ------------------------------------------------------------------------

    def telemetry(self, seq: int) -> Telemetry:
        """``controller/telemetry`` for the last sample."""
        return Telemetry(
            t=self.t, reference=self.reference, reference_filtered=self.reference_filtered,
            error=self.error, u_nominal=self.u_nominal, compensation=self.compensation,
            u=self.u, kc_hat=self.kc_hat, sigma=self.sigma, scheme=self.config.scheme.value,
            seq=seq,
        )

    def command(self, seq: int) -> PlantCommand:
        """``plant/command`` answering state ``seq``."""
        return PlantCommand(t=self.t, u=self.u, seq=seq)
