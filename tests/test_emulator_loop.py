"""The emulator and controller loops in one process over the memory link (fast, no network)."""

from __future__ import annotations

import threading
import time

import pytest

from afcbench.link import memory_pair
from afcbench.messages import BenchStats, FrictionPut, PlantCommand, Telemetry
from afcbench.scenario import load_scenario
from afcbench.simulate import simulate_run
from controller.loop import ControlLoop
from plant_emulator.emulator import ClockMode, Emulator, EmulatorOptions
from tests.bench_helpers import TelemetrySink


def _start_controller(scenario, link, telemetry: list, stats: list) -> tuple[threading.Event, threading.Thread]:
    stop = threading.Event()
    loop = ControlLoop(scenario, link=link, puts=lambda: [], publish_telemetry=telemetry.append, publish_stats=stats.append)
    thread = threading.Thread(target=loop.run, args=(stop,), daemon=True)
    thread.start()
    return stop, thread


def test_lockstep_over_memory_link_matches_simulate_bit_for_bit() -> None:
    scenario = load_scenario("paper-fig3", overrides=[("duration", 0.5)]).runs()[1]  # S_old
    plant_link, controller_link, _ = memory_pair()
    telemetry: list[Telemetry] = []
    stats: list[BenchStats] = []
    stop, thread = _start_controller(scenario, controller_link, telemetry, stats)
    emulator = Emulator(scenario, link=plant_link, friction_puts=lambda: [], publish_stats=stats.append,
                        options=EmulatorOptions(clock=ClockMode.LOCKSTEP, run_until=scenario.duration))
    totals = emulator.run(threading.Event())
    stop.set()
    thread.join(5)
    offline = TelemetrySink()
    simulate_run(scenario, sink=offline)
    assert totals.samples == len(offline.telemetry) == 5001
    assert telemetry == offline.telemetry
    assert emulator.emulated.plant.t == pytest.approx(0.5)


def test_wall_clock_watchdog_trips_and_resumes() -> None:
    scenario = load_scenario("servo-bench")
    plant_link, controller_link, _ = memory_pair()
    stats: list[BenchStats] = []
    puts: list[FrictionPut] = []
    emulator = Emulator(scenario, link=plant_link, friction_puts=lambda: [puts.pop() for _ in range(len(puts))],
                        publish_stats=stats.append, options=EmulatorOptions(watchdog_s=0.05, stats_period_s=0.2))
    stop = threading.Event()
    thread = threading.Thread(target=emulator.run, args=(stop,), daemon=True)
    thread.start()
    try:
        # A controller that pushes hard for 0.3 s, then goes silent, then comes back.
        def answer(duration: float, u: float) -> None:
            end = time.monotonic() + duration
            while time.monotonic() < end:
                state = controller_link.poll_state(0.05)
                if state is not None:
                    controller_link.publish_command(PlantCommand(t=state.t, u=u, seq=state.seq))

        answer(0.3, 6.0)
        assert emulator.u == 6.0 and not emulator.fault
        assert emulator.emulated.plant.velocity > 0.0  # it broke away: |u| > kc = 2
        time.sleep(0.2)
        assert emulator.fault and emulator.watchdog_faults == 1 and emulator.u == 0.0
        puts.append(FrictionPut(friction_level=7.5))
        answer(0.2, 1.0)
        assert not emulator.fault and emulator.watchdog_faults == 1
        assert emulator.emulated.plant.friction_level == 7.5
        # A command for a sample never published is dropped, not applied.
        controller_link.publish_command(PlantCommand(t=0.0, u=99.0, seq=emulator.seq + 1000))
        time.sleep(0.05)
        assert emulator.u in (0.0, 1.0) and emulator.stale_commands >= 1  # (the watchdog may trip again)
    finally:
        stop.set()
        thread.join(5)
    assert any(s.fault for s in stats) and stats[-1].watchdog_faults >= 1


def test_a_state_that_comes_again_gets_the_same_command_and_no_second_step() -> None:
    """A lockstep emulator republishes the pending state when its command is late (a
    controller held up by a slow observer): Algorithm 1 must not run twice on one sample."""
    from afcbench import messages
    from afcbench.keys import Key
    from afcbench.messages import PlantState
    from controller.compensator import Compensator, CompensatorConfig
    from afcbench.reference import Reference

    scenario = load_scenario("paper-fig3", overrides=[("duration", 0.01)]).runs()[1]
    plant_link, controller_link, wire = memory_pair()
    telemetry: list[Telemetry] = []
    loop = ControlLoop(scenario, link=controller_link, puts=lambda: [], publish_telemetry=telemetry.append,
                       publish_stats=lambda _s: None, reactive=True)
    stop = threading.Event()
    thread = threading.Thread(target=loop.run, args=(stop,), daemon=True)
    thread.start()
    commands: list[PlantCommand] = []
    plant_link.set_listener(commands.append)
    states = [PlantState(t=k * 1e-4, position=0.01 * k, velocity=0.1, friction_force=0.0, friction_level=1.0,
                         stuck=False, seq=k) for k in range(3)]
    try:
        deadline = time.monotonic() + 5
        while not wire.has_receiver(Key.STATE) or controller_link._listener is None:  # the loop is listening
            assert time.monotonic() < deadline
            time.sleep(0.001)
        for state in (states[0], states[1], states[1], states[1], states[2]):
            wire.inject(Key.STATE, messages.encode(state))
    finally:
        stop.set()
        thread.join(5)
    reference = Compensator(CompensatorConfig.from_scenario(scenario),
                            reference=Reference(scenario.reference.points, repeat=scenario.reference.repeat))
    expected = [reference.step(s.t, s.position, s.velocity) for s in states]
    assert [c.seq for c in commands] == [0, 1, 1, 1, 2]
    assert [c.u for c in commands] == [expected[0], expected[1], expected[1], expected[1], expected[2]]
    assert [m.seq for m in telemetry] == [0, 1, 2]  # one telemetry per sample
    assert telemetry[-1].kc_hat == reference.kc_hat
    assert loop.repeated_states == 2
