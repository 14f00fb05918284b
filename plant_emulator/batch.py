"""Many plants at once: the vectorised twins of the plant, the friction schedule and the sensor.

:class:`PlantBatch` advances ``V`` plants of the form of :mod:`plant_emulator.plant`
(``velocity' = gain*(u - kc*sigma0) - damping*velocity``) over one common interval with
numpy, with the same exact hybrid friction: a body at rest stays at rest while
``|u| <= kc``, breaks away only when ``|u| > kc``, and a velocity that reaches zero
inside a step stops at the crossing (closed form: ``t = log((v - v_inf)/-v_inf)/damping``)
and then sticks or breaks away for the rest of the step. The few loops that meet such an
event in a step are handled together on the side; kc steps inside a step split it per
loop, exactly where the scalar plant splits it.

Numerics: with one ``damping`` shared by all loops (the usual sweep) and no kc step inside
the sample, the exponentials are Python's ``math`` ones and every float is the scalar
plant's, bit for bit. Otherwise numpy's ``exp``/``expm1``/``log`` are used, which may differ
from ``math``'s in the last bit (about 1e-16 relative).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from afcbench.scenario import Scenario
from plant_emulator.emulated import _parameters as plant_parameters
from plant_emulator.friction import FrictionSchedule
from plant_emulator.plant import PlantParameters
from plant_emulator.sensor import SensorSettings, VelocitySource

__all__ = ["EmulatedPlantBatch", "FrictionScheduleBatch", "PlantBatch", "SensorBatch"]

_Vector = np.ndarray
_NOISE_BLOCK = 4096  # as plant_emulator.sensor: the same noise, drawn in the same blocks


class FrictionScheduleBatch:
    """kc(t) of ``V`` loops, each a :class:`~plant_emulator.FrictionSchedule` (same rules)."""

    def __init__(self, schedules: Sequence[float | Sequence[Sequence[float]]]) -> None:
        steps = [FrictionSchedule(s).steps for s in schedules]  # validated like the scalar
        width = max(len(s) for s in steps)
        self.size = len(steps)
        self._times = np.full((self.size, width), np.inf)
        self._levels = np.zeros((self.size, width))
        for i, pairs in enumerate(steps):
            self._times[i, : len(pairs)] = [t for t, _ in pairs]
            self._levels[i, : len(pairs)] = [kc for _, kc in pairs]
        self._rows = np.arange(self.size)

    def level_at(self, t: float | _Vector) -> _Vector:
        """kc of every loop at time ``t`` (one time, or one per loop), right-continuous."""
        t = np.broadcast_to(np.asarray(t, dtype=float), (self.size,))
        index = np.maximum(np.count_nonzero(self._times <= t[:, None], axis=1) - 1, 0)
        return self._levels[self._rows, index]

    def next_change_after(self, t: float) -> float:
        """The first step time strictly after ``t`` in any loop, or ``inf``."""
        later = self._times[self._times > t]
        return float(later.min()) if later.size else math.inf

    def breakpoints(self, t0: float, t1: float) -> _Vector:
        """Per loop, its distinct step times strictly inside ``(t0, t1)``, padded with ``t1``."""
        inside = np.where((self._times > t0) & (self._times < t1), self._times, np.inf)
        inside.sort(axis=1)
        repeated = np.zeros_like(inside, dtype=bool)
        repeated[:, 1:] = inside[:, 1:] == inside[:, :-1]
        inside[repeated] = np.inf
        inside.sort(axis=1)
        width = int(np.isfinite(inside).sum(axis=1).max())
        return np.where(np.isfinite(inside[:, :width]), inside[:, :width], t1)


def _motion(v: _Vector, drive: _Vector, h: float | _Vector, damping: float | _Vector,
            free: _Vector | None) -> tuple[_Vector, _Vector]:
    """``(dx, v_end)`` over ``h`` with a constant drive: exponential, parabola where damping = 0."""
    if isinstance(damping, float) and isinstance(h, float):
        if damping == 0.0:
            return (v + 0.5 * drive * h) * h, v + drive * h
        decay = math.exp(-damping * h)
        growth = math.expm1(-damping * h)
    else:
        decay = np.exp(-damping * h)
        growth = np.expm1(-damping * h)
    safe = damping if free is None else np.where(free, 1.0, damping)
    v_inf = drive / safe
    gap = v - v_inf
    v_end = v_inf + gap * decay
    dx = v_inf * h - gap * growth / safe
    if free is not None:
        v_end = np.where(free, v + drive * h, v_end)
        dx = np.where(free, (v + 0.5 * drive * h) * h, dx)
    return dx, v_end


def _stop(v: _Vector, drive: _Vector, h: _Vector, damping: _Vector, free: _Vector | None) -> tuple[_Vector, _Vector]:
    """``(t_stop, dx)``: when (at most ``h``) and where a decelerating body reaches v = 0."""
    safe = damping if free is None else np.where(free, 1.0, damping)
    v_inf = drive / safe
    gap = v - v_inf
    t_stop = np.fmin(h, np.log(gap / -v_inf) / safe)  # fmin: min(h, nan) is h, as in Python
    dx = v_inf * t_stop - gap * np.expm1(-damping * t_stop) / safe
    if free is not None:
        t_free = np.fmin(h, -v / np.where(free, drive, 1.0))
        t_stop = np.where(free, t_free, t_stop)
        dx = np.where(free, 0.5 * v * t_free, dx)
    return t_stop, dx


class PlantBatch:
    """``V`` plants' states (common time; position, velocity, input vectors) and exact motion."""

    def __init__(
        self,
        parameters: Sequence[PlantParameters],
        *,
        friction: FrictionScheduleBatch,
        position: Sequence[float] | _Vector,
        velocity: Sequence[float] | _Vector,
        t: float = 0.0,
    ) -> None:
        if friction.size != len(parameters):
            raise ValueError("one friction schedule per plant")
        self.size = len(parameters)
        self._gain = np.array([p.gain for p in parameters], dtype=float)
        damping = np.array([p.damping for p in parameters], dtype=float)
        self._damping = damping
        self._uniform: float | None = float(damping[0]) if np.all(damping == damping[0]) else None
        free = damping == 0.0
        self._free = free if free.any() else None
        self._limit = np.array([np.inf if p.u_limit is None else p.u_limit for p in parameters], dtype=float)
        self._saturated = bool(np.isfinite(self._limit).any())
        self.friction = friction
        self.t = float(t)
        self.position = np.array(position, dtype=float)
        self.velocity = np.array(velocity, dtype=float)
        self.u = np.zeros(self.size)
        self.friction_level = friction.level_at(self.t)
        self._next_change = friction.next_change_after(self.t)

    @property
    def stuck(self) -> _Vector:
        """At rest and held by stiction, per loop."""
        return (self.velocity == 0.0) & (np.abs(self.u) <= self.friction_level)

    def saturate(self, u: _Vector) -> _Vector:
        if self._saturated:
            return np.minimum(np.maximum(u, -self._limit), self._limit)
        return u

    def advance(self, t_end: float, u: _Vector) -> None:
        """Apply inputs ``u`` (saturated) from ``self.t`` until ``t_end``, exactly."""
        if self._saturated:
            u = np.minimum(np.maximum(u, -self._limit), self._limit)
        self.u = u
        t = self.t
        if not t_end > t:
            return
        if self._next_change < t_end:  # a kc step strictly inside: split there, loop by loop
            edges = np.column_stack([np.full(self.size, t), self.friction.breakpoints(t, t_end), np.full(self.size, t_end)])
            for j in range(edges.shape[1] - 1):
                h = edges[:, j + 1] - edges[:, j]
                self._advance_constant(h, u, self.friction.level_at(edges[:, j]))
        else:
            self._advance_constant(t_end - t, u, self.friction_level)
        self.t = t_end
        if t_end >= self._next_change:
            self.friction_level = self.friction.level_at(t_end)
            self._next_change = self.friction.next_change_after(t_end)

    def _advance_constant(self, h: float | _Vector, u: _Vector, kc: _Vector) -> None:
        """Exact motion over ``h`` (one, or one per loop) with constant ``u`` and ``kc``.

        Bodies that keep moving the whole interval are done here at once; bodies that stop
        inside it or start from rest with ``|u| > kc`` are finished by :meth:`_events`.
        """
        x, v = self.position, self.velocity
        s = np.sign(v)
        drive = self._gain * (u - kc * s)
        damping = self._damping if self._uniform is None else self._uniform
        dx, v_end = _motion(v, drive, h, damping, self._free)
        keep = v_end * s > 0.0  # moving the whole interval (implies s != 0)
        candidates = (s != 0.0) | (np.abs(u) > kc)
        if not isinstance(h, float):
            running = h > 0.0
            keep &= running
            candidates &= running
        self.position = np.where(keep, x + dx, x)
        self.velocity = np.where(keep, v_end, v)
        if np.count_nonzero(candidates) > np.count_nonzero(keep):
            index = np.flatnonzero(candidates & ~keep)
            span = np.full(index.size, h) if isinstance(h, float) else h[index]
            self._events(index, span, u[index], kc[index], x[index], v[index], drive[index])

    def _events(
        self, index: _Vector, h: _Vector, u: _Vector, kc: _Vector, x: _Vector, v: _Vector, drive: _Vector,
    ) -> None:
        """The scalar plant's events for the loops ``index``: a stop at v = 0, then rest or break-away.

        A moving body that does not keep moving reaches v = 0 inside the interval; from
        rest (then, or from the start) it breaks away only when ``|u| > kc``, and, pushed
        that way, keeps moving to the end of the interval: at most these two events.
        """
        damping = self._damping[index]
        free = None if self._free is None else self._free[index]
        if v.any():
            # For a body already at rest the stop is empty: t_stop = log(1) = 0, dx = 0.
            t_stop, dx = _stop(v, drive, h, damping, free)
            x = x + dx
            h = h - t_stop
            v = np.zeros(index.size)
        direction = np.sign(u) * (np.abs(u) > kc)  # break-away only when |u| > kc
        drive = self._gain[index] * (u - kc * direction)
        dx, v_end = _motion(v, drive, h, damping, free)
        going = (v_end * direction > 0.0) & (h > 0.0)  # else held, or too short a time to move
        self.position[index] = np.where(going, x + dx, x)
        self.velocity[index] = np.where(going, v_end, 0.0)


