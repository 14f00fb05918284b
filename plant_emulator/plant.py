"""The paper's plants with exact hybrid Coulomb friction.

Every plant here has the form

    velocity' = gain * (u - F) - damping * velocity,      position' = velocity

with ``F = kc * sigma0`` (eq. 2-3):

- ``servo`` / ``dynamixel`` (eq. 44-46): ``tau*q'' + q' = km*(u - Vf)``, so
  ``gain = km/tau``, ``damping = 1/tau``;
- ``mass`` (eq. 1): ``m*x'' + b*x' = u - Ff``, so ``gain = 1/m``, ``damping = b/m``.

Between events the input and kc are constant and the motion has a closed form
(exponential, or a parabola when ``damping == 0``). :meth:`Plant.advance` integrates
exactly, event by event: a velocity that reaches zero inside a step stops there, then
the body sticks while ``|u| <= kc`` (zero acceleration, position held bit for bit) and
breaks away in the direction of ``u`` only when ``|u| > kc``; kc steps are events too.
No I/O, no clock: time is an argument.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from plant_emulator.friction import FrictionSchedule, friction_force

__all__ = ["Plant", "PlantParameters"]

_MAX_EVENTS_PER_ADVANCE = 10_000


@dataclass(frozen=True, kw_only=True)
class PlantParameters:
    """``velocity' = gain*(u - F) - damping*velocity``; ``u_limit`` saturates u (None: none)."""

    gain: float
    damping: float
    u_limit: float | None = None

    @classmethod
    def servo(cls, *, km: float, tau: float, u_limit: float | None = None) -> PlantParameters:
        return cls(gain=km / tau, damping=1.0 / tau, u_limit=u_limit)

    @classmethod
    def mass(cls, *, m: float, b: float, u_limit: float | None = None) -> PlantParameters:
        return cls(gain=1.0 / m, damping=b / m, u_limit=u_limit)


class Plant:
    """A plant's state (time, position, velocity, applied input) and its exact motion."""

    __slots__ = ("t", "position", "velocity", "u", "friction", "_gain", "_damping", "_u_limit")

    def __init__(
        self,
        parameters: PlantParameters,
        *,
        friction: FrictionSchedule,
        position: float = 0.0,
        velocity: float = 0.0,
        t: float = 0.0,
    ) -> None:
        self._gain = parameters.gain
        self._damping = parameters.damping
        self._u_limit = parameters.u_limit
        self.friction = friction
        self.t = float(t)
        self.position = float(position)
        self.velocity = float(velocity)
        self.u = 0.0

    # -- what a sensor or the emulator reads -------------------------------------------

    @property
    def friction_level(self) -> float:
        return self.friction.level_at(self.t)

    @property
    def friction_force(self) -> float:
        """``kc*sigma0`` now, for the input being applied."""
        return friction_force(self.velocity, self.u, self.friction.level_at(self.t))

    @property
    def stuck(self) -> bool:
        """At rest and held by stiction."""
        return self.velocity == 0.0 and abs(self.u) <= self.friction.level_at(self.t)

    def saturate(self, u: float) -> float:
        limit = self._u_limit
        if limit is not None:
            if u > limit:
                return limit
            if u < -limit:
                return -limit
        return u

    # -- motion --------------------------------------------------------------------------

    def advance(self, t_end: float, u: float) -> None:
        """Apply input ``u`` (saturated) from ``self.t`` until ``t_end``, exactly."""
        u = self.saturate(u)
        self.u = u
        friction = self.friction
        t = self.t
        while t < t_end:
            change = friction.next_change_after(t)
            segment_end = t_end if change > t_end else change
            self._advance_constant(segment_end - t, u, friction.level_at(t))
            t = segment_end
        self.t = t_end if t_end > self.t else self.t

    def _advance_constant(self, h: float, u: float, kc: float) -> None:
        """Exact motion over ``h`` seconds with constant ``u`` and ``kc``."""
        gain = self._gain
        damping = self._damping
        x = self.position
        v = self.velocity
        for _ in range(_MAX_EVENTS_PER_ADVANCE):
            if h <= 0.0:
                break
            if v > 0.0:
                s = 1.0
            elif v < 0.0:
                s = -1.0
            elif u > kc:
                s = 1.0  # break-away forward
            elif u < -kc:
                s = -1.0  # break-away backward
            else:
                break  # stiction: held exactly, zero acceleration
            drive = gain * (u - kc * s)
            starting = v == 0.0
            if damping > 0.0:
                v_inf = drive / damping
                decay = math.exp(-damping * h)
                v_end = v_inf + (v - v_inf) * decay
                if v_end * s > 0.0:
                    x += v_inf * h - (v - v_inf) * math.expm1(-damping * h) / damping
                    v = v_end
                    break
                if starting:
                    break  # h too short for a break-away to move the body at all
                # The velocity reaches zero inside the step: v_inf has the opposite sign.
                t_stop = min(h, math.log((v - v_inf) / -v_inf) / damping)
                x += v_inf * t_stop - (v - v_inf) * math.expm1(-damping * t_stop) / damping
            else:
                v_end = v + drive * h
                if v_end * s > 0.0:
                    x += (v + 0.5 * drive * h) * h
                    v = v_end
                    break
                if starting:
                    break
                t_stop = min(h, -v / drive)
                x += 0.5 * v * t_stop
            v = 0.0
            h -= t_stop
        self.position = x
        self.velocity = v
