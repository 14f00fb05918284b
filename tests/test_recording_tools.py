"""The tools around recordings: trigger grammar and windows, seq gaps, file rotation,
recover, export, compare, report on live-style and cut-off files, replay over Zenoh, and
an independent (TypeScript) MCAP reader."""

from __future__ import annotations

import csv
import json
import shutil
import subprocess
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader

from afcbench import cli, messages
from afcbench.errors import RecordingError
from afcbench.keys import Key, key_expr
from afcbench.link.zenoh import declare_alive
from afcbench.messages import (
    BenchStats,
    FrictionPut,
    ParamsPut,
    PlantCommand,
    PlantState,
    ReferencePut,
    Telemetry,
)
from afcbench.recording import RecordingWriter, TruncatedRecordingWarning, open_recording
from afcbench.recording.compare import compare_runs, is_worse, metrics_of
from afcbench.recording.export import export_csv
from afcbench.recording.gaps import SeqTracker
from afcbench.recording.recover import recover
from afcbench.recording.replay import ReplayRefused, replay
from afcbench.recording.split import SplitWriter, parse_size, part_path
from afcbench.recording.trigger import TriggerError, parse_trigger
from afcbench.recording.window import TriggeredSink
from recording_helpers import ROOT, lab, mcap_contents, wait_until  # noqa: F401  (lab is a fixture)

T0 = 1_790_000_000_000_000_000  # a wall-clock log time, ns
MS = 1_000_000


def state(k: int, *, kc: float = 4.0) -> PlantState:
    return PlantState(t=k * 1e-3, position=0.01 * k, velocity=0.5, friction_level=kc,
                      friction_force=-kc, stuck=k % 5 == 0, seq=k)


def telemetry(k: int, *, error: float = 0.001, kc_hat: float = 2.0) -> Telemetry:
    return Telemetry(t=k * 1e-3, reference=1.0, reference_filtered=0.9, error=error, u_nominal=0.5,
                     compensation=-0.25, u=0.75, kc_hat=kc_hat, sigma=(k % 3) - 1, scheme="adaptive", seq=k)


