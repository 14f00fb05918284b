"""CAN backends of the link (SPEC §5): ``plant/state`` and ``plant/command`` as frames of
the shipped DBC (:mod:`afcbench.link.can_codec`) on a python-can bus.

Interfaces (``--can-interface``):

- ``socketcan``: a Linux CAN interface, ``vcan0`` by default (docs/can.md sets it up);
- ``udp_multicast``: python-can's CAN over UDP multicast, for hosts without kernel CAN.
  The channel is the multicast group (default ``239.74.163.2``). It is refused in the
  host's default network namespace, where its traffic could reach a real network: run
  the bench inside a namespace of its own (docs/can.md);
- ``virtual``: python-can's in-process bus; both ends in one process (tests).

One bus carries one bench. Each end owns a bus and a reader thread (:class:`CanBusEnd`)
that sorts every received frame:

- error frames, remote frames, CAN FD frames, unknown identifiers (extended ones
  included) and frames whose length is not 8 are ignored and counted in ``rejected``
  by kind (``error-frame``, ``remote-frame``, ``fd-frame``, ``unknown-id``, ``dlc``);
  nothing is decoded from them;
- frames of the identifiers this end sends are ignored and counted in ``echoes``
  (udp_multicast delivers a process's own frames back to it);
- the others are decoded and go through the link's validation (``_receive_fields``),
  latest wins, exactly as a zenoh payload does.

A lost bus (the interface gone, a bus error on send or receive) is logged; frames sent
meanwhile are dropped and counted (``send_failures``), and the reader thread reopens
the bus with exponential backoff (50 ms doubling to 2 s) until it is back. The
controller therefore reports the loss and retries; the emulator keeps running its plant
and its watchdog trips, since no command arrives.
"""

from __future__ import annotations

import errno
import ipaddress
import logging
import os
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from enum import Enum
from typing import Any, ClassVar

import can

from afcbench.errors import TransportError
from afcbench.link.base import ControllerLink, PlantLink
from afcbench.link.can_codec import CanCodec, CanFrameError

__all__ = [
    "DEFAULT_CHANNELS",
    "CanBusConfig",
    "CanBusEnd",
    "CanControllerLink",
    "CanCounters",
    "CanInterface",
    "CanPlantLink",
    "check_multicast_is_contained",
    "frame_fault",
    "in_default_network_namespace",
    "network_namespace_name",
    "open_bus",
]

_log = logging.getLogger(__name__)

_FRAME_BYTES = 8
_POLL_S = 0.05
_SEND_TIMEOUT_S = 0.005
BACKOFF_S = (0.05, 2.0)
"""first and longest wait between two attempts to reopen a lost bus"""


class CanInterface(str, Enum):
    SOCKETCAN = "socketcan"
    UDP_MULTICAST = "udp_multicast"
    VIRTUAL = "virtual"


DEFAULT_CHANNELS: Mapping[CanInterface, str] = {
    CanInterface.SOCKETCAN: "vcan0",
    CanInterface.UDP_MULTICAST: "239.74.163.2",  # python-can's IPv4 group; 239/8: administratively scoped
    CanInterface.VIRTUAL: "afcbench",
}


@dataclass(frozen=True, kw_only=True)
class CanBusConfig:
    """Which python-can bus: interface and channel (the interface's default if None)."""

    interface: CanInterface
    channel: str

    @classmethod
    def of(cls, interface: CanInterface | str, channel: str | None = None) -> CanBusConfig:
        try:
            kind = CanInterface(interface)
        except ValueError:
            names = ", ".join(i.value for i in CanInterface)
            raise TransportError(f"--can-interface {interface!r} is not one of {names}") from None
        channel = DEFAULT_CHANNELS[kind] if channel is None else channel
        if not channel:
            raise TransportError("--can-channel must not be empty")
        if kind is CanInterface.UDP_MULTICAST:
            try:
                group = ipaddress.ip_address(channel)
            except ValueError:
                raise TransportError(f"--can-channel {channel!r}: udp_multicast needs a multicast group address "
                                     f"such as {DEFAULT_CHANNELS[kind]}") from None
            if not group.is_multicast:
                raise TransportError(f"--can-channel {channel!r} is not a multicast address (224.0.0.0/4 or ff00::/8)")
        return cls(interface=kind, channel=channel)

    def __str__(self) -> str:
        return f"{self.interface.value}:{self.channel}"


