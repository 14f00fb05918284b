"""``afcbench up``: the whole bench on one machine, each part its own OS process.

Starts a router (loopback only by default), the controller, the emulator and, unless
``--headless``, the dashboard (and the recorder with ``--record``); prints where
everything is; stops everything cleanly on Ctrl-C, SIGTERM or ``--duration``; and exits
non-zero, naming the process, if one of them dies. With a scenario named on the command
line the bench ends when the scenario's duration of plant time has run.

Over Zenoh, ``plant/state`` and ``plant/command`` take a direct emulator-controller link
on a free loopback port (``--loop-endpoint``; ``--loop-via-router`` to route them through
the router as well): one hop instead of two for the loop, and the router only carries what
observers and puts need.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any

from afcbench.cli_args import add_scenario_arguments, scenario_from_args
from afcbench.errors import AfcbenchError
from afcbench.keys import DEFAULT_BENCH, validate_bench_id
from afcbench.link.factory import Transport, add_link_arguments, check_link_arguments, link_arguments
from afcbench.node import cpu_latency_argument, stop_on_signals
from afcbench.rt import LOOP_FIFO_PRIORITY, fifo_argument, loop_fifo_priority
from afcbench.zenoh_config import DEFAULT_ROUTER_ENDPOINT, validate_endpoint

__all__ = ["register", "run", "Bench", "Child", "choose_loop_endpoint", "free_tcp_endpoint"]

_log = logging.getLogger(__name__)

_STOP_TIMEOUT_S = 5.0


class LaunchError(AfcbenchError, RuntimeError):
    """A process of the bench could not start, or died."""


@dataclass
class Child:
    name: str
    argv: list[str]
    detail: str = ""
    process: subprocess.Popen[bytes] | None = field(default=None, repr=False)

    def start(self, *, env: dict[str, str]) -> None:
        self.process = subprocess.Popen(self.argv, env=env, start_new_session=True)

    @property
    def pid(self) -> int:
        return self.process.pid if self.process is not None else -1

    def poll(self) -> int | None:
        return self.process.poll() if self.process is not None else None

    def stop(self) -> int | None:
        """SIGTERM, then SIGKILL after a timeout; returns the exit code."""
        process = self.process
        if process is None or process.poll() is not None:
            return None if process is None else process.returncode
        process.send_signal(signal.SIGTERM)
        try:
            return process.wait(_STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            _log.warning("%s (pid %d) did not stop in %.0f s: killing it", self.name, process.pid, _STOP_TIMEOUT_S)
            process.kill()
            return process.wait()


def cli_command(*args: str, quiet: bool = False) -> list[str]:
    return [sys.executable, "-m", "afcbench.cli", *(["-q"] if quiet else []), *args]


def free_tcp_endpoint(host: str = "127.0.0.1") -> str:
    """``tcp/HOST:PORT`` with a port nobody listens on right now (the kernel's choice)."""
    with socket.socket() as probe:
        probe.bind((host, 0))
        return f"tcp/{host}:{probe.getsockname()[1]}"


def choose_loop_endpoint(args: argparse.Namespace, *, via_router: bool) -> None:
    """Give a Zenoh bench's loop a direct link on a free loopback port (``args.loop_endpoint``)
    unless one is given already or the loop is to go ``via_router``."""
    if Transport(args.transport) is Transport.ZENOH and args.loop_endpoint is None and not via_router:
        args.loop_endpoint = free_tcp_endpoint()


def loop_process_words(args: argparse.Namespace) -> list[str]:
    """The real-time and publishing options `up` gives the emulator and the controller (and
    `bench loop` its own): ``--fifo`` as ``loop_fifo_priority`` decides, ``--cpu-dma-latency``
    when asked, and ``--lossless`` in lockstep (a lockstep run is complete: observers get
    every message, the loop waits for them)."""
    fifo = loop_fifo_priority(getattr(args, "fifo", None), clock=args.clock)
    words = ["--fifo", str(fifo)] if fifo is not None else []
    if getattr(args, "cpu_dma_latency", None) is not None:
        words += ["--cpu-dma-latency", str(args.cpu_dma_latency)]
    if args.clock == "lockstep":
        words.append("--lossless")
    return words


def tcp_address(endpoint: str) -> tuple[str, int]:
    body = endpoint.split("/", 1)[1]
    host, _, port = body.rpartition(":")
    return host.strip("[]"), int(port)


def wait_for_tcp(endpoint: str, *, timeout_s: float, process: Child | None = None) -> None:
    """Return once something accepts TCP connections on ``endpoint``."""
    host, port = tcp_address(endpoint)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if process is not None and process.poll() is not None:
            raise LaunchError(f"{process.name} exited with code {process.poll()} before listening on {endpoint}")
        try:
            with socket.create_connection((host, port), timeout=0.2):
                return
        except OSError:
            time.sleep(0.05)
    raise LaunchError(f"nothing listens on {endpoint} after {timeout_s:.0f} s")


def _available_commands() -> set[str]:
    from afcbench.cli import build_parser

    parser = build_parser()
    for action in parser._actions:  # noqa: SLF001 - argparse offers no public accessor
        if isinstance(action, argparse._SubParsersAction):  # noqa: SLF001
            return set(action.choices)
    return set()


class Bench:
    """The processes of one bench, started in order and stopped in reverse."""

    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.children: list[Child] = []
        self.endpoint = args.connect or args.listen
        self.embedded_router = args.connect is None

    def plan(self) -> list[Child]:
        a = self.args
        scenario_args: list[str] = [a.scenario] if a.scenario else []
        for override in a.overrides:
            scenario_args += ["--set", override]
        if a.run:
            scenario_args += ["--run", a.run]
        common = ["--bench", a.bench, "--connect", self.endpoint]
        children = []
        if self.embedded_router:
            children.append(Child("router", cli_command("router", "--listen", self.endpoint, "--bench", a.bench), self.endpoint))
        available = _available_commands()
        if a.record:
            if "record" not in available:
                raise LaunchError("--record: the recorder (afcbench record) is not available in this version")
            recorder = ["record", *scenario_args, "--out", str(a.record), *common, *link_arguments(a)]
            children.append(Child("recorder", cli_command(*recorder), str(a.record)))
        fifo = loop_fifo_priority(getattr(a, "fifo", None), clock=a.clock)
        realtime = loop_process_words(a)
        controller = ["controller", *scenario_args, *common, *link_arguments(a), "--telemetry-every", str(a.telemetry_every),
                      *realtime]
        loop = getattr(a, "loop_endpoint", None)
        children.append(Child("controller", cli_command(*controller), f"direct loop on {loop}" if loop else ""))
        emulator = ["emulator", *scenario_args, *common, *link_arguments(a), "--clock", a.clock, *realtime]
        if a.watchdog is not None:
            emulator += ["--watchdog", str(a.watchdog)]
        children.append(Child("emulator", cli_command(*emulator),
                              f"clock {a.clock}" + (f", SCHED_FIFO {fifo}" if fifo is not None else "")))
        if not a.headless:
            dashboard = ["dashboard", "--bench", a.bench, "--connect", self.endpoint, "--port", str(a.port),
                         "--host", a.host]
            if a.scenario:
                dashboard += ["--scenario", a.scenario]
            children.append(Child("dashboard", cli_command(*dashboard), f"http://{a.host}:{a.port}"))
        if getattr(a, "quiet", False):
            for child in children:
                child.argv.insert(3, "-q")
        return children

    def start(self) -> None:
        """Start every process in order; the emulator only once the recorder and the
        controller are alive on the bench, so no sample goes unrecorded or unanswered."""
        env = dict(os.environ)
        if not self.embedded_router:
            wait_for_tcp(self.endpoint, timeout_s=2.0)
        for child in self.plan():
            if child.name == "emulator":
                self._wait_alive([c for c in self.children if c.name in ("recorder", "controller")])
            child.start(env=env)
            self.children.append(child)
            if child.name == "router":
                wait_for_tcp(self.endpoint, timeout_s=10.0, process=child)

    def _wait_alive(self, children: list[Child], *, timeout_s: float = 20.0) -> None:
        """Wait for the liveliness tokens of ``children`` on this bench."""
        if not children:
            return
        from afcbench.link.zenoh import list_alive
        from afcbench.zenoh_config import make_config, open_session

        session = open_session(make_config(mode="client", connect=[self.endpoint]))
        try:
            deadline = time.monotonic() + timeout_s
            while True:
                alive = list_alive(session, self.args.bench, timeout_s=0.5).get(self.args.bench, set())
                waiting = [c for c in children if c.name not in alive]
                if not waiting:
                    return
                for child in waiting:
                    if child.poll() is not None:
                        raise LaunchError(f"{child.name} (pid {child.pid}) exited with code {child.poll()} while starting")
                if time.monotonic() > deadline:
                    names = ", ".join(c.name for c in waiting)
                    raise LaunchError(f"{names} did not come alive on bench {self.args.bench} in {timeout_s:.0f} s")
                time.sleep(0.05)
        finally:
            session.close()

    def first_exit(self) -> Child | None:
        for child in self.children:
            if child.poll() is not None:
                return child
        return None

    def stop(self) -> None:
        order = ["emulator", "controller", "dashboard", "recorder", "router"]
        for name in order:
            for child in self.children:
                if child.name == name:
                    child.stop()


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "up", help="the main job: router, emulator, controller and dashboard as separate processes",
        description="Start a whole bench on this machine (loopback only) and stop it cleanly.",
    )
    add_scenario_arguments(parser, optional=True, runs=True)
    add_link_arguments(parser)
    parser.add_argument("--clock", choices=["wall", "lockstep"], default="wall",
                        help="wall: real time; lockstep: reproducible, as fast as the loop goes (default wall)")
    parser.add_argument("--bench", default=DEFAULT_BENCH, metavar="ID", help=f"bench id (default {DEFAULT_BENCH})")
    parser.add_argument("--duration", type=float, default=None, metavar="S", help="stop everything after S wall seconds")
    parser.add_argument("--record", default=None, metavar="F.mcap", help="record the session to this MCAP file")
    parser.add_argument("--headless", action="store_true", help="no dashboard")
    parser.add_argument("--port", type=int, default=8080, help="dashboard port (default 8080)")
    parser.add_argument("--host", default="127.0.0.1", help="dashboard address (default 127.0.0.1; no authentication!)")
    parser.add_argument("--listen", default=DEFAULT_ROUTER_ENDPOINT, metavar="ENDPOINT",
                        help=f"where the embedded router listens and everything connects (default {DEFAULT_ROUTER_ENDPOINT})")
    parser.add_argument("--connect", default=None, metavar="ENDPOINT",
                        help="use the zenoh router already running there instead of starting one")
    parser.add_argument("--loop-via-router", action="store_true",
                        help="route plant/state and plant/command through the router too (default: a direct "
                             "emulator-controller link on a free loopback port, see --loop-endpoint)")
    parser.add_argument("--fifo", type=fifo_argument, default="off", metavar="auto|off|PRIORITY",
                        help=f"SCHED_FIFO for emulator and controller (default off; auto: priority "
                             f"{LOOP_FIFO_PRIORITY} with the wall clock when permitted, e.g. as root, never for "
                             "lockstep). Off by default: on 2 cores it starved a local dashboard and browser")
    parser.add_argument("--cpu-dma-latency", type=cpu_latency_argument, default=None, metavar="US",
                        help="emulator and controller hold the CPUs' wake-up latency at US microseconds "
                             "(/dev/cpu_dma_latency; 0: idle CPUs poll, as cyclictest does; needs root). "
                             "Default: not asked (docs/bench.md: on a VM it can cost more than it saves)")
    parser.add_argument("--watchdog", type=float, default=None, metavar="MS", help="the emulator's watchdog (ms)")
    parser.add_argument("--telemetry-every", type=int, default=1, metavar="N",
                        help="controller telemetry for one sample in N (default 1)")
    parser.add_argument("--config", default=None, metavar="LAB.toml",
                        help="a lab file naming which roles run on which host: start only this host's "
                        "(see afcbench.lab and deploy/README.md)")
    parser.add_argument("--host-name", default=None, metavar="NAME",
                        help="with --config: this host's name in the lab file (default: the hostname)")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if getattr(args, "config", None) is not None:
        from afcbench.lab import run_lab

        return run_lab(args)
    if getattr(args, "host_name", None) is not None:
        raise LaunchError("--host-name only applies with --config LAB.toml")
    validate_bench_id(args.bench)
    validate_endpoint(args.listen, option="--listen", listening=True)
    if args.connect is not None:
        validate_endpoint(args.connect, option="--connect")
    if not (args.connect or args.listen).startswith("tcp/"):
        raise LaunchError("afcbench up needs a tcp/HOST:PORT endpoint for its router")
    scenario, explicit = scenario_from_args(args)  # fail here, before anything starts
    check_link_arguments(args)
    choose_loop_endpoint(args, via_router=args.loop_via_router)
    bench = Bench(args)
    stop = threading.Event()
    exit_code = 0
    with stop_on_signals(stop):
        try:
            bench.start()
            what = f"{scenario.duration:g} s of plant time" if explicit else "repeating until stopped"
            print(f"afcbench up: bench {args.bench}, scenario {scenario.name} ({what}), clock {args.clock}", flush=True)
            for child in bench.children:
                print(f"  {child.name:<11} pid {child.pid:<8} {child.detail}", flush=True)
            print("  Ctrl-C stops everything." if args.duration is None else f"  stopping after {args.duration:g} s.", flush=True)
            deadline = None if args.duration is None else time.monotonic() + args.duration
            while not stop.is_set():
                if deadline is not None and time.monotonic() >= deadline:
                    break
                child = bench.first_exit()
                if child is not None:
                    code = child.poll()
                    if child.name == "emulator" and code == 0 and explicit:
                        print(f"afcbench up: the scenario's {scenario.duration:g} s have run", flush=True)
                    else:
                        print(f"afcbench up: error: {child.name} (pid {child.pid}) exited with code {code}",
                              file=sys.stderr, flush=True)
                        exit_code = 1
                    break
                stop.wait(0.1)
        except LaunchError as err:
            print(f"afcbench up: error: {err}", file=sys.stderr, flush=True)
            exit_code = 1
        finally:
            bench.stop()
    print("afcbench up: stopped", flush=True)
    return exit_code