def write_live_like(path: Path, samples: int, *, run: str | None = None, close: bool = True,
                    errors: dict[int, float] | None = None) -> RecordingWriter:
    """What the recorder writes for a 1 kHz bench: wall-clock log times, plant time t."""
    errors = errors or {}
    writer = RecordingWriter(path, metadata={"afcbench": {"mode": "record"}}, chunk_size=32 * 1024)
    for k in range(samples):
        log = T0 + k * MS
        writer.add(state(k, kc=4.0 if k < samples // 2 else 6.0), log_time_ns=log, publish_time_ns=log - 300_000, run=run)
        writer.add(PlantCommand(t=k * 1e-3, u=0.75, seq=k), log_time_ns=log + 1000, run=run)
        writer.add(telemetry(k, error=errors.get(k, 0.001), kc_hat=2.0 + 1e-3 * k), log_time_ns=log + 2000, run=run)
        if k == samples // 2:
            writer.add(FrictionPut(friction_level=6.0), log_time_ns=log + 3000, run=run)
            writer.add(ParamsPut(P=5.0, lambda_=12.0), log_time_ns=log + 4000, run=run)
            writer.add(ReferencePut(points=[(0.0, 0.0), (1.0, 0.5)]), log_time_ns=log + 5000, run=run)
            writer.add(BenchStats(role="emulator", rate_hz=1000.0, latency_p50_us=40.0, latency_p99_us=300.0,
                                  deadline_misses=0, samples=k, rejected=0), log_time_ns=log + 6000, run=run)
    if close:
        writer.close()
    return writer


def run_cli(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = cli.main(list(argv))
    captured = capsys.readouterr()
    return code, captured.out, captured.err


# -- trigger expressions ---------------------------------------------------------------


def test_trigger_grammar_evaluates_fields_with_sample_and_hold() -> None:
    trigger = parse_trigger("abs(error) > 0.05 and not plant/state:stuck == 1 or /bench/stats:deadline_misses>=3")
    assert trigger.topics == {"/controller/telemetry", "/plant/state", "/bench/stats"}
    assert not trigger.observe("/controller/telemetry", telemetry(1, error=-0.06))  # stuck not seen yet
    assert trigger.observe("/plant/state", state(1))  # k=1: not stuck; error held at -0.06
    assert not trigger.observe("/plant/state", state(5))  # stuck
    assert not trigger.observe("/plant/command", PlantCommand(t=0.0, u=1.0, seq=1))  # not named
    stats = BenchStats(role="emulator", rate_hz=1e3, latency_p50_us=1.0, latency_p99_us=1.0,
                       deadline_misses=3, samples=1, rejected=0)
    assert trigger.observe("/bench/stats", stats)
    params = parse_trigger("lambda < 10")  # an absent (null) params field never compares true
    assert not params.observe("/controller/params", ParamsPut(P=1.0))
    assert params.observe("/controller/params", ParamsPut(lambda_=5.0))
    assert parse_trigger("0.05 < error").observe("/controller/telemetry", telemetry(0, error=0.06))
    assert parse_trigger("error > -1e-3").observe("/controller/telemetry", telemetry(0, error=0.0))


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("error>>0.05", "column 7"),
        ("", "empty"),
        ("friction_level > 1", "plant/state:friction_level or plant/friction:friction_level"),
        ("speed > 1", "no topic has a numeric field 'speed'"),
        ("scheme == 1", "no topic has a numeric field 'scheme'"),
        ("1 > 2", "needs a field"),
        ("error >", "end of the expression"),
        ("(error > 1", "expected ')'"),
        ("plant/x:t > 1", "unknown topic 'plant/x'"),
        ("error > 1 error", "unexpected 'error'"),
        ("__import__('os') > 1", "unexpected \"'\""),
        ("error ; 1", "unexpected ';'"),
    ],
)
def test_bad_trigger_names_the_problem(text: str, message: str) -> None:
    with pytest.raises(TriggerError, match="trigger") as info:
        parse_trigger(text)
    assert message in str(info.value) and "\n" not in str(info.value)


def test_bad_trigger_is_one_line_on_stderr(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    code, _out, err = run_cli(capsys, "record", "--out", str(tmp_path / "x.mcap"), "--trigger", "error >> 1",
                              "--connect", "tcp/127.0.0.1:9")
    assert code != 0
    assert err.strip().count("\n") == 0 and "column 8" in err and err.startswith("afcbench record: error:")
    assert not (tmp_path / "x.mcap").exists()


class _ListSink:
    def __init__(self) -> None:
        self.items: list[tuple[Any, int]] = []

    def add(self, message: Any, *, log_time_ns: int, publish_time_ns: int | None = None) -> None:
        self.items.append((message, log_time_ns))


def test_triggered_sink_writes_exactly_the_windows_around_events() -> None:
    sink = _ListSink()
    window = TriggeredSink(sink, trigger=parse_trigger("error > 0.05"), pre_s=0.010, post_s=0.020)
    events = {100: 0.1, 115: 0.2, 300: 0.1, 500: 0.3, 530: 0.3}  # 100/115 and 500/530 overlap
    times = {}
    for k in range(700):
        for offset, message in enumerate((state(k), telemetry(k, error=events.get(k, 0.0)))):
            log = k * MS + offset
            times[(type(message).__name__, k)] = log
            window.add(message, log_time_ns=log, publish_time_ns=log)
    event_times = [times[("Telemetry", k)] for k in events]
    expected = {
        key for key, log in times.items()
        if any(e - 10 * MS <= log <= e + 20 * MS for e in event_times)
    }
    written = [(type(m).__name__, m.seq) for m, _ in sink.items]
    assert len(written) == len(set(written))  # nothing twice
    assert set(written) == expected
    assert [log for _, log in sink.items] == sorted(log for _, log in sink.items)
    assert window.windows == [
        [times[("Telemetry", 100)] - 10 * MS, times[("Telemetry", 115)] + 20 * MS],
        [times[("Telemetry", 300)] - 10 * MS, times[("Telemetry", 300)] + 20 * MS],
        [times[("Telemetry", 500)] - 10 * MS, times[("Telemetry", 530)] + 20 * MS],
    ]
    meta = window.metadata()
    assert meta["events"] == "5" and meta["window_count"] == "3" and meta["written"] == str(len(expected))
    assert int(meta["discarded"]) == 2 * 700 - len(expected)


# -- seq gaps, sizes, rotation ---------------------------------------------------------------


def test_seq_tracker_counts_gaps_decimation_and_restarts() -> None:
    tracker = SeqTracker()
    for seq in [0, 1, 2, 5, 6, 9, 3, 4]:  # 3,4 missing; 7,8 missing; back to 3 = restart
        tracker.observe("/plant/state", seq)
    for seq in range(0, 100, 10):  # decimated telemetry: step 10, no gap...
        tracker.observe("/controller/telemetry", seq)
    tracker.observe("/controller/telemetry", 130)  # ... until 100, 110 and 120 are missing
    stats = tracker.stats()
    assert (stats["/plant/state"].gaps, stats["/plant/state"].gap_events, stats["/plant/state"].restarts) == (4, 2, 1)
    assert (stats["/controller/telemetry"].step, stats["/controller/telemetry"].gaps) == (10, 3)
    later = SeqTracker()
    later.continue_from(tracker)
    later.observe("/plant/state", 6)  # 5 was lost between the two files
    assert later.stats()["/plant/state"].as_dict() == {
        "count": 1, "first": 6, "last": 6, "step": 1, "gaps": 1, "gap_events": 1, "restarts": 0}


def test_sizes_and_part_names() -> None:
    assert parse_size("100M") == 100_000_000 and parse_size("1G") == 10**9 and parse_size("2Gi") == 2 * 2**30
    assert parse_size("1.5MB") == 1_500_000 and parse_size("4096") == 4096 and parse_size("64k") == 64_000
    for bad in ("", "M", "ten", "-5M", "0", "1T"):
        with pytest.raises(RecordingError, match="byte count|more than 0"):
            parse_size(bad)
    assert part_path(Path("/d/run.mcap"), 3) == Path("/d/run-003.mcap")
    assert part_path(Path("run.mcap"), 1234).name == "run-1234.mcap"


def test_split_writer_rotates_by_time_and_size_without_losing_a_message(tmp_path: Path) -> None:
    closed: list[int] = []
    by_time = SplitWriter(tmp_path / "t.mcap", split_time_s=0.25,
                          on_close=lambda writer, index: closed.append(index))
    for k in range(1000):  # 1 s of 1 kHz, with a hole from 0.5 to 0.8 s: no file for it
        if not 500 <= k < 800:
            by_time.add(state(k), log_time_ns=T0 + k * MS)
    by_time.close()
    assert [p.name for p in by_time.paths] == ["t-000.mcap", "t-001.mcap", "t-002.mcap"]
    assert closed == [0, 1, 2]
    seqs = [open_recording(p).arrays("/plant/state")["seq"].tolist() for p in by_time.paths]
    assert seqs == [list(range(0, 250)), list(range(250, 500)), list(range(800, 1000))]
    by_size = SplitWriter(tmp_path / "s.mcap", split_size=20_000)
    for k in range(6000):
        by_size.add(telemetry(k), log_time_ns=T0 + k * MS)
        if k % 500 == 499:
            by_size.flush()
    by_size.close()
    assert len(by_size.paths) >= 3
    everything = []
    for index, path in enumerate(by_size.paths):
        with open(path, "rb") as stream:
            assert make_reader(stream).get_summary() is not None
        assert open_recording(path).metadata["split"] == {
            "index": str(index), "base": "s.mcap", "split_size": "20000", "split_time_s": ""}
        everything += open_recording(path).arrays("/controller/telemetry")["seq"].tolist()
    assert everything == list(range(6000))


# -- recover ---------------------------------------------------------------------------------


def test_recover_makes_a_cut_off_file_whole(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    live = tmp_path / "live.mcap"
    cut = tmp_path / "cut.mcap"
    writer = write_live_like(live, 2000, close=False)
    writer.flush_chunk()
    flushed = live.stat().st_size
    for k in range(2000, 2050):  # in the open chunk, in memory: lost like a kill -9
        writer.add(state(k), log_time_ns=T0 + k * MS)
    shutil.copyfile(live, cut)
    with open(cut, "ab") as stream:
        stream.write(b"\x06" + (50_000).to_bytes(8, "little") + b"\x28" * 700)  # a chunk cut short
    writer.close()
    with open(cut, "rb") as stream:
        with pytest.raises(Exception):
            make_reader(stream).get_summary()  # mcap's indexed reader refuses it
    fixed = tmp_path / "fixed.mcap"
    code, _out, err = run_cli(capsys, "recover", str(cut), "--out", str(fixed))
    assert code == 0 and "was cut off" in err and f"{flushed} of" in err
    contents = mcap_contents(fixed)
    assert contents["summary"] is not None and contents["summary"].statistics.message_count == 3 * 2000 + 4
    assert [m["data"]["seq"] for m in contents["topics"]["/plant/state"]] == list(range(2000))
    assert contents["topics"]["/plant/state"][5]["publish_time"] == T0 + 5 * MS - 300_000
    assert contents["schemas"]["/plant/state"][:2] == ("afcbench.PlantState", "jsonschema")
    meta = contents["metadata"]
    assert meta["afcbench"] == {"mode": "record"} and "versions" in meta
    assert meta["recovered"]["was_truncated"] == "true" and meta["recovered"]["bytes_read"] == str(flushed)
    rebuilt = meta["recorder"]
    assert rebuilt["rebuilt"] == "true" and json.loads(rebuilt["gaps"]) == {
        "/plant/state": 0, "/plant/command": 0, "/controller/telemetry": 0}
    original = open_recording(live)
    again = open_recording(fixed)
    assert again.messages("/controller/telemetry") == original.messages("/controller/telemetry")[:2000]
    with pytest.raises(RecordingError, match="overwrite"):
        recover(fixed, fixed)
    whole = recover(live, tmp_path / "copy.mcap")  # a complete file is copied as it is
    assert not whole.was_truncated and whole.messages["/plant/state"] == 2050


# -- export ----------------------------------------------------------------------------------


def test_export_columns_match_the_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "runs.mcap"
    writer = RecordingWriter(path)
    for run in ("P=2", "P=5"):
        for k in range(300):
            writer.add(state(k), log_time_ns=T0 + k * MS, publish_time_ns=T0 + k * MS - 7, run=run)
            writer.add(telemetry(k, error=0.1 / (k + 3)), log_time_ns=T0 + k * MS + 1, run=run)
        writer.add(ReferencePut(points=[(0.0, 0.0), (1.5, -0.25)]), log_time_ns=T0 + 400 * MS, run=run)
        writer.add(ParamsPut(P=5.0), log_time_ns=T0 + 401 * MS, run=run)
    writer.close()
    code, out, _err = run_cli(capsys, "export", str(path), "--csv", str(tmp_path / "csv"))
    assert code == 0 and out.count("\n") == 8
    contents = mcap_contents(path)
    with open(path, "rb") as stream:
        channels = {c.id: c for c in make_reader(stream).get_summary().channels.values()}
    by_run: dict[tuple[str, str], list[dict[str, Any]]] = {}
    with open(path, "rb") as stream:
        for _schema, channel, message in make_reader(stream).iter_messages(log_time_order=False):
            run = channels[channel.id].metadata["run"]
            by_run.setdefault((run, channel.topic), []).append(
                {"log_time_ns": message.log_time, "publish_time_ns": message.publish_time, **json.loads(message.data)})
    assert len(by_run) == 8 and contents["topics"]
    for (run, topic), expected in by_run.items():
        csv_path = tmp_path / "csv" / run / (topic.strip("/").replace("/", "_") + ".csv")
        with open(csv_path, newline="") as stream:
            rows = list(csv.DictReader(stream))
        schema_fields = list(contents["schemas"][topic][2]["properties"])
        assert list(rows[0]) == ["log_time_ns", "publish_time_ns", *schema_fields]
        assert len(rows) == len(expected)
        for row, message in zip(rows, expected):
            for name, value in message.items():
                cell = row[name]
                if value is None:
                    assert cell == ""  # null: a field a partial params put left out
                elif isinstance(value, bool):
                    assert cell == ("true" if value else "false")
                elif isinstance(value, float):
                    assert float(cell) == value  # exact: repr round-trips
                elif isinstance(value, list):
                    assert json.loads(cell) == value
                else:
                    assert cell == str(value)
            assert set(row) == set(message)


def test_export_of_a_cut_off_single_run_file_warns_on_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    live = tmp_path / "live.mcap"
    writer = write_live_like(live, 500, close=False)
    writer.flush_chunk()
    cut = tmp_path / "cut.mcap"
    shutil.copyfile(live, cut)
    writer.close()
    code, _out, err = run_cli(capsys, "export", str(cut), "--csv", str(tmp_path / "csv"))
    assert code == 0
    assert err.count("\n") == 1 and err.startswith("afcbench export: warning:") and "truncated" in err
    files = sorted(p.name for p in (tmp_path / "csv").iterdir())
    assert files == sorted(["plant_state.csv", "plant_command.csv", "controller_telemetry.csv",
                            "plant_friction.csv", "controller_params.csv", "reference.csv", "bench_stats.csv"])
    with open(tmp_path / "csv" / "plant_state.csv", newline="") as stream:
        assert [int(r["seq"]) for r in csv.DictReader(stream)] == list(range(500))
    with pytest.raises(RecordingError, match="no run 'x'"):
        export_csv(live, tmp_path / "other", runs=["x"])


# -- compare and report ------------------------------------------------------------------


@pytest.fixture(scope="module")
def simulated(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    folder = tmp_path_factory.mktemp("sim")
    out, summary = folder / "fig3.mcap", folder / "fig3.json"
    code = cli.main(["simulate", "paper-fig3", "--set", "duration=0.6", "--out", str(out),
                     "--summary", str(summary), "--no-progress"])
    assert code == 0
    return out, json.loads(summary.read_text())


def test_compare_metrics_are_the_simulators(simulated: tuple[Path, dict[str, Any]]) -> None:
    path, summary = simulated
    recording = open_recording(path)
    for run in summary["runs"]:
        metrics = metrics_of(recording, run["label"])
        for name in ("iae", "ise", "max_abs_error", "final_error"):
            assert metrics.value(name) == pytest.approx(run[name], rel=1e-9, abs=1e-15)
        assert metrics.final_kc_hat_error == pytest.approx(abs(run["final_kc_hat"] - run["final_kc"]), abs=1e-12)


def test_compare_exit_code_follows_the_rule(
    simulated: tuple[Path, dict[str, Any]], capsys: pytest.CaptureFixture[str]
) -> None:
    path, _summary = simulated
    good, bad = "S_new (adaptive)", "S_old (sgn)"
    code, out, _ = run_cli(capsys, "compare", str(path), str(path))
    assert code == 0 and out.count("ok") == 10 and "B is not worse than A" in out
    code, out, _ = run_cli(capsys, "compare", str(path), str(path), "--run", good, "--run", bad)
    assert code == 1 and "WORSE" in out
    code, out, _ = run_cli(capsys, "compare", str(path), str(path), "--run", bad, "--run", good, "--json")
    assert code == 0
    result = json.loads(out)
    assert result["worse"] is False and {m["metric"] for m in result["metrics"]} == {
        "iae", "ise", "max_abs_error", "final_error", "final_kc_hat_error"}
    code, _out, err = run_cli(capsys, "compare", str(path), str(path), "--run", "nope")
    assert code == 2 and "no run 'nope'" in err and err.count("\n") == 1
    assert not is_worse("iae", 1.0, 1.009, tolerance=0.01, atol=0.0)
    assert not is_worse("iae", 1.0, 1.01, tolerance=0.01, atol=1e-9)  # the default atol absorbs rounding
    assert is_worse("iae", 1.0, 1.0101, tolerance=0.01, atol=0.0)
    assert is_worse("final_error", 0.1, -0.2, tolerance=0.5, atol=0.0)  # by magnitude
    assert not is_worse("ise", 0.0, 1e-10, tolerance=0.01, atol=1e-9)
    recording = open_recording(path)
    rows = compare_runs(metrics_of(recording, good), metrics_of(recording, bad), tolerance=1e6)
    assert not any(row.worse for row in rows)  # a huge tolerance forgives everything


def test_report_plots_live_recordings_against_t_and_reads_cut_off_files(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from afcbench.report import figure

    live = tmp_path / "live.mcap"
    writer = write_live_like(live, 3000, close=False)
    writer.flush_chunk()
    cut = tmp_path / "cut.mcap"
    shutil.copyfile(live, cut)
    for k in range(3000, 3500):
        writer.add(telemetry(k), log_time_ns=T0 + k * MS)
    writer.close()
    with pytest.warns(TruncatedRecordingWarning):
        fig = figure([live, cut])
    xmax = max(float(np.max(line.get_xdata())) for ax in fig.axes for line in ax.lines if len(line.get_xdata()))
    assert xmax == pytest.approx(3.499)  # plant time t in s, not a wall-clock log time
    # Through the CLI, the warning is one line on stderr.
    code, _out, err = run_cli(capsys, "report", str(live), str(cut), "--out", str(tmp_path / "fig.png"))
    assert code == 0 and (tmp_path / "fig.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    warning_lines = [line for line in err.splitlines() if "cut.mcap is truncated" in line]
    assert len(warning_lines) == 1 and warning_lines[0].startswith("afcbench report: warning:")


# -- replay ----------------------------------------------------------------------------------


class _Collector:
    def __init__(self, session: Any, bench: str, keys: tuple[Key, ...]) -> None:
        self.items: list[tuple[str, bytes]] = []
        self._lock = threading.Lock()
        self._subscribers = [session.declare_subscriber(key_expr(bench, key), self._on) for key in keys]

    def _on(self, sample: Any) -> None:
        with self._lock:
            self.items.append((str(sample.key_expr), sample.payload.to_bytes()))

    def of(self, key: Key) -> list[bytes]:
        with self._lock:
            return [payload for expr, payload in self.items if expr.endswith("/" + key.value)]

    def close(self) -> None:
        for subscriber in self._subscribers:
            subscriber.undeclare()


def test_replay_into_a_second_bench_reproduces_the_telemetry(lab: Any, tmp_path: Path) -> None:
    path = tmp_path / "two.mcap"
    writer = RecordingWriter(path)
    for run, offset in (("first", 0.0), ("second", 100.0)):
        for k in range(1500):
            log = T0 + k * MS
            writer.add(state(k), log_time_ns=log, run=run)
            writer.add(telemetry(k, error=offset + k * 1e-4), log_time_ns=log + 500, run=run)
    writer.close()
    recording = open_recording(path)
    session = lab.session()
    token = declare_alive(session, "live", "emulator")  # the bench the file came from is still running
    watcher = _Collector(session, "live", (Key.STATE, Key.TELEMETRY))
    collector = _Collector(session, "replayed", tuple(Key))
    replayer = lab.session()
    started = time.monotonic()
    summary = replay(replayer, recording, bench="replayed", run="second", speed=3.0)
    elapsed = time.monotonic() - started
    assert summary.messages == 3000 and summary.passes == 1 and summary.run == "second"
    assert 0.45 <= summary.duration_s <= 2.5 and elapsed < 4.0  # 1.5 s of recording at x3
    wait_until(lambda: len(collector.of(Key.TELEMETRY)) >= 1500, timeout=5.0, what="replayed telemetry")
    got = [messages.decode(Telemetry, p) for p in collector.of(Key.TELEMETRY)]
    assert [m.seq for m in got] == list(range(1500))
    assert [m.error for m in got] == [100.0 + k * 1e-4 for k in range(1500)]
    assert collector.of(Key.TELEMETRY) == recording.payloads("/controller/telemetry", run="second")
    assert len(collector.of(Key.STATE)) == 1500 and not collector.of(Key.COMMAND)
    assert watcher.items == []  # nothing went to the live bench
    with pytest.raises(ReplayRefused, match="refusing to replay into bench 'live': emulator alive"):
        replay(replayer, recording, bench="live")
    assert watcher.items == []
    token.undeclare()


def test_replay_cli_refuses_a_bench_with_an_emulator(lab: Any, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "one.mcap"
    write_live_like(path, 200)
    session = lab.session()
    token = declare_alive(session, "real", "emulator")
    watcher = _Collector(session, "real", tuple(Key))
    code, _out, err = run_cli(capsys, "replay", str(path), "--bench", "real", "--connect", lab.endpoint)
    assert code == 2 and err.count("\n") == 1 and "emulator alive" in err
    time.sleep(0.2)
    assert watcher.items == []
    token.undeclare()
    stop = threading.Event()
    passes: list[int] = []
    collector = _Collector(session, "loop", (Key.TELEMETRY,))

    def stop_after_two_passes() -> None:
        while not stop.is_set():
            if len(collector.of(Key.TELEMETRY)) >= 450:
                stop.set()
            time.sleep(0.01)

    stopper = threading.Thread(target=stop_after_two_passes)
    stopper.start()
    try:
        summary = replay(lab.session(), open_recording(path), bench="loop", speed=2.0, loop=True,
                         stop_event=stop, max_passes=10)
    finally:
        stop.set()
        stopper.join(5.0)
    passes.append(summary.passes)
    seqs = [messages.decode(Telemetry, p).seq for p in collector.of(Key.TELEMETRY)]
    assert summary.passes >= 3 and seqs[:400] == list(range(200)) * 2


# -- an independent reader -----------------------------------------------------------------------

MCAP_CHECK = ROOT / "tests" / "mcap_check"


def test_foxglove_typescript_reader_reads_our_files(tmp_path: Path) -> None:
    """@mcap/core (Foxglove's reader, from npm) validates a file we wrote: install it with
    ``npm ci --prefix tests/mcap_check`` (the README's test command does)."""
    node = shutil.which("node")
    if node is None:
        pytest.skip("node is not installed: the TypeScript reader cannot run")
    if not (MCAP_CHECK / "node_modules" / "@mcap" / "core").is_dir():
        pytest.fail("tests/mcap_check is not installed: run `npm ci --prefix tests/mcap_check`")
    path = tmp_path / "runs.mcap"
    write_live_like(path, 1200, run="P=2", close=True)
    result = subprocess.run([node, str(MCAP_CHECK / "check.mjs"), str(path)], capture_output=True,
                            text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    contents = mcap_contents(path)
    assert report["messages"] == {topic: len(items) for topic, items in contents["topics"].items()}
    assert report["schemas"] == {topic: schema[0] for topic, schema in contents["schemas"].items()}
    assert report["metadata"] == sorted(contents["metadata"])
    assert report["channelMetadata"]["/plant/state"] == {"run": "P=2"}
    assert report["firstLogTime"] == str(T0) and report["chunkCompression"] == ["zstd"]
