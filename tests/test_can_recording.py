"""Recording in CAN mode (issue 4, item 4): the recorder writes the raw frames on
``/can/frames`` and the commands the bus carried on ``/plant/command``; ``afcbench export
--can-log`` turns the frames into a python-can ``.asc`` / ``.blf`` log read back here with
``can.LogReader``. The last test runs the real bench over udp_multicast inside a network
namespace it creates (root only; skipped with the reason otherwise)."""

from __future__ import annotations

import itertools
import threading
from pathlib import Path

import can
import pytest
from recording_helpers import Lab, lab, wait_until  # noqa: F401  (lab is a fixture)

from afcbench import cli, messages
from afcbench.link.can import (
    CanBusConfig,
    CanControllerLink,
    CanInterface,
    CanPlantLink,
)
from afcbench.link.can_tap import CAN_FRAMES_TOPIC
from afcbench.messages import CanFrame, PlantCommand, PlantState
from afcbench.recording import RecordingWriter, open_recording
from afcbench.recording.recorder import Recorder, RecorderOptions, RecordingSummary
from tests.netns import multicast_host, skip_unless_netns

DBC_IDS = {0x110, 0x111, 0x120, 0x121, 0x122}


def run_cli(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = cli.main(list(argv))
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def state(seq: int) -> PlantState:
    return PlantState(t=seq * 0.001, position=0.5, velocity=-0.25, friction_level=2.0, friction_force=-2.0,
                      stuck=False, seq=seq)


FRAMES = [
    CanFrame(timestamp=1_700_000_000.0 + 0.001 * i, id=frame_id, data=data, dlc=len(data) // 2)
    for i, (frame_id, data) in enumerate([(0x110, "0102030405060708"), (0x111, "ff00ff00ff00ff00"),
                                          (0x120, "00"), (0x121, ""), (0x122, "deadbeef")])
] + [
    CanFrame(timestamp=1_700_000_000.005, id=0x1ABCDEF, data="ff", dlc=1, extended=True),
    CanFrame(timestamp=1_700_000_000.006, id=0x110, data="", dlc=8, remote=True),
]


def write_recording(path: Path, frames: list[CanFrame]) -> None:
    with RecordingWriter(path) as writer:
        for k, frame in enumerate(frames):
            log_time = round(frame.timestamp * 1e9) + 1000
            writer.add(frame, log_time_ns=log_time, publish_time_ns=round(frame.timestamp * 1e9),
                       topic=CAN_FRAMES_TOPIC)
            writer.add(state(k), log_time_ns=log_time)


@pytest.mark.parametrize("suffix", [".asc", ".blf"])
def test_export_can_log_writes_the_recorded_frames_for_python_can(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], suffix: str
) -> None:
    recording = tmp_path / "can.mcap"
    write_recording(recording, FRAMES)
    opened = open_recording(recording)
    assert opened.schemas[CAN_FRAMES_TOPIC] == messages.json_schema(CanFrame)
    log = tmp_path / f"can{suffix}"
    code, out, err = run_cli(capsys, "export", str(recording), "--can-log", str(log))  # no --csv needed
    assert (code, err) == (0, ""), err
    assert out == f"{log}\t{len(FRAMES)} frames\n"
    back = list(can.LogReader(log))
    assert [(m.arbitration_id, bytes(m.data).hex(), m.is_extended_id, m.is_remote_frame) for m in back] == [
        (f.id, f.data, f.extended, f.remote) for f in FRAMES]
    assert [m.dlc for m in back if not m.is_remote_frame] == [f.dlc for f in FRAMES if not f.remote]
    gaps = [b.timestamp - a.timestamp for a, b in itertools.pairwise(back)]  # .asc: relative times
    assert gaps == pytest.approx([b.timestamp - a.timestamp for a, b in itertools.pairwise(FRAMES)], abs=2e-5)
    if suffix == ".blf":
        assert back[0].timestamp == pytest.approx(FRAMES[0].timestamp, abs=1e-3)


def test_export_can_log_and_csv_together(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    recording = tmp_path / "can.mcap"
    write_recording(recording, FRAMES[:3])
    code, out, err = run_cli(capsys, "export", str(recording), "--can-log", str(tmp_path / "c.asc"),
                             "--csv", str(tmp_path / "csv"))
    assert code == 0, err
    assert f"{tmp_path / 'c.asc'}\t3 frames" in out
    assert (tmp_path / "csv" / "can_frames.csv").read_text().splitlines()[0] == (
        "log_time_ns,publish_time_ns,timestamp,id,data,dlc,extended,remote,error,fd")


def test_export_of_a_file_without_frames_is_one_clear_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    recording = tmp_path / "zenoh.mcap"
    with RecordingWriter(recording) as writer:
        writer.add(state(1), log_time_ns=1_000)
    log = tmp_path / "none.blf"
    code, out, err = run_cli(capsys, "export", str(recording), "--can-log", str(log))
    assert code != 0 and out == ""
    assert err == f"afcbench export: error: {recording} has no /can/frames (not recorded with --transport can)\n"
    assert not log.exists()
    code, _out, err = run_cli(capsys, "export", str(recording))
    assert code != 0 and err == "afcbench export: error: say what to export: --csv DIR and/or --can-log F.asc|F.blf\n"


def test_the_recorder_writes_the_frames_and_the_commands_of_the_bus_but_not_its_states(
    lab: Lab, tmp_path: Path  # noqa: F811
) -> None:
    """Over a virtual bus in this process (the CLI refuses ``virtual``; the Recorder takes it)."""
    config = CanBusConfig.of(CanInterface.VIRTUAL, "test-can-recording")
    out = tmp_path / "rec.mcap"
    recorder = Recorder(lab.session(), RecorderOptions(out=out, bench="canrec", can_bus=config))
    stop = threading.Event()
    ready = threading.Event()
    result: list[RecordingSummary] = []
    thread = threading.Thread(target=lambda: result.append(recorder.run(stop, ready=lambda _p: ready.set())))
    thread.start()
    try:
        assert ready.wait(10)
        with CanPlantLink(config) as plant, CanControllerLink(config) as controller:
            for seq in range(1, 6):
                plant.publish_state(state(seq))
                controller.publish_command(PlantCommand(t=seq * 0.001, u=0.25 * seq, seq=seq))
            received = recorder._received
            wait_until(lambda: received[CAN_FRAMES_TOPIC] >= 25 and received["/plant/command"] >= 5,
                       timeout=5, what="the frames and commands")
    finally:
        stop.set()
        thread.join(15)
    summary = result[0]
    recording = open_recording(out)
    assert "/plant/state" not in recording.topics(), "states come from the emulator's Zenoh mirror, once"
    frames = [messages.decode(CanFrame, p) for p in recording.payloads(CAN_FRAMES_TOPIC)]
    assert {f.id for f in frames} == DBC_IDS and len(frames) == 25
    commands = recording.messages("/plant/command")
    assert [(c["seq"], c["u"]) for c in commands] == [(seq, 0.25 * seq) for seq in range(1, 6)]
    assert summary.dropped == {} and summary.rejected == {}
    assert recording.metadata["recorder"]["can_frames"] == "25"


def test_up_over_udp_multicast_records_the_frames_and_they_export(tmp_path: Path) -> None:
    skip_unless_netns()
    from tests.bench_helpers import free_port

    out = tmp_path / "bench.mcap"
    with multicast_host(tmp_path) as host:
        up = host.hosts.afcbench(host.host, "up", "up", "servo-bench", "--headless", "--bench", "canrec",
                                 "--listen", f"tcp/127.0.0.1:{free_port()}", "--duration", "4",
                                 "--transport", "can", "--can-interface", "udp_multicast", "--record", str(out))
        assert up.wait(60) == 0, up.output()
    recording = open_recording(out)
    topics = set(recording.topics())
    assert {CAN_FRAMES_TOPIC, "/plant/command", "/plant/state", "/controller/telemetry"} <= topics, topics
    frames = [messages.decode(CanFrame, p) for p in recording.payloads(CAN_FRAMES_TOPIC)]
    assert DBC_IDS <= {f.id for f in frames}
    commands = recording.messages("/plant/command")
    # every command the bus carried (its last frame 0x122 seen), decoded once; how many
    # depends on how late a loaded host starts the emulator, so no count is asserted
    stats = recording.metadata["recorder"]
    assert len(commands) == sum(f.id == 0x122 for f in frames) >= 1, stats
    assert stats["can_rejected"] == "{}" and stats["dropped"] == "{}", stats
    assert [c["seq"] for c in commands] == sorted(c["seq"] for c in commands)
    states = recording.messages("/plant/state")
    assert len({s["seq"] for s in states}) == len(states), "each state once (the Zenoh mirror only)"
    log = tmp_path / "bench.blf"
    assert cli.main(["export", str(out), "--can-log", str(log)]) == 0
    assert sum(1 for _ in can.LogReader(log)) == len(frames)
