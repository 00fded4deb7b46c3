"""Per-call time of the controller node's stage: ControllerCore.tick + the governor hook.

    .venv/bin/python tests/bench_controller_tick.py [--cold-calls 150]

Inputs: the recorded TargetPrediction / VehiclePose sequence of paper.toml seed 1
(tests/data/mpc_paper_io.npz), through the shipped "mpc" pipeline's controller. Three regimes:
hot (back to back), cold-sleep (50 ms asleep between calls: the node's 10-20 Hz) and cold-touch
(8 MB of memory walked between calls: caches flushed) and cold-spin (50 ms of busy waiting: the
CPU never idles). The bare MPC step is timed the same way. First the construction time of the
core: its kernels are loaded (from numba's cache, or compiled) then, not on the first tick.
Wall time and the thread's CPU time per call: on a shared machine (a soak at real-time priority)
the wall time includes preemption, the CPU time does not; compare runs on the CPU time.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from runtime.controller import make_controller
from runtime.controller.base import VehicleState
from runtime.messages import ControlCommand, TargetPrediction, VehiclePose
from runtime.nodes.controller import ControllerCore
from runtime.predictor.base import Forecast
from runtime.safety import SpeedGovernor
from runtime.safety.hooks import govern_command
from runtime.tracker_config import load_tracker, vehicle_path
from runtime.vehicle.params import load_vehicle

DATA = Path(__file__).resolve().parent / "data" / "mpc_paper_io.npz"


def inputs(seed: int = 1) -> list[tuple[VehiclePose, TargetPrediction]]:
    d = np.load(DATA)
    out = []
    pre = f"s{seed}_"
    for st, t, xy, n in zip(d[pre + "state"], d[pre + "t"], d[pre + "xy"], d[pre + "len"], strict=True):
        now, x, y, heading, speed, steer, yaw_rate, _ = (float(v) for v in st)
        pose = VehiclePose(
            stamp=now, x=x, y=y, heading=heading, speed=speed, steering=steer, yaw_rate=yaw_rate
        )
        pred = TargetPrediction(
            stamp=now,
            t=tuple(t[:n].tolist()),
            x=tuple(xy[:n, 0].tolist()),
            y=tuple(xy[:n, 1].tolist()),
            method="atp",
            detection_seq=1,
        )
        out.append((pose, pred))
    return out


def make_core() -> ControllerCore:
    tracker = load_tracker()
    ctl = make_controller("mpc", tracker.controller.get("mpc", {}), load_vehicle(vehicle_path(tracker)))
    return ControllerCore(ctl, 1.0, 1.0)


_JUNK = np.zeros(8 * 2**20 // 8)


def _between(mode: str) -> None:
    if mode == "sleep":
        time.sleep(0.05)
    elif mode == "touch":
        np.add(_JUNK, 1.0, out=_JUNK)  # walk 8 MB: the caches hold the junk afterwards, not the controller
    elif mode == "spin":
        # 50 ms awake doing nothing: the CPU never idles. Beside "sleep" it separates the cost of
        # waking a halted (virtual) CPU from the cost of time passing (other processes' use).
        end = time.perf_counter() + 0.05
        while time.perf_counter() < end:
            pass


def time_stage(seq, mode: str, calls: int) -> tuple[np.ndarray, np.ndarray]:
    core, gov = make_core(), SpeedGovernor()
    ms, cpu = [], []
    for pose, pred in seq[:calls]:
        _between(mode)
        c0, t0 = time.thread_time_ns(), time.perf_counter()
        cmd: ControlCommand = core.tick(pose.stamp, pose, pred, pose.stamp, None)
        govern_command(gov, cmd, pose.stamp, 0.01, pose.speed)
        ms.append((time.perf_counter() - t0) * 1e3)
        cpu.append((time.thread_time_ns() - c0) * 1e-6)
    return np.array(ms[5:]), np.array(cpu[5:])


def time_step(seq, mode: str, calls: int) -> tuple[np.ndarray, np.ndarray]:
    ctl = make_core().controller
    ms, cpu = [], []
    for pose, pred in seq[:calls]:
        state = VehicleState(
            pose.stamp, pose.x, pose.y, pose.heading, pose.speed, pose.steering, pose.yaw_rate
        )
        fc = Forecast(np.asarray(pred.t), np.column_stack([pred.x, pred.y]))
        _between(mode)
        c0, t0 = time.thread_time_ns(), time.perf_counter()
        ctl.step(state, fc)
        ms.append((time.perf_counter() - t0) * 1e3)
        cpu.append((time.thread_time_ns() - c0) * 1e-6)
    return np.array(ms[5:]), np.array(cpu[5:])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cold-calls", type=int, default=150)
    ap.add_argument("--hot-repeats", type=int, default=3)
    a = ap.parse_args()
    seq = inputs()
    t0 = time.perf_counter()
    make_core()  # the first in the process: numba's start-up and the kernels' load (or compile)
    t1 = time.perf_counter()
    make_core()
    first, nxt = (t1 - t0) * 1e3, (time.perf_counter() - t1) * 1e3
    print(f"first core built in {first:.0f} ms (its kernels loaded or compiled), the next in {nxt:.0f} ms")
    for name, fn in (("stage (tick + governor)", time_stage), ("bare MPC step", time_step)):
        hot = [fn(seq, "hot", len(seq)) for _ in range(a.hot_repeats)]
        for mode, (ms, cpu) in (
            ("hot", (np.concatenate([h[0] for h in hot]), np.concatenate([h[1] for h in hot]))),
            ("cold-sleep", fn(seq, "sleep", a.cold_calls)),
            ("cold-touch", fn(seq, "touch", a.cold_calls)),
            ("cold-spin", fn(seq, "spin", a.cold_calls)),
        ):
            p50, p90, p99 = np.percentile(ms, [50, 90, 99])
            c50, c99 = np.percentile(cpu, [50, 99])
            print(
                f"{name:24s} {mode:10s} n={len(ms):4d}  wall p50 {p50:.3f} p90 {p90:.3f} p99 {p99:.3f}"
                f"  cpu p50 {c50:.3f} p99 {c99:.3f} ms"
            )


if __name__ == "__main__":
    main()
