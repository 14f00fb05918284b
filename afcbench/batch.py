"""Many offline runs at once: scenario variants, grouped into vectors, run by the batch engine.

The twin of :mod:`afcbench.simulate` for sweeps and tuning. Variants of a scenario (its
base, or its ``[[runs]]``, with dotted-key assignments on top) are validated like any
scenario, then grouped: variants that share the sample period, the duration, the plant
model and the reference run together as one vector (:class:`controller.batch.CompensatorBatch`
driving :class:`plant_emulator.batch.EmulatedPlantBatch`, sample by sample, as
:func:`~afcbench.simulate.simulate_run` drives the scalar objects); everything else
(gains, poles, P, lambda, epsilon, scheme, kc schedule, plant parameters, saturation,
sensor) may differ inside a vector. ``jobs > 1`` runs vector chunks in worker processes.
"""

from __future__ import annotations

import logging
import math
import multiprocessing
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from afcbench.batch_metrics import MetricsAccumulator, RunMetrics, reference_steps
from afcbench.errors import ScenarioError
from afcbench.reference import Reference
from afcbench.scenario import Scenario, apply_overrides, parse_scenario
from controller import CompensatorConfig
from controller.batch import CompensatorBatch
from plant_emulator.batch import EmulatedPlantBatch

__all__ = [
    "BASE_RUN", "BatchResult", "Trace", "Variant", "describe", "group_key", "make_variant", "make_variants",
    "simulate_batch", "sweep_sources",
]

logger = logging.getLogger(__name__)

BASE_RUN = "base"
"""the ``run`` label of variants of a scenario's base (its ``[[runs]]`` left out)"""

_MAX_VECTOR = 2048  # loops per vector: beyond this, wider vectors no longer pay
_MIN_SPLIT = 256  # a vector is split across workers only into pieces at least this wide:
#                   a step costs ~40 us at 8 loops, ~80 us at 256, ~110 us at 1000 (2 cores)
_BLOCK_VALUES = 1 << 19  # samples x loops kept per block before the metrics take them

Assignment = tuple[tuple[str, Any], ...]
Progress = Callable[[str, float], None]


@dataclass(frozen=True, kw_only=True)
class Variant:
    """One run of a sweep: a validated scenario and the assignments that made it."""

    index: int
    run: str
    assignment: Assignment
    scenario: Scenario


@dataclass(frozen=True, kw_only=True)
class Trace:
    """Every sample of one run: what the agreement tests compare with the scalar engine."""

    t: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    kc_hat: np.ndarray
    u: np.ndarray
    error: np.ndarray


@dataclass(frozen=True, kw_only=True)
class BatchResult:
    metrics: list[RunMetrics]
    """one per scenario, in the order given"""
    traces: dict[int, Trace] = field(default_factory=dict)
    run_steps: int = 0
    """samples summed over runs"""
    wall_time_s: float = 0.0
    vectors: int = 0

    @property
    def run_steps_per_s(self) -> float:
        return self.run_steps / self.wall_time_s if self.wall_time_s > 0 else math.inf


# -- variants ---------------------------------------------------------------------------


def sweep_sources(scenario: Scenario, runs: Sequence[str] = ()) -> list[Scenario]:
    """What a sweep varies: the base scenario (``[[runs]]`` left out) when ``runs`` is empty,
    else the runs with these labels (``"all"``: every run, or the base if there are none)."""
    if not runs:
        base = parse_scenario(scenario.data, source=scenario.source)
        return [replace(base, label=BASE_RUN, overrides=scenario.overrides)]
    available = scenario.runs()
    if not scenario.run_tables:
        available = [replace(available[0], label=BASE_RUN)]
    if list(runs) == ["all"]:
        return available
    by_label = {r.label: r for r in available}
    chosen = []
    for label in runs:
        if label not in by_label:
            names = ", ".join(repr(r.label) for r in available)
            raise ScenarioError(f"--run {label!r}: scenario {scenario.name} has no such run (runs: {names}, or 'all')")
        chosen.append(by_label[label])
    return chosen


def describe(assignment: Iterable[tuple[str, Any]]) -> str:
    """``controller.P=5, controller.lambda=10``"""
    return ", ".join(f"{k}={v!r}" if isinstance(v, str) else f"{k}={v}" for k, v in assignment) or "(as is)"


