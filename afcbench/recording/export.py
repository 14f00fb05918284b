"""Recordings to CSV: one file per topic (and per run), flat columns.

Columns: ``log_time_ns``, ``publish_time_ns``, then the message's fields in the order of
its JSON Schema (fields found only in some messages follow, in order of appearance).
Cells: integers as written, floats in their shortest exact form (``repr``), booleans
``true``/``false``, a missing or null field empty, lists (``reference`` points) as
JSON text. File names: the topic without its leading slash, ``/`` replaced by ``_``
(``/plant/state`` -> ``plant_state.csv``). A file with several runs gets one folder per
run (``DIR/<run>/plant_state.csv``, the run label with characters other than letters,
digits, ``.``, ``-``, ``_`` and ``=`` replaced by ``_``); a file with one run writes
straight into ``DIR``.

:func:`export_can_log` writes a recording's ``/can/frames`` (CAN mode) to a python-can
``.asc`` / ``.blf`` log, the frames of the selected runs in ``log_time`` order.
"""

from __future__ import annotations

import csv
import json
import logging
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from afcbench import messages
from afcbench.errors import MessageError, RecordingError
from afcbench.recording.reader import Recording, open_recording

__all__ = ["ExportedFile", "csv_name", "export_can_log", "export_csv", "format_cell"]

logger = logging.getLogger(__name__)

_UNSAFE = re.compile(r"[^A-Za-z0-9._=\-]")


@dataclass(frozen=True)
class ExportedFile:
    path: Path
    topic: str
    run: str
    rows: int
    columns: tuple[str, ...]


def csv_name(topic: str) -> str:
    """``/plant/state`` -> ``plant_state.csv``."""
    return topic.strip("/").replace("/", "_") + ".csv"


def _run_folder(run: str) -> str:
    folder = _UNSAFE.sub("_", run)
    return folder if folder not in ("", ".", "..") else f"run_{folder.strip('.') or 'unnamed'}"


def format_cell(value: Any) -> str:
    """One CSV cell (see module doc)."""
    if value is None:
        return ""
    if value is True:
        return "true"
    if value is False:
        return "false"
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, (list, dict)):
        return json.dumps(value, separators=(",", ":"))
    return str(value)


def _columns(recording: Recording, topic: str, rows: list[dict[str, Any]]) -> list[str]:
    names = dict.fromkeys(recording.schemas.get(topic, {}).get("properties", {}))
    for row in rows:
        for name in row:
            if name not in names:
                names[name] = None
    return list(names)


def export_csv(
    recording: Recording | str | Path, out_dir: str | Path, *, runs: list[str] | None = None
) -> list[ExportedFile]:
    """Write the CSV files of ``recording`` (every run, or ``runs``) into ``out_dir``."""
    if not isinstance(recording, Recording):
        recording = open_recording(recording)
    out = Path(out_dir)
    selected = recording.runs if not runs else runs
    for run in selected:
        if run not in recording.runs:
            raise RecordingError(f"{recording.path} has no run {run!r}; it has {recording.runs}")
    by_folder = len(recording.runs) > 1
    written: list[ExportedFile] = []
    for run in selected:
        folder = out / _run_folder(run) if by_folder else out
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise RecordingError(f"cannot create {folder}: {err}") from err
        for topic in recording.topics(run):
            written.append(_write_topic(recording, topic, run, folder / csv_name(topic)))
    logger.debug("exported %d files to %s", len(written), out)
    return written


def _write_topic(recording: Recording, topic: str, run: str, path: Path) -> ExportedFile:
    rows = recording.messages(topic, run=run)
    log_times, publish_times = recording.times(topic, run=run)
    columns = _columns(recording, topic, rows)
    try:
        with open(path, "w", newline="", encoding="utf-8") as stream:
            out = csv.writer(stream)
            out.writerow(["log_time_ns", "publish_time_ns", *columns])
            for log_time, publish_time, row in zip(log_times.tolist(), publish_times.tolist(), rows):
                out.writerow([log_time, publish_time, *(format_cell(row.get(name)) for name in columns)])
    except OSError as err:
        raise RecordingError(f"cannot write {path}: {err}") from err
    return ExportedFile(path, topic, run, len(rows), ("log_time_ns", "publish_time_ns", *columns))


def export_can_log(
    recording: Recording | str | Path, path: str | Path, *, runs: list[str] | None = None
) -> int:
    """Write the ``/can/frames`` of ``recording`` (every run, or ``runs``) to ``path``
    (``.asc`` or ``.blf``) in ``log_time`` order; return how many frames. A recording
    without frames is an error, and no log is written."""
    from afcbench.link.can_log import write_can_log  # python-can: only for a CAN log
    from afcbench.link.can_tap import CAN_FRAMES_TOPIC

    if not isinstance(recording, Recording):
        recording = open_recording(recording)
    selected = recording.runs if not runs else runs
    timed: list[tuple[int, bytes]] = []
    for run in selected:
        recording.run_label(run)  # an unknown run is an error
        if CAN_FRAMES_TOPIC in recording.topics(run):
            log_times, _publish_times = recording.times(CAN_FRAMES_TOPIC, run=run)
            timed += zip(log_times.tolist(), recording.payloads(CAN_FRAMES_TOPIC, run=run))
    if not timed:
        raise RecordingError(f"{recording.path} has no {CAN_FRAMES_TOPIC} (not recorded with --transport can)")
    timed.sort(key=lambda item: item[0])  # stable: frames of one log_time keep their file order
    try:
        frames = [messages.decode(messages.CanFrame, payload) for _log_time, payload in timed]
    except MessageError as err:
        raise RecordingError(f"{recording.path}: a {CAN_FRAMES_TOPIC} message is not a CAN frame: {err}") from err
    return write_can_log(frames, path)
