"""Choosing a link by name (``--transport``): the processes ask here, never a backend.

``zenoh`` (the default) carries ``plant/state`` and ``plant/command`` on the bench's Zenoh
session — through the router, or with ``--loop-endpoint`` over a direct peer-to-peer link
between emulator and controller (:func:`loop_node_config`); ``can`` carries them as CAN
frames (SPEC §5) while everything else stays on Zenoh, on the bus chosen by
``--can-interface`` / ``--can-channel`` (:mod:`afcbench.link.can`).
"""

from __future__ import annotations

import argparse
from enum import Enum
from typing import Any

from afcbench.link.base import ControllerLink, PlantLink

__all__ = ["LOOP_RETRY", "Transport", "add_link_arguments", "can_bus_config", "check_link_arguments",
           "link_arguments", "loop_node_config", "open_controller_link", "open_plant_link"]

LOOP_RETRY = {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 2}
"""how often the emulator retries the direct link while the controller is away (restart)"""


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
    group.add_argument("--loop-endpoint", default=None, metavar="ENDPOINT",
                       help="with --transport zenoh: a direct emulator-controller link without the router hop "
                            "(the controller listens on ENDPOINT, the emulator connects to it; both stay "
                            "connected to the router for everything else). `afcbench up` picks one itself")


def link_arguments(args: argparse.Namespace) -> list[str]:
    """The command-line words that give another process the same link (for the launcher)."""
    words = ["--transport", args.transport]
    if Transport(args.transport) is Transport.CAN:
        words += ["--can-interface", args.can_interface]
        if args.can_channel is not None:
            words += ["--can-channel", args.can_channel]
    if getattr(args, "loop_endpoint", None) is not None:
        words += ["--loop-endpoint", args.loop_endpoint]
    return words


def loop_node_config(args: argparse.Namespace, *, listens: bool) -> Any:
    """The Zenoh configuration of the emulator (``listens=False``) or controller
    (``listens=True``) process.

    Without ``--loop-endpoint``: a client of the router, like every process. With it, a
    Zenoh *peer* connected to the router (observers and supervisory puts still travel
    there) and directly to the other end of the loop: the controller listens on the
    endpoint, the emulator connects to it and, while the controller is away (a restart),
    retries every 0.1-0.5 s; meanwhile its watchdog holds the plant, as on a lost fieldbus.
    """
    from afcbench.zenoh_config import (DEFAULT_ROUTER_ENDPOINT, Mode, ZenohConfigError, config_from_args,
                                       insert_option, make_config, validate_endpoint)

    endpoint = getattr(args, "loop_endpoint", None)
    if endpoint is None:
        return _lossless(args, config_from_args(args, Mode.CLIENT))
    if Transport(args.transport) is not Transport.ZENOH:
        raise ZenohConfigError("--loop-endpoint is the Zenoh loop's direct link: it needs --transport zenoh")
    validate_endpoint(endpoint, option="--loop-endpoint", listening=listens)
    connect = list(args.connect or [DEFAULT_ROUTER_ENDPOINT])
    listen = list(args.listen or [])
    if listens:
        listen.append(endpoint)
    else:
        connect.append(endpoint)
    config = make_config(mode=Mode.PEER, connect=connect, listen=listen, config_file=args.zenoh_config)
    if not listens:
        insert_option(config, "connect/retry", LOOP_RETRY)
        # Do not wait in open() for a controller that is not there yet: retry in the background.
        insert_option(config, "connect/timeout_ms", 500)
        insert_option(config, "connect/exit_on_failure", False)
    return _lossless(args, config)


LOSSLESS_WAIT_BEFORE_CLOSE_US = 60_000_000
"""how long a ``--lossless`` process's blocked publisher waits before zenoh closes its link"""


def _lossless(args: argparse.Namespace, config: Any) -> Any:
    """With ``--lossless`` (lockstep), let a blocked publisher wait up to a minute before
    zenoh closes its link (zenoh's default: 5 s). A frozen observer blocks the router, the
    router blocks the loop's publishers; the router gives up on that observer after its
    own 5 s and everything drains. With equal timeouts the loop's publishers could give up
    on the router first and lose every observer's samples for a while (measured: 1,272
    telemetry samples lost to a live observer beside a frozen recorder)."""
    if getattr(args, "lossless", False):
        from afcbench.zenoh_config import insert_option

        insert_option(config, "transport/link/tx/queue/congestion_control/block/wait_before_close",
                      LOSSLESS_WAIT_BEFORE_CLOSE_US)
    return config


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

        return ZenohPlantLink(session, bench=bench, lossless=getattr(args, "lossless", False))
    from afcbench.link.can import CanPlantLink

    return CanPlantLink(can_bus_config(args))


def open_controller_link(args: argparse.Namespace, *, session: Any, bench: str) -> ControllerLink:
    """The controller's end of the link chosen by ``args``."""
    transport = Transport(args.transport)
    if transport is Transport.ZENOH:
        from afcbench.link.zenoh import ZenohControllerLink

        return ZenohControllerLink(session, bench=bench, lossless=getattr(args, "lossless", False))
    from afcbench.link.can import CanControllerLink

    return CanControllerLink(can_bus_config(args))
