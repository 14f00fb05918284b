"""The networked control loop: one :class:`~controller.Compensator` behind a link.

It sees only what a controller on real hardware sees: sampled states arriving over the
network (the newest wins), and it answers each with a command echoing the state's seq.
Parameter and reference puts are applied at the next sample. With ``reactive`` it answers
from the link's receiving thread (a Zenoh callback), saving a thread hand-off per sample.
Restarting it mid-run works: the compensator starts afresh on the plant time of the first
state it receives.

A state it has already answered (the same ``seq`` again: a lockstep emulator republishes
the pending state when its command is late) gets the same command again, and Algorithm 1
is not stepped a second time on one sample — that would move ``kc_hat`` and the reference
filter, and a lockstep run would no longer be the offline one.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import Union

from afcbench.bench_stats import RunTotals, StatsWindow
from afcbench.link.base import ControllerLink
from afcbench.messages import BenchStats, ParamsPut, PlantCommand, PlantState, ReferencePut, Telemetry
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
        reactive: bool = False,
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
        self._idle_ns = int(idle_warning_s * NS_PER_S)
        self._idle_reported = False
        self._reactive = reactive
        self.clock = clock or WallClock()
        self.last_seq: int | None = None
        self.last_command: PlantCommand | None = None
        self.repeated_states = 0
        """states answered again with their earlier command (republished by the emulator)"""
        self.last_state_ns = 0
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

    def _answer(self, state: PlantState, received_ns: int, stats: StatsWindow) -> None:
        """One sample: puts, Algorithm 1, the command, then telemetry."""
        if state.seq == self.last_seq and self.last_command is not None:
            self.link.publish_command(self.last_command)
            self.repeated_states += 1
            if self.repeated_states == 1:
                _log.info("state %d came again (republished by the emulator): answered with the same command; "
                          "further repeats are counted silently", state.seq)
            return
        compensator = self.compensator
        self._apply_puts(state.t)
        u = compensator.step(state.t, state.position, state.velocity)
        command = self.last_command = PlantCommand(t=state.t, u=u, seq=state.seq)
        self.link.publish_command(command)
        stats.latency(self.clock.now_ns() - received_ns)
        stats.sample()
        if self.last_seq is not None and state.seq > self.last_seq + 1:
            stats.miss(state.seq - self.last_seq - 1)  # states that were never answered
        self.last_seq = state.seq
        self.last_state_ns = received_ns
        if state.seq % self._telemetry_every == 0:
            self._publish_telemetry(compensator.telemetry(state.seq))

    def _idle(self, now: int, stats: StatsWindow) -> None:
        """Between states: warn once per outage, publish stats when due."""
        silent = now - self.last_state_ns
        if not self._idle_reported and silent > self._idle_ns:
            _log.warning("no plant/state for %.1f s: is the emulator running?", silent / 1e9)
            self._idle_reported = True
        elif self._idle_reported and silent < self._idle_ns:
            _log.warning("plant/state is back (seq %s)", self.last_seq)
            self._idle_reported = False
        if stats.due(now):
            self._publish_stats(stats.publish(now, rejected=self._rejected()))
            self._gc.collect(0)

    def run(self, stop: threading.Event) -> RunTotals:
        """Answer states until ``stop`` is set; return the run's totals."""
        clock = self.clock
        stats = StatsWindow(role="controller", start_ns=clock.now_ns(), period_s=self._stats_period_s)
        self.last_state_ns = clock.now_ns()
        with gc_frozen() as gc_control:
            self._gc = gc_control
            if self._reactive:
                self._run_reactive(stop, stats)
            else:
                while not stop.is_set():
                    state = self.link.poll_state(0.1)
                    now = clock.now_ns()
                    if state is not None:
                        self._answer(state, now, stats)
                    self._idle(now, stats)
        now = clock.now_ns()
        self.totals = stats.totals(now, rejected=self._rejected())
        return self.totals

    def _run_reactive(self, stop: threading.Event, stats: StatsWindow) -> None:
        """Answer from the link's receiving thread: no hand-off to this thread per sample."""
        lock = threading.Lock()
        clock = self.clock

        def on_state(state: PlantState) -> None:
            with lock:
                self._answer(state, clock.now_ns(), stats)

        self.link.set_listener(on_state)
        try:
            while not stop.wait(0.05):
                with lock:
                    self._idle(clock.now_ns(), stats)
        finally:
            self.link.set_listener(None)
