"""The dashboard (issue #5): real bench processes, real Zenoh on loopback, a real browser.

The module starts one bench (router, emulator, controller) and, after the first test has
measured the loop alone, one dashboard process; browsers are Debian's Chromium driven by
Playwright (tests/browser.py). Everything a test starts is stopped by PID at teardown,
and the ports are checked free again.
"""

# ruff: noqa: F811  (pytest fixtures imported from tests/browser.py are parameters here)
from __future__ import annotations

import json
import math
import os
import re
import signal
import socket
import statistics
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from afcbench import messages
from afcbench.keys import Key, key_expr
from afcbench.link.zenoh import declare_alive
from afcbench.messages import BenchStats, PlantState, ReferencePut, Telemetry
from afcbench.recording import open_recording
from afcbench.scenario import PlantModel, load_scenario
from afcbench.zenoh_config import Mode, make_config, open_session
from dashboard.programmes import FrictionPreset, ReferenceKind, friction_range, reference_programme
from dashboard.state import TRACE_COLUMNS, BenchModel, SignalRing, Trace
from tests.bench_helpers import Collector, Proc, Processes, endpoint, free_port, pid_alive, wait_for_port, wait_until
from tests.browser import (  # noqa: F401  (chromium, new_page and playwright_driver are fixtures)
    choose,
    chromium,
    control_id,
    dropdown_value,
    idle_priority,
    new_page,
    open_dashboard,
    pixel_variance,
    pixels,
    playwright_driver,
    poll,
    row_input,
    scene_clip,
    set_number,
    slider,
    slider_value,
)

ROOT = Path(__file__).resolve().parent.parent
BENCH = "dash"
URL_LINE = re.compile(r"afcbench dashboard: (http://\S+) \(bench (\S+)\)")


# -- pure parts ------------------------------------------------------------------------------


def test_friction_range_follows_the_plant_model() -> None:
    servo = friction_range(PlantModel.SERVO)
    arm = friction_range(load_scenario("paper-fig11").plant.model)
    assert (servo.maximum, arm.maximum) == (8.0, 0.5)
    assert servo.programme() == ((0.0, 4.0), (10.5, 6.0), (18.0, 2.0))  # the paper's kc(t)
    assert [servo.preset(p) for p in (FrictionPreset.OFF, FrictionPreset.LIGHT, FrictionPreset.HEAVY)] == [0, 1, 6]
    assert arm.programme()[1] == (10.5, 0.375)
    with pytest.raises(ValueError):
        servo.preset(FrictionPreset.PROGRAMME)


@pytest.mark.parametrize("kind", list(ReferenceKind))
def test_reference_programmes_are_valid_puts(kind: ReferenceKind) -> None:
    scenario = load_scenario("servo-bench")
    programme = reference_programme(kind, amplitude=0.8, speed=0.4, hold_at=0.3, scenario=scenario, horizon_s=100.0)
    put = ReferencePut(points=list(programme.points))
    decoded = messages.decode(ReferencePut, messages.encode(put))  # what a receiver accepts
    t = np.array([p[0] for p in decoded.points])
    x = np.array([p[1] for p in decoded.points])
    assert t[0] == 0.0 and np.all(np.diff(t) >= 0.0)
    if kind is ReferenceKind.HOLD:
        assert decoded.points == [(0.0, 0.3)] and programme.period_s is None
        return
    assert programme.period_s is not None and programme.period_s >= 100.0
    assert t[-1] == pytest.approx(programme.period_s)  # unrolled over the whole horizon
    if kind is ReferenceKind.SCENARIO:
        assert decoded.points[: len(scenario.reference.points)] == [tuple(p) for p in scenario.reference.points]
        return
    assert x.max() == pytest.approx(0.8) and x.min() == pytest.approx(-0.8)
    moving = np.diff(t) > 0
    slopes = np.abs(np.diff(x)[moving] / np.diff(t)[moving])
    if kind is ReferenceKind.RAMP:
        assert slopes == pytest.approx(0.4)
    elif kind is ReferenceKind.STEP:
        assert np.all(slopes == 0.0) and np.sum(~moving) >= 2  # flat levels joined by steps
    else:  # the chords of a sine that peaks at the speed
        assert slopes.max() == pytest.approx(0.4, rel=0.02)


