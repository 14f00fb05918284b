"""Lab files: which roles of a bench run on which host (``afcbench up --config bench.toml``).

A lab file names one bench and the processes that make it, each with the host it runs on
and its own zenoh configuration file. ``afcbench up --config`` on a host starts only the
processes assigned to that host (matched by ``--host-name NAME``, default the machine's
hostname), so the same file is copied to every machine of the bench::

    bench = "rig1"                       # bench id: keys under afc/rig1/
    scenario = "servo-bench"             # optional: a scenario file or a built-in name
    set = ["controller.P=5"]             # optional --set overrides
    connect = ["tcp/10.0.0.1:7447"]      # optional: where clients connect (default: their config file's)

    [[process]]
    role = "router"                      # router | emulator | controller | dashboard | recorder
    host = "hub"
    listen = ["tcp/10.0.0.1:7447"]       # router only
    zenoh_config = "deploy/lab/router.json5"   # optional

    [[process]]
    role = "emulator"
    host = "rig"
    args = ["--watchdog", "20"]          # optional: more words for the process's command line

    [[process]]
    role = "recorder"
    host = "hub"
    out = "rig1.mcap"                    # recorder only, required

A process's ``connect`` overrides the file's; a router's ``connect`` links it to other
routers. Every relative path, in the lab file and in the zenoh files it names (certificates),
is relative to the working directory of ``afcbench up`` (``/etc/afcbench`` for the systemd
units), so one directory holds the lab's configuration. Unknown keys, roles or bad endpoints
fail at load, naming them.
"""

from __future__ import annotations

import argparse
import logging
import os
import socket
import sys
import threading
import time
import tomllib
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Any

from afcbench.errors import AfcbenchError
from afcbench.keys import DEFAULT_BENCH, validate_bench_id
from afcbench.launcher import Child, LaunchError, cli_command, tcp_address, wait_for_tcp
from afcbench.node import stop_on_signals
from afcbench.zenoh_config import ZenohConfigError, validate_endpoint

__all__ = ["Lab", "LabError", "LabProcess", "Role", "load_lab", "plan_host", "run_lab"]

_log = logging.getLogger(__name__)

_ROUTER_WAIT_S = 30.0


class LabError(AfcbenchError, ValueError):
    """A lab file is malformed, or names nothing for this host; the message names the key."""


class Role(str, Enum):
    ROUTER = "router"
    EMULATOR = "emulator"
    CONTROLLER = "controller"
    DASHBOARD = "dashboard"
    RECORDER = "recorder"


_START_ORDER = (Role.ROUTER, Role.RECORDER, Role.CONTROLLER, Role.EMULATOR, Role.DASHBOARD)
_TOP_KEYS = frozenset({"bench", "scenario", "set", "connect", "process"})
_PROCESS_KEYS = frozenset({"role", "host", "zenoh_config", "connect", "listen", "args", "out"})


@dataclass(frozen=True, kw_only=True)
class LabProcess:
    """One process of the bench and the host it runs on."""

    role: Role
    host: str
    zenoh_config: Path | None = None
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    args: tuple[str, ...] = ()
    out: Path | None = None


@dataclass(frozen=True, kw_only=True)
class Lab:
    """A parsed lab file."""

    path: Path
    bench: str
    scenario: str | None
    overrides: tuple[str, ...]
    connect: tuple[str, ...]
    processes: tuple[LabProcess, ...]

    @property
    def hosts(self) -> list[str]:
        return sorted({p.host for p in self.processes})

    def on_host(self, host: str) -> list[LabProcess]:
        """The processes of ``host``, in the order they start."""
        mine = [p for p in self.processes if p.host == host]
        return sorted(mine, key=lambda p: _START_ORDER.index(p.role))


def _strings(value: Any, *, key: str) -> tuple[str, ...]:
    if not isinstance(value, list) or not all(isinstance(v, str) and v for v in value):
        raise LabError(f"{key} must be a list of non-empty strings, got {value!r}")
    return tuple(value)


def _endpoints(value: Any, *, key: str, listening: bool = False) -> tuple[str, ...]:
    endpoints = _strings(value, key=key)
    try:
        return tuple(validate_endpoint(e, option=key, listening=listening) for e in endpoints)
    except ZenohConfigError as err:
        raise LabError(str(err)) from err


def _path(value: Any, *, key: str) -> Path:
    if not isinstance(value, str) or not value:
        raise LabError(f"{key} must be a path (a non-empty string), got {value!r}")
    return Path(value).expanduser()


