"""The DBC of afcbench (``afcbench/afcbench.dbc``) and the codec between its frames and
:class:`~afcbench.messages.PlantState` / :class:`~afcbench.messages.PlantCommand`.

The layout is cantools' reading of the shipped DBC (identifiers, start bits, lengths,
signedness, factor, offset, range; docs/can.md has the table); cantools unpacks received
frames, and a small packer built from its layout packs sent ones (see
:meth:`FrameLayout.pack_raw`). This module adds what a control loop needs around it:

- **Saturation, never wrap**: a value outside its signal's ``[minimum, maximum]`` is
  sent as the nearest limit and counted per signal in :attr:`CanCodec.saturated`
  (the first of each signal is logged). NaN or infinity cannot be sent: that raises
  :class:`CanCodecError`.
- **Exact decimals**: every factor is ``10**-k``, so a raw value is decoded as
  ``raw / 10**k``; a value with no more decimals than the resolution (2.0 V, 1.5 rad,
  t = 0.0075 s) comes back exactly.
- **A message is several frames**, sent in identifier order: a state three
  (``AFC_StateHead``, ``AFC_StatePosition``, ``AFC_StateTime``), a command two
  (``AFC_Command``, ``AFC_CommandTime``). The first carries the full ``seq``, the others
  ``seq`` modulo 16; :class:`FrameAssembler` joins them and drops a message with a frame
  missing or from another message (:class:`CanFrameError` ``incomplete``).
"""

from __future__ import annotations

import importlib.resources
import logging
import math
import threading
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cantools
import msgspec
from cantools.database.can import Database
from cantools.database.can import Message as DbcMessage
from cantools.database.can import Signal as DbcSignal

from afcbench.errors import MessageError
from afcbench.messages import PlantCommand, PlantState

__all__ = [
    "COMMAND_FRAMES",
    "DBC_RESOURCE",
    "STATE_FRAMES",
    "CanCodec",
    "CanCodecError",
    "CanFrameError",
    "FrameAssembler",
    "FrameLayout",
    "MessageFrames",
    "SignalLayout",
    "dbc_path",
    "load_database",
]

_log = logging.getLogger(__name__)

DBC_RESOURCE = "afcbench.dbc"
"""the DBC's name inside the ``afcbench`` package"""

COMMAND_FRAMES = ("AFC_Command", "AFC_CommandTime")
"""the frames of one command, in the order they are sent"""
STATE_FRAMES = ("AFC_StateHead", "AFC_StatePosition", "AFC_StateTime")
"""the frames of one state sample, in the order they are sent"""

_FRAME_BYTES = 8
_SEQ_CHECK = "seq_check"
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
    """One DBC frame: its identifier, its signals, a packer and cantools' unpacker."""

    __slots__ = ("_message", "_packing", "frame_id", "name", "signals")

    def __init__(self, message: DbcMessage) -> None:
        if message.is_extended_frame or message.is_fd or message.length != _FRAME_BYTES:
            raise CanCodecError(f"{message.name}: expected a classical CAN frame with a standard "
                                f"identifier and {_FRAME_BYTES} bytes", kind="dbc")
        if any(s.byte_order != "little_endian" for s in message.signals):
            raise CanCodecError(f"{message.name}: the packer handles little-endian (Intel) signals only", kind="dbc")
        self.frame_id: int = message.frame_id
        self.name: str = message.name
        self.signals: dict[str, SignalLayout] = {s.name: SignalLayout.from_dbc(message, s) for s in message.signals}
        self._message = message
        self._packing = tuple((s.name, s.start, (1 << s.length) - 1) for s in self.signals.values())

    def pack_raw(self, raw: Mapping[str, int]) -> bytes:
        """The 8 data bytes of raw signal values, every one given and within its bits.

        Packed here rather than by ``cantools.Message.encode``: the same bits (the tests
        compare the two over every signal's range) for a quarter of the time (measured
        1.3 us against 5-8 us per frame on the project's 2-core machine).
        """
        word = 0
        for name, start, mask in self._packing:
            word |= (raw[name] & mask) << start
        return word.to_bytes(_FRAME_BYTES, "little")

    def unpack_raw(self, data: bytes | bytearray) -> dict[str, int]:
        """The raw signal values of 8 data bytes."""
        return self._message.decode(bytes(data), decode_choices=False, scaling=False)  # type: ignore[return-value]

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


# -- messages of several frames ---------------------------------------------------------


