"""Raw CAN frames to a log file that CAN tools open (``afcbench export --can-log F.asc``).

``.asc`` (Vector ASCII) and ``.blf`` (Vector binary logging format) are written with
python-can's own writers (:class:`can.ASCWriter`, :class:`can.BLFWriter`), so what
python-can, CANalyzer, SavvyCAN or ``cantools`` read back is python-can's format, not ours.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import can

from afcbench.errors import RecordingError
from afcbench.messages import CanFrame

__all__ = ["CAN_LOG_SUFFIXES", "to_can_message", "write_can_log"]

CAN_LOG_SUFFIXES = (".asc", ".blf")


def to_can_message(frame: CanFrame) -> can.Message:
    """The python-can message of a recorded :class:`CanFrame`."""
    return can.Message(
        timestamp=frame.timestamp, arbitration_id=frame.id, is_extended_id=frame.extended,
        is_remote_frame=frame.remote, is_error_frame=frame.error, is_fd=frame.fd,
        dlc=frame.dlc, data=bytes.fromhex(frame.data), check=False,  # channel None: the log's channel 1
    )


def write_can_log(frames: Iterable[CanFrame], path: Path | str) -> int:
    """Write ``frames`` (in order) to ``path`` (``.asc`` or ``.blf``); return how many."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in CAN_LOG_SUFFIXES:
        raise RecordingError(f"--can-log {path}: the file must end in .asc or .blf, not {path.suffix or 'nothing'!r}")
    try:
        writer: can.io.generic.MessageWriter = can.ASCWriter(path) if suffix == ".asc" else can.BLFWriter(path)
    except OSError as err:
        raise RecordingError(f"--can-log {path}: cannot write it: {err}") from err
    count = 0
    try:
        for frame in frames:
            writer.on_message_received(to_can_message(frame))
            count += 1
    except (OSError, ValueError) as err:
        raise RecordingError(f"--can-log {path}: writing frame {count} failed: {err}") from err
    finally:
        writer.stop()
    return count
