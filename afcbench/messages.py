"""Every message that crosses a process boundary, defined once (SPEC §4).

Zenoh payloads, MCAP JSON Schemas and the CAN signal mapping all derive from the
structs below. ``t`` is plant time in seconds; ``seq`` counts samples from 0.

Decoding is strict: wrong types, unknown fields on the command streams, NaN or
infinity and out-of-range values raise :class:`~afcbench.errors.MessageError`
with a ``kind`` used to count and log rejections.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar, Literal

import msgspec

from afcbench.errors import MessageError
from afcbench.keys import Key

__all__ = [
    "PlantState",
    "PlantCommand",
    "FrictionPut",
    "Telemetry",
    "ParamsPut",
    "ReferencePut",
    "BenchStats",
    "CanFrame",
    "SCHEMES",
    "MESSAGE_OF_KEY",
    "encode",
    "decode",
    "json_schema",
]

SCHEMES = ("adaptive", "sgn", "integral", "none")
Scheme = Literal["adaptive", "sgn", "integral", "none"]

# Friction levels above this are rejected as out of range (input units: V or normalised).
MAX_FRICTION_LEVEL = 1.0e3
# Commands beyond this magnitude are rejected before they reach the plant.
MAX_COMMAND = 1.0e6


class _Message(msgspec.Struct, kw_only=True, frozen=True, forbid_unknown_fields=True):
    """Base: a frozen struct with a JSON encoding."""

    _key: ClassVar[Key]


class PlantState(_Message):
    """``plant/state``: what the emulator's sensors report, every Ts."""

    _key: ClassVar[Key] = Key.STATE
    t: float
    """plant time, s"""
    position: float
    """measured position, rad"""
    velocity: float
    """measured (or estimated) velocity, rad/s"""
    friction_level: float
    """Coulomb level kc in force, input units"""
    friction_force: float
    """kc*sigma0 at this instant, input units"""
    stuck: bool
    """True while the body is held at rest by stiction"""
    seq: int
    """sample counter"""


class PlantCommand(_Message):
    """``plant/command``: the controller's answer to state ``seq``."""

    _key: ClassVar[Key] = Key.COMMAND
    t: float
    u: float
    """total input u_c, input units"""
    seq: int


class FrictionPut(_Message):
    """``plant/friction``: the brake lever; applied at once."""

    _key: ClassVar[Key] = Key.FRICTION
    friction_level: float


class Telemetry(_Message):
    """``controller/telemetry``: the inside of the controller at sample ``seq``."""

    _key: ClassVar[Key] = Key.TELEMETRY
    t: float
    reference: float
    reference_filtered: float
    error: float
    """raw reference minus position, rad"""
    u_nominal: float
    compensation: float
    """w, the friction compensation action"""
    u: float
    """total input applied, after saturation"""
    kc_hat: float
    sigma: int
    """the signum multiplying kc_hat in w: -1, 0 or 1"""
    scheme: str
    seq: int


class ParamsPut(_Message):
    """``controller/params``: any subset of the tunable parameters."""

    _key: ClassVar[Key] = Key.PARAMS
    scheme: Scheme | None = None
    P: float | None = None
    lambda_: float | None = msgspec.field(default=None, name="lambda")
    epsilon: float | None = None
    kp: float | None = None
    kd: float | None = None
    ki: float | None = None

    def changes(self) -> dict[str, Any]:
        """The fields that were given, by their Python names."""
        return {
            name: value
            for name in self.__struct_fields__
            if (value := getattr(self, name)) is not None
        }


class ReferencePut(_Message):
    """``reference``: a new piecewise-linear reference, times relative to now."""

    _key: ClassVar[Key] = Key.REFERENCE
    points: list[tuple[float, float]]


class BenchStats(_Message, forbid_unknown_fields=False):
    """``bench/stats``: timing and health of one process, 1 Hz."""

    _key: ClassVar[Key] = Key.STATS
    role: str
    rate_hz: float
    latency_p50_us: float
    latency_p99_us: float
    deadline_misses: int
    samples: int
    rejected: int
    latency_p999_us: float = 0.0
    watchdog_faults: int = 0
    fault: bool = False


class CanFrame(_Message):
    """``/can/frames`` (MCAP only, no Zenoh key, hence no ``_key``): one raw frame as the
    CAN bus carried it, written by the recorder in CAN mode (SPEC §6)."""

    timestamp: float
    """the bus's receive time, s since the Unix epoch (python-can's ``Message.timestamp``)"""
    id: int
    """arbitration id (11 bits, or 29 when ``extended``)"""
    data: str
    """the data bytes as lower-case hex, two digits per byte"""
    dlc: int
    extended: bool = False
    remote: bool = False
    error: bool = False
    fd: bool = False


