"""The ``afcbench`` command line (SPEC §3): one subcommand per process or tool.

Each command module offers ``register(subparsers)`` (which adds its parser and sets
``func``) and returns an exit code from its handler. Errors of afcbench's own tree end
as one clear line on stderr and a non-zero exit.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

from afcbench import __version__
from afcbench.errors import AfcbenchError

__all__ = ["main", "build_parser"]

# Modules that contribute subcommands, in the order of ``afcbench --help``.
_COMMAND_MODULES = (
    "afcbench.launcher",
    "plant_emulator.process",
    "controller.process",
    "dashboard.command",
    "afcbench.router",
    "afcbench.commands.status",
    "afcbench.commands.recording",
    "afcbench.commands.simulate",
    "afcbench.report",
    "afcbench.commands.sweep",
    "afcbench.commands.tune",
    "afcbench.commands.bench",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="afcbench",
        description="Hardware-in-the-loop testbench for adaptive friction compensation.",
    )
    parser.add_argument("--version", action="version", version=f"afcbench {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-v: debug)")
    parser.add_argument("-q", "--quiet", action="store_true", help="warnings and errors only")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in _COMMAND_MODULES:
        importlib.import_module(name).register(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.WARNING if args.quiet else logging.INFO - 10 * min(args.verbose, 1)
    logging.basicConfig(level=level, format="%(asctime)s %(name)s %(levelname)s: %(message)s")
    from afcbench.commands.recording import one_line_warnings

    try:
        with one_line_warnings(args.command):
            return int(args.func(args) or 0)
    except AfcbenchError as err:
        print(f"afcbench {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # output piped into `head` and the like
        sys.stderr.close()
        return 0


if __name__ == "__main__":
    sys.exit(main())
