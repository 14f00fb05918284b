"""The link contract (every backend), the zenoh configuration, router, supervisory keys
and liveliness — with real zenoh sessions on loopback, no mocks.

To add a backend to the contract suite (CAN), add a harness factory to ``BACKENDS``.
"""

from __future__ import annotations

import argparse
import json
import logging
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import zenoh
from conftest import ROOT, RouterHandle, stop_process, wait_until

from afcbench import messages
from afcbench.errors import MessageError, TransportError
from afcbench.keys import Key, key_expr
from afcbench.link import ControllerLink, PlantLink, memory_pair
from afcbench.link.zenoh import (
    SupervisoryChannel,
    ZenohControllerLink,
    ZenohPlantLink,
    declare_alive,
    list_alive,
    publish_time_ns,
)
from afcbench.messages import FrictionPut, ParamsPut, PlantCommand, PlantState, ReferencePut
from afcbench.router import run, run_router
from afcbench.zenoh_config import (
    DEFAULT_ROUTER_ENDPOINT,
    Mode,
    ZenohConfigError,
    add_cli_arguments,
    config_from_args,
    config_value,
    endpoints_of,
    make_config,
    open_session,
)

BENCH = "bench0"


def state(seq: int, *, position: float = 0.5) -> PlantState:
    return PlantState(
        t=seq * 1e-3, position=position, velocity=-0.25, friction_level=4.0, friction_force=-4.0, stuck=False, seq=seq
    )


def command(seq: int, *, u: float = 1.5) -> PlantCommand:
    return PlantCommand(t=seq * 1e-3, u=u, seq=seq)


# -- the contract suite -------------------------------------------------------------------


@dataclass
class LinkHarness:
    """Both ends of one backend plus a way to put raw payloads on either key."""

    plant: PlantLink
    controller: ControllerLink
    inject_command: Callable[[bytes], None]
    """a raw payload on ``plant/command``, as if a foreign process had put it"""
    inject_state: Callable[[bytes], None]
    timeout_s: float
    """how long a message may take to arrive"""
    cleanups: list[Callable[[], None]] = field(default_factory=list)


def _memory_harness(request: pytest.FixtureRequest) -> LinkHarness:
    plant, controller, wire = memory_pair()
    return LinkHarness(
        plant=plant,
        controller=controller,
        inject_command=lambda payload: wire.inject(Key.COMMAND, payload),
        inject_state=lambda payload: wire.inject(Key.STATE, payload),
        timeout_s=0.0,
    )


def _zenoh_harness(request: pytest.FixtureRequest) -> LinkHarness:
    open_client = request.getfixturevalue("zenoh_session_factory")
    emulator, controller_session, foreign = open_client(), open_client(), open_client()
    plant = ZenohPlantLink(emulator, bench=BENCH)
    controller = ZenohControllerLink(controller_session, bench=BENCH)
    inject = {
        key: foreign.declare_publisher(key_expr(BENCH, key), express=True) for key in (Key.COMMAND, Key.STATE)
    }
    assert wait_until(
        lambda: plant.peer_present
        and controller.peer_present
        and all(p.matching_status.matching for p in inject.values())
    ), "zenoh subscriptions did not propagate"
    return LinkHarness(
        plant=plant,
        controller=controller,
        inject_command=inject[Key.COMMAND].put,
        inject_state=inject[Key.STATE].put,
        timeout_s=5.0,
        cleanups=[p.undeclare for p in inject.values()],
    )


def _can_virtual_harness(request: pytest.FixtureRequest) -> LinkHarness:
    """Both CAN ends on a real python-can virtual bus of this test alone.

    CAN carries frames, not JSON: a foreign JSON payload is handed to the link's validation
    entry point, the one its decoded frames take (``_receive_payload`` via
    ``_receive_fields``). Faulty *frames* (unknown ids, DLC, error and remote frames) are
    put on the real bus in tests/test_can_link.py.
    """
    from afcbench.link.can import CanBusConfig, CanControllerLink, CanPlantLink

    config = CanBusConfig.of("virtual", f"contract-{request.node.name}")
    plant, controller = CanPlantLink(config), CanControllerLink(config)
    return LinkHarness(
        plant=plant,
        controller=controller,
        inject_command=plant._receive_payload,
        inject_state=controller._receive_payload,
        timeout_s=5.0,
    )


