"""MCAP recordings: written by RecordingWriter, read back by our reader and by mcap's own."""

from __future__ import annotations

import json
import shutil
from collections import Counter
from pathlib import Path

import msgspec
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.records import Chunk
from mcap.stream_reader import StreamReader

from afcbench.errors import RecordingError
from afcbench.messages import (
    MESSAGE_OF_KEY,
    BenchStats,
    FrictionPut,
    ParamsPut,
    PlantCommand,
    PlantState,
    ReferencePut,
    Telemetry,
    decode,
)
from afcbench.recording import RecordingWriter, TruncatedRecordingWarning, open_recording

RUNS = ("P=2", "P=5")
SAMPLES = 1500
TS_NS = 100_000
CAN_SCHEMA = {
    "type": "object",
    "properties": {"arbitration_id": {"type": "integer"}, "data": {"type": "string"}},
    "required": ["arbitration_id", "data"],
}
SCENARIO = {"name": "servo, friction steps", "toml": 'name = "servo, friction steps"\n'}


def state(i: int, run_index: int) -> PlantState:
    return PlantState(
        t=i * 1e-4,
        position=0.001 * i + run_index,
        velocity=0.01,
        friction_level=4.0 if i < SAMPLES // 2 else 6.0,
        friction_force=-4.0,
        stuck=i % 3 == 0,
        seq=i,
    )


def telemetry(i: int, run_index: int) -> Telemetry:
    return Telemetry(
        t=i * 1e-4,
        reference=1.0,
        reference_filtered=0.5,
        error=1.0 - 0.001 * i,
        u_nominal=0.2,
        compensation=-0.1 * run_index,
        u=0.1,
        kc_hat=0.002 * i,
        sigma=(i % 3) - 1,
        scheme="adaptive",
        seq=i,
    )


def log_time(i: int, run_index: int, slot: int) -> int:
    """Strictly increasing over the whole file, so chunk time ranges never overlap."""
    return 1_000_000 + i * TS_NS + run_index * 10 + slot


def write_sample(writer: RecordingWriter, i: int) -> None:
    """One sample of every run: state, command, telemetry (interleaved as a bench would)."""
    for run_index, run in enumerate(RUNS):
        writer.add(state(i, run_index), log_time_ns=log_time(i, run_index, 0), run=run)
        writer.add(
            PlantCommand(t=i * 1e-4, u=0.1, seq=i),
            log_time_ns=log_time(i, run_index, 1),
            publish_time_ns=log_time(i, run_index, 1) - 50,
            run=run,
        )
        writer.add(telemetry(i, run_index), log_time_ns=log_time(i, run_index, 2), run=run)


def write_puts(writer: RecordingWriter) -> None:
    """The rarer messages, in each run, plus raw CAN frames in the first."""
    for run_index, run in enumerate(RUNS):
        base = log_time(SAMPLES, run_index, 0)
        writer.add(FrictionPut(friction_level=6.0), log_time_ns=base, run=run)
        writer.add(ParamsPut(P=5.0, lambda_=15.0), log_time_ns=base + 1, run=run)
        writer.add(ReferencePut(points=[(0.0, 0.0), (1.0, 1.0)]), log_time_ns=base + 2, run=run)
        writer.add(
            BenchStats(
                role="controller",
                rate_hz=10_000.0,
                latency_p50_us=12.0,
                latency_p99_us=40.0,
                deadline_misses=0,
                samples=SAMPLES,
                rejected=0,
            ),
            log_time_ns=base + 3,
            run=run,
        )
    for k in range(5):
        payload = json.dumps({"arbitration_id": 0x101, "data": f"0{k}"}).encode()
        writer.add_raw(
            "/can/frames", "afcbench.CanFrame", CAN_SCHEMA, payload,
            log_time_ns=log_time(SAMPLES, 0, 0) + 100 + k, run=RUNS[0],
        )


@pytest.fixture
def recording_path(tmp_path: Path) -> Path:
    path = tmp_path / "runs.mcap"
    with RecordingWriter(path, metadata={"scenario": SCENARIO}, chunk_size=16 * 1024) as writer:
        for i in range(SAMPLES):
            write_sample(writer, i)
        write_puts(writer)
    return path


