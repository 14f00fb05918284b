"""Zenoh configuration of every afcbench process (SPEC §4 defaults).

Defaults, unless ``--zenoh-config FILE.json5`` replaces them:

- the router listens on ``tcp/127.0.0.1:7447``; clients connect there and listen on
  nothing; a peer listens on an ephemeral loopback port only (zenoh's own default
  would be every interface);
- multicast and gossip scouting are off (and the scouting delay is 0: a router opens
  in ~2 ms instead of 500 ms);
- timestamping is on in every mode, so ``Sample.timestamp`` is the *sender's* time
  (the recorder's ``publish_time``) rather than the router's.

Deliberately *not* set: ``transport/unicast/lowlatency`` (+ ``qos/enabled=false``). On
this project's 2-core machines it changed the state -> command round trip by less than
the run-to-run noise, and with it zenoh silently dropped large payloads (60 kB..200 kB,
e.g. a long ``reference`` put) put back to back, which the default transport queues
and delivers. A deployment that wants it
can set it in a ``--zenoh-config`` file. Publishers of the sample streams are
``express`` instead (see :mod:`afcbench.link.zenoh`).

With a file, the file is the configuration; only explicit ``--connect`` / ``--listen``
endpoints are applied on top (and the process's mode when the file sets none).

Endpoints are validated here because zenoh accepts ``tcp/127.0.0.1`` (no port) or port
99999 and only fails later with a message naming no option.
"""

from __future__ import annotations

import argparse
import json
import logging
import re
from collections.abc import Sequence
from enum import Enum
from pathlib import Path
from typing import Any

import zenoh

from afcbench.errors import AfcbenchError, TransportError

__all__ = [
    "DEFAULT_ROUTER_ENDPOINT",
    "Mode",
    "ZenohConfigError",
    "add_cli_arguments",
    "config_from_args",
    "config_value",
    "describe_zenoh_error",
    "endpoints_of",
    "insert_option",
    "make_config",
    "open_session",
    "validate_endpoint",
]

_log = logging.getLogger(__name__)

DEFAULT_ROUTER_ENDPOINT = "tcp/127.0.0.1:7447"
_PEER_LISTEN_ENDPOINT = "tcp/127.0.0.1:0"


class Mode(str, Enum):
    """The zenoh mode of a process."""

    CLIENT = "client"
    PEER = "peer"
    ROUTER = "router"


class ZenohConfigError(AfcbenchError, ValueError):
    """A zenoh endpoint, option or configuration file is not usable; the message names it."""


# Protocols whose address is ``host:port``; the others take a path or device name.
_HOST_PORT_PROTOCOLS = frozenset({"tcp", "udp", "tls", "quic", "ws"})
_PATH_PROTOCOLS = frozenset({"unixsock-stream", "unixpipe", "serial", "vsock"})
_HOST_RE = re.compile(r"^(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9][A-Za-z0-9.\-]*)$")
_WILDCARD_HOST_RE = re.compile(r"/(\[::\]|0\.0\.0\.0):")
_SOURCE_LOCATION_RE = re.compile(r"\s+at\s+\S+\.rs:\d+\.?")


def validate_endpoint(endpoint: str, *, option: str = "endpoint", listening: bool = False) -> str:
    """Return ``endpoint`` if it is a well-formed zenoh locator, else raise ZenohConfigError.

    ``option`` names the flag in the message (``--connect``); port 0 (an ephemeral
    port) is only accepted when ``listening``.
    """
    hint = f"expected <protocol>/<host>:<port>, e.g. {DEFAULT_ROUTER_ENDPOINT}"
    if not isinstance(endpoint, str) or not endpoint.strip():
        raise ZenohConfigError(f"{option} {endpoint!r} is empty: {hint}")
    locator = endpoint.split("#", 1)[0].split("?", 1)[0]
    protocol, sep, address = locator.partition("/")
    if not sep or not address:
        raise ZenohConfigError(f"{option} {endpoint!r} is not an endpoint: {hint}")
    if protocol in _PATH_PROTOCOLS:
        return endpoint
    if protocol not in _HOST_PORT_PROTOCOLS:
        known = ", ".join(sorted(_HOST_PORT_PROTOCOLS | _PATH_PROTOCOLS))
        raise ZenohConfigError(f"{option} {endpoint!r}: unknown protocol {protocol!r} (one of {known})")
    host, colon, port_text = address.rpartition(":")
    if not colon or not host or not _HOST_RE.match(host):
        raise ZenohConfigError(f"{option} {endpoint!r} has no valid host:port: {hint}")
    if not port_text.isdigit() or not 0 <= int(port_text) <= 65535:
        raise ZenohConfigError(f"{option} {endpoint!r}: port {port_text!r} is not in 0..65535")
    if int(port_text) == 0 and not listening:
        raise ZenohConfigError(f"{option} {endpoint!r}: port 0 is only meaningful for --listen")
    return endpoint


def insert_option(config: zenoh.Config, key: str, value: object) -> None:
    """Set zenoh option ``key`` of ``config`` to ``value`` (any JSON value)."""
    try:
        config.insert_json5(key, json.dumps(value))
    except zenoh.ZError as err:
        raise ZenohConfigError(f"zenoh option {key} = {value!r}: {describe_zenoh_error(err)}") from err


def config_value(config: zenoh.Config, key: str) -> Any:
    """The value at ``key`` of ``config`` (``Config.get_json`` returns JSON *text*)."""
    return json.loads(config.get_json(key))


