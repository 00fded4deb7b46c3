"""`ugv bench latency`: the virtual bench's pipeline latency beside the Zenoh round-trip floor.

The floor: a session publishes a small payload to a second one that echoes it back, both opened
from the nodes' own config (deploy/zenoh/node.json5: peers on loopback that link directly, the
router for discovery), so the floor has the nodes' topology; half the round trip is one hop, the
least any bus hop of the pipeline can cost on this machine. Measured twice:
- back to back (the classic floor: both ends hot, in one process);
- paced: one ping every `pace_s`, the echo in its own process, so both ends sleep between
  messages like the nodes do between lidar frames. Each hop then pays the wake-up of a sleeping
  process; that, not the back-to-back figure, is what each of the pipeline's hops can approach.
  Measured again with the CPU latency request held (idle CPUs poll instead of sleeping), as the
  perception bridge holds it for the hot path by default (runtime/launch/cpu_latency.py).
The pipeline has three hops (bridge -> tracker -> controller -> CAN driver) plus the cores' work;
summary.json's latency_ms.stages says where each millisecond goes (runtime/latency.py).
"""

from __future__ import annotations

import os
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from runtime.demo import DEPLOY, Overrides, free_port, run_demo
from runtime.launch.cpu_latency import CpuLatencyConfig, cpuidle_driver, held_request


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


def _echo(endpoint: str) -> None:
    """The paced floor's far end (`python -m runtime.bench.latency ENDPOINT`): echo until killed."""
    from runtime.bus.session import open_session

    with open_session(DEPLOY / "zenoh" / "node.json5", connect=[endpoint]) as b:
        pong = b.declare_publisher("bench/pong")
        b.declare_subscriber("bench/ping", lambda s: pong.put(s.payload))
        threading.Event().wait()


def paced_round_trip(n: int = 100, pace_s: float = 0.02, payload_bytes: int = 200) -> dict[str, float]:
    """Round trips to an echo in another process, one every `pace_s` (both ends idle between)."""
    import subprocess

    from runtime.bus.router import open_router
    from runtime.bus.session import open_session

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    rtts: list[float] = []
    with open_router(endpoint):
        echo = subprocess.Popen(
            [sys.executable, "-m", "runtime.bench.latency", endpoint],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        try:
            with open_session(DEPLOY / "zenoh" / "node.json5", connect=[endpoint]) as a:
                got = threading.Event()
                back = a.declare_subscriber("bench/pong", lambda s: got.set())
                ping = a.declare_publisher("bench/ping")
                data = b"x" * payload_bytes
                deadline = time.monotonic() + 10.0
                while not ping.matching_status.matching and time.monotonic() < deadline:
                    time.sleep(0.01)  # the echo process is up and subscribed
                time.sleep(0.2)  # and its reply path too
                for _ in range(n):
                    got.clear()
                    t0 = time.perf_counter()
                    ping.put(data)
                    if got.wait(1.0):
                        rtts.append((time.perf_counter() - t0) * 1e3)
                    time.sleep(pace_s)
                back.undeclare()
        finally:  # ended by its own pid, whatever happened above
            echo.terminate()
            try:
                echo.wait(5)
            except subprocess.TimeoutExpired:
                echo.kill()
                echo.wait()
    if not rtts:
        return {"rtt_p50_ms": float("nan"), "hop_p50_ms": float("nan"), "hop_p99_ms": float("nan"), "n": 0}
    a_ = np.asarray(rtts)
    return {
        "rtt_p50_ms": float(np.percentile(a_, 50)),
        "hop_p50_ms": float(np.percentile(a_, 50) / 2),
        "hop_p99_ms": float(np.percentile(a_, 99) / 2),
        "pace_ms": pace_s * 1e3,
        "n": int(a_.size),
    }


def machine_load() -> tuple[float, float, float] | None:
    """The 1, 5 and 15 min load averages (other jobs on the machine disturb wall-clock figures)."""
    try:
        return os.getloadavg()
    except OSError:
        return None


def run(duration_s: float, out: Path, overrides: Overrides | None = None) -> dict[str, Any]:
    """The zenoh floors, then the virtual bench for `duration_s` with `overrides` (the bench's knobs).

    The paced floor is measured twice: idle CPUs sleeping, and with the CPU latency request held
    by this process (runtime/launch/cpu_latency.py), as the perception bridge holds it by default."""
    o = overrides or Overrides()
    load_before = machine_load()
    floor = zenoh_round_trip()
    paced = paced_round_trip()
    polling = None  # the same with idle CPUs polling, if this process may hold the request
    with held_request(CpuLatencyConfig(hold=True)) as request:
        if request.held:
            polling = paced_round_trip()
    summary = run_demo(duration_s, out, overrides=o)
    default = "deployment default"
    return {
        "tick_schedule": o.tick_schedule or default,
        "rehearse": list(o.rehearse) if o.rehearse is not None else default,
        "cpu_latency_hold": o.cpu_latency_hold if o.cpu_latency_hold is not None else default,
        "zenoh_floor": floor,
        "zenoh_floor_paced": paced,
        "zenoh_floor_paced_polling": polling,
        "latency_ms": summary["latency_ms"],
        "ticks": summary.get("ticks", {}),
        "control_period_ms": 50.0,
        "load_avg": {"before": load_before, "after": machine_load()},
        # What the CPU latency request can act on: "none" (no idle states to constrain) makes the
        # held and the unheld runs alike (docs/latency.md "On a kernel without a cpuidle driver").
        "cpuidle_driver": cpuidle_driver(),
        "tracking": summary.get("tracking", {}),
    }


if __name__ == "__main__":
    _echo(sys.argv[1])
