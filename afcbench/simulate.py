"""Offline runs: the controller and the plant of a scenario, sample by sample, no transport.

The same :class:`~controller.Compensator` and :class:`~plant_emulator.EmulatedPlant`
serve the real-time bench; here they are driven by simulated time, faster than real time.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Protocol

from afcbench.reference import Reference
from afcbench.scenario import Scenario
from controller import Compensator, CompensatorConfig
from plant_emulator import EmulatedPlant

__all__ = ["RunSummary", "SampleSink", "simulate", "simulate_run", "build_loop"]


class SampleSink(Protocol):
    """Where samples go (a recording writer): ``add(message, log_time_ns=..., ...)``."""

    def add(self, message: object, *, log_time_ns: int, publish_time_ns: int | None = None, run: str | None = None) -> None: ...


@dataclass(frozen=True, kw_only=True)
class RunSummary:
    """Metrics of one run, on the true position and the raw reference."""

    label: str
    scheme: str
    samples: int
    iae: float
    """integral of |reference - position| dt, rad*s"""
    ise: float
    final_error: float
    max_abs_error: float
    final_kc_hat: float
    final_kc: float
    wall_time_s: float
    steps_per_s: float

    def as_dict(self) -> dict[str, float | int | str]:
        return asdict(self)


def build_loop(scenario: Scenario) -> tuple[EmulatedPlant, Compensator]:
    """The plant and the controller of one run of ``scenario``."""
    reference = Reference(scenario.reference.points, repeat=scenario.reference.repeat)
    return EmulatedPlant(scenario), Compensator(CompensatorConfig.from_scenario(scenario), reference=reference)


def simulate_run(
    scenario: Scenario,
    *,
    sink: SampleSink | None = None,
    decimate: int = 1,
    progress: Callable[[float], None] | None = None,
) -> RunSummary:
    """Run one scenario (ignoring its ``[[runs]]``) from 0 to ``duration``."""
    if decimate < 1:
        raise ValueError(f"decimate must be >= 1, got {decimate}")
    emulated, controller = build_loop(scenario)
    plant = emulated.plant
    Ts = scenario.controller.Ts
    n = int(round(scenario.duration / Ts))
    run = scenario.label or None
    sample = emulated.sample
    step = controller.step
    apply = plant.advance
    progress_every = max(1, n // 200) if progress is not None else n + 1
    iae = ise = max_abs = 0.0
    e = 0.0
    started = time.perf_counter()
    for k in range(n + 1):
        t = k * Ts
        position, velocity = sample()
        u = step(t, position, velocity)
        e = controller.reference - plant.position
        a = e if e >= 0.0 else -e
        iae += a
        ise += e * e
        if a > max_abs:
            max_abs = a
        if sink is not None and k % decimate == 0:
            stamp = int(round(t * 1e9))
            sink.add(emulated.state(k), log_time_ns=stamp, publish_time_ns=stamp, run=run)
            sink.add(controller.telemetry(k), log_time_ns=stamp, publish_time_ns=stamp, run=run)
        if k < n:
            apply((k + 1) * Ts, u)
        if k % progress_every == 0 and progress is not None:
            progress(k / n)
    wall = time.perf_counter() - started
    if progress is not None:
        progress(1.0)
    return RunSummary(
        label=scenario.label or scenario.name,
        scheme=controller.config.scheme.value,
        samples=n + 1,
        iae=iae * Ts,
        ise=ise * Ts,
        final_error=e,
        max_abs_error=max_abs,
        final_kc_hat=controller.kc_hat,
        final_kc=plant.friction.level_at(plant.t),
        wall_time_s=wall,
        steps_per_s=(n + 1) / wall if wall > 0 else math.inf,
    )


def simulate(
    scenario: Scenario,
    *,
    sink: SampleSink | None = None,
    decimate: int = 1,
    progress: Callable[[str, float], None] | None = None,
) -> list[RunSummary]:
    """Every run of ``scenario`` in turn; one summary per run."""
    summaries = []
    for run in scenario.runs():
        label = run.label or run.name
        report = (lambda fraction, label=label: progress(label, fraction)) if progress else None
        summaries.append(simulate_run(run, sink=sink, decimate=decimate, progress=report))
    return summaries
