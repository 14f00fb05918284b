"""``afcbench bench host``: the floor this host and transport give a loop that does no work
(:mod:`afcbench.host_floor`): the emulator's timer alone, then bare round trips over the
loop's transport, paced at the loop's rate and free-running.

``afcbench bench loop --floor`` runs it right after the loop, with the same rate, link and
scheduling, and says whether the issue's target is within reach above that floor. With
``--transport can --can-interface udp_multicast`` it runs inside a temporary network
namespace, as ``bench loop`` does.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from collections.abc import Callable
from typing import Any

from afcbench.errors import TransportError
from afcbench.link.factory import Transport, add_link_arguments, link_arguments
from afcbench.node import cpu_latency_argument
from afcbench.rt import fifo_argument, loop_fifo_priority

__all__ = ["add_parser", "bench_host", "floor_of"]


def bench_host(args: argparse.Namespace) -> dict[str, Any]:
    from afcbench.commands.bench_loop import in_own_namespace, needs_own_namespace
    from afcbench.host_floor import RoundTripEnd, free_round_trips, paced_round_trips, timer_floor
    from afcbench.launcher import free_tcp_endpoint
    from afcbench.link.can import network_namespace_name
    from afcbench.rt import cpu_latency_request, try_realtime

    if needs_own_namespace(args):
        return in_own_namespace(["bench", "host", *_argv(args)], timeout_s=3 * args.duration + 120)
    transport = Transport(args.transport)
    end = (RoundTripEnd(transport="zenoh", endpoint=free_tcp_endpoint()) if transport is Transport.ZENOH else
           RoundTripEnd(transport="can", can_interface=args.can_interface, can_channel=args.can_channel))
    with cpu_latency_request(args.cpu_dma_latency) as latency_held:
        # Lockstep's ceiling under lockstep's scheduling first; then the wall clock's policy.
        free = free_round_trips(end, duration_s=args.duration)
        fifo = loop_fifo_priority(args.fifo, clock="wall")
        if fifo is not None and not try_realtime(fifo_priority=fifo).fifo:
            fifo = None
        timer = timer_floor(rate_hz=args.rate, duration_s=args.duration)
        paced = paced_round_trips(end, rate_hz=args.rate, duration_s=args.duration, fifo=fifo)
    return {
        "benchmark": "host",
        "rate_hz": args.rate,
        "duration_s": args.duration,
        "sched_fifo": fifo,
        "cpu_dma_latency_us": args.cpu_dma_latency if latency_held else None,
        "timer": timer,
        "paced_round_trips": paced,
        "free_round_trips": free,
        "network_namespace": network_namespace_name(),
        "cpus": os.cpu_count(),
        "load_average": [round(x, 2) for x in os.getloadavg()],
    }


def _argv(args: argparse.Namespace) -> list[str]:
    words = ["--rate", repr(args.rate), "--duration", repr(args.duration), "--fifo", str(args.fifo),
             *link_arguments(args),
             *(["--cpu-dma-latency", str(args.cpu_dma_latency)] if args.cpu_dma_latency is not None else [])]
    # The direct link's endpoint of a loop is not this benchmark's: it picks its own.
    if "--loop-endpoint" in words:
        at = words.index("--loop-endpoint")
        del words[at : at + 2]
    return words


def floor_of(args: argparse.Namespace, *, duration_s: float) -> dict[str, Any]:
    """``bench host`` for the loop of ``args`` (rate, link, --fifo), in a process of its
    own (its SCHED_FIFO must not reach the bench's later processes)."""
    argv = [sys.executable, "-m", "afcbench.cli", "bench", "host",
            *_argv(argparse.Namespace(**{**vars(args), "duration": duration_s}))]
    done = subprocess.run(argv, capture_output=True, text=True, timeout=3 * duration_s + 120, check=False)
    if done.returncode != 0:
        raise TransportError(f"bench host failed: {done.stderr.strip()[-2000:]}")
    result: dict[str, Any] = json.loads(done.stdout)
    return result


def add_parser(benches: Any, *, run: Callable[[argparse.Namespace], int]) -> None:
    host = benches.add_parser("host", help="the floor under bench loop: the timer alone and bare round trips "
                                           "over the loop's transport")
    host.add_argument("--rate", type=float, default=400.0, metavar="HZ", help="loop rate (default 400, the paper's)")
    host.add_argument("--duration", type=float, default=10.0, metavar="S",
                      help="seconds for each of: the timer, paced round trips, free-running ones (default 10)")
    add_link_arguments(host)
    host.add_argument("--fifo", type=fifo_argument, default="auto", metavar="auto|off|PRIORITY",
                      help="SCHED_FIFO, as bench loop (default auto: 50 when permitted)")
    host.add_argument("--cpu-dma-latency", type=cpu_latency_argument, default=None, metavar="US",
                      help="hold the CPUs' wake-up latency at US us while measuring, as bench loop (default: not asked)")
    host.set_defaults(func=run, bench_func=bench_host)
