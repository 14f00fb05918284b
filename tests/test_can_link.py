"""The CAN link: the shipped DBC, the codec (property tests against cantools), bus faults on
real python-can ``virtual`` buses, a lost bus, the tap and the log export, and the closed
loop over CAN in one process. (The link contract itself runs in tests/test_zenoh_link.py;
two real processes over ``udp_multicast`` in tests/test_can_netns.py.)
"""

from __future__ import annotations

import argparse
import itertools
import logging
import math
import re
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import can
import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from afcbench.errors import MessageError, RecordingError, TransportError
from afcbench.link.can import (
    CanBusConfig,
    CanControllerLink,
    CanInterface,
    CanPlantLink,
    in_default_network_namespace,
    open_bus,
)
from afcbench.link.can_codec import (
    COMMAND_FRAMES,
    STATE_FRAMES,
    CanCodec,
    CanCodecError,
    CanFrameError,
    dbc_path,
    load_database,
)
from afcbench.link.can_log import write_can_log
from afcbench.link.can_tap import CanTap, to_can_frame
from afcbench.link.factory import (
    add_link_arguments,
    can_bus_config,
    check_link_arguments,
    link_arguments,
    open_plant_link,
)
from afcbench.messages import CanFrame, PlantCommand, PlantState
from afcbench.scenario import load_scenario
from afcbench.simulate import simulate_run
from controller.loop import ControlLoop
from plant_emulator.emulator import ClockMode, Emulator, EmulatorOptions
from tests.bench_helpers import TelemetrySink
from tests.conftest import ROOT, wait_until

CODEC = CanCodec()
DATABASE = load_database()
_channels = itertools.count()

# The layout docs/can.md documents: (frame id, frame, signal) -> (resolution, minimum, maximum)
LAYOUT = {
    (0x110, "AFC_Command", "seq"): (1, 0, 4294967295),
    (0x110, "AFC_Command", "u"): (1e-6, -2147.483648, 2147.483647),
    (0x111, "AFC_CommandTime", "t"): (1e-6, 0, 1099511.627775),
    (0x111, "AFC_CommandTime", "seq_check"): (1, 0, 15),
    (0x120, "AFC_StateHead", "seq"): (1, 0, 4294967295),
    (0x120, "AFC_StateHead", "velocity"): (1e-6, -2147.483648, 2147.483647),
    (0x121, "AFC_StatePosition", "position"): (1e-6, -549755.813888, 549755.813887),
    (0x121, "AFC_StatePosition", "friction_force"): (1e-4, -52.4288, 52.4287),
    (0x121, "AFC_StatePosition", "seq_check"): (1, 0, 15),
    (0x122, "AFC_StateTime", "t"): (1e-6, 0, 1099511.627775),
    (0x122, "AFC_StateTime", "friction_level"): (1e-4, 0, 52.4287),
    (0x122, "AFC_StateTime", "stuck"): (1, 0, 1),
    (0x122, "AFC_StateTime", "seq_check"): (1, 0, 15),
}


def channel() -> CanBusConfig:
    """A virtual bus of this test alone."""
    return CanBusConfig.of(CanInterface.VIRTUAL, f"test-can-{next(_channels)}")


@pytest.fixture
def pair() -> Iterator[tuple[CanPlantLink, CanControllerLink, can.BusABC]]:
    """Both ends and a foreign node (a real python-can virtual bus) on one channel."""
    config = channel()
    plant, controller = CanPlantLink(config), CanControllerLink(config)
    foreign = can.Bus(interface="virtual", channel=config.channel)
    try:
        yield plant, controller, foreign
    finally:
        plant.close()
        controller.close()
        foreign.shutdown()


def frame(frame_id: int, data: bytes, **flags: bool) -> can.Message:
    return can.Message(arbitration_id=frame_id, data=data, is_extended_id=False, **flags)


