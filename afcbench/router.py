"""``afcbench router``: a zenoh router every process of a bench connects to.

By default it listens on ``tcp/127.0.0.1:7447`` only, with multicast scouting off
(:mod:`afcbench.zenoh_config`). It runs until SIGINT / SIGTERM. A busy port or a bad
endpoint is one line on stderr and exit code 1, not a traceback.

``python -m afcbench.router [--listen ...]`` runs it without the top-level CLI.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from types import FrameType

import zenoh

from afcbench.errors import AfcbenchError
from afcbench.keys import validate_bench_id
from afcbench.zenoh_config import (
    Mode,
    add_cli_arguments,
    config_from_args,
    config_value,
    endpoints_of,
    open_session,
)

__all__ = ["register", "run", "run_router", "main"]

_log = logging.getLogger(__name__)

ROLE = "router"


def run_router(
    config: zenoh.Config,
    *,
    stop_event: threading.Event,
    ready: Callable[[zenoh.Session], None] | None = None,
    bench: str | None = None,
) -> None:
    """Keep a router-mode session on ``config`` open until ``stop_event`` is set.

    ``ready`` is called with the open session (tests use it to know when to connect).
    With ``bench``, the router also declares the liveliness token
    ``afc/<bench>/alive/router``. Raises TransportError if the session cannot open.
    """
    mode = config_value(config, "mode") or Mode.PEER.value
    if mode != Mode.ROUTER.value:
        _log.warning("running a router on a %r-mode configuration", mode)
    session = open_session(config)
    try:
        token = None
        if bench is not None:
            from afcbench.link.zenoh import declare_alive  # the link layer is not needed otherwise

            token = declare_alive(session, validate_bench_id(bench), ROLE)
        _log.info(
            "zenoh router %s listening on %s",
            session.zid(),
            ", ".join(endpoints_of(config, "listen")) or "(nothing)",
        )
        if ready is not None:
            ready(session)
        stop_event.wait()
        _log.info("zenoh router stopping")
        if token is not None:
            token.undeclare()
    finally:
        session.close()


@contextmanager
def _stop_on_signals(stop_event: threading.Event) -> Iterator[None]:
    """Set ``stop_event`` on SIGINT / SIGTERM while in the block (main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, _frame: FrameType | None) -> None:
        _log.info("received %s", signal.Signals(signum).name)
        stop_event.set()

    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> argparse.ArgumentParser:
    """Add the ``router`` command to the CLI's subparsers."""
    parser: argparse.ArgumentParser = subparsers.add_parser(
        "router",
        help="run the zenoh router the bench's processes connect to",
        description="Run a zenoh router (default: listen on tcp/127.0.0.1:7447, no multicast scouting).",
    )
    _add_arguments(parser)
    parser.set_defaults(func=run)
    return parser


def _add_arguments(parser: argparse.ArgumentParser) -> None:
    add_cli_arguments(parser)
    parser.add_argument(
        "--bench",
        default=None,
        metavar="ID",
        help="also declare the liveliness token afc/<ID>/alive/router",
    )


def run(args: argparse.Namespace) -> int:
    """Run the router for parsed ``args``; return the exit code."""
    stop_event = threading.Event()
    try:
        config = config_from_args(args, Mode.ROUTER)
        with _stop_on_signals(stop_event):
            run_router(config, stop_event=stop_event, bench=getattr(args, "bench", None))
    except (AfcbenchError, ValueError) as err:
        print(f"afcbench router: error: {err}", file=sys.stderr)
        return 1
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m afcbench.router", description=__doc__.splitlines()[0])
    _add_arguments(parser)
    parser.add_argument("-v", "--verbose", action="store_true", help="log at INFO level")
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
    )
    return run(args)


if __name__ == "__main__":
    sys.exit(main())
