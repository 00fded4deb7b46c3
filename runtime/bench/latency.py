"""`ugv bench latency`: the virtual bench's pipeline latency beside the Zenoh round-trip floor.

The floor: a client publishes a small payload through the router to a second client that echoes
it back (both on loopback, the same topology as the nodes); half the round trip is one hop, the
least any bus hop of the pipeline can cost on this machine. The pipeline has three hops (bridge ->
tracker -> controller -> CAN driver) plus the cores' work.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from runtime.demo import DEPLOY, free_port, run_demo


def zenoh_round_trip(n: int = 500, payload_bytes: int = 200) -> dict[str, float]:
    from runtime.bus.router import open_router
    from runtime.bus.session import open_session

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    node_cfg = DEPLOY / "zenoh" / "node.json5"
    rtts: list[float] = []
    with (
        open_router(endpoint),
        open_session(node_cfg, connect=[endpoint]) as a,
        open_session(node_cfg, connect=[endpoint]) as b,
    ):
        pong = b.declare_publisher("bench/pong")
        echo = b.declare_subscriber("bench/ping", lambda s: pong.put(s.payload))
        got = threading.Event()
        back = a.declare_subscriber("bench/pong", lambda s: got.set())
        ping = a.declare_publisher("bench/ping")
        data = b"x" * payload_bytes
        time.sleep(0.3)  # let both subscriptions propagate through the router
        for _ in range(n):
            got.clear()
            t0 = time.perf_counter()
            ping.put(data)
            if got.wait(1.0):
                rtts.append((time.perf_counter() - t0) * 1e3)
        echo.undeclare()
        back.undeclare()
    a_ = np.asarray(rtts)
    return {
        "rtt_p50_ms": float(np.percentile(a_, 50)),
        "rtt_p99_ms": float(np.percentile(a_, 99)),
        "hop_p50_ms": float(np.percentile(a_, 50) / 2),
        "hop_p99_ms": float(np.percentile(a_, 99) / 2),
        "n": int(a_.size),
    }


def run(duration_s: float, out: Path) -> dict[str, Any]:
    floor = zenoh_round_trip()
    summary = run_demo(duration_s, out)
    return {"zenoh_floor": floor, "latency_ms": summary["latency_ms"], "control_period_ms": 50.0}