def state(seq: int, **changes: float | bool) -> PlantState:
    fields = {"t": seq * 0.0025, "position": 1.5, "velocity": -0.25, "friction_level": 2.0,
              "friction_force": -2.0, "stuck": False, "seq": seq}
    return PlantState(**{**fields, **changes})


# -- the DBC ---------------------------------------------------------------------------------


def test_the_dbc_ships_inside_the_package_and_cantools_reads_it() -> None:
    path = dbc_path()
    assert path.is_file() and path.parent == ROOT / "afcbench"
    found = {}
    for message in DATABASE.messages:
        assert message.length == 8 and not message.is_extended_frame and not message.is_fd
        for signal in message.signals:
            assert signal.byte_order == "little_endian"
            found[(message.frame_id, message.name, signal.name)] = (signal.scale, signal.minimum, signal.maximum)
    assert found == LAYOUT
    assert [m.name for m in sorted(DATABASE.messages, key=lambda m: m.frame_id)] == [*COMMAND_FRAMES, *STATE_FRAMES]


def test_every_range_is_the_whole_raw_range_of_its_bits() -> None:
    """Ranges are chosen to use the bits fully: saturation happens only where the bits end."""
    for message in DATABASE.messages:
        for signal in message.signals:
            layout = CODEC.frames[message.frame_id].signals[signal.name]
            low, high = layout.raw_limits
            assert (layout.to_raw(signal.minimum), layout.to_raw(signal.maximum)) == (low, high), signal.name


def test_docs_table_lists_every_frame_and_signal_with_its_scaling() -> None:
    docs = (ROOT / "docs" / "can.md").read_text()
    for (frame_id, name, signal), (scale, minimum, maximum) in LAYOUT.items():
        row = [line for line in docs.splitlines()
               if line.startswith("|") and f"0x{frame_id:03X}" in line and f"`{signal}`" in line]
        assert row, f"docs/can.md has no table row for 0x{frame_id:03X} {signal}"
        assert name in docs
        if scale != 1:
            assert f"{scale:.0e}".replace("e-0", "e-") in row[0], (signal, row[0])


# -- the codec: properties over the whole range ---------------------------------------------


def _within(name: str) -> st.SearchStrategy[float]:
    signal = CODEC.signal(name)
    return st.floats(min_value=signal.minimum, max_value=signal.maximum, allow_nan=False)


STATES = st.builds(
    PlantState,
    t=_within("t"), position=_within("position"), velocity=_within("velocity"),
    friction_level=_within("friction_level"), friction_force=_within("friction_force"),
    stuck=st.booleans(), seq=st.integers(min_value=0, max_value=2**32 - 1),
)
COMMANDS = st.builds(PlantCommand, t=_within("t"), u=_within("u"),
                     seq=st.integers(min_value=0, max_value=2**32 - 1))


def _decode(frames: tuple[tuple[int, bytes], ...], cls: type) -> dict[str, object]:
    assembler = (CODEC.state if cls is PlantState else CODEC.command).assembler()
    results = [assembler.feed(frame_id, data) for frame_id, data in frames]
    assert results[:-1] == [None] * (len(frames) - 1)
    assert results[-1] is not None
    return results[-1]


def _assert_round_trip(message: PlantState | PlantCommand, decoded: dict[str, object]) -> None:
    assert set(decoded) == set(message.__struct_fields__)
    for name in message.__struct_fields__:
        sent, got = getattr(message, name), decoded[name]
        if isinstance(sent, bool) or name == "seq":
            assert got == sent and type(got) is type(sent), name
        else:
            step = CODEC.signal(name).resolution
            assert abs(got - sent) <= step / 2 * (1 + 1e-9) + 1e-12 * abs(sent), (name, sent, got)


@settings(max_examples=300, deadline=None)
@given(STATES)
def test_every_state_in_range_round_trips_within_half_a_step(message: PlantState) -> None:
    codec = CanCodec(DATABASE)
    decoded = _decode(codec.encode_state(message), PlantState)
    _assert_round_trip(message, decoded)
    assert codec.saturated == {}
    PlantState(**decoded)  # and is a valid message


