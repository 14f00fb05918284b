"""The DBC of afcbench (``afcbench/afcbench.dbc``) and the codec between its frames and
:class:`~afcbench.messages.PlantState` / :class:`~afcbench.messages.PlantCommand`.

The layout is cantools' reading of the shipped DBC (identifiers, start bits, lengths,
signedness, factor, offset, range; docs/can.md has the table), and cantools packs and
unpacks the bits. This module adds what a control loop needs around it:

- **Saturation, never wrap**: a value outside its signal's ``[minimum, maximum]`` is
  sent as the nearest limit and counted per signal in :attr:`CanCodec.saturated`
  (the first of each signal is logged). NaN or infinity cannot be sent: that raises
  :class:`CanCodecError`.
- **Exact decimals**: every factor is ``10**-k``, so a raw value is decoded as
  ``raw / 10**k``; a value with no more decimals than the resolution (2.0 V, 1.5 rad,
  t = 0.0075 s) comes back exactly.
- **A state is three frames** (``AFC_StateHead``, ``AFC_StatePosition``,
  ``AFC_StateTime``, sent in that order). :class:`StateAssembler` joins them: the head
  carries the full ``seq``, the other two ``seq`` modulo 16; a sample with a frame
  missing or from another sample is dropped (:class:`CanFrameError` ``incomplete``).
- **A command is one frame** (``AFC_Command``: ``u``, ``seq``) and carries no time: a
  command answers the state of the same ``seq``, so the receiver takes ``t`` from the
  states it sent or saw (:class:`SampleTimes`).
"""

from __future__ import annotations

import importlib.resources
import logging
import math
import threading
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import cantools
from cantools.database.can import Database
from cantools.database.can import Message as DbcMessage
from cantools.database.can import Signal as DbcSignal

from afcbench.errors import MessageError
from afcbench.messages import PlantCommand, PlantState

__all__ = [
    "COMMAND_FRAME",
    "CanCodec",
    "CanCodecError",
    "CanFrameError",
    "DBC_RESOURCE",
    "FrameLayout",
    "STATE_FRAMES",
    "SampleTimes",
    "SignalLayout",
    "StateAssembler",
    "StateFrames",
    "dbc_path",
    "load_database",
]

_log = logging.getLogger(__name__)

DBC_RESOURCE = "afcbench.dbc"
"""the DBC's name inside the ``afcbench`` package"""

COMMAND_FRAME = "AFC_Command"
STATE_FRAMES = ("AFC_StateHead", "AFC_StatePosition", "AFC_StateTime")
"""the frames of one state sample, in the order they are sent"""

_FRAME_BYTES = 8
_SEQ_CHECK_MODULO = 16


class CanCodecError(MessageError):
    """The DBC does not fit this codec, or a value cannot be encoded (NaN, infinity)."""


class CanFrameError(MessageError):
    """A received frame that cannot become a message; ``kind`` says why."""


def dbc_path() -> Path:
    """The shipped DBC as a file path (for CAN tools: ``cantools dump``, SavvyCAN, ...)."""
    return Path(str(importlib.resources.files("afcbench") / DBC_RESOURCE))


def load_database(path: Path | None = None) -> Database:
    """The DBC (the shipped one unless ``path``), read by cantools in strict mode."""
    path = dbc_path() if path is None else path
    try:
        database = cantools.database.load_file(str(path), database_format="dbc", strict=True)
    except (OSError, cantools.database.UnsupportedDatabaseFormatError, ValueError) as err:
        raise CanCodecError(f"cannot read the DBC {path}: {err}", kind="dbc") from err
    if not isinstance(database, Database):
        raise CanCodecError(f"{path} is not a CAN database", kind="dbc")
    return database


# -- one signal, one frame ---------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class SignalLayout:
    """One DBC signal: where its bits are, its scaling and its range."""

    name: str
    start: int
    length: int
    signed: bool
    scale: float
    offset: float
    minimum: float
    maximum: float
    decimals: int | None
    """k when the factor is exactly 10**-k (raw values are divided by 10**k), else None"""

    @property
    def integer(self) -> bool:
        """True for a plain count (factor 1, offset 0): decoded as an int."""
        return self.scale == 1 and self.offset == 0

    @property
    def resolution(self) -> float:
        return self.scale

    @classmethod
    def from_dbc(cls, message: DbcMessage, signal: DbcSignal) -> SignalLayout:
        where = f"{message.name}.{signal.name}"
        if signal.is_float or signal.is_multiplexer or signal.multiplexer_ids:
            raise CanCodecError(f"{where}: float and multiplexed signals are not supported", kind="dbc")
        if signal.start + signal.length > 8 * message.length:
            raise CanCodecError(f"{where}: bits {signal.start}..{signal.start + signal.length - 1} "
                                f"do not fit {message.length} bytes", kind="dbc")
        if signal.minimum is None or signal.maximum is None:
            raise CanCodecError(f"{where}: the DBC must give the signal's range [minimum|maximum]", kind="dbc")
        scale, offset = float(signal.scale), float(signal.offset)
        decimals = next((k for k in range(13) if 10.0 ** -k == scale), None)
        layout = cls(
            name=signal.name, start=signal.start, length=signal.length, signed=signal.is_signed,
            scale=scale, offset=offset, minimum=float(signal.minimum), maximum=float(signal.maximum),
            decimals=decimals,
        )
        low, high = layout.raw_limits
        if layout.to_raw(layout.minimum) < low or layout.to_raw(layout.maximum) > high:
            raise CanCodecError(f"{where}: the range [{signal.minimum}, {signal.maximum}] does not fit "
                                f"{signal.length} {'signed' if signal.is_signed else 'unsigned'} bits", kind="dbc")
        return layout

    @property
    def raw_limits(self) -> tuple[int, int]:
        """The raw values the signal's bits can hold."""
        if self.signed:
            return -(1 << (self.length - 1)), (1 << (self.length - 1)) - 1
        return 0, (1 << self.length) - 1

    def to_raw(self, value: float) -> int:
        """The raw value of an in-range physical value (no clamping)."""
        if isinstance(value, int) and self.integer:
            return value
        if self.decimals is not None:
            return round((value - self.offset) * 10**self.decimals)
        return round((value - self.offset) / self.scale)

    def from_raw(self, raw: int) -> float | int:
        if self.integer:
            return raw
        if self.decimals is not None:
            return raw / 10**self.decimals + self.offset
        return raw * self.scale + self.offset