BACKENDS: dict[str, Callable[[pytest.FixtureRequest], LinkHarness]] = {
    "memory": _memory_harness,
    "zenoh": _zenoh_harness,
    "can-virtual": _can_virtual_harness,
}


@pytest.fixture(params=sorted(BACKENDS))
def harness(request: pytest.FixtureRequest) -> Iterator[LinkHarness]:
    h = BACKENDS[request.param](request)
    try:
        yield h
    finally:
        h.plant.close()
        h.controller.close()
        for cleanup in h.cleanups:
            cleanup()


def _arrived(link: PlantLink | ControllerLink, count: int, h: LinkHarness) -> bool:
    return wait_until(lambda: link.counters().received >= count, timeout_s=h.timeout_s or 0.001)


def _rejected(link: PlantLink | ControllerLink, count: int, h: LinkHarness) -> bool:
    return wait_until(lambda: link.counters().rejected_total >= count, timeout_s=h.timeout_s or 0.001)


def test_state_and_command_round_trip(harness: LinkHarness) -> None:
    harness.plant.publish_state(state(7))
    assert harness.controller.poll_state(harness.timeout_s) == state(7)
    harness.controller.publish_command(command(7))
    assert harness.plant.poll_command(harness.timeout_s) == command(7)
    assert harness.plant.counters().sent == 1 and harness.plant.counters().received == 1
    assert harness.controller.counters().sent == 1 and harness.controller.counters().received == 1
    assert harness.plant.poll_command(0) is None


def test_poll_times_out_with_none(harness: LinkHarness) -> None:
    start = time.monotonic()
    assert harness.controller.poll_state(0.05) is None
    assert time.monotonic() - start >= 0.04
    assert harness.plant.poll_command(0.0) is None


def test_a_waiting_poll_wakes_on_arrival(harness: LinkHarness) -> None:
    sender = threading.Timer(0.05, harness.controller.publish_command, args=(command(3),))
    sender.start()
    try:
        start = time.monotonic()
        assert harness.plant.poll_command(10.0) == command(3)
        assert time.monotonic() - start < 5.0
    finally:
        sender.join()
    harness.plant.publish_state(state(4))
    assert _arrived(harness.controller, 1, harness)
    assert harness.controller.poll_state(None) == state(4)


def test_latest_command_wins_and_replaced_ones_are_counted(harness: LinkHarness) -> None:
    for seq in range(3):
        harness.controller.publish_command(command(seq, u=float(seq)))
    assert _arrived(harness.plant, 3, harness)
    assert harness.plant.poll_command(0) == command(2, u=2.0)
    assert harness.plant.poll_command(0) is None
    assert harness.plant.replaced == 2
    assert harness.plant.counters().replaced == 2


def test_controller_gets_the_newest_state_not_a_backlog(harness: LinkHarness) -> None:
    for seq in range(5):
        harness.plant.publish_state(state(seq))
    assert _arrived(harness.controller, 5, harness)
    assert harness.controller.poll_state(0) == state(4)
    assert harness.controller.counters().replaced == 4


BAD_COMMANDS = [
    (b"garbage", "json"),
    (b"", "json"),
    (b'{"t": NaN, "u": 0.0, "seq": 1}', "json"),
    (b'{"t": 0.0, "u": Infinity, "seq": 1}', "json"),
    (b'{"t": 1e999, "u": 0.0, "seq": 1}', "fields"),
    (b"[1, 2, 3]", "fields"),
    (b'{"t": "0", "u": 0.0, "seq": 1}', "fields"),
    (b'{"t": 0.0, "u": true, "seq": 1}', "fields"),
    (b'{"t": 0.0, "u": 0.0, "seq": 1.5}', "fields"),
    (b'{"t": 0.0, "u": 0.0}', "fields"),
    (b'{"t": 0.0, "u": 0.0, "seq": 1, "extra": 0}', "fields"),
    (b'{"t": 0.0, "u": 0.0, "seq": -1}', "range"),
    (b"\xff\xfe\x00", "json"),
]