def network_namespace_name() -> str | None:
    """The ``ip netns`` name of this process's network namespace, or None (not a named one)."""
    try:
        own = os.stat("/proc/self/ns/net").st_ino
        names = sorted(os.listdir("/run/netns"))
    except OSError:
        return None
    for name in names:
        try:
            if os.stat(f"/run/netns/{name}").st_ino == own:
                return name
        except OSError:
            continue
    return None


def in_default_network_namespace() -> bool | None:
    """False inside a named (``ip netns``) namespace or one that is not PID 1's; True in PID
    1's (the host's own network); None when that cannot be told (``/proc/1`` unreadable)."""
    if network_namespace_name() is not None:
        return False
    try:
        return os.stat("/proc/self/ns/net").st_ino == os.stat("/proc/1/ns/net").st_ino
    except OSError:
        return None


def check_multicast_is_contained(config: CanBusConfig) -> None:
    """Raise :class:`TransportError` unless udp_multicast may run here (see the module docstring)."""
    if config.interface is not CanInterface.UDP_MULTICAST:
        return
    default = in_default_network_namespace()
    if default is False:
        return
    why = ("this process runs in the host's default network namespace" if default
           else "this process runs in no named network namespace (ip netns) and cannot tell whether its "
                "namespace is the host's own (/proc/1/ns/net is unreadable)")
    raise TransportError(
        f"refusing --can-interface udp_multicast on {config.channel}: {why}, where multicast could reach a "
        "real network. Run the bench inside a network namespace of its own (docs/can.md), e.g. "
        "`ip netns add afc; ip netns exec afc ip link set lo up; ip netns exec afc ip link set lo multicast on; "
        "ip netns exec afc ip route add 239.0.0.0/8 dev lo; ip netns exec afc afcbench up ...`"
    )


def open_bus(config: CanBusConfig) -> can.BusABC:
    """Open the bus of ``config``; a clear :class:`TransportError` when it cannot be."""
    kwargs: dict[str, Any] = {}
    if config.interface is CanInterface.UDP_MULTICAST:
        check_multicast_is_contained(config)
        kwargs["hop_limit"] = 1  # never past the first router, should a namespace have one
    elif config.interface is CanInterface.VIRTUAL:
        kwargs["receive_own_messages"] = False
    try:
        return can.Bus(interface=config.interface.value, channel=config.channel, **kwargs)
    except OSError as err:
        hint = ""
        if config.interface is CanInterface.SOCKETCAN:
            if err.errno == errno.EAFNOSUPPORT:
                hint = ": this kernel has no SocketCAN (AF_CAN); use --can-interface udp_multicast inside a " \
                       "network namespace (docs/can.md)"
            elif err.errno in (errno.ENODEV, errno.ENXIO):
                hint = f": no interface {config.channel}; create it with `modprobe vcan; ip link add dev " \
                       f"{config.channel} type vcan; ip link set up {config.channel}` (docs/can.md)"
        raise TransportError(f"cannot open the CAN bus {config}: {err}{hint}") from err
    except (can.CanError, ValueError, ImportError) as err:
        cause = f" ({err.__cause__})" if err.__cause__ is not None else ""
        raise TransportError(f"cannot open the CAN bus {config}: {err}{cause}") from err


def frame_fault(message: can.Message, known_ids: Iterable[int] | frozenset[int]) -> tuple[str, str] | None:
    """``(kind, detail)`` when ``message`` is not a well-formed frame of the DBC, else None."""
    if message.is_error_frame:
        return "error-frame", f"an error frame (id 0x{message.arbitration_id:X})"
    if message.is_remote_frame:
        return "remote-frame", f"a remote frame for 0x{message.arbitration_id:X}"
    if message.is_fd:
        return "fd-frame", f"a CAN FD frame for 0x{message.arbitration_id:X}"
    if message.is_extended_id or message.arbitration_id not in known_ids:
        width = 8 if message.is_extended_id else 3
        return "unknown-id", f"a frame with the unknown id 0x{message.arbitration_id:0{width}X}"
    if message.dlc != _FRAME_BYTES or len(message.data) != _FRAME_BYTES:
        return "dlc", f"0x{message.arbitration_id:03X} with {len(message.data)} data bytes (dlc {message.dlc}), not 8"
    return None