# -- complete files ------------------------------------------------------------


def test_reader_returns_every_sample_of_every_run(recording_path: Path) -> None:
    recording = open_recording(recording_path)
    assert not recording.truncated
    assert recording.runs == list(RUNS)
    assert recording.metadata["scenario"] == SCENARIO
    assert set(recording.metadata["versions"]) >= {"afcbench", "mcap", "python"}
    assert recording.topics("P=2") == [
        "/plant/state", "/plant/command", "/controller/telemetry", "/plant/friction",
        "/controller/params", "/reference", "/bench/stats", "/can/frames",
    ]
    assert "/can/frames" not in recording.topics("P=5")
    for run_index, run in enumerate(RUNS):
        states = recording.arrays("/plant/state", run=run)
        np.testing.assert_array_equal(states["seq"], np.arange(SAMPLES))
        np.testing.assert_allclose(states["position"], 0.001 * np.arange(SAMPLES) + run_index)
        assert states["stuck"].dtype == np.bool_
        assert states["stuck"].tolist() == [i % 3 == 0 for i in range(SAMPLES)]
        np.testing.assert_array_equal(
            states["log_time_ns"], [log_time(i, run_index, 0) for i in range(SAMPLES)]
        )
        commands = recording.arrays("/plant/command", run=run)
        np.testing.assert_array_equal(commands["log_time_ns"] - commands["publish_time_ns"], 50)
        tele = recording.arrays("/controller/telemetry", run=run)
        assert "scheme" not in tele  # strings are not arrays
        np.testing.assert_array_equal(tele["sigma"], np.arange(SAMPLES) % 3 - 1)
        assert recording.messages("/controller/telemetry", run=run)[7]["scheme"] == "adaptive"


def test_messages_decode_back_to_the_structs_written(recording_path: Path) -> None:
    recording = open_recording(recording_path)
    for cls in MESSAGE_OF_KEY.values():
        rows = recording.messages(cls._key.topic, run="P=5")
        decoded = [decode(cls, msgspec.json.encode(row)) for row in rows]
        assert decoded, cls.__name__
    rows = recording.messages("/plant/state", run="P=5")
    first = [decode(PlantState, msgspec.json.encode(row)) for row in rows[:3]]
    assert first == [state(i, 1) for i in range(3)]
    params = recording.arrays("/controller/params", run="P=2")
    assert params["P"].tolist() == [5.0] and params["lambda"].tolist() == [15.0]
    assert "kp" not in params  # null in every message: no type to give it
    frames = recording.messages("/can/frames", run="P=2")
    assert [f["data"] for f in frames] == ["00", "01", "02", "03", "04"]