@pytest.mark.parametrize(
    ("payload", "kind"), BAD_COMMANDS, ids=[k + ":" + p[:12].decode("latin-1") for p, k in BAD_COMMANDS]
)
def test_bad_command_is_rejected_counted_and_never_returned(
    harness: LinkHarness, payload: bytes, kind: str, caplog: pytest.LogCaptureFixture
) -> None:
    with caplog.at_level(logging.WARNING, logger="afcbench.link.base"):
        harness.inject_command(payload)
        harness.inject_command(payload)
        assert _rejected(harness.plant, 2, harness)
    assert harness.plant.poll_command(0.05) is None
    assert dict(harness.plant.rejected) == {kind: 2}
    assert harness.plant.counters().received == 0
    logged = [r for r in caplog.records if "rejected" in r.getMessage()]
    assert len(logged) == 1, "each kind of rejection is logged once"


def test_bad_states_are_rejected_by_kind(harness: LinkHarness) -> None:
    good = json.loads(messages.encode(state(1)))
    bad = [
        b"{not json",
        json.dumps({**good, "stuck": "yes"}).encode(),
        json.dumps({**good, "seq": -3}).encode(),
        json.dumps({k: v for k, v in good.items() if k != "position"}).encode(),
    ]
    for payload in bad:
        harness.inject_state(payload)
    assert _rejected(harness.controller, 4, harness)
    assert harness.controller.poll_state(0) is None
    assert dict(harness.controller.rejected) == {"json": 1, "fields": 2, "range": 1}


def test_garbage_does_not_replace_an_unread_valid_message(harness: LinkHarness) -> None:
    harness.controller.publish_command(command(11))
    assert _arrived(harness.plant, 1, harness)
    harness.inject_command(b'{"t": 0.0, "u": 99.0, "seq": 12, "evil": 1}')
    assert _rejected(harness.plant, 1, harness)
    assert harness.plant.poll_command(0) == command(11)
    assert harness.plant.counters().replaced == 0


def test_a_valid_message_after_garbage_gets_through(harness: LinkHarness) -> None:
    harness.inject_state(b"\x00\x01")
    assert _rejected(harness.controller, 1, harness)
    harness.plant.publish_state(state(2))
    assert harness.controller.poll_state(harness.timeout_s) == state(2)
    assert harness.controller.counters().rejected_total == 1


def test_wrong_message_type_and_bad_timeout_are_programming_errors(harness: LinkHarness) -> None:
    with pytest.raises(TypeError):
        harness.plant.publish_state(command(1))  # type: ignore[arg-type]
    with pytest.raises(TypeError):
        harness.controller.publish_command(state(1))  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        harness.plant.poll_command(-1.0)


def test_close_is_idempotent_and_wakes_a_waiting_poll(harness: LinkHarness) -> None:
    errors: list[BaseException] = []

    def wait() -> None:
        try:
            harness.plant.poll_command(10.0)
        except TransportError as err:
            errors.append(err)

    waiter = threading.Thread(target=wait)
    waiter.start()
    time.sleep(0.05)
    start = time.monotonic()
    harness.plant.close()
    waiter.join(5.0)
    assert not waiter.is_alive() and time.monotonic() - start < 5.0
    assert len(errors) == 1
    harness.plant.close()
    assert harness.plant.closed
    with pytest.raises(TransportError):
        harness.plant.publish_state(state(1))
    with pytest.raises(TransportError):
        harness.plant.poll_command(0)


def test_ends_see_each_other(harness: LinkHarness) -> None:
    assert harness.plant.peer_present and harness.controller.peer_present