def test_reference_programme_rejects_nonsense() -> None:
    with pytest.raises(ValueError, match="amplitude"):
        reference_programme(ReferenceKind.RAMP, amplitude=0.0, speed=1.0)
    with pytest.raises(ValueError, match="speed"):
        reference_programme(ReferenceKind.SINE, amplitude=1.0, speed=math.nan)


def test_every_chart_update_has_exactly_the_same_x_extent() -> None:
    """viser re-applies a chart's x bounds when the data's extent changes, and drifts doing
    it on a slow browser: the extent must be [-window, 0] to the last bit, always."""
    from dashboard.plots import _pinned

    span = 10.0
    cases = [np.array([-10.0 - 1e-12, -9.99, -5.0, 0.0]),  # a rounding error older than the window
             np.array([-12.0, -10.0, -9.99, 0.0]),          # older samples, one exactly at -span
             np.array([-3.0, -1.0, 0.0]),                   # less than a window of data
             np.array([0.0])]
    for x in cases:
        values = np.arange(x.size, dtype=float)
        pinned_x, pinned_values = _pinned(x, span, values)
        assert pinned_x[0] == -span and pinned_x[-1] == 0.0 and np.all(np.diff(pinned_x) > 0)
        inside = x > -span
        assert np.array_equal(pinned_x[1:], x[inside]) and np.array_equal(pinned_values[1:], values[inside])
        # at -span: the newest sample at or before it, else the first one
        before = np.flatnonzero(~inside)
        assert pinned_values[0] == (values[before[-1]] if before.size else values[0])


def test_ring_window_and_decimation() -> None:
    ring = SignalRing(TRACE_COLUMNS, capacity=100)
    for i in range(250):
        ring.append((i * 0.1, *([float(i)] * (len(TRACE_COLUMNS) - 1))))
    assert len(ring) == 100
    trace = Trace.from_rows(ring.window(5.0))
    assert trace.t[0] == pytest.approx(19.9) and trace.t[-1] == pytest.approx(24.9) and len(trace) == 51
    small = trace.decimated(10)
    assert len(small) <= 10 and small.t[-1] == trace.t[-1]
    assert np.all(np.diff(small.t) > 0)


# -- a real bench: `afcbench up --headless`, its router shared by every test here ---------------


@dataclass
class RunningBench:
    port: int
    proc: Proc

    def child_pids(self) -> list[int]:
        """The PIDs `afcbench up` printed for its router, emulator and controller."""
        return [int(pid) for pid in re.findall(r"\bpid (\d+)", self.proc.output())]


def _port_is_free(port: int) -> bool:
    with socket.socket() as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


@pytest.fixture(scope="module")
def processes(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Processes]:
    """Every process this module starts; at teardown all are stopped and their ports free."""
    procs = Processes(tmp_path_factory.mktemp("dashboard-processes"))
    ports: list[int] = []
    procs.ports = ports  # type: ignore[attr-defined]
    yield procs
    children = [pid for proc in procs.started if proc.name == "up"
                for pid in RunningBench(0, proc).child_pids()]
    procs.stop_all()
    for proc in procs.started:
        assert not pid_alive(proc.pid), f"{proc.name} (pid {proc.pid}) is still running"
    for pid in children:
        wait_until(lambda: not pid_alive(pid), timeout=10.0, what=f"bench child {pid} to end")
    for port in ports:
        wait_until(lambda: _port_is_free(port), timeout=10.0, what=f"port {port} to be free")


@pytest.fixture(scope="module")
def bench(processes: Processes) -> RunningBench:
    """`afcbench up --headless` (router, emulator, controller; servo-bench, Ts = 2.5 ms)."""
    port = free_port()
    processes.ports.append(port)  # type: ignore[attr-defined]
    proc = processes.start("up", "up", "--headless", "--bench", BENCH, "--listen", endpoint(port))
    wait_for_port(port, timeout=30.0)
    running = RunningBench(port, proc)
    wait_until(lambda: len(running.child_pids()) >= 3, timeout=30.0, what="`afcbench up` to list its processes")
    return running


@pytest.fixture(scope="module")
def session(bench: RunningBench) -> Iterator[zenoh.Session]:
    with open_session(make_config(mode=Mode.CLIENT, connect=[endpoint(bench.port)])) as opened:
        yield opened