@settings(max_examples=300, deadline=None)
@given(COMMANDS)
def test_every_command_in_range_round_trips_within_half_a_step(message: PlantCommand) -> None:
    codec = CanCodec(DATABASE)
    _assert_round_trip(message, _decode(codec.encode_command(message), PlantCommand))
    assert codec.saturated == {}


SCALED = ["u", "t", "velocity", "position", "friction_force", "friction_level"]


@settings(max_examples=300, deadline=None)
@given(name=st.sampled_from(SCALED), beyond=st.floats(min_value=1e-3, max_value=1e15), above=st.booleans())
def test_out_of_range_values_saturate_at_the_limit_are_counted_and_never_wrap(
    name: str, beyond: float, above: bool
) -> None:
    codec = CanCodec(DATABASE)
    signal = codec.signal(name)
    value = signal.maximum + beyond if above else signal.minimum - beyond
    if name in ("u", "t"):
        message: PlantState | PlantCommand = PlantCommand(t=value if name == "t" else 1.0,
                                                          u=value if name == "u" else 0.5, seq=3)
        decoded = _decode(codec.encode_command(message), PlantCommand)
    else:
        message = state(3, **{name: value})
        decoded = _decode(codec.encode_state(message), PlantState)
    assert decoded[name] == (signal.maximum if above else signal.minimum)
    assert dict(codec.saturated) == {name: 1}


@settings(max_examples=300, deadline=None)
@given(data=st.data())
def test_the_packer_writes_the_bits_cantools_writes_and_cantools_reads_them_back(data: st.DataObject) -> None:
    message = DATABASE.get_message_by_frame_id(data.draw(st.sampled_from(sorted(CODEC.frames))))
    layout = CODEC.frames[message.frame_id]
    raw = {name: data.draw(st.integers(*signal.raw_limits)) for name, signal in layout.signals.items()}
    packed = layout.pack_raw(raw)
    assert packed == message.encode(raw, scaling=False, strict=False)
    assert message.decode(packed, scaling=False, decode_choices=False) == raw
    scaled = message.decode(packed, decode_choices=False)
    for name, value in layout.unpack(packed).items():
        assert value == pytest.approx(scaled[name], rel=1e-15, abs=1e-15)


def test_decimals_come_back_exactly() -> None:
    sent = PlantState(t=0.0075, position=-1.5, velocity=0.25, friction_level=3.25, friction_force=-3.25,
                      stuck=True, seq=3)
    assert PlantState(**_decode(CODEC.encode_state(sent), PlantState)) == sent
    command = PlantCommand(t=12.345678, u=-11.999999, seq=7)
    assert PlantCommand(**_decode(CODEC.encode_command(command), PlantCommand)) == command


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_a_value_that_is_not_finite_cannot_be_encoded(bad: float) -> None:
    with pytest.raises(CanCodecError, match="position") as info:
        CODEC.encode_state(state(1, position=bad))
    assert info.value.kind == "not-finite" and isinstance(info.value, MessageError)


def test_the_assembler_drops_messages_with_a_frame_missing_or_mixed() -> None:
    assembler = CODEC.state.assembler()
    one, two = CODEC.encode_state(state(1)), CODEC.encode_state(state(2, position=-3.0))
    assert assembler.feed(*one[0]) is None
    with pytest.raises(CanFrameError) as info:  # frame 2 of sample 1 lost
        assembler.feed(*one[2])
    assert info.value.kind == "incomplete"
    assert assembler.feed(*one[0]) is None
    with pytest.raises(CanFrameError):  # frame 2 of another sample
        assembler.feed(*two[1])
    assert assembler.feed(*one[0]) is None and assembler.feed(*one[1]) is None
    with pytest.raises(CanFrameError, match="lacks frames"):  # a new head before the last frame
        assembler.feed(*two[0])
    assert assembler.feed(*two[1]) is None
    assert PlantState(**assembler.feed(*two[2])) == state(2, position=-3.0)


