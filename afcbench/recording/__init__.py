"""MCAP recordings (SPEC §6): write them, read them back (also when cut off mid-write),
record a live bench, recover, replay, compare and export them (docs/recording.md).

The live parts (recorder, replay) need zenoh and are imported on first use, so that code
which only writes or reads files does not load it.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from afcbench.recording.reader import (
    Recording,
    RecordExtent,
    TruncatedRecordingWarning,
    iter_records,
    open_recording,
)
from afcbench.recording.writer import RecordingWriter, versions

if TYPE_CHECKING:
    from afcbench.recording.compare import Comparison, RunMetrics, compare_runs, metrics_of
    from afcbench.recording.export import export_csv
    from afcbench.recording.recorder import Recorder, RecorderOptions, RecordingSummary
    from afcbench.recording.recover import RecoveryResult, recover
    from afcbench.recording.replay import ReplayRefused, ReplaySummary, replay
    from afcbench.recording.split import SplitWriter, parse_size
    from afcbench.recording.trigger import Trigger, TriggerError, parse_trigger
    from afcbench.recording.window import TriggeredSink

__all__ = [
    "Comparison",
    "Recorder",
    "RecorderOptions",
    "Recording",
    "RecordingSummary",
    "RecordingWriter",
    "RecordExtent",
    "RecoveryResult",
    "ReplayRefused",
    "ReplaySummary",
    "RunMetrics",
    "SplitWriter",
    "Trigger",
    "TriggerError",
    "TriggeredSink",
    "TruncatedRecordingWarning",
    "compare_runs",
    "export_csv",
    "iter_records",
    "metrics_of",
    "open_recording",
    "parse_size",
    "parse_trigger",
    "recover",
    "replay",
    "versions",
]

_LAZY = {
    "Comparison": "compare",
    "RunMetrics": "compare",
    "compare_runs": "compare",
    "metrics_of": "compare",
    "export_csv": "export",
    "Recorder": "recorder",
    "RecorderOptions": "recorder",
    "RecordingSummary": "recorder",
    "RecoveryResult": "recover",
    "recover": "recover",
    "ReplayRefused": "replay",
    "ReplaySummary": "replay",
    "replay": "replay",
    "SplitWriter": "split",
    "parse_size": "split",
    "Trigger": "trigger",
    "TriggerError": "trigger",
    "parse_trigger": "trigger",
    "TriggeredSink": "window",
}


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"afcbench.recording.{module}"), name)
