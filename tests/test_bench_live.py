"""The real-time bench with real processes and real Zenoh sessions on loopback."""

from __future__ import annotations

import json
import re
import signal
import time
from pathlib import Path

import pytest

from afcbench import messages
from afcbench.keys import Key, key_expr
from afcbench.messages import BenchStats, FrictionPut, PlantState, Telemetry
from afcbench.scenario import load_scenario
from afcbench.simulate import simulate_run
from tests.bench_helpers import Collector, TelemetrySink, Processes, client, endpoint, free_port, pid_alive, wait_for_port, wait_until


@pytest.fixture()
def procs(tmp_path: Path):
    processes = Processes(tmp_path)
    yield processes
    processes.stop_all()
    for proc in processes.started:
        assert not pid_alive(proc.pid), f"{proc.name} (pid {proc.pid}) was left running"


@pytest.fixture()
def router(procs: Processes) -> int:
    port = free_port()
    procs.start("router", "router", "--listen", endpoint(port))
    wait_for_port(port)
    return port


def test_lockstep_up_reproduces_the_offline_run(procs: Processes, router: int) -> None:
    overrides = ["--set", "duration=0.3", "--run", "P = 5"]
    scenario = load_scenario("paper-fig6", overrides=["duration=0.3"]).runs()[1]
    offline = TelemetrySink()
    simulate_run(scenario, sink=offline)
    with client(router) as session:
        telemetry = Collector(session, "ls", Key.TELEMETRY)
        states = Collector(session, "ls", Key.STATE)
        up = procs.start("up", "up", "paper-fig6", *overrides, "--headless", "--clock", "lockstep",
                         "--bench", "ls", "--connect", endpoint(router))
        assert up.wait(120) == 0, up.output()
        live = {m.seq: m for m in telemetry.snapshot()}
        published = {m.seq: m for m in states.snapshot()}
    assert len(offline.telemetry) == 3001
    # Lockstep publishes losslessly (block congestion control): this test's subscription,
    # an observer through the router, gets every sample, the loop waiting for it if need be.
    missing = sorted(set(range(3001)) - set(live))
    assert not missing and set(live) == set(range(3001)), f"{len(missing)} telemetry samples lost: {missing[:10]}"
    assert set(published) == set(range(3001)), f"{3001 - len(published)} states lost"
    for expected in offline.telemetry:
        assert live[expected.seq] == expected  # bit for bit: same code, same samples
    assert published[3000].t == pytest.approx(0.3)
    assert "emulator: 3001 samples" in up.output()  # every sample answered, in lockstep


def test_a_frozen_recorder_stalls_a_lockstep_run_but_never_changes_it(procs: Processes, router: int,
                                                                       tmp_path: Path) -> None:
    """Lockstep publishes losslessly, so a recorder that stops reading (SIGSTOP) holds the
    loop up — the emulator republishes its pending state meanwhile — until Zenoh closes the
    recorder's session; the run then completes, every sample still the offline one (a
    republished state is not stepped twice), and the observers that are alive get the run's
    end. Samples in flight when the router gives up on the frozen recorder can be lost to
    the other observers too (seen here: none, or a block of 10,000), so this test does not
    ask for all of them."""
    overrides = ["--set", "duration=2", "--run", "P = 5"]
    scenario = load_scenario("paper-fig6", overrides=["duration=2"]).runs()[1]
    offline = TelemetrySink()
    simulate_run(scenario, sink=offline)
    recorder = procs.start("record", "record", "--out", str(tmp_path / "frozen.mcap"), "--bench", "fz",
                           "--connect", endpoint(router))
    wait_until(lambda: "recording bench fz" in recorder.output(), timeout=30, what="the recorder")
    recorder.signal(signal.SIGSTOP)
    try:
        with client(router) as session:
            telemetry = Collector(session, "fz", Key.TELEMETRY)
            up = procs.start("up", "up", "paper-fig6", *overrides, "--headless", "--clock", "lockstep",
                             "--bench", "fz", "--connect", endpoint(router))
            assert up.wait(180) == 0, up.output()
            live = {m.seq: m for m in telemetry.snapshot()}
    finally:
        recorder.signal(signal.SIGCONT)
    assert len(offline.telemetry) == 20001
    assert "emulator: 20001 samples" in up.output()  # every sample answered
    # The loop's own links to the router outlast the router's patience with the frozen
    # recorder (--lossless: 60 s against 5 s), so the end of the run reaches the live observer.
    tail = sorted(set(range(19_501, 20_001)) - set(live))
    assert not tail, f"{len(tail)} of the last 500 samples lost: {tail[:10]}"
    for expected in offline.telemetry:
        if expected.seq in live:
            assert live[expected.seq] == expected, expected.seq  # no sample stepped twice


