"""Long sessions rotated into several files: ``F-000.mcap``, ``F-001.mcap``, ...

Without a limit, :class:`SplitWriter` writes the one file it was given. With
``split_size`` (bytes) or ``split_time_s`` (seconds of log time) it writes
``<stem>-NNN<suffix>`` from ``000`` on, moving to the next file *between* two messages,
so a message is always in exactly one file and none is lost at a boundary:

- by time, file k holds the messages with ``t0 + k*T <= log_time < t0 + (k+1)*T``
  (``t0`` = the first message's log time); an interval without messages makes no file,
  so the numbers count files, not intervals;
- by size, a file is closed at the first chance after it reaches ``split_size``; since
  the open chunk is only counted once it is written (at least once a second), a file may
  overshoot by up to about a second of data.

Every file is a complete recording: the same start metadata, a ``split`` record
(``index``, ``base``) and whatever ``on_close`` adds before the file is finished.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path

import msgspec

from afcbench.errors import RecordingError
from afcbench.recording.writer import RecordingWriter

__all__ = ["SplitWriter", "part_path", "parse_size"]

logger = logging.getLogger(__name__)

NS_PER_S = 1_000_000_000
_SIZE_CHECK_EVERY = 256
_SUFFIXES = {"": 1, "K": 10**3, "M": 10**6, "G": 10**9, "KI": 2**10, "MI": 2**20, "GI": 2**30}


def parse_size(text: str) -> int:
    """``"100M"`` -> 100_000_000: a byte count with an optional K, M, G (powers of 1000) or
    Ki, Mi, Gi (powers of 1024) suffix, and an optional trailing ``B``."""
    raw = text.strip().upper()
    if raw.endswith("B"):
        raw = raw[:-1]
    number = raw.rstrip("KMGI")
    suffix = raw[len(number):]
    if suffix not in _SUFFIXES or not number:
        raise RecordingError(f"size {text!r} is not a byte count like 500000, 100M or 1G")
    try:
        value = float(number)
    except ValueError as err:
        raise RecordingError(f"size {text!r} is not a byte count like 500000, 100M or 1G") from err
    size = int(value * _SUFFIXES[suffix])
    if size <= 0:
        raise RecordingError(f"size {text!r} must be more than 0 bytes")
    return size


def part_path(path: Path, index: int) -> Path:
    """The file of part ``index`` of a split recording ``path`` (``F.mcap`` -> ``F-003.mcap``)."""
    return path.with_name(f"{path.stem}-{index:03d}{path.suffix}")


class SplitWriter:
    """A message sink over one file or a numbered series of files (see module doc)."""

    def __init__(
        self,
        path: str | Path,
        *,
        metadata: dict[str, dict[str, str]] | None = None,
        split_size: int | None = None,
        split_time_s: float | None = None,
        on_close: Callable[[RecordingWriter, int], None] | None = None,
        chunk_size: int = 1 << 20,
    ) -> None:
        if split_size is not None and split_size <= 0:
            raise RecordingError(f"split size must be > 0 bytes, got {split_size}")
        if split_time_s is not None and not split_time_s > 0.0:
            raise RecordingError(f"split time must be > 0 s, got {split_time_s}")
        self.base = Path(path)
        self.split = split_size is not None or split_time_s is not None
        self._metadata = dict(metadata or {})
        self._split_size = split_size
        self._split_ns = None if split_time_s is None else round(split_time_s * NS_PER_S)
        self._on_close = on_close
        self._chunk_size = chunk_size
        self._origin_ns: int | None = None
        self._interval = 0
        self._since_check = 0
        self._size_reached = False
        self.paths: list[Path] = []
        self.writer = self._open(0)

    def _open(self, index: int) -> RecordingWriter:
        path = part_path(self.base, index) if self.split else self.base
        metadata = dict(self._metadata)
        if self.split:
            metadata["split"] = {
                "index": str(index),
                "base": self.base.name,
                "split_size": "" if self._split_size is None else str(self._split_size),
                "split_time_s": "" if self._split_ns is None else repr(self._split_ns / NS_PER_S),
            }
        writer = RecordingWriter(path, metadata=metadata, chunk_size=self._chunk_size)
        self.paths.append(path)
        logger.debug("writing %s", path)
        return writer

    @property
    def index(self) -> int:
        """The number of the file being written (0 for the first)."""
        return len(self.paths) - 1

    def add(
        self,
        message: msgspec.Struct,
        *,
        log_time_ns: int,
        publish_time_ns: int | None = None,
        topic: str | None = None,
    ) -> None:
        if self.split:
            self._maybe_rotate(log_time_ns)
        self.writer.add(message, log_time_ns=log_time_ns, publish_time_ns=publish_time_ns, topic=topic)

    def _maybe_rotate(self, log_time_ns: int) -> None:
        due = self._size_reached
        if self._split_ns is not None:
            if self._origin_ns is None:
                self._origin_ns = log_time_ns
            interval = (log_time_ns - self._origin_ns) // self._split_ns
            if interval > self._interval:
                self._interval = interval
                due = True
        if self._split_size is not None and not due:
            self._since_check += 1
            if self._since_check >= _SIZE_CHECK_EVERY:
                self._since_check = 0
                due = self.writer.bytes_written >= self._split_size
        if due:
            self._size_reached = False
            self._finish(self.writer)
            self.writer = self._open(self.index + 1)

    def flush(self) -> None:
        """Close the open chunk of the current file (and note if it reached its size)."""
        self.writer.flush_chunk()
        if self._split_size is not None and self.writer.bytes_written >= self._split_size:
            self._size_reached = True

    def _finish(self, writer: RecordingWriter) -> None:
        try:
            if self._on_close is not None:
                self._on_close(writer, self.index)
        finally:
            writer.close()

    def close(self) -> None:
        """Finish the current file; idempotent."""
        if not self.writer.closed:
            self._finish(self.writer)
