"""The real-time plant emulator: the scenario's plant behind a link, like a drive on a bus.

Two clocks (SPEC §3):

- ``wall``: the physics follows the wall clock exactly between events. A state sample is
  published every Ts (absolute deadlines, no drift); a command is applied at the instant
  it arrives; a friction put at the instant it arrives. Plant time is wall time since
  start, so a late command really arrives late for the plant.
- ``lockstep``: the plant advances exactly one Ts per command, as fast as the loop goes;
  the sample sequence is the offline simulator's, sample for sample.

Watchdog: armed by the first valid command; then with no valid command for ``watchdog_s`` the emulator applies u = 0, sets its
fault flag (``bench/stats``: ``fault``, ``watchdog_faults``) and resumes when commands
return, as a drive does on a lost fieldbus. The loop owns the plant; links and puts only
hand it validated messages. ``mirror_state`` also hands every state sample to observers
(in CAN mode the samples travel as frames, and the dashboard and recorder see them on Zenoh).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum

from afcbench.bench_stats import RunTotals, StatsWindow
from afcbench.link.base import PlantLink
from afcbench.messages import BenchStats, FrictionPut, PlantCommand, PlantState
from afcbench.rt import NS_PER_S, Clock, WallClock, gc_frozen
from afcbench.scenario import Scenario
from plant_emulator.emulated import EmulatedPlant

__all__ = ["ClockMode", "Emulator", "EmulatorOptions", "default_watchdog_s"]

_log = logging.getLogger(__name__)

_RING = 1024  # publish times kept for latency, by seq modulo this
_SPIN_NS = 200_000  # wake this early before a sample deadline, then spin


class ClockMode(str, Enum):
    WALL = "wall"
    LOCKSTEP = "lockstep"


def default_watchdog_s(Ts: float) -> float:
    """20 ms, or 5 Ts if that is longer."""
    return max(0.020, 5.0 * Ts)


@dataclass(frozen=True, kw_only=True)
class EmulatorOptions:
    clock: ClockMode = ClockMode.WALL
    watchdog_s: float | None = None
    """None: :func:`default_watchdog_s`"""
    run_until: float | None = None
    """plant seconds to run; None: until stopped"""
    reactive: bool = False
    """act on commands from the link's receiving thread (for links that deliver on their own
    thread, such as Zenoh's and CAN's; not for the in-process memory link)"""
    stats_period_s: float = 1.0


class Emulator:
    """Runs one scenario's plant against a :class:`PlantLink` until stopped or done."""

    def __init__(
        self,
        scenario: Scenario,
        *,
        link: PlantLink,
        friction_puts: Callable[[], list[FrictionPut]],
        publish_stats: Callable[[BenchStats], None],
        rejected_elsewhere: Callable[[], int] = lambda: 0,
        mirror_state: Callable[[PlantState], None] | None = None,
        options: EmulatorOptions = EmulatorOptions(),
        clock: Clock | None = None,
    ) -> None:
        self.scenario = scenario
        self.emulated = EmulatedPlant(scenario)
        self.link = link
        self._friction_puts = friction_puts
        self._publish_stats = publish_stats
        self._rejected_elsewhere = rejected_elsewhere
        self._mirror = mirror_state
        self.options = options
        self.clock = clock or WallClock()
        self.Ts = scenario.controller.Ts
        self.Ts_ns = int(round(self.Ts * NS_PER_S))
        self.watchdog_ns = int(round((options.watchdog_s or default_watchdog_s(self.Ts)) * NS_PER_S))
        self.seq = 0
        self.u = 0.0
        self.fault = False
        self.watchdog_faults = 0
        self.stale_commands = 0
        self._published_ns = [0] * _RING
        self._last_command_ns = 0
        self._armed = False
        self.totals: RunTotals | None = None

    # -- shared parts ------------------------------------------------------------------

    def _rejected(self) -> int:
        # Stale commands (duplicates, answers to samples long gone) are dropped but are not
        # malformed: they are counted apart, in ``stale_commands``.
        return self.link.counters().rejected_total + self._rejected_elsewhere()

    def _publish_state(self, now_ns: int) -> None:
        state = self.emulated.state(self.seq)
        self.link.publish_state(state)
        self._published_ns[self.seq % _RING] = now_ns
        if self._mirror is not None:
            self._mirror(state)

    def _apply_friction_puts(self) -> bool:
        puts = self._friction_puts()
        for put in puts:
            self.emulated.set_friction_level(put.friction_level)
            _log.info("friction level %.4g from t = %.4f s", put.friction_level, self.emulated.plant.t)
        return bool(puts)

    def _stats_tick(self, stats: StatsWindow, now_ns: int) -> None:
        if stats.due(now_ns):
            self._publish_stats(
                stats.publish(now_ns, rejected=self._rejected(), watchdog_faults=self.watchdog_faults, fault=self.fault)
            )
            self._gc.collect(0)  # right after a sample went out, while the controller computes

    def _trip(self, reason: str) -> None:
        if not self.fault:
            self.fault = True
            self.watchdog_faults += 1
            _log.warning("watchdog: %s; applying u = 0 until commands return", reason)

    def _resume(self) -> None:
        if self.fault:
            self.fault = False
            _log.warning("watchdog: commands are back; fault cleared")

    def _last_seq(self) -> int | None:
        until = self.options.run_until
        return None if until is None else int(round(until / self.Ts))

    def run(self, stop: threading.Event) -> RunTotals:
        """Run until ``stop`` is set or the scenario's time is up; return the run's totals."""
        start = self.clock.now_ns()
        stats = StatsWindow(role="emulator", start_ns=start, period_s=self.options.stats_period_s)
        with gc_frozen() as gc_control:
            self._gc = gc_control
            if self.options.clock is ClockMode.LOCKSTEP:
                self._run_lockstep(stop, stats)
            else:
                self._run_wall(stop, stats, start)
        now = self.clock.now_ns()
        self.totals = stats.totals(now, rejected=self._rejected(), watchdog_faults=self.watchdog_faults)
        self._publish_stats(
            stats.publish(now, rejected=self._rejected(), watchdog_faults=self.watchdog_faults, fault=self.fault)
        )
        return self.totals

    # -- wall clock --------------------------------------------------------------------

    def _run_wall(self, stop: threading.Event, stats: StatsWindow, t0: int) -> None:
        clock, link = self.clock, self.link
        self.emulated.sample()
        self._publish_state(t0)
        stats.sample()
        self._answered = -1  # seq of the last sample answered before the next one was due
        self._last_command_ns = t0
        self._pending: tuple[PlantCommand, int] | None = None
        self._next_due = t0 + self.Ts_ns
        if self.options.reactive:
            self._run_wall_reactive(stop, stats, t0)
            return
        while not stop.is_set():
            now = clock.now_ns()
            if now >= self._next_due - _SPIN_NS:
                clock.sleep_until_ns(self._next_due)
                if self._take_sample(clock.now_ns(), t0, stats):
                    return
                continue
            command = link.poll_command((self._next_due - _SPIN_NS - now) / NS_PER_S)
            if command is not None:
                self._receive_command(command, clock.now_ns(), t0, stats)

    def _run_wall_reactive(self, stop: threading.Event, stats: StatsWindow, t0: int) -> None:
        """Commands are applied from the link's receiving thread the moment they arrive;
        this thread only keeps the sample deadlines (one lock guards the plant)."""
        clock = self.clock
        lock = threading.Lock()

        def on_command(command: PlantCommand) -> None:
            with lock:
                self._receive_command(command, clock.now_ns(), t0, stats)

        self.link.set_listener(on_command)
        try:
            while not stop.is_set():
                # Sleep without the final spin: a spinning thread would hold the GIL just
                # when commands arrive; the sample's plant time stays exact either way.
                delay_ns = self._next_due - clock.now_ns()
                if delay_ns > 0:
                    time.sleep(delay_ns / NS_PER_S)
                with lock:
                    if self._take_sample(clock.now_ns(), t0, stats):
                        return
        finally:
            self.link.set_listener(None)

    def _take_sample(self, now: int, t0: int, stats: StatsWindow) -> bool:
        """A sample is due: the plant moves on to its instant and is measured and published.
        Returns True when the scenario's time is up."""
        emulated = self.emulated
        seq = (now - t0) // self.Ts_ns
        # Until the first command arrives the loop is not closed yet (the controller's
        # subscription is still propagating): unanswered samples then are start-up, not misses.
        count = stats.miss if self._armed else stats.startup
        if seq > self.seq + 1:  # the loop stalled: samples never taken
            count(seq - self.seq - 1)
        if self._answered != self.seq:
            count()
        self._watchdog(now, t0)
        emulated.apply(self.u, until=seq * self.Ts)
        self._apply_friction_puts()
        self.seq = seq
        emulated.sample()
        self._publish_state(now)
        stats.sample()
        self._next_due = t0 + (seq + 1) * self.Ts_ns
        if self._pending is not None:
            self._apply_command(self._pending[0], self._pending[1], t0=t0)
            self._pending = None
        last_seq = self._last_seq()
        if last_seq is not None and seq >= last_seq:
            return True
        self._stats_tick(stats, now)
        return False

    def _receive_command(self, command: PlantCommand, now: int, t0: int, stats: StatsWindow) -> None:
        if command.seq > self.seq or command.seq <= self.seq - _RING:
            self.stale_commands += 1  # answers a sample never (or too long ago) published
            return
        stats.latency(now - self._published_ns[command.seq % _RING])
        if now >= self._next_due:  # the next sample is due first; the command lands after it
            self._pending = (command, now)
            return
        if command.seq == self.seq:
            self._answered = self.seq
        self._apply_command(command, now, t0=t0)

    def _watchdog(self, now_ns: int, t0: int) -> None:
        # Armed by the first valid command, as a drive's: a bench starting up is no fault.
        if self._armed and not self.fault and now_ns - self._last_command_ns > self.watchdog_ns:
            tripped_at = (self._last_command_ns + self.watchdog_ns - t0) / NS_PER_S
            self.emulated.apply(self.u, until=max(self.emulated.plant.t, tripped_at))
            self.u = 0.0
            self._trip(f"no valid command for {(now_ns - self._last_command_ns) / 1e6:.1f} ms")

    def _apply_command(self, command: PlantCommand, arrived_ns: int, *, t0: int) -> None:
        """The command takes effect at the plant instant it arrived."""
        emulated = self.emulated
        emulated.apply(self.u, until=max(emulated.plant.t, (arrived_ns - t0) / NS_PER_S))
        self.u = command.u
        self._last_command_ns = arrived_ns
        self._armed = True
        self._resume()
        self._apply_friction_puts()

    # -- lockstep ----------------------------------------------------------------------

    def _lockstep_command(self, command: PlantCommand, now: int, stats: StatsWindow) -> bool:
        """Take one command: advance exactly one Ts and publish the next state.

        Returns True when the scenario's last sample has been answered.
        """
        if command.seq != self.seq:
            self.stale_commands += 1  # a duplicate answer (to a republished state) or a stale one
            return False
        stats.latency(now - self._published_ns[command.seq % _RING])
        stats.sample()
        self._last_command_ns = now
        self._armed = True
        self._resume()
        last_seq = self._last_seq()
        if last_seq is not None and self.seq >= last_seq:
            return True
        self._apply_friction_puts()
        self.emulated.apply(command.u, until=(self.seq + 1) * self.Ts)
        self.u = command.u
        self.seq += 1
        self.emulated.sample()
        self._publish_state(now)
        return False

    def _lockstep_idle(self, now: int, stats: StatsWindow) -> None:
        """No command for a while: flag the fault, publish the pending state again."""
        if self._armed and now - self._last_command_ns > self.watchdog_ns:
            self._trip(f"no command for sample {self.seq} in {(now - self._last_command_ns) / 1e6:.0f} ms")
        self._publish_state(now)  # a (re)started controller picks up here

    def _run_lockstep(self, stop: threading.Event, stats: StatsWindow) -> None:
        clock, link = self.clock, self.link
        self.emulated.sample()
        now = clock.now_ns()
        self._publish_state(now)
        self._last_command_ns = now
        wait_s = min(self.watchdog_ns, 50_000_000) / NS_PER_S
        if self.options.reactive:
            self._run_lockstep_reactive(stop, stats, wait_s)
            return
        while not stop.is_set():
            command = link.poll_command(wait_s)
            now = clock.now_ns()
            if command is None:
                self._lockstep_idle(now, stats)
            elif self._lockstep_command(command, now, stats):
                return
            self._stats_tick(stats, now)

    def _run_lockstep_reactive(self, stop: threading.Event, stats: StatsWindow, wait_s: float) -> None:
        """Step from the link's receiving thread: no hand-off to this thread per sample."""
        lock = threading.Lock()
        done = threading.Event()
        clock = self.clock

        def on_command(command: PlantCommand) -> None:
            with lock:
                if not done.is_set() and self._lockstep_command(command, clock.now_ns(), stats):
                    done.set()

        self.link.set_listener(on_command)
        try:
            progress = -1
            while not stop.is_set() and not done.wait(wait_s):
                with lock:
                    now = clock.now_ns()
                    if self.seq == progress:
                        self._lockstep_idle(now, stats)
                    progress = self.seq
                    self._stats_tick(stats, now)
        finally:
            self.link.set_listener(None)