def _run_wall(procs: Processes, router: int, bench: str, *extra: str) -> tuple[list[Telemetry], list[PlantState], list[BenchStats]]:
    with client(router) as session:
        telemetry = Collector(session, bench, Key.TELEMETRY)
        states = Collector(session, bench, Key.STATE)
        stats = Collector(session, bench, Key.STATS)
        up = procs.start("up", "up", *extra, "--headless", "--bench", bench, "--connect", endpoint(router))
        assert up.wait(60) == 0, up.output()
        return telemetry.snapshot(), states.snapshot(), stats.snapshot()


def test_wall_clock_removes_the_steady_state_error_like_offline(procs: Processes, router: int) -> None:
    telemetry, states, stats = _run_wall(procs, router, "wall", "servo-bench", "--set", "duration=8.2")
    scenario = load_scenario("servo-bench", overrides=["duration=8.2"])
    offline = TelemetrySink()
    simulate_run(scenario, sink=offline)
    # The hold from t = 1 to 4 s at 1.5 rad: the friction (kc = 2 V, 0.95 rad of P-action) is
    # compensated and the hold ends inside the dead zone, live as offline.
    live_end = [m for m in telemetry if 3.8 <= m.t <= 3.99]
    offline_end = [m for m in offline.telemetry if 3.8 <= m.t <= 3.99]
    assert live_end and offline_end
    assert max(abs(m.error) for m in offline_end) <= 0.0101
    assert max(abs(m.error) for m in live_end) <= 0.0101
    # After the ramp from 4 to 8 s the estimate has converged to kc (offline within 5 %; live
    # the wall clock's jitter on the velocity error keeps it within 15 %).
    ramp_end = [m for m in telemetry if 7.9 <= m.t <= 7.99]
    offline_ramp_end = [m for m in offline.telemetry if 7.9 <= m.t <= 7.99]
    assert offline_ramp_end[-1].kc_hat == pytest.approx(2.0, rel=0.05)
    assert ramp_end and ramp_end[-1].kc_hat == pytest.approx(2.0, rel=0.15)
    emulator_stats = [s for s in stats if s.role == "emulator"]
    assert emulator_stats and emulator_stats[-1].samples >= 0.9 * 8.2 / 0.0025
    assert {s.role for s in stats} == {"emulator", "controller"}


def test_friction_put_shows_in_the_next_state_sample(procs: Processes, router: int) -> None:
    with client(router) as session:
        states = Collector(session, "fr", Key.STATE)
        up = procs.start("up", "up", "--headless", "--bench", "fr", "--connect", endpoint(router), "--duration", "20")
        first = states.wait_for(lambda s: s.t > 0.5, timeout=20)
        assert first.friction_level == 2.0
        for level in (3.25, 0.0, 5.5):
            seen = states.last().seq
            session.put(key_expr("fr", Key.FRICTION), messages.encode(FrictionPut(friction_level=level)))
            changed = states.wait_for(lambda s, level=level: s.friction_level == level, timeout=5)
            # The emulator applies a put at its next wake; the put's own trip through the router
            # is the rest. A generous bound (20 samples = 50 ms) that only a broken loop misses.
            assert changed.seq <= seen + 20, f"applied {changed.seq - seen} samples after the put"
            before = [s for s in states.snapshot() if s.seq < changed.seq][-1]
            assert before.friction_level != level  # it changed exactly at one sample
        up.signal(signal.SIGTERM)
        assert up.wait(20) == 0


def test_bad_input_is_rejected_counted_and_never_reaches_the_plant(procs: Processes, router: int) -> None:
    garbage = [
        (Key.FRICTION, b"not json"), (Key.FRICTION, b'{"friction_level": NaN}'),
        (Key.FRICTION, b'{"friction_level": -1.0}'), (Key.FRICTION, b'{"friction_level": "high"}'),
        (Key.FRICTION, b'{"friction_level": 1e999}'), (Key.FRICTION, b'{"level": 3}'),
        (Key.PARAMS, b'{"scheme": "magic"}'), (Key.PARAMS, b'{"P": -5}'), (Key.PARAMS, b'{"lambda": "x"}'),
        (Key.PARAMS, b'{"P": NaN}'), (Key.REFERENCE, b'{"points": []}'), (Key.REFERENCE, b'{"points": [[0, NaN]]}'),
        (Key.COMMAND, b'{"t": 0, "u": NaN, "seq": 1}'), (Key.COMMAND, b'{"t": 0, "u": 1e300, "seq": 1}'),
        (Key.COMMAND, b"\x00\xff"),
    ]
    with client(router) as session:
        states = Collector(session, "bad", Key.STATE)
        telemetry = Collector(session, "bad", Key.TELEMETRY)
        stats = Collector(session, "bad", Key.STATS)
        up = procs.start("up", "up", "--headless", "--bench", "bad", "--connect", endpoint(router), "--duration", "30")
        states.wait_for(lambda s: s.t > 0.5, timeout=20)
        for key, payload in garbage:
            session.put(key_expr("bad", key), payload)
        time.sleep(2.5)  # two stats periods
        try:
            emulator = stats.wait_for(lambda s: s.role == "emulator" and s.rejected >= 9, timeout=5)
            controller = stats.wait_for(lambda s: s.role == "controller" and s.rejected >= 6, timeout=5)
        except AssertionError:
            raise AssertionError([(s.role, s.rejected) for s in stats.snapshot()]) from None
        assert emulator.rejected == 9 and controller.rejected == 6
        assert all(s.friction_level == 2.0 for s in states.snapshot())
        assert all(m.scheme == "adaptive" for m in telemetry.snapshot())
        assert up.process.poll() is None, "the bench keeps running"
        up.signal(signal.SIGTERM)
        assert up.wait(20) == 0