def test_a_dbc_that_does_not_fit_is_a_clear_error() -> None:
    text = dbc_path().read_text().replace("SG_ u : 32|32@1-", "SG_ u : 39|32@0-")  # big-endian u, same bytes
    with pytest.raises(CanCodecError, match="little-endian"):
        CanCodec(cantools.database.load_string(text, database_format="dbc"))
    text = dbc_path().read_text().replace("AFC_StatePosition", "AFC_Renamed")
    with pytest.raises(CanCodecError, match="AFC_StatePosition"):
        CanCodec(cantools.database.load_string(text, database_format="dbc"))


# -- the link on a virtual bus ------------------------------------------------------------------


def test_state_and_command_travel_as_frames_of_the_dbc(pair) -> None:
    plant, controller, foreign = pair
    plant.publish_state(state(9))
    got = [foreign.recv(2.0) for _ in STATE_FRAMES]
    assert [m.arbitration_id for m in got] == [0x120, 0x121, 0x122]
    assert DATABASE.decode_message(0x121, got[1].data)["position"] == 1.5
    assert controller.poll_state(2.0) == state(9)
    controller.publish_command(PlantCommand(t=0.0225, u=-1.25, seq=9))
    got = [foreign.recv(2.0) for _ in COMMAND_FRAMES]
    assert [m.arbitration_id for m in got] == [0x110, 0x111]
    assert DATABASE.decode_message(0x110, got[0].data) == {"seq": 9, "u": -1.25}
    assert plant.poll_command(2.0) == PlantCommand(t=0.0225, u=-1.25, seq=9)


def test_bad_frames_are_counted_by_kind_and_nothing_reaches_the_consumer(pair) -> None:
    plant, _controller, foreign = pair
    delivered: list[PlantCommand] = []
    plant.set_listener(delivered.append)
    good = CODEC.encode_command(PlantCommand(t=0.5, u=1.0, seq=4))
    faults = [
        frame(0x7FF, bytes(8)),  # unknown-id
        can.Message(arbitration_id=0x110, data=good[0][1], is_extended_id=True),  # unknown-id: 29-bit 0x110
        frame(0x110, good[0][1][:3]),  # dlc
        frame(0x111, bytes(0)),  # dlc
        can.Message(arbitration_id=0x110, is_error_frame=True),  # error-frame
        can.Message(arbitration_id=0x110, is_remote_frame=True, dlc=8),  # remote-frame
        can.Message(arbitration_id=0x110, data=good[0][1] + bytes(4), is_fd=True, is_extended_id=False),  # fd
        frame(0x111, good[1][1]),  # incomplete: a second frame with no first
    ]
    for message in faults:
        foreign.send(message)
    assert wait_until(lambda: plant.counters().rejected_total >= len(faults))
    assert dict(plant.rejected) == {"unknown-id": 2, "dlc": 2, "error-frame": 1, "remote-frame": 1,
                                    "fd-frame": 1, "incomplete": 1}
    assert delivered == [] and plant.counters().received == 0
    for frame_id, data in good:
        foreign.send(frame(frame_id, data))
    assert wait_until(lambda: len(delivered) == 1)
    assert delivered == [PlantCommand(t=0.5, u=1.0, seq=4)]


def test_own_frames_are_echoes_not_faults(pair) -> None:
    """udp_multicast hands a process its own frames back: an end ignores its own identifiers."""
    plant, _controller, foreign = pair
    for frame_id, data in CODEC.encode_state(state(1)):
        foreign.send(frame(frame_id, data))
    assert wait_until(lambda: plant.can_counters().echoes == 3)
    assert plant.counters().rejected_total == 0 and plant.poll_command(0) is None