class BenchProbe:
    """The test's own view of the bench: every state, telemetry and stats message."""

    def __init__(self, session: zenoh.Session, bench: str) -> None:
        self.states = Collector(session, bench, Key.STATE)
        self.telemetry = Collector(session, bench, Key.TELEMETRY)
        self.stats = Collector(session, bench, Key.STATS)

    def stats_since(self, start: int, role: str) -> list[BenchStats]:
        return [s for s in self.stats.snapshot()[start:] if s.role == role]

    def telemetry_after(self, t: float) -> list[Telemetry]:
        return [m for m in self.telemetry.snapshot()[-4000:] if m.t > t]

    def close(self) -> None:
        for collector in (self.states, self.telemetry, self.stats):
            collector.close()


@pytest.fixture(scope="module")
def probe(session: zenoh.Session) -> Iterator[BenchProbe]:
    watcher = BenchProbe(session, BENCH)
    watcher.telemetry.wait_for(lambda m: True, timeout=30.0)
    watcher.stats.wait_for(lambda m: m.role == "emulator", timeout=10.0)
    yield watcher
    watcher.close()


# -- the bench model over real zenoh ------------------------------------------------------------


def _telemetry(t: float, seq: int, *, kc_hat: float = 1.0, scheme: str = "adaptive") -> Telemetry:
    return Telemetry(t=t, reference=1.0, reference_filtered=0.9, error=0.25, u_nominal=0.5, compensation=kc_hat,
                     u=0.5 + kc_hat, kc_hat=kc_hat, sigma=1, scheme=scheme, seq=seq)


def test_bench_model_decimates_keeps_kc_and_counts_rejections(session: zenoh.Session, bench: RunningBench) -> None:
    with open_session(make_config(mode=Mode.CLIENT, connect=[endpoint(bench.port)])) as publisher:
        model = BenchModel(session, bench="model", keep_rate_hz=100.0)
        try:
            state_key, telemetry_key = key_expr("model", Key.STATE), key_expr("model", Key.TELEMETRY)
            token = declare_alive(publisher, "model", "emulator")
            wait_until(lambda: "emulator" in model.alive, timeout=5.0, what="the liveliness token")
            publisher.put(state_key, messages.encode(PlantState(
                t=0.0, position=0.75, velocity=0.0, friction_level=4.5, friction_force=0.0, stuck=True, seq=0)))
            wait_until(lambda: model.poll() >= 0 and model.state is not None, timeout=5.0, what="a plant state")
            for i in range(1000):  # 1 s of plant time at 1 kHz, none dropped on the way (BLOCK)
                publisher.put(telemetry_key, messages.encode(_telemetry(i * 1e-3, i)),
                              congestion_control=zenoh.CongestionControl.BLOCK)
            publisher.put(telemetry_key, b"{not json", congestion_control=zenoh.CongestionControl.BLOCK)
            publisher.put(telemetry_key, b'{"t": NaN}', congestion_control=zenoh.CongestionControl.BLOCK)
            wait_until(lambda: model.poll() >= 0 and model.telemetry is not None and model.telemetry.seq == 999,
                       timeout=5.0, what="the last telemetry sample")
            trace = model.trace(10.0)
            assert 95 <= len(trace) <= 101  # 100 rows per second of plant time kept out of 1000
            assert np.all(trace.kc == 4.5) and np.all(trace.position == 0.75)  # reference - error
            wait_until(lambda: model.poll() >= 0 and sum(model.rejected.values()) == 2, timeout=5.0,
                       what="two rejections")
            token.undeclare()
            wait_until(lambda: "emulator" not in model.alive, timeout=5.0, what="the token to go")
            publisher.put(telemetry_key, messages.encode(_telemetry(0.0, 0)))  # plant time went back: a new run
            wait_until(lambda: model.poll() >= 0 and len(model.trace(10.0)) == 1, timeout=5.0,
                       what="the ring to restart")
        finally:
            model.close()


# -- the command line ---------------------------------------------------------------------------