def _process(entry: Any, *, index: int) -> LabProcess:
    where = f"process[{index}]"
    if not isinstance(entry, dict):
        raise LabError(f"{where} must be a table ([[process]])")
    unknown = sorted(set(entry) - _PROCESS_KEYS)
    if unknown:
        raise LabError(f"{where}: unknown key {unknown[0]!r} (known: {', '.join(sorted(_PROCESS_KEYS))})")
    for required in ("role", "host"):
        if required not in entry:
            raise LabError(f"{where}: missing key {required!r}")
    try:
        role = Role(entry["role"])
    except ValueError:
        raise LabError(f"{where}.role {entry['role']!r} is not one of {', '.join(r.value for r in Role)}") from None
    host = entry["host"]
    if not isinstance(host, str) or not host.strip():
        raise LabError(f"{where}.host must be a host name, got {host!r}")
    if "listen" in entry and role is not Role.ROUTER:
        raise LabError(f"{where}.listen: only a router listens ({role.value} connects)")
    if role is Role.RECORDER and "out" not in entry:
        raise LabError(f"{where}: a recorder needs out = \"FILE.mcap\"")
    if "out" in entry and role is not Role.RECORDER:
        raise LabError(f"{where}.out: only a recorder writes a file")
    return LabProcess(
        role=role,
        host=host,
        zenoh_config=_path(entry["zenoh_config"], key=f"{where}.zenoh_config")
        if "zenoh_config" in entry else None,
        connect=_endpoints(entry.get("connect", []), key=f"{where}.connect"),
        listen=_endpoints(entry.get("listen", []), key=f"{where}.listen", listening=True),
        args=_strings(entry.get("args", []), key=f"{where}.args"),
        out=_path(entry["out"], key=f"{where}.out") if "out" in entry else None,
    )


