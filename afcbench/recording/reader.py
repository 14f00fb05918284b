"""Reading MCAP recordings back, whole or cut off mid-write.

The file is read in one sequential pass with mcap's ``StreamReader`` (the record reader
behind its ``NonSeekingReader``), which needs no summary section. A first, cheap scan of
the record headers finds where the last complete record ends: a file with no footer (a
killed writer, a copy taken while recording) is read up to there, marked ``truncated``
and announced with a :class:`TruncatedRecordingWarning`.
"""

from __future__ import annotations

import io
import json
import logging
import struct
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from collections.abc import Iterator
from typing import Any, BinaryIO

import msgspec
import numpy as np
from mcap.exceptions import EndOfFile, McapError
from mcap.opcode import Opcode
from mcap.records import Channel, DataEnd, McapRecord, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from zstandard import ZstdError

from afcbench.errors import RecordingError

__all__ = ["Recording", "RecordExtent", "TruncatedRecordingWarning", "iter_records", "open_recording"]

logger = logging.getLogger(__name__)

_MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEADER = struct.Struct("<BQ")


class TruncatedRecordingWarning(UserWarning):
    """A recording ends without its footer; only its complete records were read."""


@dataclass
class _Stream:
    """The messages of one topic in one run, in file order, still encoded."""

    encoding: str
    payloads: list[bytes] = field(default_factory=list)
    log_times: list[int] = field(default_factory=list)
    publish_times: list[int] = field(default_factory=list)