@pytest.mark.parametrize("path", ["router", "direct"])
def test_controller_restart_under_the_emulator_watchdog(procs: Processes, router: int, path: str) -> None:
    common = ["--bench", "wd", "--connect", endpoint(router)]
    if path == "direct":  # the restarted controller listens again; the emulator reconnects
        common += ["--loop-endpoint", endpoint(free_port())]
    with client(router) as session:
        stats = Collector(session, "wd", Key.STATS)
        telemetry = Collector(session, "wd", Key.TELEMETRY)
        states = Collector(session, "wd", Key.STATE)
        controller = procs.start("controller", "controller", *common)
        procs.start("emulator", "emulator", *common)
        telemetry.wait_for(lambda m: m.t > 1.0, timeout=20)
        controller.signal(signal.SIGKILL)
        controller.wait(10)
        faulted = stats.wait_for(lambda s: s.role == "emulator" and s.fault, timeout=5)
        assert faulted.watchdog_faults >= 1
        held = states.last()
        assert held.t > 1.0, "the emulator keeps running without its controller"
        procs.start("controller-2", "controller", *common)
        resumed = stats.wait_for(lambda s: s.role == "emulator" and not s.fault and s.samples > faulted.samples, timeout=20)
        assert resumed.watchdog_faults >= faulted.watchdog_faults
        after = telemetry.wait_for(lambda m: m.t > held.t + 0.5, timeout=20)
        assert after.t > held.t  # the new controller picked up on the plant's time


def test_direct_loop_link_delivers_once_and_observers_still_see_everything(
    procs: Processes, router: int, tmp_path: Path
) -> None:
    """With --loop-endpoint the loop's messages take the peer link, once (the router does not
    deliver them a second time), while a client of the router still sees every one."""
    common = ["--bench", "dl", "--connect", endpoint(router), "--loop-endpoint", endpoint(free_port())]
    with client(router) as session:
        states = Collector(session, "dl", Key.STATE)
        commands = Collector(session, "dl", Key.COMMAND)
        controller = procs.start("controller", "controller", *common, "--stats-json", str(tmp_path / "c.json"))
        time.sleep(1.0)
        emulator = procs.start("emulator", "emulator", *common, "--duration", "4",
                               "--stats-json", str(tmp_path / "e.json"))
        assert emulator.wait(30) == 0, emulator.output()
        time.sleep(0.3)
        controller.signal(signal.SIGTERM)
        assert controller.wait(20) == 0, controller.output()
        emulated = json.loads((tmp_path / "e.json").read_text())
        answered = json.loads((tmp_path / "c.json").read_text())
        seen_states, seen_commands = states.snapshot(), commands.snapshot()
    assert emulated["samples"] >= 0.9 * 4 / 0.0025
    # Every state answered once: twice as many would mean a second delivery via the router.
    assert emulated["samples"] - 5 <= answered["samples"] <= emulated["samples"] + 1
    assert emulated["watchdog_faults"] == 0
    assert "startup_samples" in emulated
    # The observer (through the router) saw the loop's traffic too, each message once.
    assert len({s.seq for s in seen_states}) == len(seen_states) >= 0.95 * emulated["samples"]
    assert len({c.seq for c in seen_commands}) == len(seen_commands) >= 0.95 * answered["samples"]


