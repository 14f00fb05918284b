"""Choosing a link by name (``--transport``): the processes ask here, never a backend.

``zenoh`` (the default) carries ``plant/state`` and ``plant/command`` on the bench's Zenoh
session; ``can`` carries them as CAN frames (SPEC §5) while everything else stays on Zenoh.
"""

from __future__ import annotations

import argparse
from enum import Enum
from typing import Any

from afcbench.link.base import ControllerLink, PlantLink

__all__ = ["Transport", "add_link_arguments", "open_controller_link", "open_plant_link"]


class Transport(str, Enum):
    ZENOH = "zenoh"
    CAN = "can"


def add_link_arguments(parser: argparse.ArgumentParser) -> None:
    """``--transport`` (and the options of the transports that need some)."""
    group = parser.add_argument_group("state/command link")
    group.add_argument("--transport", choices=[t.value for t in Transport], default=Transport.ZENOH.value,
                       help="how plant/state and plant/command travel (default zenoh)")


def link_arguments(args: argparse.Namespace) -> list[str]:
    """The command-line words that give another process the same link (for the launcher)."""
    return ["--transport", args.transport]


def open_plant_link(args: argparse.Namespace, *, session: Any, bench: str) -> PlantLink:
    """The emulator's end of the link chosen by ``args``."""
    transport = Transport(args.transport)
    if transport is Transport.ZENOH:
        from afcbench.link.zenoh import ZenohPlantLink

        return ZenohPlantLink(session, bench=bench)
    raise NotImplementedError(f"transport {transport.value} is not available yet")


def open_controller_link(args: argparse.Namespace, *, session: Any, bench: str) -> ControllerLink:
    """The controller's end of the link chosen by ``args``."""
    transport = Transport(args.transport)
    if transport is Transport.ZENOH:
        from afcbench.link.zenoh import ZenohControllerLink

        return ZenohControllerLink(session, bench=bench)
    raise NotImplementedError(f"transport {transport.value} is not available yet")