@dataclass
class Recording:
    """The content of one MCAP file: metadata, runs, and per run the messages of each topic."""

    path: Path
    truncated: bool
    metadata: dict[str, dict[str, str]]
    runs: list[str]
    """run labels in order of first appearance; ``""`` for channels without one"""
    schemas: dict[str, dict[str, Any]]
    """topic -> JSON Schema"""
    _streams: dict[tuple[str, str], _Stream] = field(repr=False)

    def topics(self, run: str | None = None) -> list[str]:
        """The topics of ``run`` (the only run if omitted), in order of first appearance."""
        run = self._run(run)
        return [topic for run_, topic in self._streams if run_ == run]

    def messages(self, topic: str, *, run: str | None = None) -> list[dict[str, Any]]:
        """The decoded JSON messages of ``topic`` in ``run``, in file order."""
        stream = self._stream(topic, run)
        if stream.encoding != "json":
            raise RecordingError(
                f"{self.path}: {topic} has message encoding {stream.encoding!r}, not json"
            )
        try:
            decoded: list[dict[str, Any]] = msgspec.json.decode(
                b"[" + b",".join(stream.payloads) + b"]"
            )
        except msgspec.DecodeError as err:
            raise RecordingError(f"{self.path}: {topic} holds a non-JSON message: {err}") from err
        return decoded

    def arrays(self, topic: str, *, run: str | None = None) -> dict[str, np.ndarray]:
        """One array per numeric or boolean field of ``topic``, plus ``log_time_ns`` and
        ``publish_time_ns``. A field null (or missing) in some messages reads as NaN there;
        one null in every message is left out."""
        stream = self._stream(topic, run)
        rows = self.messages(topic, run=run)
        columns: dict[str, np.ndarray] = {
            "log_time_ns": np.asarray(stream.log_times, dtype=np.int64),
            "publish_time_ns": np.asarray(stream.publish_times, dtype=np.int64),
        }
        names = dict.fromkeys(self.schemas.get(topic, {}).get("properties", {}))
        for row in rows[:1]:
            names.update(dict.fromkeys(row))
        for name in names:
            column = _numeric_column([row.get(name) for row in rows])
            if column is not None:
                columns[name] = column
        return columns

    def times(self, topic: str, *, run: str | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``(log_time_ns, publish_time_ns)`` of the messages of ``topic`` in ``run``."""
        stream = self._stream(topic, run)
        return (
            np.asarray(stream.log_times, dtype=np.int64),
            np.asarray(stream.publish_times, dtype=np.int64),
        )

    def payloads(self, topic: str, *, run: str | None = None) -> list[bytes]:
        """The messages of ``topic`` in ``run`` as recorded (JSON bytes), in file order."""
        return list(self._stream(topic, run).payloads)

    def run_label(self, run: str | None = None) -> str:
        """``run`` if the file has it, or the only run when ``run`` is None; else an error."""
        return self._run(run)

    def _run(self, run: str | None) -> str:
        if run is None:
            if len(self.runs) > 1:
                raise RecordingError(f"{self.path} holds runs {self.runs}: say which one")
            return self.runs[0] if self.runs else ""
        if run not in self.runs:
            raise RecordingError(f"{self.path} has no run {run!r}; it has {self.runs}")
        return run

    def _stream(self, topic: str, run: str | None) -> _Stream:
        run = self._run(run)
        stream = self._streams.get((run, topic))
        if stream is None:
            raise RecordingError(
                f"{self.path}: no topic {topic} in run {run!r}; it has {self.topics(run)}"
            )
        return stream


def _numeric_column(values: list[Any]) -> np.ndarray | None:
    """``values`` as a 1-D bool/int/float array (``None`` -> NaN), or None if not numeric."""
    try:
        column = np.asarray(values)
    except ValueError:  # ragged lists
        return None
    if column.ndim != 1 or column.size == 0:
        return None
    if column.dtype.kind in "biuf":
        return column
    if column.dtype.kind != "O":  # strings
        return None
    present = [value for value in values if value is not None]
    if not present or not all(isinstance(value, (bool, int, float)) for value in present):
        return None
    return np.asarray([np.nan if value is None else value for value in values], dtype=np.float64)


class _Prefix(io.RawIOBase):
    """The first ``end`` bytes of a binary file (mcap's reader buffers it)."""

    def __init__(self, file: BinaryIO, end: int) -> None:
        super().__init__()
        self._file = file
        self._left = end
        file.seek(0)

    def readable(self) -> bool:
        return True

    def readinto(self, buffer: Any) -> int:
        view = memoryview(buffer).cast("B")[: self._left]
        count: int = self._file.readinto(view)  # type: ignore[attr-defined]
        self._left -= count
        return count


def _complete_prefix(path: Path, file: BinaryIO, size: int) -> tuple[int, bool]:
    """Where the last complete record ends, and whether the file has its footer."""
    file.seek(0)
    if file.read(len(_MAGIC)) != _MAGIC:
        raise RecordingError(f"{path} is not an MCAP file")
    end = len(_MAGIC)
    while end + _RECORD_HEADER.size <= size:
        file.seek(end)
        opcode, length = _RECORD_HEADER.unpack(file.read(_RECORD_HEADER.size))
        record_end = end + _RECORD_HEADER.size + length
        if record_end > size:
            break
        end = record_end
        if opcode == Opcode.FOOTER:
            return end, _has_magic_at(file, end)
    return end, False


def _has_magic_at(file: BinaryIO, offset: int) -> bool:
    file.seek(offset)
    return file.read(len(_MAGIC)) == _MAGIC


@dataclass(frozen=True)
class RecordExtent:
    """How much of a file :func:`iter_records` reads."""

    end: int
    """where the last complete record ends, bytes"""
    size: int
    """the file's size, bytes"""
    complete: bool
    """whether the file has its footer"""


def iter_records(path: Path, file: BinaryIO) -> tuple[Iterator[McapRecord], RecordExtent]:
    """Every complete record of the data section of an open MCAP ``file`` (chunks already
    opened; the summary section, which repeats schemas and channels, is left out), and
    how much of the file that is. A cut-off file yields the records up to its last
    complete one and then stops; nothing is warned here (the caller decides)."""
    size = file.seek(0, io.SEEK_END)
    end, complete = _complete_prefix(path, file, size)
    records = StreamReader(_Prefix(file, end), record_size_limit=None).records

    def generate() -> Iterator[McapRecord]:
        try:
            for record in records:
                if isinstance(record, DataEnd):
                    return
                yield record
        except EndOfFile as err:
            if complete:
                raise RecordingError(f"{path}: recording ends before its data section does") from err
        except (McapError, ZstdError, ValueError, struct.error) as err:
            raise RecordingError(f"{path}: corrupt recording: {err}") from err

    return generate(), RecordExtent(end, size, complete)


def _read(path: Path, file: BinaryIO) -> Recording:
    size = file.seek(0, io.SEEK_END)
    end, complete = _complete_prefix(path, file, size)
    schemas: dict[int, Schema] = {}
    channels: dict[int, _Stream] = {}
    streams: dict[tuple[str, str], _Stream] = {}
    metadata: dict[str, dict[str, str]] = {}
    runs: list[str] = []
    topic_schemas: dict[str, dict[str, Any]] = {}
    records = StreamReader(_Prefix(file, end), record_size_limit=None).records
    try:
        for record in records:
            if isinstance(record, Message):
                stream = channels[record.channel_id]
                stream.payloads.append(record.data)
                stream.log_times.append(record.log_time)
                stream.publish_times.append(record.publish_time)
            elif isinstance(record, Channel):
                run = record.metadata.get("run", "")
                if run not in runs:
                    runs.append(run)
                key = (run, record.topic)
                channels[record.id] = streams.setdefault(key, _Stream(record.message_encoding))
                schema = schemas.get(record.schema_id)
                if schema is not None and schema.encoding == "jsonschema":
                    topic_schemas.setdefault(record.topic, json.loads(schema.data))
            elif isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Metadata):
                metadata[record.name] = dict(record.metadata)
            elif isinstance(record, DataEnd):
                break
    except EndOfFile as err:
        if complete:
            raise RecordingError(f"{path}: recording ends before its data section does") from err
    except KeyError as err:
        raise RecordingError(f"{path}: a message refers to unknown channel {err}") from err
    except (McapError, ZstdError, ValueError, struct.error) as err:
        raise RecordingError(f"{path}: corrupt recording: {err}") from err
    if not complete:
        warnings.warn(
            f"{path} is truncated (no footer): read its complete records, up to byte "
            f"{end} of {size}",
            TruncatedRecordingWarning,
            stacklevel=3,
        )
    logger.debug("read %s: runs %s, truncated=%s", path, runs, not complete)
    return Recording(path, not complete, metadata, runs, topic_schemas, streams)


def open_recording(path: str | Path) -> Recording:
    """Read an MCAP recording; a file cut off mid-write is read up to its last complete
    record, with ``truncated=True`` and a :class:`TruncatedRecordingWarning`."""
    path = Path(path)
    try:
        with open(path, "rb") as file:
            return _read(path, file)
    except OSError as err:
        raise RecordingError(f"cannot read recording {path}: {err}") from err
