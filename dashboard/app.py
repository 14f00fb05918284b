"""The dashboard application: a Viser server showing one bench and steering it.

Threads: zenoh queues the fast streams in its own ring channels and calls back only for
the 1 Hz stats and liveliness (:class:`~dashboard.state.BenchModel`); viser's threads
run the control callbacks, which end in puts; one refresh thread,
:meth:`DashboardApp._refresh_loop`, drains the streams and redraws the plots and the
3-D view at ``refresh_hz`` and the status panel at 2 Hz. The dashboard is never in the control
loop's path: it only subscribes and puts, so a slow or absent dashboard (or browser)
changes nothing in the loop's timing.

Viser binds ``host`` (127.0.0.1 by default here) and has no authentication; when the
port is busy it silently takes the next one, which :func:`start_viser` turns into an
error (port 0 asks for any free port, reported by :attr:`DashboardApp.url`).
"""

from __future__ import annotations

import contextlib
import errno
import io
import logging
import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import viser
import zenoh

from afcbench.errors import AfcbenchError
from afcbench.link.zenoh import SupervisoryChannel, declare_alive
from afcbench.scenario import Scenario

from dashboard.controls import Controls
from dashboard.plots import Plots
from dashboard.programmes import friction_range
from dashboard.recorder import Recorder
from dashboard.scene import BenchScene, make_scene
from dashboard.state import BenchModel

__all__ = ["DashboardApp", "DashboardError", "PortBusyError", "check_port", "start_viser", "ROLE"]

_log = logging.getLogger(__name__)

ROLE = "dashboard"
_STATUS_PERIOD_S = 0.5
_STATS_STALE_S = 3.0


class DashboardError(AfcbenchError, RuntimeError):
    """The dashboard cannot start (its message is one line)."""


class PortBusyError(DashboardError):
    """The requested HTTP port is taken."""


def _port_free(host: str, port: int) -> bool:
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as asyncio's server does
        try:
            probe.bind((host, port))
        except OSError as err:
            if err.errno == errno.EADDRINUSE:
                return False
            raise DashboardError(f"cannot bind {host}:{port}: {err.strerror}") from err
    return True


def _busy(host: str, port: int) -> str:
    return f"port {port} on {host} is already in use: stop what holds it or pick another with --port"


def check_port(host: str, port: int) -> None:
    """Raise PortBusyError if ``host:port`` cannot be bound now (port 0 always can)."""
    if port != 0 and not _port_free(host, port):
        raise PortBusyError(_busy(host, port))


def start_viser(*, host: str, port: int, label: str) -> viser.ViserServer:
    """A ViserServer on exactly ``host:port`` (port 0: any free port), else PortBusyError."""
    check_port(host, port)
    busy = _busy(host, port)
    # viser prints a banner with the URL it thinks it serves; the command prints the real one.
    logging.getLogger("websockets").setLevel(logging.WARNING)
    with contextlib.redirect_stdout(io.StringIO()):
        server = viser.ViserServer(host=host, port=port, label=label, verbose=False)
    if port != 0 and server.get_port() != port:  # taken between the probe and the bind
        moved = server.get_port()
        server.stop()
        raise PortBusyError(f"{busy} (viser moved to {moved}; refused)")
    return server


@dataclass(frozen=True, kw_only=True)
class RefreshCounter:
    """Plot refreshes per second, measured over the last status period."""

    frames: int
    at: float


def replay_banner(alive: set[str]) -> str | None:
    """The 'replay' badge, while an ``afcbench replay`` feeds this bench (its ``alive/replay``)."""
    if "replay" in alive:
        return "### ⏵ REPLAY — what you see is a recording played back (`afcbench replay`)"
    return None