class SensorBatch:
    """:class:`~plant_emulator.Sensor` for ``V`` loops: noise, quantisation, difference, delay.

    Each loop draws its noise from ``default_rng(seed).normal(0, noise_std, 4096)`` blocks,
    as the scalar sensor does, so a loop sees the same noise sequence in both.
    """

    def __init__(self, settings: Sequence[SensorSettings], *, Ts: float) -> None:
        self.size = len(settings)
        self._Ts = Ts
        self._std = np.array([s.noise_std for s in settings], dtype=float)
        self._quantum = np.array([s.quantization for s in settings], dtype=float)
        self._difference = np.array([s.velocity is VelocitySource.DIFFERENCE for s in settings])
        self._delay = np.array([s.delay for s in settings], dtype=int)
        self._noise_mask = self._std > 0.0
        self._noisy = np.flatnonzero(self._noise_mask)
        self._rngs = [np.random.default_rng(settings[i].seed) for i in self._noisy]
        self._noise = np.zeros((_NOISE_BLOCK, self.size))
        self._quantised = self._quantum > 0.0
        self._safe_quantum = np.where(self._quantised, self._quantum, 1.0)
        self._previous: _Vector | None = None
        depth = int(self._delay.max()) + 1 if self.size else 1
        self._ring = np.zeros((2, depth, self.size)) if depth > 1 else None
        self._k = 0
        self.ideal = not (self._noisy.size or self._quantised.any() or self._difference.any() or depth > 1)

    def measure(self, position: _Vector, velocity: _Vector) -> tuple[_Vector, _Vector]:
        """``(position, velocity)`` as measured at this sample, per loop."""
        if self.ideal:
            return position, velocity
        k = self._k
        self._k = k + 1
        measured = position
        if self._noisy.size:
            column = k % _NOISE_BLOCK
            if column == 0:
                for i, rng in zip(self._noisy, self._rngs):
                    self._noise[:, i] = rng.normal(0.0, self._std[i], _NOISE_BLOCK)
            measured = np.where(self._noise_mask, measured + self._noise[column], measured)
        if self._quantised.any():
            rounded = np.rint(measured / self._safe_quantum) * self._safe_quantum
            measured = np.where(self._quantised, rounded, measured)
        if self._difference.any():
            previous = measured if self._previous is None else self._previous
            velocity = np.where(self._difference, (measured - previous) / self._Ts, velocity)
            self._previous = measured
        if self._ring is not None:
            depth = self._ring.shape[1]
            self._ring[0, k % depth] = measured
            self._ring[1, k % depth] = velocity
            rows = np.maximum(k - self._delay, 0) % depth
            columns = np.arange(self.size)
            measured, velocity = self._ring[0, rows, columns], self._ring[1, rows, columns]
        return measured, velocity