def test_a_busy_port_is_a_one_line_error(bench: RunningBench) -> None:
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        port = holder.getsockname()[1]
        result = subprocess.run(
            [sys.executable, "-m", "afcbench.cli", "dashboard", "--bench", "busy", "--port", str(port),
             "--connect", endpoint(bench.port)],
            capture_output=True, text=True, timeout=60, env=_env(),
        )
    assert result.returncode != 0
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert f"port {port} on 127.0.0.1 is already in use" in lines[0]
    assert "http://" not in result.stdout  # it did not quietly serve on the next port


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


# -- the dashboard process and browsers ------------------------------------------------------------


@dataclass
class Dashboard:
    proc: Proc
    url: str
    record_dir: Path

    @property
    def port(self) -> int:
        return int(self.url.rsplit(":", 1)[1])


def start_dashboard(processes: Processes, bench: RunningBench, *, name: str, bench_id: str, scenario: str,
                    record_dir: Path) -> Dashboard:
    """`afcbench dashboard --port 0 ...`; its one stdout line gives the port it really serves."""
    proc = processes.start(name, "dashboard", "--bench", bench_id, "--port", "0", "--connect", endpoint(bench.port),
                           "--scenario", scenario, "--record-dir", str(record_dir))

    def url() -> str | None:
        if proc.process.poll() is not None:
            raise AssertionError(f"the dashboard exited: {proc.output()}")
        match = URL_LINE.search(proc.output())
        return match.group(1) if match else None

    found = poll(url, timeout_s=30.0, what="the dashboard's URL line")
    assert found.startswith("http://127.0.0.1:") and not found.endswith(":0")  # the real port, not 0
    dashboard = Dashboard(proc, found, record_dir)
    processes.ports.append(dashboard.port)  # type: ignore[attr-defined]
    return dashboard


STATS_WINDOW_S = 4.0
ROLES = ("emulator", "controller")
NOMINAL_RATE_HZ = 400.0  # servo-bench: Ts = 2.5 ms
TS_US = 2500.0


@pytest.fixture(scope="module")
def loop_alone(probe: BenchProbe) -> dict[str, list[BenchStats]]:
    """bench/stats with no dashboard yet (the dashboard fixture depends on this one)."""
    return _stats_window(probe, STATS_WINDOW_S)


@pytest.fixture(scope="module")
def dashboard(processes: Processes, bench: RunningBench, loop_alone: dict[str, list[BenchStats]],
              tmp_path_factory: pytest.TempPathFactory) -> Dashboard:
    return start_dashboard(processes, bench, name="dashboard", bench_id=BENCH, scenario="servo-bench",
                           record_dir=tmp_path_factory.mktemp("recordings"))


WIDE = {"width": 1600, "height": 1000}  # room for the 3-D view between the panels


@pytest.fixture(scope="module")
def page(chromium: Any, dashboard: Dashboard) -> Iterator[Any]:
    """One page on the dashboard, shared by the tests that drive its controls (a page load
    costs seconds on a machine that draws WebGL in software)."""
    context = chromium.new_context(viewport=WIDE)
    try:
        yield open_dashboard(context.new_page(), dashboard.url)
    finally:
        context.close()


def _stats_window(probe: BenchProbe, seconds: float) -> dict[str, list[BenchStats]]:
    start = len(probe.stats.snapshot())
    time.sleep(seconds)
    return {role: probe.stats_since(start, role) for role in ROLES}


def _summary(windows: list[list[BenchStats]]) -> dict[str, float]:
    """Medians of the 1 s reports of several windows; misses and watchdog trips counted
    within each window (the counters are cumulative)."""
    reports = [s for window in windows for s in window]
    seconds = sum(max(len(w) - 1, 0) for w in windows)
    return {
        "reports": len(reports),
        "p99_us": round(statistics.median(s.latency_p99_us for s in reports)),
        "misses_per_s": round(sum(w[-1].deadline_misses - w[0].deadline_misses for w in windows if w)
                              / max(seconds, 1), 1),
        "rate_hz": round(statistics.median(s.rate_hz for s in reports), 1),
        "watchdog_faults": sum(w[-1].watchdog_faults - w[0].watchdog_faults for w in windows if w),
    }