class DashboardApp:
    """The dashboard of bench ``bench`` on an open zenoh ``session`` (the caller owns it)."""

    def __init__(
        self,
        session: zenoh.Session,
        *,
        bench: str,
        scenario: Scenario,
        host: str = "127.0.0.1",
        port: int = 8080,
        refresh_hz: float = 20.0,
        window_s: float = 10.0,
        record_dir: Path = Path("."),
        recorder_args: tuple[str, ...] = (),
    ) -> None:
        if not 1.0 <= refresh_hz <= 60.0:
            raise ValueError(f"refresh_hz must be in 1..60, got {refresh_hz}")
        self.bench = bench
        self.scenario = scenario
        self.refresh_hz = refresh_hz
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.refresh_rate_hz = 0.0
        self._counter = RefreshCounter(frames=0, at=time.monotonic())
        brake = friction_range(scenario.plant.model)

        self.model = BenchModel(session, bench=bench)
        self._channel = SupervisoryChannel(session, bench=bench, keys=())
        self._token = declare_alive(session, bench, ROLE)
        self.recorder = Recorder(bench=bench, directory=record_dir, extra_args=recorder_args)
        try:
            self.server = start_viser(host=host, port=port, label=f"afcbench — {bench}")
        except BaseException:
            self._close_bench_side()
            raise
        gui = self.server.gui
        gui.configure_theme(control_width="large", show_share_button=False, dark_mode=False)
        gui.main_panel.dock_right()
        gui.main_panel.set_width(420)
        self.header = gui.add_markdown(self._header())
        self.controls = Controls(self.server, channel=self._channel, model=self.model,
                                 scenario=scenario, recorder=self.recorder)
        with gui.add_folder("Plots"):
            self.window = gui.add_slider("Window [s]", min=2.0, max=60.0, step=1.0, initial_value=window_s)
        with gui.add_folder("Status"):
            self.status = gui.add_markdown("_waiting for the bench ..._")
        plots_panel = gui.add_panel()
        self.plots = Plots(self.server, container=plots_panel.add_tab("Plots"), input_unit=brake.unit,
                           window_s=window_s)
        plots_panel.dock_left()
        plots_panel.set_width(560)
        self.scene: BenchScene = make_scene(self.server, model=scenario.plant.model, friction_max=brake.maximum,
                                             unit=brake.unit)
        self.server.on_client_connect(lambda client: _log.info("browser %d connected", client.client_id))
        self.server.on_client_disconnect(lambda client: _log.info("browser %d left", client.client_id))

    # -- lifecycle ----------------------------------------------------------------------

    @property
    def port(self) -> int:
        return self.server.get_port()

    @property
    def url(self) -> str:
        host = self.server.get_host()
        shown = "localhost" if host in ("0.0.0.0", "::") else host
        return f"http://{shown}:{self.port}"

    def start(self) -> DashboardApp:
        """Start the refresh thread."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._refresh_loop, name="dashboard-refresh", daemon=True)
            self._thread.start()
        return self

    def close(self) -> None:
        """Stop refreshing, stop a recording, close the web server, undeclare everything."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self.recorder.close()
        self.server.stop()
        self._close_bench_side()

    def _close_bench_side(self) -> None:
        self.model.close()
        self._channel.close()
        try:
            self._token.undeclare()
        except zenoh.ZError as err:
            _log.debug("undeclare the liveliness token: %s", err)

    def __enter__(self) -> DashboardApp:
        return self.start()

    def __exit__(self, *_exc: object) -> None:
        self.close()

    # -- the refresh thread -------------------------------------------------------------

    def _refresh_loop(self) -> None:
        period = 1.0 / self.refresh_hz
        next_frame = time.monotonic()
        next_status = next_frame
        while not self._stop.is_set():
            try:
                self.refresh()
                now = time.monotonic()
                if now >= next_status:
                    self._refresh_status(now)
                    next_status = now + _STATUS_PERIOD_S
            except Exception:  # keep drawing; one bad frame must not end the dashboard
                _log.exception("dashboard refresh failed")
            next_frame += period
            delay = next_frame - time.monotonic()
            if delay < 0:  # fell behind (a slow machine): drop frames, keep the phase
                next_frame = time.monotonic()
                delay = 0.0
            self._stop.wait(delay)

    def refresh(self) -> None:
        """One frame: drain the bench's streams, run the controls' timers, then (when a
        browser is there to see them) the plots and the 3-D view."""
        self.model.poll()
        self.controls.tick()
        if not self.server.get_clients():
            return  # nothing to draw for; a browser that connects gets the next frame
        self.plots.set_window(float(self.window.value))  # here, not in a callback: one thread draws
        trace = self.model.trace(self.plots.window_s)
        with self.server.atomic():
            self.plots.update(trace, self.model)
            state = self.model.state
            if state is not None:
                telemetry = self.model.telemetry
                self.scene.update(
                    position=state.position,
                    reference=telemetry.reference if telemetry is not None else None,
                    friction_level=state.friction_level,
                )

    def _header(self) -> str:
        plant = self.scenario.plant.model.value
        return f"**Bench `{self.bench}`** — scenario `{self.scenario.name}` ({plant})"

    def _refresh_status(self, now: float) -> None:
        elapsed = now - self._counter.at
        if elapsed > 0:
            self.refresh_rate_hz = (self.plots.frames - self._counter.frames) / elapsed
        self._counter = RefreshCounter(frames=self.plots.frames, at=now)
        text = self.status_text(now)
        if self.status.content != text:
            self.status.content = text

    def status_text(self, now: float | None = None) -> str:
        """The status panel as markdown."""
        now = time.monotonic() if now is None else now
        model = self.model
        alive = model.alive
        roles = ["router", "emulator", "controller", "recorder", ROLE]
        extra = sorted(alive - set(roles))
        banner = replay_banner(alive)
        lines = [
            *([banner, ""] if banner else []),
            "**Alive** (● up, ○ absent): " + " · ".join(
                (f"**● {r}**" if r in alive else f"○ {r}") for r in roles + extra
            ),
            "",
            "| role | rate Hz | p50 µs | p99 µs | misses | rejected | watchdog |",
            "|---|---|---|---|---|---|---|",
        ]
        stats = model.stats()
        for role in sorted(stats):
            point = stats[role]
            s = point.stats
            stale = " (stale)" if now - point.received > _STATS_STALE_S else ""
            fault = " ⚠ FAULT" if s.fault else ""
            lines.append(
                f"| {role}{stale} | {s.rate_hz:.1f} | {s.latency_p50_us:.0f} | {s.latency_p99_us:.0f} | "
                f"{s.deadline_misses} | {s.rejected} | {s.watchdog_faults}{fault} |"
            )
        if not stats:
            lines.append("| — | no bench/stats yet | | | | | |")
        rejected = model.rejected
        state = model.state
        lines += [
            "",
            f"- **Streams:** plant/state {model.state_rate.sample():.0f}/s, "
            f"telemetry {model.telemetry_rate.sample():.0f}/s; "
            f"plots {self.refresh_rate_hz:.1f} Hz; browsers {len(self.server.get_clients())}",
            f"- **Rejected here:** {sum(rejected.values())}"
            + (f" ({', '.join(f'{k} {v}' for k, v in sorted(rejected.items()))})" if rejected else ""),
        ]
        if state is not None:
            lines.append(
                f"- **Plant:** t = {state.t:.2f} s, q = {state.position:+.3f} rad, "
                f"kc = {state.friction_level:g}{' (stuck)' if state.stuck else ''}"
            )
        telemetry = model.telemetry
        if telemetry is not None:
            lines.append(f"- **Controller:** scheme {telemetry.scheme}, kc_hat = {telemetry.kc_hat:.3f}, "
                         f"e = {telemetry.error:+.4f} rad")
        lines.append(f"- **Recording:** {self.controls.recording_text}")
        return "\n".join(lines)