def make_variant(source: Scenario, assignment: Assignment) -> Scenario:
    """``source`` with the dotted keys of ``assignment`` set, validated as a whole scenario."""
    try:
        data = apply_overrides(source.data, assignment)
    except ScenarioError as err:
        raise ScenarioError(f"{describe(assignment)}: {str(err).removeprefix('--set ')}") from None
    data.pop("runs", None)
    try:
        variant = parse_scenario(data, source=source.source)
    except ScenarioError as err:
        raise ScenarioError(f"{describe(assignment)}: {err}") from None
    return replace(variant, label=source.label, overrides=(*source.overrides, *assignment))


def make_variants(sources: Sequence[Scenario], assignments: Sequence[Assignment]) -> list[Variant]:
    """Every source crossed with every assignment, each validated before anything runs."""
    variants = []
    for source in sources:
        for assignment in assignments:
            scenario = make_variant(source, tuple(assignment))
            variants.append(Variant(index=len(variants), run=source.label, assignment=tuple(assignment), scenario=scenario))
    return variants


def group_key(scenario: Scenario) -> tuple[Any, ...]:
    """Variants with equal keys share one vector: Ts, duration, plant model and reference."""
    return (
        scenario.controller.Ts, scenario.duration, scenario.plant.model.value,
        scenario.reference.points, scenario.reference.repeat,
    )


# -- the engine -------------------------------------------------------------------------


