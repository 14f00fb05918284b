"""Writing MCAP recordings (SPEC §6): JSON messages, a JSON Schema per channel, zstd chunks.

A file may hold several runs (e.g. ``P=2`` and ``P=5`` of one scenario) on the same topic
names: each run gets its own channels, told apart by the channel metadata ``"run"``.

``add`` is on the offline simulator's hot path (two messages per sample), so it does one
dict lookup, one encode and one ``mcap`` call; everything else happens once per channel.
"""

from __future__ import annotations

import json
import logging
import operator
import platform
from collections import Counter
from collections.abc import Callable
from importlib import metadata as package_metadata
from pathlib import Path
from types import TracebackType
from typing import Any, BinaryIO

import mcap
import msgspec
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

from afcbench.errors import RecordingError
from afcbench.messages import encode, json_schema

__all__ = ["RecordingWriter", "versions"]

logger = logging.getLogger(__name__)

_UINT32 = 0xFFFFFFFF
_UINT64_END = 1 << 64


def _version(distribution: str) -> str:
    try:
        return package_metadata.version(distribution)
    except package_metadata.PackageNotFoundError:
        return "unknown"


def versions() -> dict[str, str]:
    """The versions a recording was made with (its ``versions`` metadata record)."""
    return {
        "afcbench": _version("afcbench"),
        "mcap": mcap.__version__,
        "msgspec": msgspec.__version__,
        "python": platform.python_version(),
    }


def _as_time_ns(value: Any, name: str) -> int:
    """``value`` as a uint64 nanosecond count, or a :class:`RecordingError` naming it."""
    try:
        ns = operator.index(value)
    except TypeError as err:
        raise RecordingError(f"{name} must be an integer number of ns, got {value!r}") from err
    if not 0 <= ns < _UINT64_END:
        raise RecordingError(f"{name} = {ns} is outside the range of an MCAP timestamp")
    return ns


def _check_metadata(name: str, data: dict[str, str]) -> None:
    for key, value in data.items():
        if not isinstance(key, str) or not isinstance(value, str):
            raise RecordingError(
                f"metadata {name!r}: keys and values must be strings, got {key!r}: {value!r}"
            )


class _Channel:
    """One registered channel; ``sequence`` counts its messages (stored modulo 2**32)."""

    __slots__ = ("id", "topic", "sequence")

    def __init__(self, channel_id: int, topic: str) -> None:
        self.id = channel_id
        self.topic = topic
        self.sequence = 0