def test_out_of_range_command_saturates_and_is_counted(pair) -> None:
    plant, controller, _ = pair
    controller.publish_command(PlantCommand(t=0.0, u=1e4, seq=0))
    assert plant.poll_command(2.0) == PlantCommand(t=0.0, u=2147.483647, seq=0)
    assert controller.can_counters().saturated == {"u": 1}


class FlakyInterface:
    """Opens real virtual buses, but refuses while ``gone`` is set: the interface unplugged.

    (A virtual bus cannot disappear by itself; a socketcan interface can. Breaking the bus
    the link holds is real python-can: ``shutdown`` makes its next recv/send fail.)
    """

    def __init__(self) -> None:
        self.gone = threading.Event()
        self.attempts = 0

    def __call__(self, config: CanBusConfig) -> can.BusABC:
        self.attempts += 1
        if self.gone.is_set():
            raise TransportError(f"cannot open the CAN bus {config}: no such device")
        return open_bus(config)

    def unplug(self, link: CanPlantLink | CanControllerLink) -> None:
        self.gone.set()
        bus = link.bus_end.bus
        assert bus is not None
        bus.shutdown()


def test_a_lost_bus_is_reported_and_reopened_with_backoff(caplog: pytest.LogCaptureFixture) -> None:
    config, interface = channel(), FlakyInterface()
    plant = CanPlantLink(config)
    controller = CanControllerLink(config, opener=interface, backoff_s=(0.01, 0.05))
    try:
        with caplog.at_level(logging.WARNING, logger="afcbench.link.can"):
            interface.unplug(controller)
            assert wait_until(lambda: not controller.can_counters().connected)
            plant.publish_state(state(1))
            controller.publish_command(PlantCommand(t=0.0, u=1.0, seq=1))  # dropped, counted
            assert wait_until(lambda: interface.attempts >= 4), "retries while the interface is gone"
            assert plant.poll_command(0.1) is None
            interface.gone.clear()
            assert wait_until(lambda: controller.can_counters().connected)
        counters = controller.can_counters()
        assert counters.bus_losses == 1 and counters.reconnects == 1 and counters.send_failures == 1
        text = caplog.text
        assert "is lost" in text and "is back" in text and str(config) in text
        plant.publish_state(state(2))
        assert controller.poll_state(2.0) == state(2)
        controller.publish_command(PlantCommand(t=0.005, u=2.0, seq=2))
        assert plant.poll_command(2.0) == PlantCommand(t=0.005, u=2.0, seq=2)
    finally:
        plant.close()
        controller.close()


def test_a_lost_bus_trips_the_emulator_watchdog_until_it_is_back() -> None:
    scenario = load_scenario("servo-bench")
    config, interface = channel(), FlakyInterface()
    plant, controller = CanPlantLink(config), CanControllerLink(config, opener=interface, backoff_s=(0.01, 0.05))
    stats: list = []
    emulator = Emulator(scenario, link=plant, friction_puts=list, publish_stats=stats.append,
                        options=EmulatorOptions(watchdog_s=0.05, stats_period_s=0.2))
    loop = ControlLoop(scenario, link=controller, puts=list, publish_telemetry=lambda _m: None,
                       publish_stats=stats.append, reactive=True)
    stop = threading.Event()
    threads = [threading.Thread(target=part.run, args=(stop,), daemon=True) for part in (loop, emulator)]
    for thread in threads:
        thread.start()
    try:
        assert wait_until(lambda: plant.counters().received > 40, timeout_s=10)
        faults_before = emulator.watchdog_faults
        interface.unplug(controller)
        assert wait_until(lambda: emulator.fault, timeout_s=5), "no command arrives: the watchdog trips"
        assert emulator.u == 0.0 and emulator.watchdog_faults == faults_before + 1
        time.sleep(0.2)
        interface.gone.clear()
        assert wait_until(lambda: controller.can_counters().reconnects == 1, timeout_s=5)
        assert wait_until(lambda: not emulator.fault, timeout_s=5), "commands return: the fault clears"
    finally:
        stop.set()
        for thread in threads:
            thread.join(5)
        plant.close()
        controller.close()
    assert not any(thread.is_alive() for thread in threads)


