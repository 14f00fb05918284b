"""``afcbench report``: a four-panel PNG overlaying every run of every file."""

from __future__ import annotations

import argparse
import struct
from pathlib import Path

import numpy as np
import pytest

from afcbench.errors import RecordingError
from afcbench.messages import BenchStats, PlantState, Telemetry
from afcbench.recording import RecordingWriter, TruncatedRecordingWarning, open_recording
from afcbench.report import downsample, figure, make_report, register

TS = 1e-3
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def write_step_responses(path: Path, runs: dict[str, float], samples: int) -> None:
    """A damped step response per run (faster for larger P), kc stepping from 4 to 6."""
    times = np.arange(samples) * TS
    t = times.tolist()
    kc = np.where(times < times[-1] / 2, 4.0, 6.0).tolist()
    with RecordingWriter(path) as writer:
        for run, P in runs.items():
            position = (1.0 - np.exp(-P * times) * np.cos(3.0 * times)).tolist()
            kc_hat = (np.asarray(kc) * (1.0 - np.exp(-P * times))).tolist()
            for i in range(samples):
                ns = int(round(t[i] * 1e9))
                error = 1.0 - position[i]
                writer.add(
                    PlantState(
                        t=t[i], position=position[i], velocity=0.0, friction_level=kc[i],
                        friction_force=kc[i], stuck=False, seq=i,
                    ),
                    log_time_ns=ns, run=run or None,
                )
                writer.add(
                    Telemetry(
                        t=t[i], reference=1.0, reference_filtered=1.0, error=error,
                        u_nominal=3.0 * error, compensation=kc_hat[i], u=3.0 * error + kc_hat[i],
                        kc_hat=kc_hat[i], sigma=1, scheme="adaptive", seq=i,
                    ),
                    log_time_ns=ns, run=run or None,
                )


@pytest.fixture(scope="module")
def two_files(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    folder = tmp_path_factory.mktemp("recordings")
    sweep = folder / "sweep.mcap"
    single = folder / "single.mcap"
    write_step_responses(sweep, {"P=2": 2.0, "P=5": 5.0}, 3000)
    write_step_responses(single, {"": 1.0}, 25_000)  # longer than one line may be
    return [sweep, single]


def png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE and data[12:16] == b"IHDR"
    width, height = struct.unpack(">II", data[16:24])
    return width, height


def test_report_writes_a_readable_png(two_files: list[Path], tmp_path: Path) -> None:
    out = make_report(two_files, tmp_path / "fig.png", title="step responses")
    assert out == tmp_path / "fig.png"
    width, height = png_size(out)
    assert (width, height) == (1200, 1080)  # 10 x 9 in at 120 dpi
    assert 30_000 < out.stat().st_size < 2_000_000


def test_figure_has_four_panels_and_every_run(two_files: list[Path]) -> None:
    fig = figure(two_files)
    axes = fig.axes
    assert len(axes) == 4
    position_ax, error_ax, compensation_ax, kc_ax = axes
    labels = [text.get_text() for text in position_ax.get_legend().get_texts()]
    # the two sweep runs share one reference; the longer file's is drawn again, in its colour
    assert labels == ["sweep [P=2]", "sweep [P=5]", "single", "reference", "reference (single)"]
    assert len(error_ax.lines) == 3 + 1  # three runs and the zero line
    assert len(compensation_ax.lines) == 2 * 3  # w and u_nominal per run
    assert len(kc_ax.lines) == 3 + 2  # kc_hat per run; true kc differs between the files
    assert all(ax.get_shared_x_axes().joined(axes[0], ax) for ax in axes)
    assert fig.get_suptitle() == "sweep, single"
    longest = max(len(line.get_xdata()) for ax in axes for line in ax.lines)
    assert longest <= 20_002  # the 25,000-sample run is downsampled


def test_figure_takes_recordings_and_truncated_files(two_files: list[Path], tmp_path: Path) -> None:
    data = two_files[1].read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.warns(TruncatedRecordingWarning):
        recording = open_recording(cut)
    fig = figure([open_recording(two_files[0]), recording], title="mixed")
    assert fig.get_suptitle() == "mixed"
    assert len(fig.axes[0].get_legend().get_texts()) >= 3


def test_downsample_keeps_spikes_and_ends() -> None:
    x = np.linspace(0.0, 10.0, 1_000_003)
    y = np.sin(x)
    y[123_457] = 50.0
    y[777_777] = -50.0
    y[500_000] = np.nan
    xs, ys = downsample(x, y, 2_000)
    assert len(xs) <= 2_000
    assert np.all(np.diff(xs) > 0)
    assert xs[0] == x[0] and xs[-1] == x[-1]
    assert np.nanmax(ys) == 50.0 and np.nanmin(ys) == -50.0
    short = np.arange(10.0)
    assert downsample(short, short, 100)[0] is short


def test_cli_command(two_files: list[Path], tmp_path: Path) -> None:
    parser = argparse.ArgumentParser(prog="afcbench")
    register(parser.add_subparsers(dest="command", required=True))
    out = tmp_path / "cli.png"
    args = parser.parse_args(["report", *map(str, two_files), "--out", str(out), "--title", "T"])
    assert args.func(args) == 0
    assert png_size(out) == (1200, 1080)
    with pytest.raises(SystemExit):
        parser.parse_args(["report", str(two_files[0])])  # --out is required


def test_report_errors(two_files: list[Path], tmp_path: Path) -> None:
    with pytest.raises(RecordingError, match="cannot read"):
        make_report([tmp_path / "missing.mcap"], tmp_path / "x.png")
    stats_only = tmp_path / "stats.mcap"
    with RecordingWriter(stats_only) as writer:
        writer.add(
            BenchStats(role="emulator", rate_hz=1e4, latency_p50_us=1.0, latency_p99_us=2.0,
                       deadline_misses=0, samples=1, rejected=0),
            log_time_ns=1,
        )
    with pytest.raises(RecordingError, match="no run with"):
        make_report([stats_only], tmp_path / "x.png")
    with pytest.raises(RecordingError, match="cannot write figure"):
        make_report(two_files[:1], tmp_path / "no-such-dir" / "x.png")