def _assert_running(summary: dict[str, float], report: Any) -> None:
    """The loop runs: at least half its rate (a loop that waited on a frozen dashboard
    would stop), judged on at least three 1 s reports."""
    assert summary["reports"] >= 3, report
    assert summary["rate_hz"] >= 0.5 * NOMINAL_RATE_HZ, report


def _assert_no_worse(summary: dict[str, float], baseline: dict[str, float], report: Any) -> None:
    """Generous bounds against a baseline measured in turns with it (STYLE: timing is
    benchmarked; a test only catches a broken loop). They hold on a 2-core machine busy
    with other work; a loop that waited on the dashboard's 20 Hz frames would lose a good
    part of its rate and miss them by far."""
    _assert_running(summary, report)
    assert summary["rate_hz"] >= baseline["rate_hz"] - 0.15 * NOMINAL_RATE_HZ, report
    assert summary["p99_us"] <= max(3.0 * baseline["p99_us"], baseline["p99_us"] + 4 * TS_US), report
    assert summary["misses_per_s"] <= baseline["misses_per_s"] + 0.25 * NOMINAL_RATE_HZ, report


def test_loop_timing_is_the_same_with_a_dashboard_and_two_browsers(
    loop_alone: dict[str, list[BenchStats]], dashboard: Dashboard, probe: BenchProbe, new_page: Any
) -> None:
    """bench/stats alone, then with the dashboard serving two browsers, in turns with the
    dashboard frozen (SIGSTOP: no CPU, its zenoh connection stalled, its socket buffers
    full) — interleaved, so that other load on the machine hits both alike.

    While measuring, the browsers run at idle CPU priority (tests/browser.py): they stand
    for browsers on other machines, so the figures show what the dashboard costs the loop.
    """
    pages = [open_dashboard(new_page(), dashboard.url) for _ in range(2)]
    serving: dict[str, list[list[BenchStats]]] = {role: [] for role in ROLES}
    frozen: dict[str, list[list[BenchStats]]] = {role: [] for role in ROLES}
    with idle_priority() as threads:
        assert threads > 0
        time.sleep(1.0)
        for _ in range(3):
            for role, window in _stats_window(probe, 2.2).items():
                serving[role].append(window)
            dashboard.proc.signal(signal.SIGSTOP)
            try:
                for role, window in _stats_window(probe, 2.2).items():
                    frozen[role].append(window)
            finally:
                dashboard.proc.signal(signal.SIGCONT)
    report = {
        role: {"alone": _summary([loop_alone[role]]), "dashboard + 2 browsers": _summary(serving[role]),
               "dashboard frozen": _summary(frozen[role])}
        for role in ROLES
    }
    print("\nloop timing (bench/stats):", json.dumps(report, indent=1))
    for role in ROLES:
        figures = report[role]
        _assert_running(figures["alone"], report)
        _assert_running(figures["dashboard frozen"], report)  # a stalled dashboard stalls nothing
        _assert_no_worse(figures["dashboard + 2 browsers"], figures["dashboard frozen"], report)
    for page in pages:  # the dashboard is back, and both browsers still steer the bench
        set_number(page, "Friction kc", "2.25")
        probe.states.wait_for(lambda s: s.friction_level == 2.25, timeout=10.0)
        set_number(page, "Friction kc", "2")
        probe.states.wait_for(lambda s: s.friction_level == 2.0, timeout=10.0)


def test_the_friction_slider_reaches_the_plant_and_kc_hat_follows(
    dashboard: Dashboard, probe: BenchProbe, page: Any
) -> None:
    # Keep the disc moving (a triangle at 1 rad/s), so that kc_hat adapts all the time.
    set_number(page, "Speed [rad/s]", "1")
    choose(page, "Programme", ReferenceKind.RAMP.value)
    first = probe.telemetry.last()
    moving = probe.telemetry.wait_for(lambda m: m.t > first.t + 0.5 and abs(m.reference) > 0.2, timeout=10.0)
    assert abs(moving.reference) <= 1.0 + 1e-9  # the ramp's amplitude
    for level in ("5", "1.5"):
        before = probe.states.last()
        set_number(page, "Friction kc", level)
        poll(lambda: slider_value(page, "Friction kc") == float(level), timeout_s=10.0, what=f"the slider at {level}")
        changed = probe.states.wait_for(lambda s: s.friction_level == float(level), timeout=10.0)
        assert changed.seq > before.seq
        # the plant reports exactly the new level from then on
        later = probe.states.wait_for(lambda s: s.seq >= changed.seq + 40, timeout=10.0)
        assert later.friction_level == float(level)

        def converged() -> float | None:
            recent = probe.telemetry_after(changed.t + 0.5)
            if len(recent) < 400:  # 1 s of samples at 400 Hz
                return None
            kc_hat = statistics.median(m.kc_hat for m in recent[-400:])
            return kc_hat if abs(kc_hat - float(level)) < 0.1 * float(level) else None

        kc_hat = poll(converged, timeout_s=20.0, interval_s=0.2, what=f"kc_hat to converge to kc = {level}")
        assert kc_hat == pytest.approx(float(level), rel=0.1)
        assert slider_value(page, "Friction kc") == pytest.approx(float(level))
        poll(lambda: f"kc = {level}" in page.inner_text("body"), timeout_s=10.0, what="the status panel's kc")


