"""The record button: an ``afcbench record --bench ID --out NAME.mcap`` child process.

SPEC §4 has no key to ask a recorder to start or stop, so the dashboard runs the
recorder itself, as any user would from a shell, and stops it with SIGINT (the
recorder then finishes the file). Whether this afcbench has a ``record`` command is
asked once, of ``afcbench record --help`` in a child process (the dashboard does not
import the CLI, which sits above it).
"""

from __future__ import annotations

import logging
import re
import signal
import subprocess
import sys
import threading
from collections.abc import Sequence
from pathlib import Path

__all__ = ["Recorder", "RecorderState", "recording_path"]

_log = logging.getLogger(__name__)

_NAME_RE = re.compile(r"^[A-Za-z0-9_.\-]+$")
_STOP_TIMEOUT_S = 10.0


def recording_path(name: str, *, directory: Path) -> Path:
    """``directory/NAME.mcap`` for a plain file name; raise ValueError for anything else."""
    name = name.strip()
    if name.endswith(".mcap"):
        name = name[: -len(".mcap")]
    if not name or not _NAME_RE.match(name) or name.startswith("."):
        raise ValueError(f"recording name {name!r}: use letters, digits, '.', '-' and '_' only")
    return directory / f"{name}.mcap"


class RecorderState:
    """What the status panel shows about recording."""

    UNKNOWN = "checking for `afcbench record` ..."
    UNAVAILABLE = "unavailable: this afcbench has no `record` command"
    IDLE = "idle"
    RECORDING = "recording"


class Recorder:
    """Starts and stops one ``afcbench record`` child at a time.

    ``extra_args`` go after ``record --bench ID --out F``: the scenario (for the file's
    metadata) and the zenoh flags the dashboard itself was given.
    """

    def __init__(
        self,
        *,
        bench: str,
        directory: Path,
        extra_args: Sequence[str] = (),
        command: Sequence[str] | None = None,
    ) -> None:
        self.bench = bench
        self.directory = directory
        self._extra_args = list(extra_args)
        self._command = list(command) if command is not None else [sys.executable, "-m", "afcbench.cli"]
        self._lock = threading.Lock()
        self._process: subprocess.Popen[bytes] | None = None
        self.path: Path | None = None
        self.last_error = ""
        self.available: bool | None = None
        self._probe = threading.Thread(target=self._check_available, name="recorder-probe", daemon=True)
        self._probe.start()

    def _check_available(self) -> None:
        try:
            result = subprocess.run(
                [*self._command, "record", "--help"],
                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=30,
            )
            self.available = result.returncode == 0
        except (OSError, subprocess.TimeoutExpired) as err:
            _log.warning("cannot check for `afcbench record`: %s", err)
            self.available = False

    def wait_checked(self, timeout_s: float = 30.0) -> bool | None:
        self._probe.join(timeout_s)
        return self.available

    @property
    def state(self) -> str:
        if self.available is None:
            return RecorderState.UNKNOWN
        if not self.available:
            return RecorderState.UNAVAILABLE
        with self._lock:
            process = self._process
        if process is not None and process.poll() is None:
            return RecorderState.RECORDING
        if process is not None and not self.last_error:  # it ended by itself
            self.last_error = f"the recorder exited by itself (code {process.returncode})"
        return RecorderState.IDLE

    @property
    def recording(self) -> bool:
        return self.state == RecorderState.RECORDING

    @property
    def size_bytes(self) -> int | None:
        path = self.path
        if path is None:
            return None
        try:
            return path.stat().st_size
        except OSError:
            return None

    def start(self, name: str) -> Path:
        """Start recording to ``directory/NAME.mcap``; raise RuntimeError/ValueError when it cannot."""
        if not self.available:
            raise RuntimeError(RecorderState.UNAVAILABLE)
        path = recording_path(name, directory=self.directory)
        with self._lock:
            if self._process is not None and self._process.poll() is None:
                raise RuntimeError(f"already recording to {self.path}")
            self.directory.mkdir(parents=True, exist_ok=True)
            argv = [*self._command, "record", "--bench", self.bench, "--out", str(path), *self._extra_args]
            _log.info("starting %s", " ".join(argv))
            # stderr is inherited: the recorder's messages go where the dashboard's go.
            self._process = subprocess.Popen(argv, stdin=subprocess.DEVNULL)
            self.path = path
            self.last_error = ""
        return path

    def stop(self) -> int | None:
        """Stop the recorder (SIGINT, then SIGKILL after 10 s); return its exit code."""
        with self._lock:
            process, self._process = self._process, None
        if process is None:
            return None
        if process.poll() is None:
            process.send_signal(signal.SIGINT)
            try:
                process.wait(timeout=_STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                _log.warning("the recorder (pid %d) did not stop in %.0f s; killing it", process.pid, _STOP_TIMEOUT_S)
                process.kill()
                process.wait()
        if process.returncode not in (0, -signal.SIGINT, 130):
            self.last_error = f"the recorder ended with exit code {process.returncode}"
            _log.warning("%s", self.last_error)
        return process.returncode

    def close(self) -> None:
        self.stop()
        self._probe.join(timeout=0.1)