def _load_file(path: Path) -> zenoh.Config:
    if not path.is_file():
        raise ZenohConfigError(f"--zenoh-config {str(path)!r}: no such file")
    try:
        return zenoh.Config.from_file(str(path))
    except zenoh.ZError as err:
        raise ZenohConfigError(f"--zenoh-config {str(path)!r}: {describe_zenoh_error(err)}") from err


def _default_listen(mode: Mode) -> list[str]:
    return {
        Mode.ROUTER: [DEFAULT_ROUTER_ENDPOINT],
        Mode.PEER: [_PEER_LISTEN_ENDPOINT],
        Mode.CLIENT: [],
    }[mode]


def _default_connect(mode: Mode) -> list[str]:
    return [] if mode is Mode.ROUTER else [DEFAULT_ROUTER_ENDPOINT]


def make_config(
    *,
    mode: Mode | str = Mode.CLIENT,
    connect: Sequence[str] | None = None,
    listen: Sequence[str] | None = None,
    config_file: str | Path | None = None,
) -> zenoh.Config:
    """The zenoh configuration of a process in ``mode``.

    ``connect`` / ``listen`` replace the endpoint lists when given (``[]`` means none).
    ``config_file`` (JSON5) replaces every default; ``connect`` / ``listen`` still apply
    on top of it, and ``mode`` only if the file sets none.
    """
    try:
        mode = Mode(mode)
    except ValueError as err:
        raise ZenohConfigError(f"zenoh mode {mode!r} is not one of client, peer, router") from err
    connect = [validate_endpoint(e, option="--connect") for e in connect] if connect is not None else None
    listen = (
        [validate_endpoint(e, option="--listen", listening=True) for e in listen] if listen is not None else None
    )
    if config_file is not None:
        config = _load_file(Path(config_file))
        file_mode = config_value(config, "mode")
        if file_mode is None:
            insert_option(config, "mode", mode.value)
        elif file_mode != mode.value:
            _log.info("zenoh mode %r from %s is kept (this process defaults to %r)", file_mode, config_file, mode.value)
        if config_value(config, "scouting/multicast/enabled") is not False:
            _log.warning(
                "%s does not set scouting/multicast/enabled = false: zenoh will scout by UDP multicast",
                config_file,
            )
    else:
        config = zenoh.Config()
        insert_option(config, "mode", mode.value)
        insert_option(config, "scouting/multicast/enabled", False)
        insert_option(config, "scouting/gossip/enabled", False)
        # With scouting off, the 500 ms a router/peer waits for scouted peers at open is dead time.
        insert_option(config, "scouting/delay", 0)
        insert_option(config, "timestamping/enabled", True)
        if connect is None:
            connect = _default_connect(mode)
        if listen is None:
            listen = _default_listen(mode)
    if connect is not None:
        insert_option(config, "connect/endpoints", connect)
    if listen is not None:
        insert_option(config, "listen/endpoints", listen)
    if config_file is not None:
        wide = [e for e in endpoints_of(config, "listen") if _WILDCARD_HOST_RE.search(e)]
        if wide:
            _log.warning("zenoh will listen on every network interface: %s (from %s)", ", ".join(wide), config_file)
    return config


def endpoints_of(config: zenoh.Config, which: str) -> list[str]:
    """The ``connect`` or ``listen`` endpoints of ``config`` for its own mode."""
    endpoints = config_value(config, f"{which}/endpoints")
    if isinstance(endpoints, dict):  # a mode-dependent value: {router: [...], peer: [...]}
        endpoints = endpoints.get(config_value(config, "mode") or Mode.PEER.value, [])
    return list(endpoints or [])


def describe_zenoh_error(err: BaseException) -> str:
    """A one-line message of a ``zenoh.ZError`` without its Rust source locations."""
    text = _SOURCE_LOCATION_RE.sub("", str(err))
    text = re.sub(r"\s+", " ", text).strip()
    return text.rstrip(".") or type(err).__name__


def open_session(config: zenoh.Config) -> zenoh.Session:
    """``zenoh.open(config)``, with failures raised as one-line TransportError."""
    try:
        return zenoh.open(config)
    except zenoh.ZError as err:
        message = describe_zenoh_error(err)
        if "Address already in use" in message:
            listen = ", ".join(endpoints_of(config, "listen")) or "the listen endpoint"
            message = f"cannot listen on {listen}: address already in use (is another router running?)"
        elif "Unable to connect" in message:
            connect = ", ".join(endpoints_of(config, "connect")) or "any endpoint"
            message = f"cannot connect to {connect}: no zenoh router answers there (start `afcbench router`)"
        raise TransportError(message) from err


def add_cli_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--connect``, ``--listen`` (repeatable) and ``--zenoh-config`` to ``parser``."""
    group = parser.add_argument_group("zenoh")
    group.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        default=None,
        help=f"zenoh endpoint to connect to (repeatable; default {DEFAULT_ROUTER_ENDPOINT})",
    )
    group.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        default=None,
        help="zenoh endpoint to listen on (repeatable; router default "
        f"{DEFAULT_ROUTER_ENDPOINT}, clients none)",
    )
    group.add_argument(
        "--zenoh-config",
        metavar="FILE.json5",
        default=None,
        help="zenoh configuration file replacing the defaults (--connect/--listen still apply)",
    )


def config_from_args(args: argparse.Namespace, mode: Mode | str) -> zenoh.Config:
    """The configuration for parsed ``args`` (see :func:`add_cli_arguments`)."""
    return make_config(
        mode=mode,
        connect=getattr(args, "connect", None),
        listen=getattr(args, "listen", None),
        config_file=getattr(args, "zenoh_config", None),
    )