def test_the_scheme_switches_live(probe: BenchProbe, page: Any) -> None:
    for scheme in ("sgn", "none", "adaptive"):
        choose(page, "Scheme", scheme)
        probe.telemetry.wait_for(lambda m: m.scheme == scheme, timeout=10.0)
        assert dropdown_value(page, "Scheme") == scheme
    set_number(page, "P", "20")  # a parameter put the controller must accept (no rejection counted)
    time.sleep(1.5)
    controller = [s for s in probe.stats.snapshot() if s.role == "controller"][-1]
    assert controller.rejected == 0


def test_pause_holds_the_reference_and_resume_restarts_it(
    dashboard: Dashboard, probe: BenchProbe, page: Any
) -> None:
    set_number(page, "Speed [rad/s]", "1")
    choose(page, "Programme", ReferenceKind.RAMP.value)  # a reference that never rests
    time.sleep(0.5)
    page.get_by_role("button", name="Pause (hold here)").click()
    page.get_by_role("button", name="Resume").wait_for(timeout=10000)
    time.sleep(0.3)
    held = probe.telemetry.last()
    time.sleep(1.0)
    assert probe.telemetry.last().t > held.t + 0.5
    assert {m.reference for m in probe.telemetry_after(held.t)} == {held.reference}  # not a sample moved
    page.get_by_role("button", name="Resume").click()
    resumed = probe.telemetry.wait_for(lambda m: m.t > held.t + 1.0 and abs(m.reference - held.reference) > 0.2,
                                       timeout=10.0)
    assert abs(resumed.reference) <= 1.0 + 1e-9


def _reddish(png: bytes) -> int:
    """Pixels of the brake pad's colour at high friction (red, not the grey of no friction)."""
    rgb = pixels(png).astype(int)
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    return int(np.sum((r > 140) & (r - g > 60) & (r - b > 60)))


def test_presets_the_paper_programme_and_the_brake_in_3d(
    dashboard: Dashboard, probe: BenchProbe, page: Any
) -> None:
    clip = scene_clip(page)
    for preset, level in (("off", 0.0), ("heavy", 6.0)):
        page.get_by_role("button", name=preset, exact=True).click()
        probe.states.wait_for(lambda s: s.friction_level == level, timeout=10.0)
        poll(lambda: slider_value(page, "Friction kc") == level, timeout_s=10.0, what=f"the slider at {level}")
        time.sleep(0.5)
        if preset == "off":
            grey_pad = _reddish(page.screenshot(clip=clip))
    red_pad = poll(lambda: _reddish(page.screenshot(clip=clip)) > grey_pad + 150 and _reddish(page.screenshot(clip=clip)),
                   timeout_s=10.0, what="the brake pad to turn red in the 3-D view")
    assert red_pad > grey_pad
    page.get_by_role("button", name="light", exact=True).click()
    probe.states.wait_for(lambda s: s.friction_level == 1.0, timeout=10.0)
    page.get_by_role("button", name=FrictionPreset.PROGRAMME.value, exact=True).click()
    probe.states.wait_for(lambda s: s.friction_level == 4.0, timeout=10.0)  # the programme's first step, at once
    poll(lambda: "programme 4 → 6 → 2" in page.inner_text("body"), timeout_s=10.0, what="the programme's progress")
    set_number(page, "Friction kc", "2")  # moving the lever by hand ends the programme
    probe.states.wait_for(lambda s: s.friction_level == 2.0, timeout=10.0)
    poll(lambda: "programme 4" not in page.inner_text("body"), timeout_s=10.0, what="the programme to end")


