"""A one-line progress bar on stderr, shown only on a terminal."""

from __future__ import annotations

import sys
import time
from typing import TextIO

__all__ = ["ProgressBar"]


class ProgressBar:
    """``bar(label, fraction)`` redraws at most 10 times a second; silent when not a TTY."""

    def __init__(self, *, stream: TextIO | None = None, enabled: bool | None = None, width: int = 30) -> None:
        self._stream = stream or sys.stderr
        self._enabled = self._stream.isatty() if enabled is None else enabled
        self._width = width
        self._last = 0.0
        self._label = ""

    def __call__(self, label: str, fraction: float) -> None:
        if not self._enabled:
            return
        now = time.monotonic()
        if fraction < 1.0 and now - self._last < 0.1 and label == self._label:
            return
        self._last = now
        self._label = label
        filled = int(round(self._width * min(max(fraction, 0.0), 1.0)))
        bar = "#" * filled + "-" * (self._width - filled)
        end = "\n" if fraction >= 1.0 else ""
        self._stream.write(f"\r{label[:28]:<28} [{bar}] {100 * fraction:5.1f}%{end}")
        self._stream.flush()