def test_closed_loop_lockstep_over_can_matches_simulate_within_the_resolution() -> None:
    """Emulator + ControlLoop over virtual CAN, lockstep, against the offline run.

    Measured: the quantised measurements (1 urad, 1 urad/s) can move a stick-slip switching
    instant by one sample (2 of 801 samples of servo-bench here, sigma differs there); the
    runs rejoin at once, and the end states agree to ~1e-7 rad and ~1e-6 V in kc_hat.
    """
    scenario = load_scenario("servo-bench", overrides=[("duration", 2.0)])
    config = channel()
    plant, controller = CanPlantLink(config), CanControllerLink(config)
    telemetry: list = []
    stop = threading.Event()
    loop = ControlLoop(scenario, link=controller, puts=list, publish_telemetry=telemetry.append,
                       publish_stats=lambda _s: None, reactive=True)
    thread = threading.Thread(target=loop.run, args=(stop,), daemon=True)
    thread.start()
    try:
        emulator = Emulator(scenario, link=plant, friction_puts=list, publish_stats=lambda _s: None,
                            options=EmulatorOptions(clock=ClockMode.LOCKSTEP, run_until=scenario.duration,
                                                    reactive=True))
        totals = emulator.run(threading.Event())
    finally:
        stop.set()
        thread.join(5)
        plant.close()
        controller.close()
    offline = TelemetrySink()
    simulate_run(scenario, sink=offline)
    live = {m.seq: m for m in telemetry}
    assert totals.samples == len(offline.telemetry) == 801 and sorted(live) == list(range(801))
    switched = [o.seq for o in offline.telemetry if live[o.seq].sigma != o.sigma]
    assert len(switched) <= 8, switched
    for o in offline.telemetry:
        l = live[o.seq]
        assert l.t == pytest.approx(o.t, abs=1e-12)
        assert l.reference == pytest.approx(o.reference, abs=1e-12)
        assert abs(l.error - o.error) < 2e-3, o.seq
    end, end_live = offline.telemetry[-1], live[800]
    assert end_live.error == pytest.approx(end.error, abs=1e-5)
    assert end_live.kc_hat == pytest.approx(end.kc_hat, abs=1e-3)
    assert plant.counters().rejected_total == 0 and controller.counters().rejected_total == 0


# -- opening buses, the CLI options ----------------------------------------------------------------


def test_socketcan_construction_errors_are_clear() -> None:
    with pytest.raises(TransportError) as info:
        open_bus(CanBusConfig.of("socketcan", "afcnosuch0"))
    message = str(info.value)
    assert "cannot open the CAN bus socketcan:afcnosuch0" in message
    assert "no SocketCAN" in message or "ip link add dev afcnosuch0 type vcan" in message
    assert CanBusConfig.of("socketcan").channel == "vcan0"


@pytest.mark.parametrize(("interface", "channel_name", "expected"), [
    ("udp_multicast", "10.0.0.1", "not a multicast address"),
    ("udp_multicast", "bus0", "needs a multicast group address"),
    ("pcan", None, "is not one of"),
    ("virtual", "", "must not be empty"),
])
def test_bad_bus_options_are_clear(interface: str, channel_name: str | None, expected: str) -> None:
    with pytest.raises(TransportError, match=expected):
        CanBusConfig.of(interface, channel_name)


def test_udp_multicast_is_refused_outside_a_namespace_of_its_own() -> None:
    if in_default_network_namespace() is False:
        pytest.skip("this test runs inside a network namespace already")
    with pytest.raises(TransportError, match="refusing --can-interface udp_multicast") as info:
        open_bus(CanBusConfig.of("udp_multicast"))
    assert "ip netns" in str(info.value)


