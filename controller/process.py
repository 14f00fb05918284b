"""``afcbench controller``: the control loop as a bench process over Zenoh."""

from __future__ import annotations

import argparse
import logging
import threading
from pathlib import Path
from typing import Any

from afcbench.cli_args import add_scenario_arguments, scenario_from_args
from afcbench.keys import Key
from afcbench.link.factory import add_link_arguments, loop_node_config, open_controller_link
from afcbench.link.zenoh import SupervisoryChannel
from afcbench.messages import ParamsPut, ReferencePut
from afcbench.node import BenchNode, add_lossless_argument, add_node_arguments, add_realtime_arguments, stop_after, stop_on_signals, write_json
from afcbench.rt import cpu_latency_request, try_realtime
from controller.loop import ControlLoop

__all__ = ["register", "run"]

_log = logging.getLogger(__name__)

ROLE = "controller"


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "controller", help="the networked controller (answers plant/state with plant/command)",
        description="Run Algorithm 1 (or a baseline) of a scenario as a networked control loop.",
    )
    add_scenario_arguments(parser, optional=True, runs=True)
    parser.add_argument("--telemetry-every", type=int, default=1, metavar="N",
                        help="publish controller/telemetry for one sample in N (default 1)")
    parser.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S wall seconds")
    parser.add_argument("--stats-json", type=Path, default=None, metavar="FILE",
                        help="write the whole run's timing figures to FILE at exit")
    add_link_arguments(parser)
    add_realtime_arguments(parser)
    add_lossless_argument(parser)
    add_node_arguments(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    scenario, _ = scenario_from_args(args)
    if args.telemetry_every < 1:
        raise SystemExit("afcbench controller: error: --telemetry-every must be >= 1")
    stop = threading.Event()
    config = loop_node_config(args, listens=True)
    with BenchNode(role=ROLE, bench=args.bench, config=config, lossless=args.lossless) as node, stop_on_signals(stop):
        link = open_controller_link(args, session=node.session, bench=node.bench)
        puts = SupervisoryChannel(node.session, bench=node.bench, keys=[Key.PARAMS, Key.REFERENCE])
        try:
            loop = ControlLoop(
                scenario,
                link=link,
                puts=lambda: [m for _, m in puts.drain() if isinstance(m, (ParamsPut, ReferencePut))],
                publish_telemetry=node.put,
                publish_stats=node.put,
                rejected_elsewhere=lambda: sum(puts.rejected.values()),
                telemetry_every=args.telemetry_every,
                reactive=True,  # answer from the link's receiving thread
            )
            _log.info("controller: %s, scheme %s, Ts = %g s, bench %s", scenario.name,
                         scenario.controller.scheme, scenario.controller.Ts, node.bench)
            try_realtime(cpu=args.cpu, fifo_priority=args.fifo)
            stop_after(stop, args.duration)
            with cpu_latency_request(args.cpu_dma_latency):
                totals = loop.run(stop)
        finally:
            puts.close()
            link.close()
    _log.info("controller: %d samples answered, compute p50 %.0f us p99 %.0f us, %d states skipped, %d rejected",
                 totals.samples, totals.latency_p50_us, totals.latency_p99_us, totals.deadline_misses, totals.rejected)
    write_json(args.stats_json, totals.as_dict())
    return 0