@dataclass(frozen=True, slots=True)
class CanCounters:
    """A snapshot of the CAN-specific counters of one end."""

    echoes: int = 0
    """frames of this end's own identifiers received (udp_multicast's own echo), ignored"""
    bus_losses: int = 0
    reconnects: int = 0
    send_failures: int = 0
    """messages not sent: bus lost, or a send timed out"""
    saturated: Mapping[str, int] = field(default_factory=dict)
    """values sent as their signal's limit, by signal"""
    connected: bool = True


class CanBusEnd:
    """A python-can bus with a reader thread that hands every frame to ``on_frame``, and
    reopens the bus with backoff when it is lost (see the module docstring).

    The first open happens here, and its failure is a :class:`TransportError`: a bench
    that cannot start says so at once.
    """

    def __init__(
        self,
        config: CanBusConfig,
        *,
        on_frame: Callable[[can.Message], None],
        on_fault: Callable[[str, str], None],
        name: str,
        opener: Callable[[CanBusConfig], can.BusABC] = open_bus,
        backoff_s: tuple[float, float] = BACKOFF_S,
    ) -> None:
        self.config = config
        self._on_frame = on_frame
        self._on_fault = on_fault
        self._name = name
        self._opener = opener
        self._backoff_s = backoff_s
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.bus_losses = 0
        self.reconnects = 0
        self.send_failures = 0
        self._bus: can.BusABC | None = opener(config)
        self._thread = threading.Thread(target=self._run, name=f"can-{name}", daemon=True)
        self._thread.start()

    @property
    def connected(self) -> bool:
        return self._bus is not None

    @property
    def bus(self) -> can.BusABC | None:
        """The bus open now (None while lost); for tests that break it on purpose."""
        return self._bus

    def send(self, frames: Iterable[tuple[int, bytes]]) -> bool:
        """Send frames in order; False (counted in ``send_failures``) when they were not."""
        bus = self._bus
        if bus is None:
            self.send_failures += 1
            return False
        try:
            for frame_id, data in frames:
                bus.send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False, check=False),
                         timeout=_SEND_TIMEOUT_S)
        except can.CanTimeoutError:
            self.send_failures += 1
            return False
        except (can.CanError, OSError) as err:
            self.send_failures += 1
            self._lose(bus, f"send failed: {err}")
            return False
        return True

    def _lose(self, bus: can.BusABC, why: str) -> None:
        with self._lock:
            if self._bus is not bus or self._stop.is_set():
                return  # already lost (the other thread saw it first) or closing
            self._bus = None
            self.bus_losses += 1
        _log.warning("%s: the CAN bus %s is lost (%s); reopening it with backoff %g s .. %g s",
                     self._name, self.config, why, *self._backoff_s)
        _shutdown(bus)

    def _reopen(self) -> None:
        delay, longest = self._backoff_s
        started, attempts = time.monotonic(), 0
        while not self._stop.is_set():
            attempts += 1
            try:
                bus: can.BusABC | None = self._opener(self.config)
            except (TransportError, can.CanError, OSError) as err:
                level = logging.WARNING if attempts == 1 else logging.DEBUG
                _log.log(level, "%s: attempt %d to reopen the CAN bus failed: %s", self._name, attempts, err)
                self._stop.wait(delay)
                delay = min(2.0 * delay, longest)
                continue
            with self._lock:
                if not self._stop.is_set():
                    self._bus, bus = bus, None
                    self.reconnects += 1
            if bus is not None:  # closed meanwhile
                _shutdown(bus)
                return
            _log.warning("%s: the CAN bus %s is back (attempt %d, after %.1f s)", self._name, self.config,
                         attempts, time.monotonic() - started)
            return

    def _run(self) -> None:
        while not self._stop.is_set():
            bus = self._bus
            if bus is None:
                self._reopen()
                continue
            try:
                message = bus.recv(_POLL_S)
            except can.CanOperationError as err:
                if err.__cause__ is not None and not isinstance(err.__cause__, OSError):
                    # udp_multicast: a datagram on the group that is no python-can frame
                    self._on_fault("malformed", f"a datagram that is not a CAN frame: {err.__cause__!r}")
                    continue
                self._lose(bus, f"receive failed: {err}")
                continue
            except (can.CanError, OSError, ValueError) as err:
                self._lose(bus, f"receive failed: {err}")
                continue
            if message is None:
                continue
            try:
                self._on_frame(message)
            except Exception as err:  # noqa: BLE001 - never let a surprise kill the reader thread
                self._on_fault("internal", f"{type(err).__name__}: {err}")

    def close(self) -> None:
        """Stop the reader thread and shut the bus down. Idempotent."""
        self._stop.set()
        if self._thread is not threading.current_thread():
            self._thread.join(5.0)
        with self._lock:
            bus, self._bus = self._bus, None
        if bus is not None:
            _shutdown(bus)


