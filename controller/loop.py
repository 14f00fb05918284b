"""The networked control loop: one :class:`~controller.Compensator` behind a link.

It sees only what a controller on real hardware sees: sampled states arriving over the
network (the newest wins), and it answers each with a command echoing the state's seq.
Parameter and reference puts are applied at the next sample. Restarting it mid-run works:
the compensator starts afresh on the plant time of the first state it receives.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import Union

from afcbench.bench_stats import RunTotals, StatsWindow
from afcbench.link.base import ControllerLink
from afcbench.messages import BenchStats, ParamsPut, PlantCommand, ReferencePut, Telemetry
from afcbench.reference import Reference
from afcbench.rt import NS_PER_S, Clock, WallClock, gc_frozen
from afcbench.scenario import Scenario
from controller.compensator import Compensator, CompensatorConfig

__all__ = ["ControlLoop"]

_log = logging.getLogger(__name__)

SupervisoryPut = Union[ParamsPut, ReferencePut]


class ControlLoop:
    """Answers every state with a command; publishes telemetry and 1 Hz stats."""

    def __init__(
        self,
        scenario: Scenario,
        *,
        link: ControllerLink,
        puts: Callable[[], list[SupervisoryPut]],
        publish_telemetry: Callable[[Telemetry], None],
        publish_stats: Callable[[BenchStats], None],
        rejected_elsewhere: Callable[[], int] = lambda: 0,
        telemetry_every: int = 1,
        stats_period_s: float = 1.0,
        idle_warning_s: float = 2.0,
        clock: Clock | None = None,
    ) -> None:
        if telemetry_every < 1:
            raise ValueError(f"telemetry_every must be >= 1, got {telemetry_every}")
        reference = Reference(scenario.reference.points, repeat=scenario.reference.repeat)
        self.compensator = Compensator(CompensatorConfig.from_scenario(scenario), reference=reference)
        self.link = link
        self._puts = puts
        self._publish_telemetry = publish_telemetry
        self._publish_stats = publish_stats
        self._rejected_elsewhere = rejected_elsewhere
        self._telemetry_every = telemetry_every
        self._stats_period_s = stats_period_s
        self._idle_warning_s = idle_warning_s
        self.clock = clock or WallClock()
        self.last_seq: int | None = None
        self.totals: RunTotals | None = None

    def _rejected(self) -> int:
        return self.link.counters().rejected_total + self._rejected_elsewhere()

    def _apply_puts(self, t: float) -> None:
        for put in self._puts():
            if isinstance(put, ParamsPut):
                changes = put.changes()
                self.compensator.set_params(**changes)
                _log.info("parameters from t = %.4f s: %s", t, changes)
            else:
                self.compensator.set_reference(Reference(put.points, start=t))
                _log.info("new reference from t = %.4f s (%d points)", t, len(put.points))

    def run(self, stop: threading.Event) -> RunTotals:
        clock, link, compensator = self.clock, self.link, self.compensator
        stats = StatsWindow(role="controller", start_ns=clock.now_ns(), period_s=self._stats_period_s)
        idle_ns = int(self._idle_warning_s * NS_PER_S)
        last_state_ns = clock.now_ns()
        idle_reported = False
        every = self._telemetry_every
        with gc_frozen() as gc_control:
            while not stop.is_set():
                state = link.poll_state(0.1)
                now = clock.now_ns()
                if state is None:
                    if not idle_reported and now - last_state_ns > idle_ns:
                        _log.warning("no plant/state for %.1f s: is the emulator running?", (now - last_state_ns) / 1e9)
                        idle_reported = True
                    if stats.due(now):
                        self._publish_stats(stats.publish(now, rejected=self._rejected()))
                    continue
                if idle_reported:
                    _log.warning("plant/state is back (seq %d)", state.seq)
                    idle_reported = False
                last_state_ns = now
                self._apply_puts(state.t)
                u = compensator.step(state.t, state.position, state.velocity)
                link.publish_command(PlantCommand(t=state.t, u=u, seq=state.seq))
                stats.latency(clock.now_ns() - now)
                stats.sample()
                if self.last_seq is not None and state.seq > self.last_seq + 1:
                    stats.miss(state.seq - self.last_seq - 1)  # states that were never answered
                self.last_seq = state.seq
                if state.seq % every == 0:
                    self._publish_telemetry(compensator.telemetry(state.seq))
                if stats.due(now):
                    self._publish_stats(stats.publish(now, rejected=self._rejected()))
                    gc_control.collect(0)
        now = clock.now_ns()
        self.totals = stats.totals(now, rejected=self._rejected())
        return self.totals