def test_field_hook_validates_like_a_payload() -> None:
    """The hook a CAN backend uses: decoded signals go through the same validation."""
    plant, _controller, _wire = memory_pair()
    plant._receive_fields({"t": 0.0, "u": float("nan"), "seq": 1})
    plant._receive_fields({"t": 0.0, "u": 1.0})
    plant._receive_fields({"t": 0.0, "u": 1.0, "seq": 2})
    plant._reject("dlc", "a frame of 3 bytes")
    assert plant.poll_command(0) == PlantCommand(t=0.0, u=1.0, seq=2)
    assert dict(plant.rejected) == {"not-finite": 1, "fields": 1, "dlc": 1}


# -- zenoh configuration ------------------------------------------------------------------


@pytest.mark.parametrize("mode", list(Mode))
def test_default_config_scouts_nothing_and_listens_only_on_loopback(mode: Mode) -> None:
    config = make_config(mode=mode)
    as_json = json.loads(str(config))
    assert as_json["mode"] == mode.value
    assert as_json["scouting"]["multicast"]["enabled"] is False
    assert as_json["scouting"]["gossip"]["enabled"] is False
    assert as_json["timestamping"]["enabled"] is True
    listen = endpoints_of(config, "listen")
    assert all(e.startswith("tcp/127.0.0.1:") for e in listen), listen
    assert "[::]" not in json.dumps(as_json["listen"]) and "0.0.0.0" not in json.dumps(as_json["listen"])


def test_default_endpoints_per_mode() -> None:
    assert endpoints_of(make_config(mode=Mode.ROUTER), "listen") == [DEFAULT_ROUTER_ENDPOINT]
    assert endpoints_of(make_config(mode=Mode.ROUTER), "connect") == []
    assert endpoints_of(make_config(mode=Mode.CLIENT), "connect") == [DEFAULT_ROUTER_ENDPOINT]
    assert endpoints_of(make_config(mode=Mode.CLIENT), "listen") == []
    assert endpoints_of(make_config(mode="peer"), "listen") == ["tcp/127.0.0.1:0"]
    explicit = make_config(mode=Mode.CLIENT, connect=["tcp/127.0.0.1:7500", "tcp/[::1]:7501"])
    assert endpoints_of(explicit, "connect") == ["tcp/127.0.0.1:7500", "tcp/[::1]:7501"]


@pytest.mark.parametrize(
    ("option", "endpoint", "expected"),
    [
        ("connect", "tcp/127.0.0.1", "host:port"),
        ("connect", "127.0.0.1:7447", "not an endpoint"),
        ("connect", "tcp/127.0.0.1:99999", "0..65535"),
        ("connect", "tcp/127.0.0.1:http", "0..65535"),
        ("connect", "tcp/127.0.0.1:0", "only meaningful for --listen"),
        ("connect", "tpc/127.0.0.1:7447", "unknown protocol"),
        ("listen", "tcp/:7447", "host:port"),
        ("listen", "", "empty"),
    ],
)
def test_bad_endpoint_is_a_clear_error_naming_it(option: str, endpoint: str, expected: str) -> None:
    with pytest.raises(ZenohConfigError) as info:
        make_config(mode=Mode.CLIENT, **{option: [endpoint]})
    message = str(info.value)
    assert f"--{option}" in message and repr(endpoint) in message and expected in message
    assert isinstance(info.value, ValueError)


def test_listen_accepts_an_ephemeral_port() -> None:
    assert endpoints_of(make_config(mode=Mode.PEER, listen=["tcp/127.0.0.1:0"]), "listen") == ["tcp/127.0.0.1:0"]


def test_config_file_replaces_defaults_and_explicit_endpoints_apply_on_top(tmp_path: Path) -> None:
    path = tmp_path / "bench.json5"
    path.write_text(
        "{ // a deployment file\n"
        '  mode: "client", connect: { endpoints: ["tcp/127.0.0.1:7600"] },\n'
        "  scouting: { multicast: { enabled: false } },\n"
        "  transport: { unicast: { max_sessions: 7 } },\n"
        "}\n"
    )
    from_file = make_config(mode=Mode.CLIENT, config_file=path)
    assert endpoints_of(from_file, "connect") == ["tcp/127.0.0.1:7600"]
    assert config_value(from_file, "transport/unicast/max_sessions") == 7
    assert config_value(from_file, "timestamping/enabled") is None  # defaults are not mixed in
    overridden = make_config(mode=Mode.CLIENT, config_file=path, connect=["tcp/127.0.0.1:7601"])
    assert endpoints_of(overridden, "connect") == ["tcp/127.0.0.1:7601"]
    assert config_value(overridden, "transport/unicast/max_sessions") == 7


