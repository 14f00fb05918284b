"""The dashboard's controls: the brake, the controller's parameters, the reference, recording.

Every control ends in :meth:`SupervisoryChannel.put` of a :mod:`afcbench.messages`
struct — the same validated put any client makes; there is no other way in. The GUI
handles live on the server, not per client, so every browser sees (and moves) the
same controls.

Setting a handle's value from Python also fires its ``on_update`` (with
``event.client is None``); the callbacks below act only on a browser's changes, so the
dashboard echoing the bench's state into a widget never turns into a put.
"""

from __future__ import annotations

import logging
import threading
import time
from datetime import datetime
from typing import Any

import viser

from afcbench.errors import AfcbenchError
from afcbench.link.zenoh import SupervisoryChannel
from afcbench.messages import SCHEMES, FrictionPut, ParamsPut, ReferencePut
from afcbench.scenario import Scenario

from dashboard.programmes import (
    FrictionPreset,
    ReferenceKind,
    ReferenceProgramme,
    friction_range,
    reference_programme,
)
from dashboard.recorder import Recorder, RecorderState
from dashboard.state import BenchModel

__all__ = ["Controls", "FRICTION_LABEL"]

_log = logging.getLogger(__name__)

FRICTION_LABEL = "Friction kc"
_SYNC_QUIET_S = 1.0
"""A widget follows a change of the bench only this long after the last change in a browser."""
_RECONCILE_S = 5.0
"""... and shows the bench's value, whatever it is, this long after it."""


class _FrictionProgramme:
    """Plays ``(seconds from start, level)`` steps; :meth:`due` returns the levels now due."""

    def __init__(self, steps: tuple[tuple[float, float], ...], *, start: float) -> None:
        self._steps = list(steps)
        self._start = start
        self._next = 0

    def due(self, now: float) -> list[float]:
        levels = []
        while self._next < len(self._steps) and now - self._start >= self._steps[self._next][0]:
            levels.append(self._steps[self._next][1])
            self._next += 1
        return levels

    @property
    def finished(self) -> bool:
        return self._next >= len(self._steps)

    def describe(self, now: float) -> str:
        elapsed = now - self._start
        parts = [
            f"**{level:g}**" if i == self._next - 1 else f"{level:g}"
            for i, (_, level) in enumerate(self._steps)
        ]
        return f"programme {' → '.join(parts)} at t = {elapsed:.1f} s"