MESSAGE_OF_KEY: dict[Key, type[_Message]] = {
    cls._key: cls
    for cls in (PlantState, PlantCommand, FrictionPut, Telemetry, ParamsPut, ReferencePut, BenchStats)
}

_encoder = msgspec.json.Encoder()
_decoders: dict[type, msgspec.json.Decoder] = {}


def encode(message: _Message) -> bytes:
    """The JSON payload of ``message``."""
    return _encoder.encode(message)


def _check_finite(message: _Message) -> None:
    for name in message.__struct_fields__:
        value = getattr(message, name)
        if isinstance(value, float) and not math.isfinite(value):
            raise MessageError(f"{type(message).__name__}.{name} is not finite", kind="not-finite")
        if isinstance(value, list):
            for point in value:
                for x in point:
                    if not math.isfinite(x):
                        raise MessageError(
                            f"{type(message).__name__}.{name} holds a non-finite value",
                            kind="not-finite",
                        )


def _check_range(message: _Message) -> None:
    if isinstance(message, FrictionPut):
        if not 0.0 <= message.friction_level <= MAX_FRICTION_LEVEL:
            raise MessageError(
                f"friction_level {message.friction_level} is outside [0, {MAX_FRICTION_LEVEL:g}]",
                kind="range",
            )
    elif isinstance(message, ParamsPut):
        for name in ("P", "lambda_", "epsilon", "kp", "kd", "ki"):
            value = getattr(message, name)
            if value is not None and value < 0.0:
                label = "lambda" if name == "lambda_" else name
                raise MessageError(f"{label} = {value} must be >= 0", kind="range")
        if message.lambda_ is not None and message.lambda_ == 0.0:
            raise MessageError("lambda must be > 0", kind="range")
    elif isinstance(message, ReferencePut):
        if not message.points:
            raise MessageError("reference points must not be empty", kind="range")
        times = [p[0] for p in message.points]
        if times[0] < 0.0 or any(b < a for a, b in zip(times, times[1:])):
            raise MessageError("reference point times must be >= 0 and non-decreasing", kind="range")
    elif isinstance(message, CanFrame):
        if not 0 <= message.id < (1 << 29 if message.extended else 1 << 11) or not 0 <= message.dlc <= 64:
            raise MessageError(f"CanFrame id 0x{message.id:X} / dlc {message.dlc} out of range", kind="range")
        try:
            bytes.fromhex(message.data)
        except ValueError as err:
            raise MessageError(f"CanFrame data {message.data!r} is not hex", kind="fields") from err
    elif isinstance(message, (PlantState, PlantCommand, Telemetry)):
        if isinstance(message, PlantCommand) and not -MAX_COMMAND <= message.u <= MAX_COMMAND:
            raise MessageError(f"command u = {message.u:g} is outside [-{MAX_COMMAND:g}, {MAX_COMMAND:g}]", kind="range")
        if message.seq < 0:
            raise MessageError(f"seq {message.seq} must be >= 0", kind="range")


def decode(cls: type[msgspec.Struct], payload: bytes | bytearray | memoryview | str) -> Any:
    """Decode and validate a payload as ``cls``; raise :class:`MessageError` if it is bad."""
    decoder = _decoders.get(cls)
    if decoder is None:
        decoder = _decoders[cls] = msgspec.json.Decoder(cls)
    try:
        message = decoder.decode(payload)
    except msgspec.ValidationError as err:
        raise MessageError(f"{cls.__name__}: {err}", kind="fields") from err
    except msgspec.DecodeError as err:
        raise MessageError(f"{cls.__name__}: not valid JSON ({err})", kind="json") from err
    _check_finite(message)
    _check_range(message)
    return message


def json_schema(cls: type[msgspec.Struct]) -> dict[str, Any]:
    """A self-contained JSON Schema (draft 2020-12) of ``cls``, for MCAP channels."""
    schema = msgspec.json.schema(cls)
    ref = schema.get("$ref")
    defs = schema.get("$defs", {})
    if ref:
        name = ref.rsplit("/", 1)[-1]
        body = dict(defs.pop(name))
        if defs:
            body["$defs"] = defs
        schema = body
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    return schema