def test_config_file_without_mode_gets_the_process_mode_and_a_scouting_warning(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    path = tmp_path / "router.json5"
    path.write_text('{ listen: { endpoints: ["tcp/127.0.0.1:7602"] } }')
    with caplog.at_level(logging.WARNING, logger="afcbench.zenoh_config"):
        config = make_config(mode=Mode.ROUTER, config_file=path)
    assert config_value(config, "mode") == "router"
    assert any("multicast" in r.getMessage() for r in caplog.records)


def test_config_file_listening_everywhere_is_warned_about(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    path = tmp_path / "router.json5"
    path.write_text('{ mode: "router", scouting: { multicast: { enabled: false } } }')  # zenoh: tcp/[::]:7447
    with caplog.at_level(logging.WARNING, logger="afcbench.zenoh_config"):
        make_config(mode=Mode.ROUTER, config_file=path)
    assert [r.getMessage() for r in caplog.records if "every network interface" in r.getMessage()]
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="afcbench.zenoh_config"):
        make_config(mode=Mode.ROUTER, config_file=path, listen=["tcp/127.0.0.1:7447"])
    assert not caplog.records


def test_bad_config_files_are_clear_errors(tmp_path: Path) -> None:
    with pytest.raises(ZenohConfigError, match="no such file"):
        make_config(config_file=tmp_path / "missing.json5")
    broken = tmp_path / "broken.json5"
    broken.write_text("{ mode: ")
    with pytest.raises(ZenohConfigError, match="broken.json5"):
        make_config(config_file=broken)


def test_cli_arguments_build_the_config(tmp_path: Path) -> None:
    parser = argparse.ArgumentParser()
    add_cli_arguments(parser)
    args = parser.parse_args(["--connect", "tcp/127.0.0.1:7701", "--connect", "tcp/127.0.0.1:7702"])
    config = config_from_args(args, Mode.CLIENT)
    assert endpoints_of(config, "connect") == ["tcp/127.0.0.1:7701", "tcp/127.0.0.1:7702"]
    args = parser.parse_args(["--listen", "tcp/127.0.0.1:7703"])
    assert endpoints_of(config_from_args(args, Mode.ROUTER), "listen") == ["tcp/127.0.0.1:7703"]
    assert parser.parse_args([]).zenoh_config is None


def test_no_router_is_a_one_line_transport_error(free_port: int) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port}"
    with pytest.raises(TransportError) as info:
        open_session(make_config(mode=Mode.CLIENT, connect=[endpoint]))
    message = str(info.value)
    assert endpoint in message and "\n" not in message and ".rs:" not in message


def test_sample_timestamp_is_the_senders_time(zenoh_session_factory: Callable[[], zenoh.Session]) -> None:
    sender, receiver = zenoh_session_factory(), zenoh_session_factory()
    samples: list[zenoh.Sample] = []
    subscriber = receiver.declare_subscriber("afc/bench0/probe", samples.append)
    publisher = sender.declare_publisher("afc/bench0/probe")
    try:
        assert wait_until(lambda: publisher.matching_status.matching)
        before = time.time_ns()
        publisher.put(b"{}")
        assert wait_until(lambda: bool(samples))
        after = time.time_ns()
        sample = samples[0]
        assert sample.timestamp is not None
        assert str(sample.timestamp.get_id()) == str(sender.zid())  # stamped by the sender, not the router
        stamp = publish_time_ns(sample)
        assert stamp is not None and before - 50_000_000 <= stamp <= after
    finally:
        subscriber.undeclare()
        publisher.undeclare()


