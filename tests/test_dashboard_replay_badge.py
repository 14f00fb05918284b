"""The dashboard marks a bench fed by `afcbench replay` (its `alive/replay` token)."""

from __future__ import annotations

import time

from afcbench.link.zenoh import declare_alive
from dashboard.app import replay_banner
from dashboard.state import BenchModel


def test_status_shows_a_replay_badge_while_a_replay_is_alive(zenoh_session_factory) -> None:
    observer, replayer = zenoh_session_factory(), zenoh_session_factory()
    model = BenchModel(observer, bench="rb")
    try:
        assert replay_banner(model.alive) is None
        token = declare_alive(replayer, "rb", "replay")
        deadline = time.monotonic() + 5.0
        while "replay" not in model.alive and time.monotonic() < deadline:
            time.sleep(0.02)
        assert "REPLAY" in (replay_banner(model.alive) or "")
        token.undeclare()
        deadline = time.monotonic() + 5.0
        while "replay" in model.alive and time.monotonic() < deadline:
            time.sleep(0.02)
        assert replay_banner(model.alive) is None
    finally:
        model.close()