def _run_vector(
    scenarios: Sequence[Scenario], *, trace: Sequence[int] = (), report: Callable[[int], None] | None = None,
) -> tuple[list[RunMetrics], dict[int, Trace]]:
    """One vector of runs from 0 to ``duration``, sample by sample (cf. simulate_run)."""
    first = scenarios[0]
    Ts = first.controller.Ts
    n = int(round(first.duration / Ts))
    size = len(scenarios)
    reference = Reference(first.reference.points, repeat=first.reference.repeat)
    emulated = EmulatedPlantBatch(scenarios)
    plant = emulated.plant
    controller = CompensatorBatch([CompensatorConfig.from_scenario(s) for s in scenarios], reference=reference)
    metrics = MetricsAccumulator(
        size=size, Ts=Ts, n=n,
        steps=reference_steps(first.reference.points, repeat=first.reference.repeat, duration=first.duration),
        epsilon=np.array([s.controller.epsilon for s in scenarios]),
    )
    rows = max(16, min(4096, _BLOCK_VALUES // size, n + 1))
    names = ("error", "velocity", "kc_hat", "kc", "u") + (("position",) if trace else ())
    block = {name: np.empty((rows, size)) for name in names}
    error, velocity, kc_hat, kc, u_block = (block[name] for name in names[:5])
    position = block.get("position")
    traced = {i: {name: np.empty(n + 1) for name in names} for i in trace}
    ideal = emulated.sensor.ideal
    sample, step, advance = emulated.sample, controller.step, plant.advance
    every = max(1, n // 100)
    k0 = 0
    for k in range(n + 1):
        x, v = plant.position, plant.velocity
        u = step(k * Ts, *sample())
        j = k - k0
        error[j] = controller.error if ideal else controller.reference - x
        velocity[j] = v
        kc_hat[j] = controller.kc_hat
        kc[j] = plant.friction_level
        u_block[j] = u
        if position is not None:
            position[j] = x
        if j == rows - 1 or k == n:
            count = j + 1
            metrics.add_block(k0, error=error[:count], velocity=velocity[:count], kc_hat=kc_hat[:count],
                              kc=kc[:count], u=u_block[:count])
            for i, arrays in traced.items():
                for name, values in arrays.items():
                    values[k0 : k0 + count] = block[name][:count, i]
            k0 = k + 1
        if k < n:
            advance((k + 1) * Ts, u)
        if report is not None and k % every == 0:
            report(k + 1)
    if report is not None:
        report(n + 1)
    traces = {
        i: Trace(t=np.arange(n + 1) * Ts, position=a["position"], velocity=a["velocity"], kc_hat=a["kc_hat"],
                 u=a["u"], error=a["error"])
        for i, a in traced.items()
    }
    result = metrics.finish(labels=[s.label or s.name for s in scenarios], schemes=[s.controller.scheme for s in scenarios])
    return result, traces


def _chunks(scenarios: Sequence[Scenario], *, jobs: int, max_vector: int) -> list[list[int]]:
    """Index lists: one per vector. Groups by :func:`group_key`, split for size and workers."""
    groups: dict[tuple[Any, ...], list[int]] = {}
    for i, scenario in enumerate(scenarios):
        groups.setdefault(group_key(scenario), []).append(i)
    chunks = []
    for members in groups.values():
        pieces = max(math.ceil(len(members) / max_vector), min(jobs, len(members) // _MIN_SPLIT))
        chunks.extend(part.tolist() for part in np.array_split(np.array(members), pieces))
    return chunks


def _samples(scenario: Scenario) -> int:
    return int(round(scenario.duration / scenario.controller.Ts)) + 1


_shared_progress: Any = None


def _init_worker(progress: Any) -> None:
    global _shared_progress
    _shared_progress = progress


def _worker(task: int, scenarios: list[Scenario], trace: list[int]) -> tuple[list[RunMetrics], dict[int, Trace]]:
    size = len(scenarios)

    def report(samples: int) -> None:
        _shared_progress[task] = samples * size

    return _run_vector(scenarios, trace=trace, report=report)


def simulate_batch(
    scenarios: Sequence[Scenario],
    *,
    jobs: int = 1,
    progress: Progress | None = None,
    trace: Iterable[int] = (),
    max_vector: int = _MAX_VECTOR,
) -> BatchResult:
    """Run every scenario (ignoring their ``[[runs]]``); metrics in the order given.

    ``trace``: indices of scenarios whose every sample is kept (:class:`Trace`).
    ``jobs``: worker processes (1: this process). ``progress(label, fraction)``.
    """
    if jobs < 1:
        raise ValueError(f"jobs must be >= 1, got {jobs}")
    if not scenarios:
        return BatchResult(metrics=[])
    traced = set(trace)
    chunks = _chunks(scenarios, jobs=jobs, max_vector=max_vector)
    weights = [len(c) * _samples(scenarios[c[0]]) for c in chunks]
    total = sum(weights)
    label = f"{len(scenarios)} runs"
    metrics: list[RunMetrics | None] = [None] * len(scenarios)
    traces: dict[int, Trace] = {}

    def collect(chunk: list[int], outcome: tuple[list[RunMetrics], dict[int, Trace]]) -> None:
        for i, m in zip(chunk, outcome[0]):
            metrics[i] = m
        traces.update({chunk[local]: t for local, t in outcome[1].items()})

    started = time.perf_counter()
    if jobs == 1 or len(chunks) == 1:  # in this process
        done = 0
        for chunk, weight in zip(chunks, weights):
            size = len(chunk)
            report = (lambda s, base=done, size=size: progress(label, (base + s * size) / total)) if progress else None
            local = [j for j, i in enumerate(chunk) if i in traced]
            collect(chunk, _run_vector([scenarios[i] for i in chunk], trace=local, report=report))
            done += weight
    else:
        shared = multiprocessing.Array("d", len(chunks), lock=False)
        with ProcessPoolExecutor(max_workers=jobs, initializer=_init_worker, initargs=(shared,)) as pool:
            pending: dict[Future[Any], list[int]] = {
                pool.submit(_worker, task, [scenarios[i] for i in chunk], [j for j, i in enumerate(chunk) if i in traced]): chunk
                for task, chunk in enumerate(chunks)
            }
            while pending:
                finished, _ = wait(pending, timeout=0.1, return_when=FIRST_COMPLETED)
                for future in finished:
                    collect(pending.pop(future), future.result())
                if progress is not None:
                    progress(label, min(sum(shared) / total, 1.0) if pending else 1.0)
    wall = time.perf_counter() - started
    if progress is not None:
        progress(label, 1.0)
    logger.debug("%d runs in %d vectors: %.2f s", len(scenarios), len(chunks), wall)
    return BatchResult(
        metrics=[m for m in metrics if m is not None], traces=traces,
        run_steps=sum(_samples(s) for s in scenarios), wall_time_s=wall, vectors=len(chunks),
    )
