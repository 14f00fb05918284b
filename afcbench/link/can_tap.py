"""A passive listener on a bench's CAN bus: what the recorder writes in CAN mode (SPEC §6).

:class:`CanTap` opens its own bus (same ``--can-interface`` / ``--can-channel`` as the
bench), never sends, and hands on its reader thread:

- every frame, as the bus carried it, to ``on_frame`` as a
  :class:`~afcbench.messages.CanFrame` (topic ``/can/frames``): id, data as hex, dlc,
  the bus's timestamp and the error/remote/extended/FD flags — malformed frames included,
  since a raw log is for looking at exactly those;
- the ``plant/state`` and ``plant/command`` decoded from well-formed frames to
  ``on_message``, validated as a link validates them (a command gets the ``t`` of the
  state of the same ``seq`` the tap saw). What cannot be decoded is counted in
  ``rejected`` by kind, as a link counts it.

Callbacks run on the tap's reader thread and must be quick (append to a queue).
``CanFrame`` lives in :mod:`afcbench.messages` with the other structs, so its JSON
Schema for MCAP comes from ``messages.json_schema(CanFrame)``; it has no Zenoh key.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Self

import can
import msgspec

from afcbench import messages
from afcbench.errors import MessageError
from afcbench.link.base import RejectionCounter
from afcbench.link.can import CanBusConfig, CanBusEnd, frame_fault, open_bus
from afcbench.link.can_codec import CanCodec
from afcbench.messages import CanFrame, PlantCommand, PlantState

__all__ = ["CAN_FRAMES_TOPIC", "CanTap", "to_can_frame"]

_log = logging.getLogger(__name__)

CAN_FRAMES_TOPIC = "/can/frames"

DecodedMessage = PlantState | PlantCommand


def to_can_frame(message: can.Message) -> CanFrame:
    """The :class:`CanFrame` of a python-can message."""
    return CanFrame(
        timestamp=float(message.timestamp), id=message.arbitration_id, data=bytes(message.data).hex(),
        dlc=message.dlc, extended=message.is_extended_id, remote=message.is_remote_frame,
        error=message.is_error_frame, fd=message.is_fd,
    )


class CanTap:
    """Every frame of the bus, and the messages decoded from them (see the module docstring)."""

    def __init__(
        self,
        config: CanBusConfig,
        *,
        on_frame: Callable[[CanFrame], None],
        on_message: Callable[[DecodedMessage, CanFrame], None] | None = None,
        codec: CanCodec | None = None,
        opener: Callable[[CanBusConfig], can.BusABC] = open_bus,
    ) -> None:
        self.codec = codec = codec or CanCodec()
        self._on_frame = on_frame
        self._on_message = on_message
        self._assemblers = {frame_id: (layout.cls, assembler)
                            for layout in (codec.state, codec.command)
                            for assembler in [layout.assembler()] for frame_id in layout.ids}
        self._rejections = RejectionCounter(logger=_log, what="CAN tap")
        self.frames = 0
        self.decoded = 0
        self._end = CanBusEnd(config, on_frame=self._on_bus_frame, on_fault=self._rejections.add,
                              name="CanTap", opener=opener)

    @property
    def rejected(self) -> dict[str, int]:
        return self._rejections.snapshot()

    def _on_bus_frame(self, message: can.Message) -> None:
        frame = to_can_frame(message)
        self.frames += 1
        self._on_frame(frame)
        if self._on_message is None:
            return
        fault = frame_fault(message, self._assemblers.keys())
        if fault is not None:
            self._rejections.add(*fault)
            return
        cls, assembler = self._assemblers[message.arbitration_id]
        try:
            fields = assembler.feed(message.arbitration_id, message.data)
            if fields is None:
                return
            decoded: DecodedMessage = messages.decode(cls, msgspec.json.encode(fields))
        except MessageError as err:  # CanFrameError included
            self._rejections.add(err.kind, str(err))
            return
        self.decoded += 1
        self._on_message(decoded, frame)

    def close(self) -> None:
        self._end.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()