def test_browsers_share_the_controls_and_a_reconnect_leaves_the_loop_alone(
    loop_alone: dict[str, list[BenchStats]], dashboard: Dashboard, probe: BenchProbe, page: Any, new_page: Any
) -> None:
    first, second = page, open_dashboard(new_page(), dashboard.url)
    set_number(first, "Friction kc", "3.5")
    try:
        poll(lambda: slider_value(second, "Friction kc") == 3.5, timeout_s=20.0, what="the second browser's slider")
    except AssertionError as err:
        raise AssertionError(f"{err}: it shows {slider_value(second, 'Friction kc')}, the first browser "
                             f"{slider_value(first, 'Friction kc')}, the plant {probe.states.last().friction_level}") from None
    windows: dict[str, list[BenchStats]] = {}
    with idle_priority():  # the browsers stand for remote ones while the loop is measured
        start = len(probe.stats.snapshot())
        second.context.close()  # a browser goes away
        time.sleep(3.2)
        windows["after a browser left"] = probe.stats.snapshot()[start:]
    third = open_dashboard(new_page(), dashboard.url)  # another one comes, and sees the same state
    assert slider_value(third, "Friction kc") == 3.5
    set_number(third, "Friction kc", "2.5")
    try:
        # Generous waits: on a 2-core runner the browsers render in software beside the bench;
        # a change that is slow to show still has to show (see the diagnostic below).
        probe.states.wait_for(lambda s: s.friction_level == 2.5, timeout=45.0)
        poll(lambda: slider_value(first, "Friction kc") == 2.5, timeout_s=45.0, what="the first browser's slider")
    except AssertionError as err:
        raise AssertionError(f"{err}: the third browser shows {slider_value(third, 'Friction kc')}, the first "
                             f"{slider_value(first, 'Friction kc')}, the plant {probe.states.last().friction_level}") from None
    with idle_priority():
        start = len(probe.stats.snapshot())
        time.sleep(3.2)
        windows["after a browser came"] = probe.stats.snapshot()[start:]
    for role in ROLES:
        for name, window in windows.items():
            mine = [s for s in window if s.role == role]
            report = {"alone": _summary([loop_alone[role]]), name: _summary([mine])}
            assert not mine[-1].fault, report  # the emulator's watchdog is not holding the plant
            _assert_running(report[name], report)


def test_the_record_button_writes_an_mcap(dashboard: Dashboard, probe: BenchProbe, page: Any) -> None:
    button = page.get_by_role("button", name="Start recording")
    poll(lambda: button.is_enabled(), timeout_s=20.0, what="the record button (afcbench record exists)")
    name_box = row_input(page, "File name")
    name_box.fill("browser-run")
    name_box.press("Enter")
    time.sleep(0.3)
    button.click()
    path = dashboard.record_dir / "browser-run.mcap"
    poll(lambda: "● recording" in page.inner_text("body"), timeout_s=10.0, what="the recording status")
    poll(lambda: path.exists() and path.stat().st_size > 0, timeout_s=15.0, what=f"{path} to grow")
    time.sleep(1.5)
    page.get_by_role("button", name="Stop recording").click()
    poll(lambda: "idle — last:" in page.inner_text("body"), timeout_s=15.0, what="the recorder to stop")
    recording = open_recording(path)  # a finished, indexed file (the recorder stopped cleanly)
    states = recording.messages("/plant/state")
    assert "/controller/telemetry" in recording.topics()
    assert len(states) > 100  # > 0.25 s at 400 Hz
    assert {m["friction_level"] for m in states} == {probe.states.last().friction_level}


def _colour(png: bytes, rgb: tuple[int, int, int], *, tolerance: int = 40) -> int:
    """How many pixels of ``png`` are within ``tolerance`` of ``rgb``."""
    distance = np.abs(pixels(png).astype(int) - np.array(rgb)).max(axis=-1)
    return int(np.sum(distance <= tolerance))


