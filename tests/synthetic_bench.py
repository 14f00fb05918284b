"""A stand-in bench in one process, for dashboard tests when `afcbench up` is not there.

The scenario's own plant and compensator (``afcbench.simulate.build_loop``), stepped in
wall time every Ts; it publishes ``plant/state``, ``controller/telemetry`` and
``bench/stats`` and applies ``plant/friction``, ``controller/params`` and ``reference``
puts exactly like the real processes do (through SupervisoryChannel). Run with
``python tests/synthetic_bench.py --connect tcp/127.0.0.1:PORT --bench ID``.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from afcbench import messages  # noqa: E402
from afcbench.keys import Key, key_expr  # noqa: E402
from afcbench.link.zenoh import SupervisoryChannel, declare_alive  # noqa: E402
from afcbench.messages import BenchStats, FrictionPut, ParamsPut, ReferencePut  # noqa: E402
from afcbench.reference import Reference  # noqa: E402
from afcbench.rt import DeadlineTimer, LatencyStats  # noqa: E402
from afcbench.scenario import load_scenario  # noqa: E402
from afcbench.simulate import build_loop  # noqa: E402
from afcbench.zenoh_config import Mode, make_config, open_session  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--connect", required=True)
    parser.add_argument("--bench", required=True)
    parser.add_argument("--scenario", default="servo-bench")
    args = parser.parse_args()
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    scenario = load_scenario(args.scenario)
    emulated, controller = build_loop(scenario)
    plant = emulated.plant
    Ts = scenario.controller.Ts
    with open_session(make_config(mode=Mode.CLIENT, connect=[args.connect])) as session:
        tokens = [declare_alive(session, args.bench, role) for role in ("emulator", "controller")]
        channel = SupervisoryChannel(session, bench=args.bench)
        pub = {k: session.declare_publisher(key_expr(args.bench, k)) for k in (Key.STATE, Key.TELEMETRY, Key.STATS)}
        timer = DeadlineTimer(round(Ts * 1e9))
        lateness = LatencyStats(capacity=2000)
        k = 0
        last_stats = time.monotonic()
        while not stop.is_set():
            lateness.add(timer.wait())
            t = k * Ts
            for key, message in channel.drain():
                if isinstance(message, FrictionPut):
                    emulated.set_friction_level(message.friction_level)
                elif isinstance(message, ParamsPut):
                    controller.set_params(**message.changes())
                elif isinstance(message, ReferencePut):
                    controller.set_reference(Reference(message.points, start=t))
            position, velocity = emulated.sample()
            u = controller.step(t, position, velocity)
            pub[Key.STATE].put(messages.encode(emulated.state(k)))
            pub[Key.TELEMETRY].put(messages.encode(controller.telemetry(k)))
            plant.advance((k + 1) * Ts, u)
            k += 1
            if time.monotonic() - last_stats >= 1.0:
                last_stats = time.monotonic()
                summary = lateness.summary()
                for role in ("emulator", "controller"):
                    pub[Key.STATS].put(messages.encode(BenchStats(
                        role=role, rate_hz=1.0 / Ts, latency_p50_us=summary.p50_us, latency_p99_us=summary.p99_us,
                        deadline_misses=timer.misses, samples=k, rejected=sum(channel.rejected.values()),
                    )))
        channel.close()
        for token in tokens:
            token.undeclare()
    return 0


if __name__ == "__main__":
    sys.exit(main())
