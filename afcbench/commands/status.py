"""``afcbench status``: what is alive on a router, bench by bench and role by role.

Reads the liveliness tokens ``afc/<bench>/alive/<role>`` (SPEC §4) that every bench process
declares, as seen through one router (or through the routers linked to it). It only
subscribes and queries, so the ``observer`` identity of ``deploy/secure`` is enough.
Exit code 0 whatever is (not) alive; one clear line and exit code 2 when no router answers.
"""

from __future__ import annotations

import argparse
import json
import logging
from collections.abc import Iterable, Mapping

from afcbench.errors import TransportError
from afcbench.node import bench_id_argument
from afcbench.zenoh_config import (
    DEFAULT_ROUTER_ENDPOINT,
    Mode,
    endpoints_of,
    make_config,
    open_session,
)

__all__ = ["ROLE_ORDER", "format_status", "query_status", "register", "run"]

_log = logging.getLogger(__name__)

ROLE_ORDER = ("router", "emulator", "controller", "dashboard", "recorder")
"""Roles in the order they are listed; any other role (``replay``, ...) follows by name."""

_LOOP_ROLES = ("emulator", "controller")


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = subparsers.add_parser(
        "status",
        help="what is alive on the router, bench by bench and role by role",
        description="List the benches and roles alive on a zenoh router (from the liveliness tokens).",
    )
    parser.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                        help=f"router to ask (repeatable; default {DEFAULT_ROUTER_ENDPOINT})")
    parser.add_argument("--zenoh-config", default=None, metavar="FILE.json5",
                        help="zenoh configuration file replacing the defaults (e.g. deploy/secure/mtls/observer.json5)")
    parser.add_argument("--bench", default=None, type=bench_id_argument, metavar="ID", help="only this bench")
    parser.add_argument("--timeout", type=_positive, default=2.0, metavar="S",
                        help="how long to wait for the router's answer (default 2 s)")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")
    parser.set_defaults(func=run)


def _positive(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return value


def _role_key(role: str) -> tuple[int, str]:
    return (ROLE_ORDER.index(role), "") if role in ROLE_ORDER else (len(ROLE_ORDER), role)


def query_status(
    *, connect: list[str] | None, config_file: str | None, bench: str | None, timeout_s: float
) -> tuple[list[str], dict[str, list[str]]]:
    """The endpoints asked and ``{bench: [roles...]}`` alive there (roles in :data:`ROLE_ORDER`)."""
    from afcbench.link.zenoh import list_alive

    config = make_config(mode=Mode.CLIENT, connect=connect, config_file=config_file)
    endpoints = endpoints_of(config, "connect")
    try:
        session = open_session(config)
    except TransportError as err:
        if any(e.startswith(("tls/", "quic/")) for e in endpoints):
            raise TransportError(
                f"{err} (with TLS also check the certificates, and that the router's certificate "
                "names the host you connect to)"
            ) from err
        raise
    try:
        alive = list_alive(session, bench or "*", timeout_s=timeout_s)
    finally:
        session.close()
    return endpoints, {name: sorted(roles, key=_role_key) for name, roles in sorted(alive.items())}


def format_status(endpoints: Iterable[str], benches: Mapping[str, list[str]], *, bench: str | None = None) -> str:
    """The human-readable listing printed by ``afcbench status``."""
    where = ", ".join(endpoints) or "the configured router"
    if not benches:
        return f"{where}: nothing alive" + (f" on bench {bench}" if bench else "")
    lines = [f"{where}: {len(benches)} bench{'es' if len(benches) != 1 else ''} alive"]
    width = max(len(name) for name in benches)
    for name, roles in benches.items():
        # A router alone (router@lab) is not a bench missing its loop.
        missing = [role for role in _LOOP_ROLES if role not in roles] if set(roles) - {"router"} else []
        note = f"   (no {' or '.join(missing)})" if missing else ""
        lines.append(f"  {name:<{width}}  {', '.join(roles)}{note}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    endpoints, benches = query_status(
        connect=args.connect, config_file=args.zenoh_config, bench=args.bench, timeout_s=args.timeout
    )
    if args.json:
        print(json.dumps({"endpoints": endpoints, "benches": benches}, indent=2))
    else:
        print(format_status(endpoints, benches, bench=args.bench))
    return 0