# -- router ------------------------------------------------------------------------------


def _router_command(*args: str) -> list[str]:
    return [sys.executable, "-m", "afcbench.router", *args]


def _env() -> dict[str, str]:
    import os

    return dict(os.environ, PYTHONPATH=str(ROOT))


def test_router_port_busy_in_process_is_a_transport_error(free_port: int) -> None:
    with socket.socket() as squatter:
        squatter.bind(("127.0.0.1", free_port))
        squatter.listen()
        with pytest.raises(TransportError, match="address already in use"):
            config = make_config(mode=Mode.ROUTER, listen=[f"tcp/127.0.0.1:{free_port}"])
            run_router(config, stop_event=threading.Event())


def test_router_cli_port_busy_is_one_line_and_nonzero(free_port: int) -> None:
    with socket.socket() as squatter:
        squatter.bind(("127.0.0.1", free_port))
        squatter.listen()
        result = subprocess.run(
            _router_command("--listen", f"tcp/127.0.0.1:{free_port}"),
            env=_env(), capture_output=True, text=True, timeout=30,
        )
    assert result.returncode != 0
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert f"tcp/127.0.0.1:{free_port}" in lines[0] and "already in use" in lines[0]
    assert "Traceback" not in result.stderr


def test_router_run_returns_an_exit_code_on_bad_endpoint(capsys: pytest.CaptureFixture[str]) -> None:
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers()
    from afcbench.router import register

    register(sub)
    args = parser.parse_args(["router", "--listen", "tcp/127.0.0.1:notaport"])
    assert args.func is run
    assert run(args) == 1
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "notaport" in err


def test_router_with_a_bench_is_listed_alive(free_port: int) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port}"
    stop, ready = threading.Event(), threading.Event()
    config = make_config(mode=Mode.ROUTER, listen=[endpoint])
    thread = threading.Thread(
        target=run_router, args=(config,), kwargs={"stop_event": stop, "ready": lambda _s: ready.set(), "bench": "b9"}
    )
    thread.start()
    try:
        assert ready.wait(10)
        with open_session(make_config(mode=Mode.CLIENT, connect=[endpoint])) as session:
            assert wait_until(lambda: list_alive(session) == {"b9": {"router"}})
    finally:
        stop.set()
        thread.join(10)
    assert not thread.is_alive()


@pytest.mark.parametrize("signal_name", ["SIGTERM", "SIGINT"])
def test_router_process_serves_and_stops_cleanly_on_signal(
    router_process: tuple[RouterHandle, subprocess.Popen], signal_name: str
) -> None:
    import signal

    handle, process = router_process
    with open_session(make_config(mode=Mode.CLIENT, connect=[handle.endpoint])) as session:
        assert session.info.routers_zid(), "the client sees the router"
    process.send_signal(getattr(signal, signal_name))
    assert process.wait(timeout=10) == 0
    assert process.stderr is not None and "Traceback" not in process.stderr.read().decode()
    assert stop_process(process) == 0


# -- supervisory keys ------------------------------------------------------------------------


