"""MCAP recordings (SPEC §6): write them, read them back (also when cut off mid-write)."""

from afcbench.recording.reader import Recording, TruncatedRecordingWarning, open_recording
from afcbench.recording.writer import RecordingWriter, versions

__all__ = [
    "Recording",
    "RecordingWriter",
    "TruncatedRecordingWarning",
    "open_recording",
    "versions",
]