def _args(*words: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_link_arguments(parser)
    return parser.parse_args(list(words))


def test_link_options_pass_to_the_other_processes() -> None:
    assert link_arguments(_args()) == ["--transport", "zenoh"]
    words = ["--transport", "can", "--can-interface", "udp_multicast", "--can-channel", "239.1.2.3"]
    assert link_arguments(_args(*words)) == words
    assert link_arguments(_args("--transport", "can")) == ["--transport", "can", "--can-interface", "socketcan"]
    assert can_bus_config(_args(*words)) == CanBusConfig.of("udp_multicast", "239.1.2.3")


def test_up_can_check_the_link_options_before_it_starts_anything() -> None:
    check_link_arguments(_args())
    check_link_arguments(_args("--transport", "can", "--can-interface", "socketcan"))
    if in_default_network_namespace() is not False:
        with pytest.raises(TransportError, match="refusing"):
            check_link_arguments(_args("--transport", "can", "--can-interface", "udp_multicast"))


def test_a_bench_process_refuses_the_in_process_bus() -> None:
    with pytest.raises(TransportError, match="inside one process only"):
        open_plant_link(_args("--transport", "can", "--can-interface", "virtual"), session=None, bench="b")


# -- the tap and the log export ---------------------------------------------------------------------


def test_the_tap_sees_every_frame_and_decodes_the_messages(pair) -> None:
    plant, controller, foreign = pair
    frames: list[CanFrame] = []
    decoded: list[object] = []
    lock = threading.Lock()

    def keep(target: list) -> Callable:
        def add(item: object, *_rest: object) -> None:
            with lock:
                target.append(item)
        return add

    with CanTap(CanBusConfig.of("virtual", plant.bus_end.config.channel), on_frame=keep(frames),
                on_message=keep(decoded)) as tap:
        plant.publish_state(state(5))
        controller.publish_command(PlantCommand(t=0.0125, u=0.75, seq=5))
        foreign.send(frame(0x7FF, b"\x01\x02"))
        assert wait_until(lambda: len(frames) == 6 and len(decoded) == 2)
        assert tap.rejected == {"unknown-id": 1}
    assert decoded == [state(5), PlantCommand(t=0.0125, u=0.75, seq=5)]
    assert [f.id for f in frames] == [0x120, 0x121, 0x122, 0x110, 0x111, 0x7FF]
    assert frames[-1].data == "0102" and frames[-1].dlc == 2
    assert all(f.timestamp > 1e9 for f in frames)


@pytest.mark.parametrize("suffix", [".asc", ".blf"])
def test_can_log_is_read_back_by_python_can(tmp_path: Path, suffix: str) -> None:
    start = time.time()
    sent = [frame(fid, data) for fid, data in CODEC.encode_state(state(1))] + [
        can.Message(arbitration_id=0x1ABCDEF, data=b"\xff", is_extended_id=True),
        can.Message(arbitration_id=0x110, is_remote_frame=True, dlc=8, is_extended_id=False),
    ]
    for i, message in enumerate(sent):
        message.timestamp = start + 0.001 * i
    path = tmp_path / f"run{suffix}"
    assert write_can_log([to_can_frame(m) for m in sent], path) == len(sent)
    reader = can.ASCReader(path, relative_timestamp=False) if suffix == ".asc" else can.BLFReader(path)
    back = list(reader)
    assert [(m.arbitration_id, bytes(m.data), m.is_extended_id, m.is_remote_frame) for m in back] == [
        (m.arbitration_id, bytes(m.data), m.is_extended_id, m.is_remote_frame) for m in sent]
    gaps = [b.timestamp - a.timestamp for a, b in itertools.pairwise(back)]
    assert gaps == pytest.approx([0.001] * (len(sent) - 1), abs=2e-5)


def test_can_log_refuses_other_formats(tmp_path: Path) -> None:
    with pytest.raises(RecordingError, match=re.escape(".asc or .blf")):
        write_can_log([], tmp_path / "run.csv")
