"""Choosing a link by name (``--transport``): the processes ask here, never a backend.

``zenoh`` (the default) carries ``plant/state`` and ``plant/command`` on the bench's Zenoh
session; ``can`` carries them as CAN frames (SPEC §5) while everything else stays on Zenoh,
on the bus chosen by ``--can-interface`` / ``--can-channel`` (:mod:`afcbench.link.can`).
"""

from __future__ import annotations

import argparse
from enum import Enum
from typing import Any

from afcbench.link.base import ControllerLink, PlantLink

__all__ = ["Transport", "add_link_arguments", "can_bus_config", "check_link_arguments", "link_arguments",
           "open_controller_link", "open_plant_link"]


class Transport(str, Enum):
    ZENOH = "zenoh"
    CAN = "can"


def add_link_arguments(parser: argparse.ArgumentParser) -> None:
    """``--transport`` (and the options of the transports that need some)."""
    group = parser.add_argument_group("state/command link")
    group.add_argument("--transport", choices=[t.value for t in Transport], default=Transport.ZENOH.value,
                       help="how plant/state and plant/command travel (default zenoh)")
    group.add_argument("--can-interface", choices=["socketcan", "udp_multicast", "virtual"], default="socketcan",
                       help="with --transport can: the python-can bus (default socketcan; udp_multicast only "
                            "inside a network namespace of its own, see docs/can.md)")
    group.add_argument("--can-channel", default=None, metavar="CHANNEL",
                       help="with --transport can: the bus's channel (default vcan0 for socketcan, the group "
                            "239.74.163.2 for udp_multicast)")


def link_arguments(args: argparse.Namespace) -> list[str]:
    """The command-line words that give another process the same link (for the launcher)."""
    words = ["--transport", args.transport]
    if Transport(args.transport) is Transport.CAN:
        words += ["--can-interface", args.can_interface]
        if args.can_channel is not None:
            words += ["--can-channel", args.can_channel]
    return words


def can_bus_config(args: argparse.Namespace) -> Any:
    """The :class:`~afcbench.link.can.CanBusConfig` of ``args`` for a bench process.

    ``virtual`` joins buses inside one process only, so a bench process refuses it.
    """
    from afcbench.errors import TransportError
    from afcbench.link.can import CanBusConfig, CanInterface

    config = CanBusConfig.of(args.can_interface, args.can_channel)
    if config.interface is CanInterface.VIRTUAL:
        raise TransportError("--can-interface virtual joins buses inside one process only (tests); between "
                             "processes use socketcan, or udp_multicast inside a network namespace (docs/can.md)")
    return config


def check_link_arguments(args: argparse.Namespace) -> None:
    """Fail now, with a clear :class:`~afcbench.errors.TransportError`, on link options that
    a bench process would refuse (for ``afcbench up``, before it starts anything)."""
    if Transport(args.transport) is Transport.CAN:
        from afcbench.link.can import check_multicast_is_contained

        check_multicast_is_contained(can_bus_config(args))


def open_plant_link(args: argparse.Namespace, *, session: Any, bench: str) -> PlantLink:
    """The emulator's end of the link chosen by ``args``."""
    transport = Transport(args.transport)
    if transport is Transport.ZENOH:
        from afcbench.link.zenoh import ZenohPlantLink

        return ZenohPlantLink(session, bench=bench)
    from afcbench.link.can import CanPlantLink

    return CanPlantLink(can_bus_config(args))


def open_controller_link(args: argparse.Namespace, *, session: Any, bench: str) -> ControllerLink:
    """The controller's end of the link chosen by ``args``."""
    transport = Transport(args.transport)
    if transport is Transport.ZENOH:
        from afcbench.link.zenoh import ZenohControllerLink

        return ZenohControllerLink(session, bench=bench)
    from afcbench.link.can import CanControllerLink

    return CanControllerLink(can_bus_config(args))