def test_up_stops_cleanly_and_names_a_dead_process(procs: Processes) -> None:
    port = free_port()
    up = procs.start("up", "up", "--headless", "--bench", "down", "--listen", endpoint(port))
    wait_until(lambda: "emulator" in up.output() and "pid" in up.output(), timeout=20, what="up's process list")
    pids = {m.group(1): int(m.group(2)) for m in re.finditer(r"^\s+(\w+)\s+pid (\d+)", up.output(), re.M)}
    assert set(pids) == {"router", "controller", "emulator"}
    time.sleep(1.0)
    up.signal(signal.SIGINT)
    assert up.wait(30) == 0
    for name, pid in pids.items():
        assert not pid_alive(pid), f"{name} left behind"

    port = free_port()
    up = procs.start("up-2", "up", "--headless", "--bench", "dead", "--listen", endpoint(port))
    wait_until(lambda: "emulator" in up.output() and "pid" in up.output(), timeout=20, what="up's process list")
    pids = {m.group(1): int(m.group(2)) for m in re.finditer(r"^\s+(\w+)\s+pid (\d+)", up.output(), re.M)}
    time.sleep(1.0)
    import os

    os.kill(pids["controller"], signal.SIGKILL)
    assert up.wait(30) == 1
    assert "controller" in up.output() and "exited with code -9" in up.output()
    for name, pid in pids.items():
        assert not pid_alive(pid), f"{name} left behind"


def _up_plan(*words: str) -> dict[str, list[str]]:
    """The command lines `afcbench up WORDS` would start, by process name (nothing runs)."""
    import argparse

    from afcbench import launcher
    from afcbench.cli import build_parser

    args = build_parser().parse_args(["up", "--headless", *words])
    assert isinstance(args, argparse.Namespace)
    launcher.choose_loop_endpoint(args, via_router=args.loop_via_router)  # as launcher.run does
    return {child.name: child.argv for child in launcher.Bench(args).plan()}


def test_up_gives_the_loop_a_direct_link_unless_told_otherwise() -> None:
    from afcbench.rt import LOOP_FIFO_PRIORITY, fifo_permitted

    assert all("--fifo" not in argv for argv in _up_plan().values())  # off unless asked for
    plan = _up_plan("--fifo", "auto")
    controller, emulator = plan["controller"], plan["emulator"]
    endpoint = controller[controller.index("--loop-endpoint") + 1]
    assert endpoint.startswith("tcp/127.0.0.1:")  # loopback only
    assert emulator[emulator.index("--loop-endpoint") + 1] == endpoint
    assert "--loop-endpoint" not in plan["router"]
    for argv in (controller, emulator):  # SCHED_FIFO for a wall-clock loop when permitted (root in CI)
        if fifo_permitted():
            assert argv[argv.index("--fifo") + 1] == str(LOOP_FIFO_PRIORITY)
        else:
            assert "--fifo" not in argv

    routed = _up_plan("--loop-via-router", "--fifo", "off")
    assert all("--loop-endpoint" not in argv and "--fifo" not in argv for argv in routed.values())
    lockstep = _up_plan("--clock", "lockstep", "--fifo", "auto")
    assert "--fifo" not in lockstep["emulator"] and "--fifo" not in lockstep["controller"]
    # Lockstep publishes losslessly (observers get every sample); the wall clock never waits.
    assert "--lossless" in lockstep["emulator"] and "--lossless" in lockstep["controller"]
    assert all("--lossless" not in argv for argv in plan.values())
    explicit = _up_plan("--loop-endpoint", "tcp/127.0.0.1:7600", "--fifo", "20")
    assert explicit["emulator"][explicit["emulator"].index("--loop-endpoint") + 1] == "tcp/127.0.0.1:7600"
    assert explicit["emulator"][explicit["emulator"].index("--fifo") + 1] == "20"
    assert all("--cpu-dma-latency" not in argv for argv in explicit.values())  # not asked unless told
    held = _up_plan("--cpu-dma-latency", "0")
    for name, argv in held.items():
        if name in ("emulator", "controller"):
            assert argv[argv.index("--cpu-dma-latency") + 1] == "0"
        else:
            assert "--cpu-dma-latency" not in argv


def test_bench_loop_measures_the_direct_link_beside_the_router_path() -> None:
    """`bench loop --baseline` over Zenoh: the bench as `up` runs it, then the loop through
    the router, in one run; each with its figures and a verdict against the target."""
    import subprocess
    import sys

    done = subprocess.run(
        [sys.executable, "-m", "afcbench.cli", "bench", "loop", "--rate", "400", "--duration", "2", "--baseline"],
        capture_output=True, text=True, timeout=180, check=False,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    result = json.loads(done.stdout)
    baseline = result["via_router_baseline"]
    assert result["loop_path"] == "direct peer-to-peer" and baseline["loop_path"] == "via the router"
    for run in (result, baseline):
        assert run["samples"] >= 0.8 * 2 * 400 and run["rejected"] == 0
        assert 0 < run["latency_p50_us"] <= run["latency_p99_us"] <= run["latency_p999_us"]
        assert isinstance(run["target_met"], bool)
        assert run["target_met"] == (run["deadline_misses"] == 0 and run["latency_p99_us"] <= 500)
        assert run["startup_samples"] >= 0
        # The loop's own CPU (emulator + controller while running) is part of all processes' CPU.
        assert 0 < run["cpu_us_per_sample_loop"] <= run["cpu_us_per_sample_all_processes"]
