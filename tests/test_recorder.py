"""``afcbench record`` against live benches over real Zenoh: a bounded synthetic 1 kHz
publisher (tests/recording_publisher.py) and the real ``afcbench up --headless``. Every
file is read back with mcap's own indexed reader (and our reader for cut-off files)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader

from afcbench import cli
from afcbench.keys import Key
from afcbench.messages import MESSAGE_OF_KEY, json_schema
from afcbench.recording import TruncatedRecordingWarning, open_recording
from recording_helpers import (  # noqa: F401  (lab is a fixture)
    ROOT,
    SEQ_TOPICS,
    Lab,
    free_port,
    lab,
    mcap_contents,
    recorder_stats,
    wait_until,
)

ALL_TOPICS = {key.topic for key in Key}


def stop_recorder(recorder: Any, *, sig: int = signal.SIGTERM) -> str:
    recorder.send(sig)
    assert recorder.wait(20.0) == 0, recorder.stderr()
    return recorder.stderr()


def seqs(contents: dict[str, Any], topic: str) -> list[int]:
    return [m["data"]["seq"] for m in contents["topics"][topic]]


def test_30_s_at_1_khz_records_every_message_with_zero_gaps(lab: Lab, tmp_path: Path) -> None:
    out = tmp_path / "live.mcap"
    recorder = lab.recorder("b30", out, "servo-bench")
    publisher = lab.publisher("b30", 30_000, "--supervisory")
    assert publisher.wait(60.0) == 0, publisher.stderr()
    assert publisher.result()["published"] == 30_000
    time.sleep(0.5)
    summary_line = stop_recorder(recorder).strip().splitlines()[-1]
    assert "gaps 0, dropped 0, rejected 0" in summary_line, summary_line

    contents = mcap_contents(out)
    summary = contents["summary"]
    assert summary is not None  # finished and indexed
    assert set(contents["topics"]) == ALL_TOPICS
    for topic in SEQ_TOPICS:
        assert seqs(contents, topic) == list(range(30_000)), topic
    stats = [m["data"] for m in contents["topics"]["/bench/stats"]]
    assert {s["role"] for s in stats} == {"emulator", "controller"} and len(stats) == 60
    assert [m["data"] for m in contents["topics"]["/plant/friction"]] == [{"friction_level": 6.0}]
    assert contents["topics"]["/controller/params"][0]["data"]["P"] == 5.0
    assert contents["topics"]["/reference"][0]["data"]["points"] == [[0.0, 0.0], [1.0, 0.5]]
    for key, cls in MESSAGE_OF_KEY.items():
        name, encoding, schema = contents["schemas"][key.topic]
        assert (name, encoding, schema) == (f"afcbench.{cls.__name__}", "jsonschema", json_schema(cls))
    for topic, items in contents["topics"].items():
        log_times = [m["log_time"] for m in items]
        assert log_times == sorted(log_times), topic
        assert all(abs(m["log_time"] - m["publish_time"]) < 500_000_000 for m in items), topic
    state = contents["topics"]["/plant/state"]
    span = (state[-1]["log_time"] - state[0]["log_time"]) / 1e9
    assert 29.0 < span < 60.0  # 30 s of samples; a loaded host publishes late, never early
    assert abs(state[0]["log_time"] - time.time_ns()) < 120e9  # wall clock, ns

    meta = contents["metadata"]
    assert {"versions", "afcbench", "scenario", "parameters", "recorder"} <= set(meta)
    assert meta["scenario"]["name"] == "servo-bench" and json.loads(meta["parameters"]["json"])["P"] == 50.0
    assert meta["afcbench"]["bench"] == "b30" and meta["afcbench"]["host"] and meta["afcbench"]["zenoh"]
    record = recorder_stats(meta)
    assert record["gaps"] == {topic: 0 for topic in SEQ_TOPICS}
    assert record["dropped"] == {} and record["rejected"] == {}
    assert record["messages"] == {topic: len(items) for topic, items in contents["topics"].items()}
    assert record["seq"]["/plant/state"]["first"] == 0 and record["seq"]["/plant/state"]["last"] == 29_999
    chunks = summary.chunk_indexes
    assert len(chunks) >= 30  # closed at least once a second
    assert max(c.message_end_time - c.message_start_time for c in chunks) <= 1_000_000_000
    assert {c.compression for c in chunks} == {"zstd"}


def test_sigterm_finishes_the_file_and_counts_what_it_rejected(lab: Lab, tmp_path: Path) -> None:
    out = tmp_path / "term.mcap"
    recorder = lab.recorder("bterm", out)
    publisher = lab.publisher("bterm", 1500, "--invalid", "--supervisory")
    assert publisher.wait(30.0) == 0, publisher.stderr()
    time.sleep(0.3)
    stop_recorder(recorder)
    with open(out, "rb") as stream:
        assert make_reader(stream).get_summary() is not None
    contents = mcap_contents(out)
    record = recorder_stats(contents["metadata"])
    assert record["rejected"] == {
        "/plant/state": {"json": 1, "fields": 1},
        "/controller/telemetry": {"fields": 1},
        "/plant/friction": {"range": 1},
        "/plant/command": {"range": 1},
    }
    assert record["end"] == "stopped"
    # nothing invalid became a message: only the publisher's valid ones are there
    assert [m["data"] for m in contents["topics"]["/plant/friction"]] == [{"friction_level": 6.0}]
    for topic in SEQ_TOPICS:
        assert seqs(contents, topic) == list(range(1500)), topic
    assert record["received"]["/plant/state"] == 1500


def test_kill_9_loses_at_most_about_a_second_and_recover_makes_the_file_whole(
    lab: Lab, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "killed.mcap"
    recorder = lab.recorder("bkill", out)
    publisher = lab.publisher("bkill", 5000)
    wait_until(lambda: out.stat().st_size > 20_000, timeout=15.0, what="data in the file")
    time.sleep(1.3)
    killed_at = time.time_ns()
    recorder.send(signal.SIGKILL)
    recorder.process.wait(5.0)
    publisher.stop()
    with open(out, "rb") as stream:
        with pytest.raises(Exception):
            make_reader(stream).get_summary()  # no footer, no summary
    with pytest.warns(TruncatedRecordingWarning):
        broken = open_recording(out)
    assert broken.truncated

    fixed = tmp_path / "fixed.mcap"
    assert cli.main(["recover", str(out), "--out", str(fixed)]) == 0
    assert "was cut off" in capsys.readouterr().err
    contents = mcap_contents(fixed)
    assert contents["summary"] is not None
    for topic in SEQ_TOPICS:
        got = seqs(contents, topic)
        assert got[0] == 0 and got == sorted(set(got)), topic
    last = max(m["log_time"] for items in contents["topics"].values() for m in items)
    lost_s = (killed_at - last) / 1e9
    assert 0.0 <= lost_s < 1.5, f"lost {lost_s:.2f} s"
    rebuilt = contents["metadata"]["recorder"]
    assert rebuilt["rebuilt"] == "true" and set(json.loads(rebuilt["gaps"])) == set(SEQ_TOPICS)
    assert contents["metadata"]["recovered"]["was_truncated"] == "true"
    assert "afcbench" in contents["metadata"]  # the start metadata survived


def test_split_by_time_rotates_files_and_loses_nothing_at_the_boundaries(lab: Lab, tmp_path: Path) -> None:
    out = tmp_path / "long.mcap"
    recorder = lab.recorder("bsplit", out, "--split-time", "0.7")
    publisher = lab.publisher("bsplit", 2500)
    assert publisher.wait(30.0) == 0, publisher.stderr()
    time.sleep(0.3)
    stop_recorder(recorder)
    parts = sorted(tmp_path.glob("long-*.mcap"))
    assert not out.exists() and len(parts) >= 4
    assert [p.name for p in parts] == [f"long-{i:03d}.mcap" for i in range(len(parts))]
    joined: dict[str, list[int]] = {topic: [] for topic in SEQ_TOPICS}
    for index, part in enumerate(parts):
        contents = mcap_contents(part)
        assert contents["summary"] is not None
        assert contents["metadata"]["split"]["index"] == str(index)
        record = recorder_stats(contents["metadata"])
        assert record["file_index"] == str(index)
        assert record["end"] == ("stopped" if index == len(parts) - 1 else "split")
        if index:
            assert all(gaps == 0 for gaps in record["gaps"].values()), (part, record["gaps"])
        for topic in SEQ_TOPICS:
            joined[topic] += seqs(contents, topic) if topic in contents["topics"] else []
    for topic, values in joined.items():
        assert values == list(range(2500)), topic


def test_trigger_writes_only_the_windows_around_events(lab: Lab, tmp_path: Path) -> None:
    out = tmp_path / "trig.mcap"
    recorder = lab.recorder("btrig", out, "--trigger", "error > 0.05", "--pre", "0.2", "--post", "0.3")
    publisher = lab.publisher("btrig", 2600, "--events", "600:0.2,700:0.3,1900:0.1")
    assert publisher.wait(30.0) == 0, publisher.stderr()
    time.sleep(0.4)
    stop_recorder(recorder)
    contents = mcap_contents(out)
    telemetry = contents["topics"]["/controller/telemetry"]
    events = [m["log_time"] for m in telemetry if m["data"]["error"] > 0.05]
    assert [m["data"]["seq"] for m in telemetry if m["data"]["error"] > 0.05] == [600, 700, 1900]
    pre, post = 200_000_000, 300_000_000
    expected_windows = [[events[0] - pre, events[1] + post], [events[2] - pre, events[2] + post]]
    trigger = contents["metadata"]["trigger"]
    assert json.loads(trigger["windows"]) == expected_windows
    assert trigger["events"] == "3" and trigger["expression"] == "error > 0.05"
    for topic, items in contents["topics"].items():
        for m in items:
            assert any(start <= m["log_time"] <= end for start, end in expected_windows), (topic, m)
    for topic in SEQ_TOPICS:
        items = contents["topics"][topic]
        for start, end in expected_windows:  # each window: one unbroken stretch, edge to edge
            inside = [m for m in items if start <= m["log_time"] <= end]
            values = [m["data"]["seq"] for m in inside]
            assert values == list(range(values[0], values[-1] + 1)), topic
            assert inside[0]["log_time"] - start < 100_000_000, topic  # a message every ms
            assert end - inside[-1]["log_time"] < 100_000_000, topic
    record = recorder_stats(contents["metadata"])
    assert record["received"]["/plant/state"] == 2600, record  # everything was received, little written
    assert record["messages"]["/plant/state"] < 1600


def test_duration_ends_a_recording_by_itself(lab: Lab, tmp_path: Path) -> None:
    out = tmp_path / "short.mcap"
    recorder = lab.recorder("bdur", out, "--duration", "1.0")
    assert recorder.wait(15.0) == 0, recorder.stderr()
    contents = mcap_contents(out)
    assert contents["summary"] is not None and contents["topics"] == {}
    assert recorder_stats(contents["metadata"])["end"] == "duration"


def test_record_errors_are_one_line(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    port = free_port()  # nothing listens there
    code = cli.main(["record", "--out", str(tmp_path / "x.mcap"), "--connect", f"tcp/127.0.0.1:{port}"])
    err = capsys.readouterr().err
    assert code != 0 and err.count("\n") == 1 and err.startswith("afcbench record: error:")
    assert f"127.0.0.1:{port}" in err
    code = cli.main(["record", "--out", str(tmp_path / "y.mcap"), "--pre", "1"])
    err = capsys.readouterr().err
    assert code == 2 and err == "afcbench record: error: --pre and --post need --trigger\n"
    for argv, message in ((["--split-size", "12X"], "byte count"), (["--duration", "-1"], "finite number > 0")):
        with pytest.raises(SystemExit):  # argparse: usage, then the error naming the option
            cli.main(["record", "--out", str(tmp_path / "y.mcap"), *argv])
        err = capsys.readouterr().err
        assert message in err.splitlines()[-1] and argv[0] in err.splitlines()[-1], err
    assert not (tmp_path / "x.mcap").exists() and not (tmp_path / "y.mcap").exists()


# -- the real bench --------------------------------------------------------------------------


def _up_available() -> bool:
    from afcbench.cli import build_parser

    return "up" in build_parser().format_help()


@pytest.mark.skipif(not _up_available(), reason="afcbench up is not in this version")
def test_records_the_real_bench_of_afcbench_up(tmp_path: Path, lab: Lab) -> None:
    out = tmp_path / "bench.mcap"
    port = free_port()
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    argv = [sys.executable, "-m", "afcbench.cli", "up", "--headless", "--bench", "realrec",
            "--listen", f"tcp/127.0.0.1:{port}", "--duration", "6", "--record", str(out)]
    process = subprocess.Popen(argv, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                               start_new_session=True)
    try:
        output, _ = process.communicate(timeout=60)
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait(5)
    text = output.decode(errors="replace")
    assert process.returncode == 0, text
    contents = mcap_contents(out)
    assert contents["summary"] is not None, text
    assert {"/plant/state", "/plant/command", "/controller/telemetry", "/bench/stats"} <= set(contents["topics"])
    record = recorder_stats(contents["metadata"])
    assert record["dropped"] == {} and record["rejected"] == {}
    for topic in SEQ_TOPICS:  # what the recorder says is missing is what the file misses
        values = seqs(contents, topic)
        assert values == sorted(set(values)) and len(values) > 200, topic
        holes = sum(b - a - 1 for a, b in zip(values, values[1:]))
        assert record["gaps"][topic] == holes, (topic, record["seq"][topic])
    # State gaps: zero on a quiet host; a loaded one loses some before the recorder, in the
    # bench's router or publishers (zenoh drops after 1 ms; docs/recording.md) — measured
    # here 0 to 20 % under a load average of 7 from other work — hence only a bound that a
    # broken pipeline would miss. Command/telemetry gaps also count states a late
    # controller skipped on purpose (latest wins).
    state_holes = record["gaps"]["/plant/state"]
    assert state_holes <= 0.5 * record["seq"]["/plant/state"]["count"], record["seq"]
    roles = {m["data"]["role"] for m in contents["topics"]["/bench/stats"]}
    assert {"emulator", "controller"} <= roles
    t = [m["data"]["t"] for m in contents["topics"]["/plant/state"]]
    assert t == sorted(t)
    print(f"real bench: {record['seq']}")

    # ... and replayed into another bench id, it shows the same telemetry there
    from afcbench.recording.replay import replay

    received: list[bytes] = []
    watcher = lab.session().declare_subscriber(
        "afc/again/controller/telemetry", lambda sample: received.append(sample.payload.to_bytes()))
    recording = open_recording(out)
    telemetry = seqs(contents, "/controller/telemetry")
    summary = replay(lab.session(), recording, bench="again", speed=8.0)
    wait_until(lambda: len(received) >= len(telemetry), timeout=10.0, what="replayed telemetry")
    watcher.undeclare()
    assert summary.messages == sum(len(items) for items in contents["topics"].values())
    assert [json.loads(p)["seq"] for p in received] == telemetry
    assert received == recording.payloads("/controller/telemetry")