def test_supervisory_puts_arrive_in_order_per_key_and_validated(
    zenoh_session_factory: Callable[[], zenoh.Session],
) -> None:
    dashboard, plant_side = zenoh_session_factory(), zenoh_session_factory()
    with (
        SupervisoryChannel(plant_side, bench=BENCH) as receiver,
        SupervisoryChannel(dashboard, bench=BENCH, keys=()) as sender,
    ):
        probe = dashboard.declare_publisher(key_expr(BENCH, Key.FRICTION))
        assert wait_until(lambda: probe.matching_status.matching)
        probe.undeclare()
        time.sleep(0.1)  # the other two subscribers were declared alongside
        sender.put(FrictionPut(friction_level=2.5))
        sender.put(ParamsPut(P=1.0))
        sender.put(ParamsPut(lambda_=5.0))
        sender.put(ReferencePut(points=[(0.0, 0.0), (1.0, 1.0)]))
        got: list[tuple[Key, object]] = []

        def four_arrived() -> bool:
            got.extend(receiver.drain())
            return len(got) >= 4

        assert wait_until(four_arrived)
        # in order per key (each key has its own subscriber, so not across keys)
        assert [m for k, m in got if k is Key.PARAMS] == [ParamsPut(P=1.0), ParamsPut(lambda_=5.0)]
        assert [m for k, m in got if k is Key.FRICTION] == [FrictionPut(friction_level=2.5)]
        assert [m for k, m in got if k is Key.REFERENCE] == [ReferencePut(points=[(0.0, 0.0), (1.0, 1.0)])]
        assert receiver.drain() == []

        bad = (b"nope", b'{"friction_level": -1.0}', b'{"friction_level": 1.0, "x": 1}', b'{"friction_level": 1e999}')
        for payload in bad:
            dashboard.put(key_expr(BENCH, Key.FRICTION), payload)
        dashboard.put(key_expr(BENCH, Key.PARAMS), b'{"scheme": "magic"}')
        assert wait_until(lambda: sum(receiver.rejected.values()) >= 5)
        assert receiver.rejected == {"json": 1, "range": 1, "fields": 3}
        assert receiver.drain() == []


def test_supervisory_put_refuses_invalid_messages(zenoh_session_factory: Callable[[], zenoh.Session]) -> None:
    with SupervisoryChannel(zenoh_session_factory(), bench=BENCH, keys=()) as channel:
        with pytest.raises(MessageError, match="friction_level"):
            channel.put(FrictionPut(friction_level=-2.0))
        with pytest.raises(MessageError):
            channel.put(FrictionPut(friction_level=float("nan")))
        with pytest.raises(TypeError):
            channel.put(command(1))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="not a supervisory key"):
        SupervisoryChannel(zenoh_session_factory(), keys=[Key.STATE])


def test_supervisory_queue_is_bounded_and_counts_drops(zenoh_session_factory: Callable[[], zenoh.Session]) -> None:
    sender_session, receiver_session = zenoh_session_factory(), zenoh_session_factory()
    with SupervisoryChannel(receiver_session, bench=BENCH, keys=[Key.FRICTION], capacity=3) as receiver:
        publisher = sender_session.declare_publisher(key_expr(BENCH, Key.FRICTION))
        assert wait_until(lambda: publisher.matching_status.matching)
        for level in range(6):
            publisher.put(json.dumps({"friction_level": float(level)}).encode())
        assert wait_until(lambda: receiver.received >= 6)
        publisher.undeclare()
        assert [m.friction_level for _, m in receiver.drain()] == [3.0, 4.0, 5.0]
        assert receiver.dropped == 3


# -- liveliness -----------------------------------------------------------------------------


def test_liveliness_lists_benches_and_roles(zenoh_session_factory: Callable[[], zenoh.Session]) -> None:
    emulator, controller, observer = zenoh_session_factory(), zenoh_session_factory(), zenoh_session_factory()
    tokens = [
        declare_alive(emulator, "bench0", "emulator"),
        declare_alive(controller, "bench0", "controller"),
        declare_alive(controller, "bench1", "controller"),
    ]
    expected = {"bench0": {"emulator", "controller"}, "bench1": {"controller"}}
    assert wait_until(lambda: list_alive(observer) == expected), list_alive(observer)
    assert list_alive(observer, "bench1") == {"bench1": {"controller"}}
    assert list_alive(observer, "bench7") == {}
    tokens[0].undeclare()
    assert wait_until(lambda: list_alive(observer, "bench0") == {"bench0": {"controller"}})
    emulator.close()
    for token in tokens[1:]:
        token.undeclare()
    assert wait_until(lambda: list_alive(observer) == {})


def test_liveliness_rejects_bad_names(zenoh_session_factory: Callable[[], zenoh.Session]) -> None:
    session = zenoh_session_factory()
    with pytest.raises(ValueError, match="role"):
        declare_alive(session, "bench0", "a/b")
    with pytest.raises(ValueError, match="bench"):
        list_alive(session, "bench*")
