"""Making a recording cut off mid-write (a killed recorder, a full disk) whole again.

:func:`recover` copies every complete record of the broken file — schemas, channels
(with their run labels), messages with their log/publish times and sequence numbers,
metadata, attachments — into a new, properly finished and indexed MCAP file. What was
lost (the chunk being written when the writer died) cannot come back; the new file says
what it holds in a ``recovered`` metadata record and, when the recorder's own closing
``recorder`` record is missing, writes one rebuilt from the messages (counts per topic
and ``seq`` gaps, ``"rebuilt": "true"``).
"""

from __future__ import annotations

import json
import logging
import time
from collections import Counter
from dataclasses import dataclass
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

import msgspec
from mcap.records import Attachment, Channel, Header, McapRecord, Message, Metadata, Schema
from mcap.writer import CompressionType, Writer

from afcbench.errors import RecordingError
from afcbench.recording.gaps import SEQ_TOPICS, SeqTracker
from afcbench.recording.reader import RecordExtent, iter_records

__all__ = ["RecoveryResult", "recover"]

logger = logging.getLogger(__name__)

class _SeqOnly(msgspec.Struct):
    seq: int | None = None


_SEQ_DECODER = msgspec.json.Decoder(_SeqOnly)


@dataclass(frozen=True)
class RecoveryResult:
    """What :func:`recover` found and wrote."""

    source: Path
    out: Path
    was_truncated: bool
    messages: dict[str, int]
    bytes_read: int
    bytes_total: int
    last_log_time_ns: int | None


def recover(source: str | Path, out: str | Path, *, chunk_size: int = 1 << 20) -> RecoveryResult:
    """Copy the complete records of ``source`` into a finished MCAP file ``out``."""
    source, out = Path(source), Path(out)
    if source.resolve() == out.resolve():
        raise RecordingError(f"recover would overwrite {source}: give another --out")
    try:
        stream = open(source, "rb")  # noqa: SIM115 - closed below
    except OSError as err:
        raise RecordingError(f"cannot read recording {source}: {err}") from err
    try:
        records, extent = iter_records(source, stream)
        try:
            target = open(out, "wb")  # noqa: SIM115 - closed below
        except OSError as err:
            raise RecordingError(f"cannot create {out}: {err}") from err
        try:
            result = _copy(records, target, source=source, out=out, chunk_size=chunk_size, extent=extent)
        finally:
            target.close()
    finally:
        stream.close()
    logger.debug("recovered %s -> %s: %s", source, out, result.messages)
    return result


def _copy(
    records: Iterator[McapRecord],
    target: BinaryIO,
    *,
    source: Path,
    out: Path,
    chunk_size: int,
    extent: RecordExtent,
) -> RecoveryResult:
    complete = extent.complete
    writer = Writer(target, chunk_size=chunk_size, compression=CompressionType.ZSTD)
    schema_ids: dict[int, int] = {0: 0}
    channels: dict[int, tuple[int, str]] = {}
    counts: Counter[str] = Counter()
    seq = SeqTracker()
    names: list[str] = []
    last_log_time: int | None = None
    started = False
    for record in records:
        if isinstance(record, Header):
            library = f"{record.library}; recovered by afcbench" if record.library else "afcbench recover"
            writer.start(profile=record.profile, library=library)
            started = True
            continue
        if not started:
            writer.start(profile="", library="afcbench recover")
            started = True
        if isinstance(record, Message):
            channel = channels.get(record.channel_id)
            if channel is None:
                raise RecordingError(f"{source}: a message refers to unknown channel {record.channel_id}")
            channel_id, topic = channel
            writer.add_message(channel_id, record.log_time, record.data, record.publish_time, record.sequence)
            counts[topic] += 1
            if last_log_time is None or record.log_time > last_log_time:
                last_log_time = record.log_time
            if topic in SEQ_TOPICS:
                try:
                    value = _SEQ_DECODER.decode(record.data).seq
                except msgspec.DecodeError:
                    value = None
                if value is not None:
                    seq.observe(topic, value)
        elif isinstance(record, Channel):
            schema_id = schema_ids.get(record.schema_id)
            if schema_id is None:
                raise RecordingError(f"{source}: channel {record.topic} refers to unknown schema {record.schema_id}")
            new_id = writer.register_channel(record.topic, record.message_encoding, schema_id, dict(record.metadata))
            channels[record.id] = (new_id, record.topic)
        elif isinstance(record, Schema):
            schema_ids[record.id] = writer.register_schema(record.name, record.encoding, record.data)
        elif isinstance(record, Metadata):
            writer.add_metadata(record.name, dict(record.metadata))
            names.append(record.name)
        elif isinstance(record, Attachment):
            writer.add_attachment(record.create_time, record.log_time, record.name, record.media_type, record.data)
    if not started:
        writer.start(profile="", library="afcbench recover")
    stats = seq.stats()
    if "recorder" not in names:
        writer.add_metadata(
            "recorder",
            {
                "rebuilt": "true",
                "messages": json.dumps(dict(counts)),
                "gaps": json.dumps({topic: s.gaps for topic, s in stats.items()}),
                "seq": json.dumps({topic: s.as_dict() for topic, s in stats.items()}),
                "end": "cut off" if not complete else "unknown",
            },
        )
    writer.add_metadata(
        "recovered",
        {
            "source": str(source),
            "was_truncated": "true" if not complete else "false",
            "bytes_read": str(extent.end),
            "bytes_total": str(extent.size),
            "messages": json.dumps(dict(counts)),
            "last_log_time_ns": "" if last_log_time is None else str(last_log_time),
            "recovered_unix_ns": str(time.time_ns()),
        },
    )
    writer.finish()
    return RecoveryResult(
        source=source,
        out=out,
        was_truncated=not complete,
        messages=dict(counts),
        bytes_read=extent.end,
        bytes_total=extent.size,
        last_log_time_ns=last_log_time,
    )