class FrameLayout:
    """One DBC frame: its identifier, its signals, and cantools' packer for raw values."""

    __slots__ = ("frame_id", "name", "signals", "_message")

    def __init__(self, message: DbcMessage) -> None:
        if message.is_extended_frame or message.is_fd or message.length != _FRAME_BYTES:
            raise CanCodecError(f"{message.name}: expected a classical CAN frame with a standard "
                                f"identifier and {_FRAME_BYTES} bytes", kind="dbc")
        self.frame_id: int = message.frame_id
        self.name: str = message.name
        self.signals: dict[str, SignalLayout] = {s.name: SignalLayout.from_dbc(message, s) for s in message.signals}
        self._message = message

    def pack_raw(self, raw: Mapping[str, int]) -> bytes:
        """The 8 data bytes of raw signal values, every one given and within its bits."""
        return bytes(self._message.encode(raw, scaling=False, padding=False, strict=False))

    def unpack_raw(self, data: bytes | bytearray) -> dict[str, int]:
        """The raw signal values of 8 data bytes."""
        return self._message.decode(data, decode_choices=False, scaling=False)  # type: ignore[return-value]

    def unpack(self, data: bytes | bytearray) -> dict[str, float | int]:
        """The physical signal values of 8 data bytes."""
        signals = self.signals
        return {name: signals[name].from_raw(raw) for name, raw in self.unpack_raw(data).items()}


# -- saturation ----------------------------------------------------------------------------