class Controls:
    """Builds the control folders on ``server.gui`` and turns browser input into puts."""

    def __init__(
        self,
        server: viser.ViserServer,
        *,
        channel: SupervisoryChannel,
        model: BenchModel,
        scenario: Scenario,
        recorder: Recorder,
    ) -> None:
        self._channel = channel
        self._model = model
        self._scenario = scenario
        self._recorder = recorder
        self._range = friction_range(scenario.plant.model)
        self._lock = threading.Lock()
        self._programme: _FrictionProgramme | None = None
        self._reference: ReferenceProgramme | None = None
        self._reference_put_at = 0.0
        self._paused = False
        self._last_browser_change: dict[str, float] = {}
        self._seen_level: float | None = None
        self._seen_scheme: str | None = None
        gui = server.gui
        controller = scenario.controller
        kc0 = scenario.friction.kc[0][1]

        with gui.add_folder("Brake (friction)"):
            self.friction = gui.add_slider(
                FRICTION_LABEL, min=0.0, max=self._range.maximum, step=self._range.step,
                initial_value=min(kc0, self._range.maximum),
                hint=f"The brake lever: the emulator's Coulomb level kc, {self._range.unit}.",
            )
            self.preset = gui.add_button_group("Preset", [p.value for p in FrictionPreset])
            self.programme_status = gui.add_markdown("")
        with gui.add_folder("Controller"):
            self.scheme = gui.add_dropdown("Scheme", SCHEMES, initial_value=controller.scheme)
            self.P = gui.add_number("P", controller.P, min=0.0, step=0.01, hint="adaptation gain (eq. 10)")
            self.lambda_ = gui.add_number("lambda", controller.lambda_, min=0.01, step=0.1,
                                          hint="lambda of the update law (eq. 10)")
            self.epsilon = gui.add_number("epsilon", controller.epsilon, min=0.0, step=0.001,
                                          hint="dead zone of Algorithm 1, rad")
        with gui.add_folder("Reference"):
            self.reference_kind = gui.add_dropdown(
                "Programme", [k.value for k in ReferenceKind], initial_value=ReferenceKind.SCENARIO.value,
            )
            self.amplitude = gui.add_number("Amplitude [rad]", 1.0, min=0.01, step=0.05)
            self.speed = gui.add_number("Speed [rad/s]", 0.5, min=0.01, step=0.05,
                                        hint="ramp speed; steps dwell 2A/speed; the sine peaks at this speed")
            self.pause = gui.add_button("Pause (hold here)", hint="hold the reference where it is now; "
                                        "Resume restarts the selected programme")
        with gui.add_folder("Recording"):
            self.record_name = gui.add_text("File name", datetime.now().strftime("run-%Y%m%d-%H%M%S"))
            self.record = gui.add_button("Start recording", disabled=True)
            self.record_status = gui.add_markdown(f"_{RecorderState.UNKNOWN}_")
        self.message = gui.add_markdown("")

        self.friction.on_update(self._on_friction)
        self.preset.on_click(self._on_preset)
        self.scheme.on_update(self._on_scheme)
        for handle, name in ((self.P, "P"), (self.lambda_, "lambda_"), (self.epsilon, "epsilon")):
            handle.on_update(self._param_callback(name))
        self.reference_kind.on_update(self._on_reference_change)
        self.amplitude.on_update(self._on_reference_change)
        self.speed.on_update(self._on_reference_change)
        self.pause.on_click(self._on_pause)
        self.record.on_click(self._on_record)

    # -- puts ---------------------------------------------------------------------------

    def _put(self, message: FrictionPut | ParamsPut | ReferencePut, what: str) -> bool:
        try:
            self._channel.put(message)
        except (AfcbenchError, ValueError) as err:
            self.message.content = f"⚠ {what}: {err}"
            _log.warning("%s: %s", what, err)
            return False
        self.message.content = ""
        return True

    def _browser(self, event: viser.GuiEvent[Any], name: str) -> bool:
        """True for a change made in a browser (and remember when it was made)."""
        if event.client is None:
            return False
        self._last_browser_change[name] = time.monotonic()
        return True

    def _on_friction(self, event: viser.GuiEvent[Any]) -> None:
        if not self._browser(event, "friction"):
            return
        with self._lock:
            self._programme = None
        self.programme_status.content = ""
        self._put(FrictionPut(friction_level=float(self.friction.value)), "friction level")

    def _on_preset(self, event: viser.GuiEvent[Any]) -> None:
        if not self._browser(event, "friction"):
            return
        preset = FrictionPreset(event.target.value)
        if preset is FrictionPreset.PROGRAMME:
            with self._lock:
                self._programme = _FrictionProgramme(self._range.programme(), start=time.monotonic())
            self.tick()
            return
        with self._lock:
            self._programme = None
        self.programme_status.content = ""
        level = self._range.preset(preset)
        if self._put(FrictionPut(friction_level=level), f"friction preset {preset.value}"):
            self.friction.value = level

    def _on_scheme(self, event: viser.GuiEvent[Any]) -> None:
        if self._browser(event, "scheme"):
            self._put(ParamsPut(scheme=self.scheme.value), "scheme")

    def _param_callback(self, name: str) -> Any:
        handle = {"P": self.P, "lambda_": self.lambda_, "epsilon": self.epsilon}[name]
        label = "lambda" if name == "lambda_" else name

        def on_update(event: viser.GuiEvent[Any]) -> None:
            if self._browser(event, name):
                self._put(ParamsPut(**{name: float(handle.value)}), label)

        return on_update

    def _current_reference(self) -> float:
        telemetry = self._model.telemetry
        if telemetry is not None:
            return telemetry.reference
        state = self._model.state
        return state.position if state is not None else 0.0

    def _send_reference(self) -> None:
        kind = ReferenceKind(self.reference_kind.value)
        try:
            programme = reference_programme(
                kind, amplitude=float(self.amplitude.value), speed=float(self.speed.value),
                hold_at=self._current_reference(), scenario=self._scenario,
            )
        except ValueError as err:
            self.message.content = f"⚠ reference: {err}"
            return
        if self._put(ReferencePut(points=list(programme.points)), f"reference {kind.value}"):
            with self._lock:
                self._reference = programme
                self._reference_put_at = time.monotonic()
                self._paused = False
            self.pause.label = "Pause (hold here)"

    def _on_reference_change(self, event: viser.GuiEvent[Any]) -> None:
        if self._browser(event, "reference"):
            self._send_reference()

    def _on_pause(self, event: viser.GuiEvent[Any]) -> None:
        if event.client is None:
            return
        if self._paused:
            self._send_reference()
            return
        hold = reference_programme(ReferenceKind.HOLD, amplitude=1.0, speed=1.0, hold_at=self._current_reference())
        if self._put(ReferencePut(points=list(hold.points)), "pause"):
            with self._lock:
                self._paused = True
                self._reference = None
            self.pause.label = "Resume"

    def _on_record(self, event: viser.GuiEvent[Any]) -> None:
        if event.client is None:
            return
        if self._recorder.recording:
            self._recorder.stop()
            self.record_name.value = datetime.now().strftime("run-%Y%m%d-%H%M%S")
        else:
            try:
                path = self._recorder.start(self.record_name.value)
            except (RuntimeError, ValueError, OSError) as err:
                self.message.content = f"⚠ recording: {err}"
                return
            self.message.content = f"recording to `{path}`"
        self._refresh_recording()

    # -- the refresh thread, ~20 Hz --------------------------------------------------------

    def tick(self) -> None:
        """Play the friction programme, renew a periodic reference, mirror the bench's state."""
        now = time.monotonic()
        with self._lock:
            programme = self._programme
            reference = self._reference
            reference_due = reference is not None and reference.period_s is not None and (
                now - self._reference_put_at >= reference.period_s
            )
        if programme is not None:
            for level in programme.due(now):
                if self._put(FrictionPut(friction_level=level), "friction programme"):
                    self.friction.value = min(level, self._range.maximum)
            _assign(self.programme_status, "content",
                    programme.describe(now) + (" (done)" if programme.finished else ""))
            if programme.finished:
                with self._lock:
                    if self._programme is programme:
                        self._programme = None
        if reference_due:
            self._send_reference()
        self._mirror_bench()
        self._refresh_recording()

    def _quiet(self, name: str, now: float, seconds: float = _SYNC_QUIET_S) -> bool:
        return now - self._last_browser_change.get(name, -1e9) > seconds

    def _mirror_bench(self) -> None:
        """Show what the bench reports when it changes (another client put something).

        A widget follows the bench when the bench's value *changes*, a second after the
        last change made in a browser here; a difference that lasts (a put that was
        refused) is reconciled after ``_RECONCILE_S``. Following every difference at
        once would snap the slider back while a put is still on its way.
        """
        now = time.monotonic()
        state = self._model.state
        if state is not None:
            level = min(state.friction_level, self._range.maximum)
            changed = level != self._seen_level
            self._seen_level = level
            differs = abs(level - float(self.friction.value)) > 1e-9
            if differs and ((changed and self._quiet("friction", now)) or self._quiet("friction", now, _RECONCILE_S)):
                self.friction.value = level
        telemetry = self._model.telemetry
        if telemetry is not None and telemetry.scheme in SCHEMES:
            changed = telemetry.scheme != self._seen_scheme
            self._seen_scheme = telemetry.scheme
            differs = telemetry.scheme != self.scheme.value
            if differs and ((changed and self._quiet("scheme", now)) or self._quiet("scheme", now, _RECONCILE_S)):
                self.scheme.value = telemetry.scheme

    def _refresh_recording(self) -> None:
        state = self._recorder.state
        available = bool(self._recorder.available)
        recording = state == RecorderState.RECORDING
        _assign(self.record, "disabled", not available)
        _assign(self.record, "label", "Stop recording" if recording else "Start recording")
        _assign(self.record_name, "disabled", recording or not available)
        if recording:
            size = self._recorder.size_bytes
            text = f"● recording `{self._recorder.path}` — {_human_size(size)}"
        elif self._recorder.available is None:
            text = f"_{state}_"
        elif not available:
            text = f"_{state}_ — start one from a shell: `afcbench record --bench {self._recorder.bench} --out F.mcap`"
        else:
            last = self._recorder.path
            text = "idle" + (f" — last: `{last}` ({_human_size(self._recorder.size_bytes)})" if last else "")
            if self._recorder.last_error:
                text += f" ⚠ {self._recorder.last_error}"
        _assign(self.record_status, "content", text)

    @property
    def recording_text(self) -> str:
        return self.record_status.content


def _assign(handle: Any, name: str, value: Any) -> None:
    """Set a handle's property only when it changes (each assignment is a message to every browser)."""
    if getattr(handle, name) != value:
        setattr(handle, name, value)


def _human_size(size: int | None) -> str:
    if size is None:
        return "no file yet"
    if size < 1024:
        return f"{size} B"
    value = float(size)
    for unit in ("KiB", "MiB", "GiB"):
        value /= 1024.0
        if value < 1024.0 or unit == "GiB":
            break
    return f"{value:.1f} {unit}"