class EmulatedPlantBatch:
    """Plants + friction schedules + sensors of ``V`` scenarios sharing Ts (cf. EmulatedPlant)."""

    def __init__(self, scenarios: Sequence[Scenario]) -> None:
        if not scenarios:
            raise ValueError("an EmulatedPlantBatch needs at least one scenario")
        Ts = scenarios[0].controller.Ts
        if any(s.controller.Ts != Ts for s in scenarios):
            raise ValueError("the scenarios of an EmulatedPlantBatch must share Ts")
        self.plant = PlantBatch(
            [plant_parameters(s) for s in scenarios],
            friction=FrictionScheduleBatch([s.friction.kc for s in scenarios]),
            position=[s.plant.position0 for s in scenarios],
            velocity=[s.plant.velocity0 for s in scenarios],
        )
        self.sensor = SensorBatch(
            [SensorSettings(velocity=VelocitySource(s.sensor.velocity), quantization=s.sensor.quantization,
                            noise_std=s.sensor.noise_std, delay=s.sensor.delay, seed=s.sensor.seed)
             for s in scenarios],
            Ts=Ts,
        )

    def sample(self) -> tuple[_Vector, _Vector]:
        """Read every sensor now: ``(position, velocity)`` as the controllers see them."""
        return self.sensor.measure(self.plant.position, self.plant.velocity)
