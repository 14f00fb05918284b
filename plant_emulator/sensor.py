"""The sensor model of SPEC §2 ``[sensor]``: noise, quantisation, delay, velocity estimate."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from enum import Enum

import numpy as np

__all__ = ["Sensor", "SensorSettings", "VelocitySource"]

_NOISE_BLOCK = 4096


class VelocitySource(str, Enum):
    TRUE = "true"
    """the plant's own velocity"""
    DIFFERENCE = "difference"
    """backward difference of measured positions (Algorithm 1, step 4)"""


@dataclass(frozen=True, kw_only=True)
class SensorSettings:
    velocity: VelocitySource = VelocitySource.TRUE
    quantization: float = 0.0
    noise_std: float = 0.0
    delay: int = 0
    seed: int = 0


class Sensor:
    """Turns the plant's true state into what the controller measures, sample by sample.

    Position: true position plus seeded Gaussian noise, rounded to the encoder's
    resolution, ``delay`` samples late. With no noise, quantisation or delay it is the
    true state, bit for bit.
    """

    __slots__ = ("_settings", "_Ts", "_rng", "_noise", "_noise_i", "_queue", "_previous", "_ideal")

    def __init__(self, settings: SensorSettings, *, Ts: float) -> None:
        self._settings = settings
        self._Ts = Ts
        self._rng = np.random.default_rng(settings.seed)
        self._noise: list[float] = []
        self._noise_i = 0
        self._queue: deque[tuple[float, float]] = deque()
        self._previous: float | None = None
        self._ideal = (
            settings.noise_std == 0.0
            and settings.quantization == 0.0
            and settings.delay == 0
            and settings.velocity is VelocitySource.TRUE
        )

    @property
    def ideal(self) -> bool:
        """True when measurements equal the true state."""
        return self._ideal

    def _next_noise(self) -> float:
        if self._noise_i >= len(self._noise):
            self._noise = self._rng.normal(0.0, self._settings.noise_std, _NOISE_BLOCK).tolist()
            self._noise_i = 0
        value = self._noise[self._noise_i]
        self._noise_i += 1
        return value

    def measure(self, position: float, velocity: float) -> tuple[float, float]:
        """``(position, velocity)`` as measured at this sample."""
        if self._ideal:
            return position, velocity
        settings = self._settings
        measured = position
        if settings.noise_std > 0.0:
            measured += self._next_noise()
        if settings.quantization > 0.0:
            measured = round(measured / settings.quantization) * settings.quantization
        if settings.velocity is VelocitySource.DIFFERENCE:
            previous = self._previous if self._previous is not None else measured
            velocity = (measured - previous) / self._Ts
            self._previous = measured
        if settings.delay > 0:
            self._queue.append((measured, velocity))
            if len(self._queue) <= settings.delay:
                return self._queue[0]
            return self._queue.popleft()
        return measured, velocity