def _shutdown(bus: can.BusABC) -> None:
    try:
        bus.shutdown()
    except (can.CanError, OSError) as err:
        _log.debug("shutting down %s: %s", bus, err)


class _CanLink:
    """What both CAN ends share: the codec, the bus end, and sorting received frames.

    A mixin before :class:`PlantLink` / :class:`ControllerLink`; ``_sends_state`` says
    which end it is.
    """

    _sends_state: ClassVar[bool]
    _reject: Callable[[str, str], None]  # from _LinkBase
    _receive_fields: Callable[[Mapping[str, Any]], None]  # from _LinkBase

    def __init__(
        self,
        config: CanBusConfig,
        *,
        codec: CanCodec | None = None,
        opener: Callable[[CanBusConfig], can.BusABC] = open_bus,
        backoff_s: tuple[float, float] = BACKOFF_S,
    ) -> None:
        super().__init__()  # the link's base (no arguments)
        self.codec = codec = codec or CanCodec()
        sends, receives = (codec.state, codec.command) if self._sends_state else (codec.command, codec.state)
        self._encode: Callable[[Any], tuple[tuple[int, bytes], ...]] = (
            codec.encode_state if self._sends_state else codec.encode_command)
        self._assembler = receives.assembler()
        self._send_ids = frozenset(sends.ids)
        self._known_ids = frozenset(codec.frames)
        self.echoes = 0
        self._end = CanBusEnd(config, on_frame=self._on_frame, on_fault=self._reject,
                              name=type(self).__name__, opener=opener, backoff_s=backoff_s)

    def _on_frame(self, message: can.Message) -> None:
        fault = frame_fault(message, self._known_ids)
        if fault is not None:
            self._reject(*fault)
            return
        if message.arbitration_id in self._send_ids:
            self.echoes += 1
            return
        try:
            fields = self._assembler.feed(message.arbitration_id, message.data)
        except CanFrameError as err:
            self._reject(err.kind, str(err))
            return
        if fields is not None:
            self._receive_fields(fields)

    def _transmit(self, message: Any) -> None:
        self._end.send(self._encode(message))

    def _shutdown(self) -> None:
        self._end.close()

    def can_counters(self) -> CanCounters:
        end = self._end
        return CanCounters(echoes=self.echoes, bus_losses=end.bus_losses, reconnects=end.reconnects,
                           send_failures=end.send_failures, saturated=self.codec.saturated, connected=end.connected)

    @property
    def bus_end(self) -> CanBusEnd:
        return self._end


class CanPlantLink(_CanLink, PlantLink):
    """The emulator's end: sends the state frames, receives the command frames."""

    _sends_state = True


class CanControllerLink(_CanLink, ControllerLink):
    """The controller's end: receives the state frames, sends the command frames."""

    _sends_state = False