class _Saturations:
    """Values sent as their signal's limit, by signal; the first of each is logged."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._counts: dict[str, int] = {}

    def clamp(self, signal: SignalLayout, value: float) -> int:
        if not math.isfinite(value):
            raise CanCodecError(f"{signal.name} = {value} cannot be sent: not finite", kind="not-finite")
        if signal.minimum <= value <= signal.maximum:
            return signal.to_raw(value)
        limit = signal.minimum if value < signal.minimum else signal.maximum
        with self._lock:
            count = self._counts.get(signal.name, 0) + 1
            self._counts[signal.name] = count
        if count == 1:
            _log.warning("CAN: %s = %.9g is outside [%.9g, %.9g]: sent as %.9g (saturated, counted; "
                         "further saturations of %s are counted silently)",
                         signal.name, value, signal.minimum, signal.maximum, limit, signal.name)
        return signal.to_raw(limit)

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counts)


# -- the codec -------------------------------------------------------------------------------


class StateFrames(NamedTuple):
    """The frames of one state, and the ``seq`` and ``t`` a receiver will decode from them."""

    frames: tuple[tuple[int, bytes], ...]
    seq: int
    t: float


class CanCodec:
    """PlantState / PlantCommand <-> frames of the DBC (the shipped one by default)."""

    def __init__(self, database: Database | None = None) -> None:
        database = load_database() if database is None else database
        try:
            self.command = FrameLayout(database.get_message_by_name(COMMAND_FRAME))
            head, position, time = (FrameLayout(database.get_message_by_name(n)) for n in STATE_FRAMES)
        except KeyError as err:
            raise CanCodecError(f"the DBC lacks the frame {err}", kind="dbc") from err
        self.head, self.position, self.time = head, position, time
        self.state_frames: tuple[FrameLayout, ...] = (head, position, time)
        self.frames: dict[int, FrameLayout] = {f.frame_id: f for f in (self.command, *self.state_frames)}
        if len(self.frames) != 4:
            raise CanCodecError("the DBC's command and state frames must have distinct identifiers", kind="dbc")
        self.command_id: int = self.command.frame_id
        self.state_ids: tuple[int, ...] = tuple(f.frame_id for f in self.state_frames)
        expected = {
            self.command: {"u", "seq"}, head: {"seq", "velocity"},
            position: {"position", "friction_force", "seq_check"},
            time: {"t", "friction_level", "stuck", "seq_check"},
        }
        for frame, names in expected.items():
            if set(frame.signals) != names:
                raise CanCodecError(f"{frame.name} must hold the signals {sorted(names)}, "
                                    f"has {sorted(frame.signals)}", kind="dbc")
        self._saturations = _Saturations()
        c, h, p, t = self.command.signals, head.signals, position.signals, time.signals
        self._u, self._command_seq = c["u"], c["seq"]
        self._seq, self._velocity = h["seq"], h["velocity"]
        self._position, self._force = p["position"], p["friction_force"]
        self._t, self._level = t["t"], t["friction_level"]

    @property
    def saturated(self) -> Mapping[str, int]:
        """Values sent as their signal's limit, by signal name."""
        return self._saturations.snapshot()

    @property
    def saturated_total(self) -> int:
        return sum(self._saturations.snapshot().values())

    def encode_command(self, command: PlantCommand) -> tuple[int, bytes]:
        clamp = self._saturations.clamp
        raw = {"u": clamp(self._u, command.u), "seq": clamp(self._command_seq, command.seq)}
        return self.command_id, self.command.pack_raw(raw)

    def decode_command(self, data: bytes | bytearray) -> tuple[float, int]:
        """``(u, seq)`` of a command frame's data."""
        raw = self.command.unpack_raw(data)
        return self._u.from_raw(raw["u"]), raw["seq"]

    def encode_state(self, state: PlantState) -> StateFrames:
        clamp = self._saturations.clamp
        seq = clamp(self._seq, state.seq)
        check = seq % _SEQ_CHECK_MODULO
        t = clamp(self._t, state.t)
        frames = (
            (self.head.frame_id, self.head.pack_raw({"seq": seq, "velocity": clamp(self._velocity, state.velocity)})),
            (self.position.frame_id, self.position.pack_raw({
                "position": clamp(self._position, state.position),
                "friction_force": clamp(self._force, state.friction_force), "seq_check": check,
            })),
            (self.time.frame_id, self.time.pack_raw({
                "t": t, "friction_level": clamp(self._level, state.friction_level),
                "stuck": 1 if state.stuck else 0, "seq_check": check,
            })),
        )
        return StateFrames(frames=frames, seq=seq, t=float(self._t.from_raw(t)))

    def assembler(self) -> StateAssembler:
        return StateAssembler(self)


class StateAssembler:
    """Joins the three frames of a state sample into PlantState fields (one reader thread)."""

    __slots__ = ("_codec", "_head", "_position")

    def __init__(self, codec: CanCodec) -> None:
        self._codec = codec
        self._head: dict[str, float | int] | None = None
        self._position: dict[str, float | int] | None = None

    def feed(self, frame_id: int, data: bytes | bytearray) -> dict[str, Any] | None:
        """The sample's fields once its last frame came, else None; raises
        :class:`CanFrameError` (``incomplete``) for a sample that cannot be completed."""
        codec = self._codec
        if frame_id == codec.head.frame_id:
            previous, self._head, self._position = self._head, codec.head.unpack(data), None
            if previous is not None:
                raise CanFrameError(f"state sample {previous['seq']} lacks its frames 2-3 "
                                    f"(a new sample {self._head['seq']} started)", kind="incomplete")
            return None
        head = self._head
        if frame_id == codec.position.frame_id:
            position = codec.position.unpack(data)
            if head is None or self._position is not None or position["seq_check"] != head["seq"] % _SEQ_CHECK_MODULO:
                self._head = self._position = None
                raise CanFrameError("AFC_StatePosition does not follow the head of its sample", kind="incomplete")
            self._position = position
            return None
        if frame_id == codec.time.frame_id:
            position, self._head, self._position = self._position, None, None
            time = codec.time.unpack(data)
            if head is None or position is None or time["seq_check"] != head["seq"] % _SEQ_CHECK_MODULO:
                raise CanFrameError("AFC_StateTime does not complete a sample", kind="incomplete")
            return {
                "t": time["t"], "position": position["position"], "velocity": head["velocity"],
                "friction_level": time["friction_level"], "friction_force": position["friction_force"],
                "stuck": time["stuck"] == 1, "seq": head["seq"],
            }
        raise CanFrameError(f"0x{frame_id:03X} is not a state frame", kind="unknown-id")


class SampleTimes:
    """``t`` of the last ``capacity`` states by ``seq``: the time of a command's sample."""

    __slots__ = ("_capacity", "_seqs", "_times", "_lock")

    def __init__(self, capacity: int = 4096) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self._capacity = capacity
        self._seqs = [-1] * capacity
        self._times = [0.0] * capacity
        self._lock = threading.Lock()

    def record(self, seq: int, t: float) -> None:
        index = seq % self._capacity
        with self._lock:
            self._seqs[index] = seq
            self._times[index] = t

    def lookup(self, seq: int) -> float | None:
        index = seq % self._capacity
        with self._lock:
            return self._times[index] if self._seqs[index] == seq else None
