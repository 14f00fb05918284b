"""``afcbench dashboard``: the Viser web app of one bench.

    afcbench dashboard --bench ID --port 8080 [--host 127.0.0.1] [--connect ENDPOINT]
                       [--scenario NAME] [--record-dir DIR]

It prints one line, ``afcbench dashboard: http://HOST:PORT (bench ID)``, once it
serves, and runs until SIGINT / SIGTERM. A busy port is an error (viser would
silently take the next one); ``--port 0`` takes any free port and prints it.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from pathlib import Path
from types import FrameType
from typing import Any

from afcbench.keys import DEFAULT_BENCH, validate_bench_id
from afcbench.scenario import load_scenario
from afcbench.zenoh_config import Mode, add_cli_arguments, config_from_args, open_session

__all__ = ["register", "run", "main", "DEFAULT_PORT", "DEFAULT_SCENARIO"]

_log = logging.getLogger(__name__)

DEFAULT_PORT = 8080
DEFAULT_SCENARIO = "servo-bench"


def _bench(text: str) -> str:
    try:
        return validate_bench_id(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from err


def _port(text: str) -> int:
    try:
        port = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a port number") from None
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"port {port} is not in 0..65535")
    return port


def _refresh_hz(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not 1.0 <= value <= 60.0:
        raise argparse.ArgumentTypeError(f"{value:g} Hz is not in 1..60")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--bench", type=_bench, default=DEFAULT_BENCH, metavar="ID",
                        help=f"bench id, the key prefix afc/<ID>/ (default {DEFAULT_BENCH})")
    parser.add_argument("--port", type=_port, default=DEFAULT_PORT,
                        help=f"HTTP port (default {DEFAULT_PORT}; 0 = any free port); a busy port is an error")
    parser.add_argument("--host", default="127.0.0.1",
                        help="address to bind (default 127.0.0.1). The dashboard has NO authentication: "
                             "reach it from another machine through an SSH tunnel, not by binding 0.0.0.0")
    parser.add_argument("--scenario", default=DEFAULT_SCENARIO, metavar="NAME",
                        help=f"scenario the bench runs: sets the brake's range, the initial control values "
                             f"and the 3-D view (default {DEFAULT_SCENARIO})")
    parser.add_argument("--record-dir", type=Path, default=Path("."), metavar="DIR",
                        help="where the record button writes NAME.mcap (default: the current directory)")
    parser.add_argument("--refresh-hz", type=_refresh_hz, default=20.0, metavar="HZ",
                        help="plot and 3-D refresh rate, 1..60 (default 20)")
    add_cli_arguments(parser)


def register(subparsers: Any) -> argparse.ArgumentParser:
    parser = subparsers.add_parser(
        "dashboard",
        help="web dashboard of a bench (Viser): brake slider, live plots, 3-D view",
        description="Serve the Viser dashboard of one bench: change the friction live and watch the "
                    "compensation act. No authentication: binds 127.0.0.1 unless --host says otherwise.",
    )
    add_arguments(parser)
    parser.set_defaults(func=run)
    return parser


def _recorder_args(args: argparse.Namespace) -> tuple[str, ...]:
    """The scenario and the zenoh flags again, for the recorder child process."""
    out: list[str] = [args.scenario]
    for endpoint in args.connect or ():
        out += ["--connect", endpoint]
    if args.zenoh_config:
        out += ["--zenoh-config", args.zenoh_config]
    return tuple(out)


def run(args: argparse.Namespace) -> int:
    """Serve until SIGINT / SIGTERM; errors of afcbench's tree propagate to the CLI."""
    from dashboard.app import DashboardApp, check_port  # viser is imported only when the command runs

    scenario = load_scenario(args.scenario)
    check_port(args.host, args.port)  # before anything else starts (start_viser checks again)
    stop = threading.Event()

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        _log.info("received %s", signal.Signals(signum).name)
        stop.set()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        session = open_session(config_from_args(args, Mode.CLIENT))
        try:
            app = DashboardApp(
                session, bench=args.bench, scenario=scenario, host=args.host, port=args.port,
                refresh_hz=args.refresh_hz, record_dir=args.record_dir, recorder_args=_recorder_args(args),
            )
            with app:
                print(f"afcbench dashboard: {app.url} (bench {args.bench})", flush=True)
                stop.wait()
        finally:
            session.close()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m dashboard.command``: the same command without the top-level CLI."""
    from afcbench.errors import AfcbenchError

    parser = argparse.ArgumentParser(prog="afcbench dashboard", description=__doc__.splitlines()[0])
    add_arguments(parser)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s %(levelname)s: %(message)s")
    try:
        return run(args)
    except (AfcbenchError, ValueError) as err:
        print(f"afcbench dashboard: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
