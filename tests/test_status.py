"""``afcbench status``: what is alive on a router, from the liveliness tokens (real processes)."""

from __future__ import annotations

import contextlib
import io
import json
import os
import re
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from afcbench.cli import main
from afcbench.commands.status import format_status
from afcbench.link.zenoh import declare_alive
from tests.bench_helpers import (
    ROOT,
    Processes,
    client,
    endpoint,
    free_port,
    wait_for_port,
    wait_until,
)


@pytest.fixture()
def procs(tmp_path: Path) -> Iterator[Processes]:
    processes = Processes(tmp_path)
    yield processes
    processes.stop_all()


@pytest.fixture()
def router(procs: Processes) -> int:
    port = free_port()
    procs.start("router", "router", "--listen", endpoint(port), "--bench", "hall")
    wait_for_port(port)
    return port


def _status_process(*args: str) -> subprocess.CompletedProcess[str]:
    """``afcbench status ARGS`` as its own process."""
    return subprocess.run([sys.executable, "-m", "afcbench.cli", "status", *args], capture_output=True, text=True,
                          timeout=60, cwd=ROOT, check=False)


def _status(*args: str) -> subprocess.CompletedProcess[str]:
    """``afcbench status ARGS`` through the CLI's ``main`` in this process (quicker to start)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(["status", *args])
    return subprocess.CompletedProcess(["afcbench", "status", *args], code, out.getvalue(), err.getvalue())


def test_status_lists_benches_role_by_role(router: int) -> None:
    with client(router) as a, client(router) as b:
        tokens = [declare_alive(a, "rig1", role) for role in ("dashboard", "controller", "emulator")]
        tokens.append(declare_alive(b, "rig2", "emulator"))
        shown = _status_process("--connect", endpoint(router))
        assert shown.returncode == 0, shown.stderr
        lines = shown.stdout.splitlines()
        assert lines[0] == f"{endpoint(router)}: 3 benches alive"
        assert re.fullmatch(r"\s+hall\s+router", lines[1])
        assert re.fullmatch(r"\s+rig1\s+emulator, controller, dashboard", lines[2])
        assert re.fullmatch(r"\s+rig2\s+emulator\s+\(no controller\)", lines[3])
        only = _status("--connect", endpoint(router), "--bench", "rig2", "--json")
        assert only.returncode == 0 and json.loads(only.stdout) == {
            "endpoints": [endpoint(router)], "benches": {"rig2": ["emulator"]}}
        for token in tokens:
            token.undeclare()


def test_a_dead_process_leaves_the_listing(procs: Processes, router: int) -> None:
    controller = procs.start("controller", "controller", "--bench", "gone", "--connect", endpoint(router))
    with client(router) as session:
        from afcbench.link.zenoh import list_alive

        wait_until(lambda: "controller" in list_alive(session, "gone").get("gone", set()), timeout=30,
                   what="the controller's token")
        assert "gone  controller   (no emulator)" in _status("--connect", endpoint(router)).stdout
        controller.signal(signal.SIGKILL)
        controller.wait(10)
        wait_until(lambda: "gone" not in list_alive(session, "gone"), timeout=10, what="the token to go")
    shown = _status("--connect", endpoint(router), "--bench", "gone")
    assert shown.returncode == 0 and shown.stdout.strip() == f"{endpoint(router)}: nothing alive on bench gone"


def test_no_router_is_one_clear_error_line() -> None:
    port = free_port()
    shown = _status_process("--connect", endpoint(port))
    assert shown.returncode == 2 and shown.stdout == ""
    expected = (f"afcbench status: error: cannot connect to {endpoint(port)}: no zenoh router answers there "
                "(start `afcbench router`)")
    assert shown.stderr.strip().splitlines() == [expected]
    bad = _status("--connect", "tcp/127.0.0.1")
    assert bad.returncode == 2 and "host:port" in bad.stderr


def test_format_orders_roles_and_flags_incomplete_benches() -> None:
    assert format_status(["tcp/h:1"], {}) == "tcp/h:1: nothing alive"
    text = format_status(["tcp/h:1"], {"b": ["router", "emulator", "replay"], "lab": ["router"]})
    assert text.splitlines() == ["tcp/h:1: 2 benches alive", "  b    router, emulator, replay   (no controller)",
                                 "  lab  router"]


def test_status_follows_a_lab_bench_started_with_up_config(procs: Processes, tmp_path: Path,
                                                           monkeypatch: pytest.MonkeyPatch) -> None:
    port = free_port()
    lab = tmp_path / "bench.toml"
    lab.write_text(f"""
bench = "here1"
connect = ["{endpoint(port)}"]

[[process]]
role = "router"
host = "this-host"
zenoh_config = "{ROOT / 'deploy' / 'lab' / 'router.json5'}"
listen = ["{endpoint(port)}"]

[[process]]
role = "controller"
host = "this-host"

[[process]]
role = "emulator"
host = "this-host"

[[process]]
role = "recorder"
host = "this-host"
out = "here1.mcap"

[[process]]
role = "emulator"
host = "another-host"
""")
    monkeypatch.chdir(tmp_path)
    up = procs.start("up", "up", "--config", str(lab), "--host-name", "this-host", "--headless")
    wait_for_port(port, timeout=30)
    with client(port) as session:
        from afcbench.link.zenoh import list_alive

        wait_until(lambda: list_alive(session, "here1").get("here1") == {"controller", "emulator", "recorder"},
                   timeout=30, what="the lab bench's processes")
    shown = _status("--connect", endpoint(port))
    assert re.search(r"^\s+here1\s+emulator, controller, recorder$", shown.stdout, re.MULTILINE), shown.stdout
    assert "pid" in up.output() and "host this-host" in up.output()
    up.signal(signal.SIGTERM)
    assert up.wait(30) == 0, up.output()
    assert (tmp_path / "here1.mcap").stat().st_size > 0
    nothing = procs.start("up-2", "up", "--config", str(lab), "--host-name", "nobody")
    assert nothing.wait(30) == 2 and "no process runs on host 'nobody'" in nothing.output()


def test_bench_fleet_runs_benches_side_by_side_with_a_baseline() -> None:
    """Several bench ids on one router (``afcbench bench fleet``): figures per bench (short run)."""
    import argparse

    from afcbench.commands.bench_fleet import bench_fleet

    figures = bench_fleet(argparse.Namespace(benches=2, rate=400.0, duration=1.0, scenario="servo-bench"))
    assert figures["baseline"]["bench"] == "fleet-base"
    assert [f["bench"] for f in figures["fleet"]] == ["fleet0", "fleet1"]
    for bench in [figures["baseline"], *figures["fleet"]]:
        assert bench["samples"] >= 0.5 * 1.0 * 400, bench  # generous: only a broken loop misses this
        assert bench["latency_p99_us"] is not None and bench["deadline_misses"] >= 0
    assert set(figures["fleet_summary"]) == {"worst_latency_p99_us", "total_deadline_misses", "worst_miss_ratio",
                                             "saturated"}
    assert figures["cpus"] == os.cpu_count() and "after_fleet" in figures["load_average_1min"]