class RecordingWriter:
    """An MCAP file being written; use as a context manager or call :meth:`close`.

    Not thread-safe: one thread (the recorder's or the simulator's) owns a writer.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        metadata: dict[str, dict[str, str]] | None = None,
        chunk_size: int = 1 << 20,
        profile: str = "",
    ) -> None:
        self.path = Path(path)
        records = {"versions": versions(), **(metadata or {})}
        for name, data in records.items():
            _check_metadata(name, data)
        try:
            self._file: BinaryIO = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        except OSError as err:
            raise RecordingError(f"cannot create recording {self.path}: {err}") from err
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        library = f"afcbench {_version('afcbench')}; {LIBRARY_IDENTIFIER}"
        self._writer.start(profile=profile, library=library)
        self._schemas: dict[str, int] = {}
        # (message class or raw schema name, topic, run) -> channel; emptied by close()
        # so that a late add() takes the slow path, which checks the writer is open.
        self._channels: dict[tuple[Any, str | None, str | None], _Channel] = {}
        self._registered: list[_Channel] = []
        self._encode = encode
        self._closed = False
        for name, data in records.items():
            self.add_metadata(name, data)

    # -- messages -------------------------------------------------------------

    def add(
        self,
        message: msgspec.Struct,
        *,
        log_time_ns: int,
        publish_time_ns: int | None = None,
        run: str | None = None,
        topic: str | None = None,
    ) -> None:
        """Write ``message`` on its key's topic (or ``topic``), in run ``run``.

        ``log_time_ns`` is the receive time, ``publish_time_ns`` the sender's time
        (defaults to ``log_time_ns``).
        """
        channel = self._channels.get((type(message), topic, run))
        if channel is None:
            channel = self._message_channel(type(message), topic, run)
        if log_time_ns.__class__ is not int or not 0 <= log_time_ns < _UINT64_END:
            log_time_ns = _as_time_ns(log_time_ns, "log_time_ns")
        if publish_time_ns is None:
            publish_time_ns = log_time_ns
        elif publish_time_ns.__class__ is not int or not 0 <= publish_time_ns < _UINT64_END:
            publish_time_ns = _as_time_ns(publish_time_ns, "publish_time_ns")
        try:
            payload = self._encode(message)
        except TypeError as err:  # e.g. a numpy scalar in a field
            raise RecordingError(f"cannot encode {type(message).__name__}: {err}") from err
        sequence = channel.sequence
        channel.sequence = sequence + 1
        self._writer.add_message(
            channel.id, log_time_ns, payload, publish_time_ns, sequence & _UINT32
        )

    def add_raw(
        self,
        topic: str,
        schema_name: str,
        schema: dict[str, Any],
        payload: bytes,
        *,
        log_time_ns: int,
        publish_time_ns: int | None = None,
        run: str | None = None,
    ) -> None:
        """Write a JSON ``payload`` on a topic with no msgspec struct (e.g. ``/can/frames``)."""
        channel = self._channels.get((schema_name, topic, run))
        if channel is None:
            channel = self._raw_channel(topic, schema_name, schema, run)
        log_time_ns = _as_time_ns(log_time_ns, "log_time_ns")
        publish_time_ns = (
            log_time_ns
            if publish_time_ns is None
            else _as_time_ns(publish_time_ns, "publish_time_ns")
        )
        sequence = channel.sequence
        channel.sequence = sequence + 1
        self._writer.add_message(
            channel.id, log_time_ns, bytes(payload), publish_time_ns, sequence & _UINT32
        )

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """Write a metadata record (e.g. ``scenario``: the TOML text and its name)."""
        self._check_open()
        _check_metadata(name, data)
        self._writer.add_metadata(name, dict(data))

    # -- channels -------------------------------------------------------------

    def _message_channel(self, cls: type, topic: str | None, run: str | None) -> _Channel:
        self._check_open()
        channel_topic = topic
        if channel_topic is None:
            key = getattr(cls, "_key", None)
            if key is None:
                raise RecordingError(f"{cls.__name__} has no Zenoh key: give its topic (or use add_raw)")
            channel_topic = key.topic
        schema_name = f"afcbench.{cls.__name__}"
        channel = self._register(channel_topic, schema_name, lambda: json_schema(cls), run)
        self._channels[(cls, topic, run)] = channel
        return channel

    def _raw_channel(
        self, topic: str, schema_name: str, schema: dict[str, Any], run: str | None
    ) -> _Channel:
        self._check_open()
        channel = self._register(topic, schema_name, lambda: schema, run)
        self._channels[(schema_name, topic, run)] = channel
        return channel

    def _register(
        self, topic: str, schema_name: str, schema: Callable[[], dict[str, Any]], run: str | None
    ) -> _Channel:
        schema_id = self._schemas.get(schema_name)
        if schema_id is None:
            data = json.dumps(schema(), separators=(",", ":")).encode()
            schema_id = self._writer.register_schema(schema_name, SchemaEncoding.JSONSchema, data)
            self._schemas[schema_name] = schema_id
        channel_metadata = {} if run is None else {"run": run}
        channel_id = self._writer.register_channel(
            topic, MessageEncoding.JSON, schema_id, channel_metadata
        )
        logger.debug("channel %d: %s (run %r, schema %s)", channel_id, topic, run, schema_name)
        channel = _Channel(channel_id, topic)
        self._registered.append(channel)
        return channel

    # -- life cycle -----------------------------------------------------------

    @property
    def counts(self) -> dict[str, int]:
        """Messages written so far, by topic (all runs together)."""
        totals: Counter[str] = Counter()
        for channel in self._registered:
            totals[channel.topic] += channel.sequence
        return dict(totals)

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def bytes_written(self) -> int:
        """Bytes handed to the file so far; the open chunk, still in memory, is not counted."""
        if self._closed:
            return self.path.stat().st_size
        return self._file.tell()

    def flush_chunk(self) -> None:
        """Close the open chunk and push everything written so far to the file."""
        self._check_open()
        self._writer.flush()

    def close(self) -> None:
        """Write the summary and footer and close the file; idempotent."""
        if self._closed:
            return
        self._closed = True
        self._channels.clear()
        try:
            self._writer.finish()
        finally:
            self._file.close()
        logger.debug("closed %s: %s", self.path, self.counts)

    def _check_open(self) -> None:
        if self._closed:
            raise RecordingError(f"recording {self.path} is already closed")

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        self.close()