def test_mcap_reader_sees_a_standard_file(recording_path: Path) -> None:
    with open(recording_path, "rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        assert summary is not None
        per_channel: Counter[tuple[str, str]] = Counter()
        sequences: dict[int, list[int]] = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            assert channel.message_encoding == "json"
            assert schema is not None and schema.encoding == "jsonschema"
            per_channel[(channel.topic, channel.metadata["run"])] += 1
            sequences.setdefault(channel.id, []).append(message.sequence)
            json.loads(message.data)
        metadata = {record.name: record.metadata for record in reader.iter_metadata()}
    for run in RUNS:
        for topic in ("/plant/state", "/plant/command", "/controller/telemetry"):
            assert per_channel[(topic, run)] == SAMPLES
        for topic in ("/plant/friction", "/controller/params", "/reference", "/bench/stats"):
            assert per_channel[(topic, run)] == 1
    assert per_channel[("/can/frames", "P=2")] == 5
    assert all(seq == list(range(len(seq))) for seq in sequences.values())
    assert metadata["scenario"] == SCENARIO
    assert summary.statistics is not None
    assert summary.statistics.message_count == sum(per_channel.values())
    assert len(summary.chunk_indexes) > 3
    assert {index.compression for index in summary.chunk_indexes} == {"zstd"}
    with open(recording_path, "rb") as stream:
        records = StreamReader(stream, emit_chunks=True).records
        chunks = [record for record in records if isinstance(record, Chunk)]
    assert chunks and {chunk.compression for chunk in chunks} == {"zstd"}


def test_every_channel_carries_the_json_schema_of_its_message(recording_path: Path) -> None:
    with open(recording_path, "rb") as stream:
        summary = make_reader(stream).get_summary()
    assert summary is not None
    schemas = {schema.name: schema for schema in summary.schemas.values()}
    for cls in MESSAGE_OF_KEY.values():
        schema = json.loads(schemas[f"afcbench.{cls.__name__}"].data)
        assert schema["$schema"] == "https://json-schema.org/draft/2020-12/schema"
        assert schema["type"] == "object"
        fields = {field.encode_name for field in msgspec.structs.fields(cls)}
        assert set(schema["properties"]) == fields
        assert set(schema.get("required", [])) <= fields
    recording = open_recording(recording_path)
    assert set(recording.schemas["/plant/state"]["properties"]) == set(PlantState.__struct_fields__)
    assert recording.schemas["/can/frames"] == CAN_SCHEMA


def test_counts_per_topic(tmp_path: Path) -> None:
    with RecordingWriter(tmp_path / "c.mcap") as writer:
        for i in range(10):
            write_sample(writer, i)
        counts = writer.counts
    assert counts == {"/plant/state": 20, "/plant/command": 20, "/controller/telemetry": 20}
    assert writer.closed


def test_file_without_runs_has_one_unnamed_run(tmp_path: Path) -> None:
    path = tmp_path / "single.mcap"
    with RecordingWriter(path) as writer:
        for i in range(5):
            writer.add(state(i, 0), log_time_ns=i)
        writer.add(FrictionPut(friction_level=2.0), log_time_ns=9, topic="/brake/lever")
    recording = open_recording(path)
    assert recording.runs == [""]
    assert recording.topics() == ["/plant/state", "/brake/lever"]
    assert recording.arrays("/plant/state")["seq"].tolist() == [0, 1, 2, 3, 4]
    assert recording.messages("/brake/lever") == [{"friction_level": 2.0}]


def test_context_manager_finishes_the_file_on_error(tmp_path: Path) -> None:
    path = tmp_path / "error.mcap"
    with pytest.raises(ZeroDivisionError), RecordingWriter(path) as writer:
        writer.add(state(0, 0), log_time_ns=1)
        raise ZeroDivisionError
    recording = open_recording(path)
    assert not recording.truncated and len(recording.messages("/plant/state")) == 1


# -- files cut off mid-write ---------------------------------------------------------


def test_file_cut_in_the_middle_reads_up_to_the_last_complete_chunk(
    recording_path: Path, tmp_path: Path
) -> None:
    data = recording_path.read_bytes()
    cut = len(data) // 2
    broken = tmp_path / "cut.mcap"
    broken.write_bytes(data[:cut])
    with open(recording_path, "rb") as stream:
        summary = make_reader(stream).get_summary()
    assert summary is not None
    complete = [c for c in summary.chunk_indexes if c.chunk_start_offset + c.chunk_length <= cut]
    last_time = max(c.message_end_time for c in complete)

    with pytest.warns(TruncatedRecordingWarning, match="truncated"):
        recording = open_recording(broken)
    assert recording.truncated
    assert recording.metadata["scenario"] == SCENARIO
    full = open_recording(recording_path)
    for run in RUNS:
        for topic in ("/plant/state", "/plant/command", "/controller/telemetry"):
            times = full.arrays(topic, run=run)["log_time_ns"]
            expected = int((times <= last_time).sum())
            got = recording.arrays(topic, run=run)
            assert 0 < expected < SAMPLES
            np.testing.assert_array_equal(got["seq"], np.arange(expected))  # only the tail is lost
        kept = full.messages("/plant/state", run=run)[:expected]
        assert recording.messages("/plant/state", run=run) == kept


def test_cut_anywhere_never_fails(recording_path: Path, tmp_path: Path) -> None:
    data = recording_path.read_bytes()
    broken = tmp_path / "cut.mcap"
    previous = -1
    for cut in (8, 20, 100, 5000, len(data) // 3, len(data) - 200, len(data) - 1):
        broken.write_bytes(data[:cut])
        with pytest.warns(TruncatedRecordingWarning):
            recording = open_recording(broken)
        count = sum(
            len(recording.messages(topic, run=run))
            for run in recording.runs
            for topic in recording.topics(run)
        )
        assert count >= previous
        previous = count
    assert previous > 0


def test_writer_never_closed_reads_what_was_flushed(tmp_path: Path) -> None:
    path = tmp_path / "live.mcap"
    copy = tmp_path / "copy.mcap"
    writer = RecordingWriter(path, metadata={"scenario": SCENARIO}, chunk_size=16 * 1024)
    try:
        for i in range(400):
            write_sample(writer, i)
        writer.flush_chunk()
        shutil.copyfile(path, copy)
        with pytest.warns(TruncatedRecordingWarning):
            recording = open_recording(copy)
        assert recording.truncated and recording.runs == list(RUNS)
        for run in RUNS:
            assert recording.arrays("/plant/state", run=run)["seq"].tolist() == list(range(400))

        for i in range(400, 900):  # more chunks close on their own; the copy may end mid-record
            write_sample(writer, i)
        shutil.copyfile(path, copy)
        with pytest.warns(TruncatedRecordingWarning):
            recording = open_recording(copy)
        for run in RUNS:
            seq = recording.arrays("/controller/telemetry", run=run)["seq"]
            assert 400 <= len(seq) < 900 and seq.tolist() == list(range(len(seq)))
    finally:
        writer.close()
    recording = open_recording(path)
    assert not recording.truncated
    assert len(recording.messages("/plant/state", run="P=5")) == 900


# -- misuse ------------------------------------------------------------------------


def test_writer_rejects_bad_input_and_keeps_the_file_valid(tmp_path: Path) -> None:
    path = tmp_path / "bad.mcap"
    with RecordingWriter(path) as writer:
        writer.add(state(0, 0), log_time_ns=1)
        with pytest.raises(RecordingError, match="log_time_ns"):
            writer.add(state(1, 0), log_time_ns=-5)
        with pytest.raises(RecordingError, match="log_time_ns"):
            writer.add(state(1, 0), log_time_ns=1 << 64)
        with pytest.raises(RecordingError, match="publish_time_ns"):
            writer.add(state(1, 0), log_time_ns=5, publish_time_ns=1.5)  # type: ignore[arg-type]
        with pytest.raises(RecordingError, match="add_raw"):
            writer.add(msgspec.Struct(), log_time_ns=5)
        with pytest.raises(RecordingError, match="metadata"):
            writer.add_metadata("scenario", {"P": 2.0})  # type: ignore[dict-item]
        with pytest.raises(RecordingError, match="cannot encode PlantCommand"):
            writer.add(PlantCommand(t=np.float64(0.1), u=0.0, seq=0), log_time_ns=6)
        writer.add(state(2, 0), log_time_ns=np.int64(7))  # numpy integers are fine as times
    with pytest.raises(RecordingError, match="closed"):
        writer.add(state(3, 0), log_time_ns=9)
    with pytest.raises(RecordingError, match="closed"):
        writer.flush_chunk()
    recording = open_recording(path)
    assert recording.arrays("/plant/state")["seq"].tolist() == [0, 2]


def test_reader_errors_name_the_problem(recording_path: Path, tmp_path: Path) -> None:
    with pytest.raises(RecordingError, match="cannot read"):
        open_recording(tmp_path / "missing.mcap")
    not_mcap = tmp_path / "notes.mcap"
    not_mcap.write_text("hello, this is not an MCAP file")
    with pytest.raises(RecordingError, match="not an MCAP file"):
        open_recording(not_mcap)
    recording = open_recording(recording_path)
    with pytest.raises(RecordingError, match="say which one"):
        recording.messages("/plant/state")
    with pytest.raises(RecordingError, match="no run 'P=9'"):
        recording.arrays("/plant/state", run="P=9")
    with pytest.raises(RecordingError, match="no topic /plant/stat "):
        recording.messages("/plant/stat", run="P=2")
    with pytest.raises(RecordingError, match="cannot create"):
        RecordingWriter(tmp_path / "no-such-dir" / "x.mcap")
