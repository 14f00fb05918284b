"""What the dashboard's controls send, as pure functions: friction presets and reference
programmes (no GUI, no transport).

The brake's range comes from the scenario's plant model: 0..8 V for the servo (the
paper's Fig. 6-9 levels are 2-6 V), 0..0.5 for the Dynamixel link (input normalised to
[-1, 1]), 0..12 N for the mass. Presets scale with that range: *light* is 1/8 of it,
*heavy* 6/8, and the *programme* is the paper's kc = 4 -> 6 -> 2 (t = 0, 10.5, 18 s) in
eighths of the range.

A ``reference`` put is a list of ``[t, position]`` points starting now and held at the
last value (SPEC §4); there is no "repeat". A periodic programme is therefore unrolled
over ``horizon_s`` and the dashboard puts it again when that runs out
(:attr:`ReferenceProgramme.period_s` tells it when).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

from afcbench.scenario import PlantModel, Scenario

__all__ = [
    "FrictionPreset",
    "FrictionRange",
    "ReferenceKind",
    "ReferenceProgramme",
    "friction_range",
    "reference_programme",
    "DEFAULT_HORIZON_S",
]

DEFAULT_HORIZON_S = 600.0
SINE_SEGMENTS_PER_PERIOD = 24
_PAPER_PROGRAMME = ((0.0, 4.0), (10.5, 6.0), (18.0, 2.0))  # kc(t) of Fig. 6/7, in V of an 8 V range


class FrictionPreset(str, Enum):
    """The brake presets offered beside the slider."""

    OFF = "off"
    LIGHT = "light"
    HEAVY = "heavy"
    PROGRAMME = "4 -> 6 -> 2 programme"


@dataclass(frozen=True, kw_only=True)
class FrictionRange:
    """The brake's slider range and presets for one plant model."""

    maximum: float
    step: float
    unit: str

    @property
    def light(self) -> float:
        return self.maximum / 8.0

    @property
    def heavy(self) -> float:
        return 6.0 * self.maximum / 8.0

    def programme(self) -> tuple[tuple[float, float], ...]:
        """``(seconds from the press, friction_level)`` steps of the paper's programme."""
        return tuple((t, level * self.maximum / 8.0) for t, level in _PAPER_PROGRAMME)

    def preset(self, preset: FrictionPreset) -> float:
        """The constant level of ``off``/``light``/``heavy``."""
        if preset is FrictionPreset.OFF:
            return 0.0
        if preset is FrictionPreset.LIGHT:
            return self.light
        if preset is FrictionPreset.HEAVY:
            return self.heavy
        raise ValueError(f"{preset.value} is a programme, not a level")


_RANGES = {
    PlantModel.SERVO: FrictionRange(maximum=8.0, step=0.05, unit="V"),
    PlantModel.DYNAMIXEL: FrictionRange(maximum=0.5, step=0.005, unit="norm."),
    PlantModel.MASS: FrictionRange(maximum=12.0, step=0.05, unit="N"),
}


def friction_range(model: PlantModel) -> FrictionRange:
    """The brake's range for ``model``."""
    return _RANGES[PlantModel(model)]


class ReferenceKind(str, Enum):
    """The reference programmes of the dashboard."""

    SCENARIO = "scenario programme"
    HOLD = "hold"
    STEP = "step"
    RAMP = "ramp"
    SINE = "sine"


@dataclass(frozen=True, kw_only=True)
class ReferenceProgramme:
    """The points of one ``reference`` put, and when to put it again (None: never)."""

    points: tuple[tuple[float, float], ...]
    period_s: float | None


def _unroll(points: list[tuple[float, float]], period: float, horizon_s: float) -> list[tuple[float, float]]:
    cycles = max(1, math.ceil(horizon_s / period))
    out: list[tuple[float, float]] = []
    t0 = points[0][0]
    for k in range(cycles):
        shift = k * period
        for t, x in points:
            if k > 0 and t == t0:
                continue  # the first point of a cycle equals the last of the previous one
            out.append((t + shift - t0, x))
    return out


def reference_programme(
    kind: ReferenceKind,
    *,
    amplitude: float,
    speed: float,
    hold_at: float = 0.0,
    scenario: Scenario | None = None,
    horizon_s: float = DEFAULT_HORIZON_S,
) -> ReferenceProgramme:
    """The reference of ``kind``, in rad from now.

    ``amplitude`` (rad) and ``speed`` (rad/s) shape the periodic programmes, which swing
    between ``-amplitude`` and ``+amplitude``: the *ramp* is a triangle at ``speed``; the
    *step* holds each level for ``2*amplitude/speed`` (as long as the ramp takes); the
    *sine* peaks at ``speed`` (omega = speed/amplitude), as a piecewise-linear curve of
    24 segments per period. *hold* stays at ``hold_at``; *scenario programme* is the
    scenario's own points (unrolled when they repeat).
    """
    kind = ReferenceKind(kind)
    if kind is ReferenceKind.HOLD:
        return ReferenceProgramme(points=((0.0, float(hold_at)),), period_s=None)
    if kind is ReferenceKind.SCENARIO:
        if scenario is None:
            raise ValueError("the scenario programme needs a scenario")
        points = [(float(t), float(x)) for t, x in scenario.reference.points]
        t0 = points[0][0]
        points = [(t - t0, x) for t, x in points]
        if not scenario.reference.repeat:
            return ReferenceProgramme(points=tuple(points), period_s=None)
        period = points[-1][0]
        return ReferenceProgramme(points=tuple(_unroll(points, period, horizon_s)), period_s=_horizon(period, horizon_s))
    if not (math.isfinite(amplitude) and amplitude > 0.0):
        raise ValueError(f"amplitude must be > 0 rad, got {amplitude}")
    if not (math.isfinite(speed) and speed > 0.0):
        raise ValueError(f"speed must be > 0 rad/s, got {speed}")
    a = float(amplitude)
    travel = 2.0 * a / speed  # time to go from -a to +a at speed
    if kind is ReferenceKind.RAMP:
        cycle = [(0.0, 0.0), (travel / 2.0, a), (1.5 * travel, -a), (2.0 * travel, 0.0)]
        period = 2.0 * travel
    elif kind is ReferenceKind.STEP:
        cycle = [(0.0, a), (travel, a), (travel, -a), (2.0 * travel, -a), (2.0 * travel, a)]
        period = 2.0 * travel
    else:  # sine
        omega = speed / a
        period = 2.0 * math.pi / omega
        n = SINE_SEGMENTS_PER_PERIOD
        cycle = [(period * i / n, a * math.sin(2.0 * math.pi * i / n)) for i in range(n + 1)]
        cycle[-1] = (period, 0.0)
    return ReferenceProgramme(points=tuple(_unroll(cycle, period, horizon_s)), period_s=_horizon(period, horizon_s))


def _horizon(period: float, horizon_s: float) -> float:
    return max(1, math.ceil(horizon_s / period)) * period