class MessageFrames:
    """The frames one message travels in, in the order they are sent: the first carries the
    full ``seq``, each other one ``seq_check`` (``seq`` modulo 16). The signals are named
    after the message's fields."""

    __slots__ = ("_bools", "cls", "frames", "ids")

    def __init__(self, cls: type[PlantState | PlantCommand], frames: Sequence[FrameLayout]) -> None:
        self.cls = cls
        self.frames = tuple(frames)
        self.ids = tuple(f.frame_id for f in self.frames)
        names = " + ".join(f.name for f in self.frames)
        carried = set().union(*(f.signals for f in self.frames)) - {_SEQ_CHECK}
        if carried != set(cls.__struct_fields__):
            raise CanCodecError(f"{names} must carry exactly the fields of {cls.__name__} "
                                f"{sorted(cls.__struct_fields__)}, carry {sorted(carried)}", kind="dbc")
        if "seq" not in self.frames[0].signals or any(_SEQ_CHECK not in f.signals for f in self.frames[1:]):
            raise CanCodecError(f"{names}: the first frame must carry seq, every other one {_SEQ_CHECK}", kind="dbc")
        self._bools = frozenset(f.name for f in msgspec.structs.fields(cls) if f.type is bool)

    def encode(self, message: PlantState | PlantCommand, saturations: _Saturations) -> tuple[tuple[int, bytes], ...]:
        clamp = saturations.clamp
        seq = clamp(self.frames[0].signals["seq"], message.seq)
        frames = []
        for frame in self.frames:
            raw: dict[str, int] = {}
            for name, signal in frame.signals.items():
                if name == "seq":
                    raw[name] = seq
                elif name == _SEQ_CHECK:
                    raw[name] = seq % _SEQ_CHECK_MODULO
                elif name in self._bools:
                    raw[name] = 1 if getattr(message, name) else 0
                else:
                    raw[name] = clamp(signal, getattr(message, name))
            frames.append((frame.frame_id, frame.pack_raw(raw)))
        return tuple(frames)

    def assembler(self) -> FrameAssembler:
        return FrameAssembler(self)


class FrameAssembler:
    """Joins the frames of one message into its fields; fed by one reader thread."""

    __slots__ = ("_index", "_layout", "_parts")

    def __init__(self, layout: MessageFrames) -> None:
        self._layout = layout
        self._index = {frame_id: i for i, frame_id in enumerate(layout.ids)}
        self._parts: list[dict[str, float | int]] = []

    def feed(self, frame_id: int, data: bytes | bytearray) -> dict[str, Any] | None:
        """The message's fields once its last frame came, else None; raises
        :class:`CanFrameError` (``incomplete``) for a message that cannot be completed."""
        layout = self._layout
        index = self._index.get(frame_id)
        if index is None:
            raise CanFrameError(f"0x{frame_id:03X} is not a frame of {layout.cls.__name__}", kind="unknown-id")
        values = layout.frames[index].unpack(data)
        parts = self._parts
        if index == 0:
            self._parts = [values]
            if parts:
                raise CanFrameError(f"{layout.cls.__name__} {parts[0]['seq']} lacks frames "
                                    f"(the next one, {values['seq']}, started)", kind="incomplete")
        elif len(parts) != index or values[_SEQ_CHECK] != parts[0]["seq"] % _SEQ_CHECK_MODULO:
            self._parts = []
            raise CanFrameError(f"{layout.frames[index].name} does not follow the frames of its "
                                f"{layout.cls.__name__}", kind="incomplete")
        else:
            parts.append(values)
        if len(self._parts) < len(layout.frames):
            return None
        fields: dict[str, Any] = {}
        for part in self._parts:
            fields.update(part)
        self._parts = []
        del fields[_SEQ_CHECK]
        for name in layout._bools:
            fields[name] = fields[name] == 1
        return fields


# -- the codec -------------------------------------------------------------------------------


class CanCodec:
    """PlantState / PlantCommand <-> frames of the DBC (the shipped one by default)."""

    def __init__(self, database: Database | None = None) -> None:
        database = load_database() if database is None else database
        try:
            self.command = MessageFrames(PlantCommand, [FrameLayout(database.get_message_by_name(n))
                                                        for n in COMMAND_FRAMES])
            self.state = MessageFrames(PlantState, [FrameLayout(database.get_message_by_name(n))
                                                    for n in STATE_FRAMES])
        except KeyError as err:
            raise CanCodecError(f"the DBC lacks the frame {err}", kind="dbc") from err
        self.frames: dict[int, FrameLayout] = {f.frame_id: f for f in (*self.command.frames, *self.state.frames)}
        if len(self.frames) != len(COMMAND_FRAMES) + len(STATE_FRAMES):
            raise CanCodecError("the DBC's command and state frames must have distinct identifiers", kind="dbc")
        self._saturations = _Saturations()

    @property
    def saturated(self) -> Mapping[str, int]:
        """Values sent as their signal's limit, by signal name."""
        return self._saturations.snapshot()

    def signal(self, name: str) -> SignalLayout:
        """The layout of the signal ``name`` (the first frame that carries it)."""
        for frame in self.frames.values():
            if name in frame.signals:
                return frame.signals[name]
        raise KeyError(name)

    def encode_command(self, command: PlantCommand) -> tuple[tuple[int, bytes], ...]:
        """The command's frames ``(id, data)``, in the order they are sent."""
        return self.command.encode(command, self._saturations)

    def encode_state(self, state: PlantState) -> tuple[tuple[int, bytes], ...]:
        """The state's frames ``(id, data)``, in the order they are sent."""
        return self.state.encode(state, self._saturations)
