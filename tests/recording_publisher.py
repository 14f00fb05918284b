"""A bounded synthetic bench for the recorder's tests: valid messages on a bench's keys.

Every sample k (at ``--rate`` Hz, ``--samples`` of them, absolute deadlines) puts
``plant/state``, ``plant/command`` and ``controller/telemetry`` with ``seq = k``; once a
second ``bench/stats`` of the emulator and the controller; optionally the supervisory
puts (friction, params, reference) at a third, a half and two thirds of the run, and a
handful of invalid payloads first. ``--events K:E,...`` sets telemetry ``error = E`` at
sample K (0.001 elsewhere) for trigger tests. Prints one JSON line when done.

    python tests/recording_publisher.py --connect tcp/127.0.0.1:PORT --bench ID --samples 3000
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import zenoh  # noqa: E402

from afcbench import messages  # noqa: E402
from afcbench.keys import Key, key_expr  # noqa: E402
from afcbench.link.zenoh import declare_alive  # noqa: E402
from afcbench.messages import (  # noqa: E402
    BenchStats,
    FrictionPut,
    ParamsPut,
    PlantCommand,
    PlantState,
    ReferencePut,
    Telemetry,
)
from afcbench.rt import DeadlineTimer  # noqa: E402
from afcbench.zenoh_config import make_config, open_session  # noqa: E402

INVALID = (
    (Key.STATE, b"not json"),
    (Key.STATE, b'{"t": 0.0}'),
    (Key.TELEMETRY, b'{"t": 1e999, "reference": 0}'),
    (Key.FRICTION, b'{"friction_level": -1.0}'),
    (Key.COMMAND, b'{"t": 0.0, "u": 0.0, "seq": -4}'),
)
"""(key, payload): two on plant/state, one each on telemetry, friction and command"""


def state(k: int, ts: float, kc: float) -> PlantState:
    return PlantState(t=k * ts, position=math.sin(k * ts), velocity=math.cos(k * ts),
                      friction_level=kc, friction_force=-kc, stuck=k % 7 == 0, seq=k)


def telemetry(k: int, ts: float, error: float) -> Telemetry:
    return Telemetry(t=k * ts, reference=1.0, reference_filtered=0.9, error=error, u_nominal=0.5,
                     compensation=0.1 * math.sin(k * ts), u=0.6, kc_hat=2.0 + 1e-4 * k,
                     sigma=(k % 3) - 1, scheme="adaptive", seq=k)


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--connect", required=True)
    parser.add_argument("--bench", required=True)
    parser.add_argument("--samples", type=int, required=True)
    parser.add_argument("--rate", type=float, default=1000.0)
    parser.add_argument("--events", default="", help="K:E,... telemetry error E at sample K")
    parser.add_argument("--supervisory", action="store_true")
    parser.add_argument("--invalid", action="store_true")
    parser.add_argument("--wait-before-drop-us", type=int, default=1_000_000)
    parser.add_argument("--roles", default="", help="liveliness roles to declare, e.g. emulator,controller")
    args = parser.parse_args()
    if not 0 < args.samples <= 1_000_000:
        parser.error("--samples must be in 1..1000000")
    events = {int(k): float(e) for k, e in (item.split(":") for item in args.events.split(",") if item)}
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())

    config = make_config(mode="client", connect=[args.connect])
    # Three puts at once from one process onto zenoh's 2-batch queue: with the default
    # 1 ms wait-before-drop a busy 2-core machine drops some *here*, before the router,
    # which is no test of the recorder (see ROUTER_DROP_WAIT_US in recording_helpers).
    config.insert_json5("transport/link/tx/queue/congestion_control/drop/wait_before_drop",
                        str(args.wait_before_drop_us))
    session = open_session(config)
    tokens = [declare_alive(session, args.bench, role) for role in args.roles.split(",") if role]
    publishers = {
        key: session.declare_publisher(key_expr(args.bench, key), express=True,
                                       congestion_control=zenoh.CongestionControl.DROP)
        for key in (Key.STATE, Key.COMMAND, Key.TELEMETRY, Key.STATS)
    }
    deadline = time.monotonic() + 10.0
    while not publishers[Key.STATE].matching_status.matching:
        if time.monotonic() > deadline or stop.is_set():
            print(json.dumps({"error": "nobody subscribed to plant/state"}), flush=True)
            return 1
        time.sleep(0.01)
    if args.invalid:
        for key, payload in INVALID:
            session.put(key_expr(args.bench, key), payload)
    puts = {}
    if args.supervisory:
        puts = {
            args.samples // 3: (Key.FRICTION, FrictionPut(friction_level=6.0)),
            args.samples // 2: (Key.PARAMS, ParamsPut(P=5.0, lambda_=12.0)),
            2 * args.samples // 3: (Key.REFERENCE, ReferencePut(points=[(0.0, 0.0), (1.0, 0.5)])),
        }
    ts = 1.0 / args.rate
    per_second = max(1, round(args.rate))
    kc = 4.0
    timer = DeadlineTimer(round(1e9 / args.rate))
    started = time.time_ns()
    published = 0
    for k in range(args.samples):
        if stop.is_set():
            break
        timer.wait()
        if k in puts:
            key, message = puts[k]
            session.put(key_expr(args.bench, key), messages.encode(message))
            if isinstance(message, FrictionPut):
                kc = message.friction_level
        publishers[Key.STATE].put(messages.encode(state(k, ts, kc)))
        publishers[Key.COMMAND].put(messages.encode(PlantCommand(t=k * ts, u=0.6, seq=k)))
        publishers[Key.TELEMETRY].put(messages.encode(telemetry(k, ts, events.get(k, 0.001))))
        if k % per_second == per_second - 1:
            for role in ("emulator", "controller"):
                publishers[Key.STATS].put(messages.encode(BenchStats(
                    role=role, rate_hz=args.rate, latency_p50_us=50.0, latency_p99_us=300.0,
                    deadline_misses=timer.misses, samples=k + 1, rejected=0)))
        published = k + 1
    ended = time.time_ns()
    for token in tokens:
        token.undeclare()
    session.close()
    print(json.dumps({"published": published, "started_unix_ns": started, "ended_unix_ns": ended,
                      "deadline_misses": timer.misses, "skipped": timer.skipped}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