BLUE, GREEN = (31, 119, 180), (44, 160, 44)  # position and kc_hat in dashboard/plots.py


def test_the_page_is_drawn_and_refreshes_at_the_plot_rate(page: Any, tmp_path: Path) -> None:
    time.sleep(1.0)
    shot = page.screenshot(path=str(tmp_path / "dashboard.png"))
    assert pixel_variance(shot) > 200.0  # a blank or single-colour page is ~0
    charts = page.locator(".uplot")
    assert charts.count() == 5
    position, kc = charts.nth(0), charts.nth(3)
    # the curves are drawn, not only the axes: the position line and the kc_hat line
    poll(lambda: _colour(position.screenshot(), BLUE) > 80, timeout_s=10.0, what="the position curve")
    poll(lambda: _colour(kc.screenshot(), GREEN) > 80, timeout_s=10.0, what="the kc_hat curve")
    before = position.screenshot()
    time.sleep(1.0)
    assert position.screenshot() != before  # the sliding window moved
    # every chart shows the newest data: its x scale is the window, [-10 s, 0] (viser keeps
    # x bounds relative to the data's extent, which drifted while the extent slid)
    for _ in range(3):
        time.sleep(1.0)
        bounds = sorted(page.evaluate(CHART_X_BOUNDS))  # [x min, x max, newest x] of each chart
        assert bounds == [[-120.0, 0.0, 0.0]] + [[-10.0, 0.0, 0.0]] * 4, bounds  # latency: 120 s
    match = poll(lambda: re.search(r"plots (\d+\.\d) Hz", page.inner_text("body")), timeout_s=10.0,
                 what="the refresh-rate readout")
    server_hz = float(match.group(1))
    assert 10.0 <= server_hz <= 30.0
    browser_hz = page.evaluate(CANVAS_CHANGES_PER_S)
    print(f"\nplot refresh: {server_hz} Hz sent by the dashboard, {browser_hz:.1f} Hz drawn by the browser")
    assert browser_hz > 1.0  # a frozen chart would be 0


CHART_X_BOUNDS = """() => Object.values(window.__viserTestpoints.uplots).map(({chart}) =>
  [chart.scales.x.min, chart.scales.x.max, chart.data[0][chart.data[0].length - 1]])"""

CANVAS_CHANGES_PER_S = """() => new Promise(resolve => {
  const canvas = document.querySelector('.uplot canvas');
  const context = canvas.getContext('2d');
  let last = null, changes = 0;
  const start = performance.now();
  function frame() {
    const pixels = context.getImageData(0, 0, canvas.width, canvas.height).data;
    let hash = 0;
    for (let i = 0; i < pixels.length; i += 61) hash = (hash * 31 + pixels[i]) | 0;
    if (last !== null && hash !== last) changes++;
    last = hash;
    const elapsed = performance.now() - start;
    if (elapsed < 2000) requestAnimationFrame(frame); else resolve(changes * 1000 / elapsed);
  }
  requestAnimationFrame(frame);
})"""


def test_the_dynamixel_scenario_shows_the_arm_and_its_range(
    processes: Processes, bench: RunningBench, new_page: Any, tmp_path: Path
) -> None:
    arm = start_dashboard(processes, bench, name="dashboard-arm", bench_id="arm", scenario="paper-fig11",
                          record_dir=tmp_path)
    try:
        _check_the_arm(open_dashboard(new_page(viewport=WIDE), arm.url))
    finally:
        arm.proc.stop()
    assert arm.proc.process.returncode == 0


def _check_the_arm(page: Any) -> None:
    assert float(slider(page, "Friction kc").get_attribute("aria-valuemax")) == 0.5
    assert slider_value(page, "Friction kc") == pytest.approx(0.12)  # the scenario's kc
    assert "paper-fig11" in page.inner_text("body") and "dynamixel" in page.inner_text("body")

    def orange() -> int:  # the distal link's colour, (240, 150, 30), in the 3-D view
        rgb = pixels(page.screenshot(clip=scene_clip(page))).astype(int)
        r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
        return int(np.sum((r > 180) & (g > 90) & (g < 190) & (b < 90) & (r - g > 50)))

    poll(lambda: orange() > 100, timeout_s=15.0, what="the arm's distal link in the 3-D view")