def load_lab(path: str | Path) -> Lab:
    """Parse and check the lab file at ``path``; raise LabError naming what is wrong."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as err:
        raise LabError(f"lab file {str(path)!r}: {err.strerror or err}") from err
    except tomllib.TOMLDecodeError as err:
        raise LabError(f"lab file {str(path)!r}: {err}") from err
    unknown = sorted(set(data) - _TOP_KEYS)
    if unknown:
        raise LabError(f"lab file {path}: unknown key {unknown[0]!r} (known: {', '.join(sorted(_TOP_KEYS))})")
    entries = data.get("process", [])
    if not isinstance(entries, list) or not entries:
        raise LabError(f"lab file {path}: no [[process]] entries")
    processes = tuple(_process(entry, index=i) for i, entry in enumerate(entries))
    seen: set[tuple[str, Role]] = set()
    for process in processes:
        if (process.host, process.role) in seen:
            raise LabError(f"lab file {path}: two {process.role.value} processes on host {process.host!r}")
        seen.add((process.host, process.role))
    bench = data.get("bench", DEFAULT_BENCH)
    if not isinstance(bench, str):
        raise LabError(f"lab file {path}: bench must be a string, got {bench!r}")
    try:
        validate_bench_id(bench)
    except ValueError as err:
        raise LabError(f"lab file {path}: bench: {err}") from err
    scenario = data.get("scenario")
    if scenario is not None and (not isinstance(scenario, str) or not scenario):
        raise LabError(f"lab file {path}: scenario must be a file or a built-in name, got {scenario!r}")
    return Lab(
        path=path,
        bench=bench,
        scenario=scenario,
        overrides=_strings(data.get("set", []), key="set"),
        connect=_endpoints(data.get("connect", []), key="connect"),
        processes=processes,
    )


def _command(lab: Lab, process: LabProcess, *, scenario: str | None, overrides: tuple[str, ...]) -> list[str]:
    """The ``afcbench ...`` words of one process (without the interpreter)."""
    zenoh = ["--zenoh-config", str(process.zenoh_config)] if process.zenoh_config else []
    connect = process.connect or (() if process.role is Role.ROUTER else lab.connect)
    endpoints = [w for e in connect for w in ("--connect", e)]
    scenario_words = ([scenario] if scenario else []) + [w for o in overrides for w in ("--set", o)]
    bench = ["--bench", lab.bench]
    if process.role is Role.ROUTER:
        words = ["router", *zenoh, *[w for e in process.listen for w in ("--listen", e)], *endpoints]
    elif process.role is Role.DASHBOARD:
        words = ["dashboard", *bench, *(["--scenario", scenario] if scenario else []), *zenoh, *endpoints]
    elif process.role is Role.RECORDER:
        words = ["record", *scenario_words, "--out", str(process.out), *bench, *zenoh, *endpoints]
    else:
        words = [process.role.value, *scenario_words, *bench, *zenoh, *endpoints]
    return [*words, *process.args]


def plan_host(lab: Lab, host: str, *, scenario: str | None = None, overrides: tuple[str, ...] = (),
              headless: bool = False, quiet: bool = False) -> list[Child]:
    """The processes ``host`` runs, in start order (not started yet)."""
    processes = [p for p in lab.on_host(host) if not (headless and p.role is Role.DASHBOARD)]
    if not processes:
        raise LabError(f"{lab.path}: no process runs on host {host!r} (hosts: {', '.join(lab.hosts)}); "
                       "give the host's name with --host-name")
    for process in processes:
        if process.zenoh_config is not None and not process.zenoh_config.is_file():
            raise LabError(f"{lab.path}: {process.role.value} on {host}: zenoh_config {str(process.zenoh_config)!r}"
                           " is not a file")
    children = []
    for process in processes:
        words = _command(lab, process, scenario=scenario or lab.scenario, overrides=overrides or lab.overrides)
        detail = ", ".join(process.listen) if process.role is Role.ROUTER else (str(process.out or "") or lab.bench)
        children.append(Child(process.role.value, cli_command(*words, quiet=quiet), detail))
    return children


def _tcp_reachable(endpoint: str) -> bool:
    try:
        with socket.create_connection(tcp_address(endpoint), timeout=0.5):
            return True
    except OSError:
        return False


def _wait_for_router(endpoints: list[str], *, stop: threading.Event, timeout_s: float) -> None:
    """Wait until one of ``endpoints`` (tcp/tls) accepts connections: its router may start later."""
    reachable = [e for e in endpoints if e.split("/", 1)[0] in {"tcp", "tls"}]
    if not reachable:
        return
    deadline = time.monotonic() + timeout_s
    while not stop.is_set():
        if any(_tcp_reachable(e) for e in reachable):
            return
        if time.monotonic() > deadline:
            raise LaunchError(f"no router answers at {', '.join(reachable)} after {timeout_s:.0f} s")
        stop.wait(0.2)


def run_lab(args: argparse.Namespace) -> int:
    """``afcbench up --config LAB.toml``: start this host's processes, supervise, stop them."""
    if args.connect is not None or args.record is not None or args.bench != DEFAULT_BENCH:
        raise LabError("with --config the lab file names the bench, the endpoints and the recorder: "
                       "drop --bench/--connect/--record")
    lab = load_lab(args.config)
    host = args.host_name or socket.gethostname()
    children = plan_host(lab, host, scenario=args.scenario, overrides=tuple(args.overrides),
                         headless=args.headless, quiet=getattr(args, "quiet", False))
    processes = {p.role.value: p for p in lab.on_host(host)}
    explicit = bool(args.scenario or lab.scenario)
    stop = threading.Event()
    started: list[Child] = []
    exit_code = 0
    with stop_on_signals(stop):
        try:
            for child in children:
                process = processes[child.name]
                if process.role is not Role.ROUTER:
                    _wait_for_router(list(process.connect or lab.connect), stop=stop, timeout_s=_ROUTER_WAIT_S)
                if stop.is_set():
                    break
                child.start(env=dict(os.environ))
                started.append(child)
                if process.role is Role.ROUTER and process.listen:
                    wait_for_tcp(process.listen[0], timeout_s=10.0, process=child)
            print(f"afcbench up: lab {lab.path}, host {host}, bench {lab.bench}", flush=True)
            for child in started:
                print(f"  {child.name:<11} pid {child.pid:<8} {child.detail}", flush=True)
            exit_code = _supervise(started, stop=stop, duration=args.duration, explicit=explicit)
        except LaunchError as err:
            print(f"afcbench up: error: {err}", file=sys.stderr, flush=True)
            exit_code = 1
        finally:
            for child in reversed(started):
                child.stop()
    print("afcbench up: stopped", flush=True)
    return exit_code


def _supervise(children: list[Child], *, stop: threading.Event, duration: float | None, explicit: bool) -> int:
    """Wait for a stop, the deadline or a child's exit; the exit code ``up`` returns."""
    deadline = None if duration is None else time.monotonic() + duration
    while not stop.is_set():
        if deadline is not None and time.monotonic() >= deadline:
            return 0
        for child in children:
            code = child.poll()
            if code is None:
                continue
            if child.name == Role.EMULATOR.value and code == 0 and explicit:
                print("afcbench up: the scenario has run", flush=True)
                return 0
            print(f"afcbench up: error: {child.name} (pid {child.pid}) exited with code {code}",
                  file=sys.stderr, flush=True)
            return 1
        stop.wait(0.1)
    return 0
