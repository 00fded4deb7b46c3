"""Per-call time of the tracker's two cores, hot (back to back) and cold (as at 10 Hz).

    .venv/bin/python -m tests.bench_fastcore [n_calls]

Only the current code: the code before the fast-core work left the tree when its results were
recorded (tests/data/fastcore_io.npz). Commit 638f78b still has it and times both side by side;
docs/latency.md has the stage timings before and after.

The cores: the IMM estimator step as the "mpc" pipeline runs it (deploy/tracker.toml) and ATP's
predict() with the shipped [predictor.atp] params on a 150-point history and 21 query times, as
TrackerCore calls them. "imm kernel" is the IMM step's compiled call alone (imm_kernel.imm_step on
a copy of the estimator's buffer, the same frames): the rest of "imm step" is its Python around.
ATP also runs on its numpy path ("numpy", the code before its kernels), side by side.
"Cold" sleeps 60 ms and walks 8 MB between calls, so caches and the branch predictor have moved
on, as they have between two lidar frames on the vehicle.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable

import numpy as np

from runtime.estimator import make_estimator
from runtime.estimator.imm_kernel import imm_step
from runtime.geometry import TurntableMount
from runtime.predictor import History, make_predictor
from runtime.tracker_config import load_tracker
from tests.fastcore_inputs import FORECAST_OFFSETS, atp_history, tracker_frames

_SCRATCH = np.ones(1 << 20)  # 8 MB


def _cool() -> None:
    time.sleep(0.06)
    _SCRATCH.sum()  # evicts the core's data and code from the caches


def _time(calls: dict[str, list[Callable[[], object]]], cold: bool) -> dict[str, np.ndarray]:
    """Microseconds per call. The versions take turns (one call each when cold, blocks of 20
    back-to-back calls when hot) so that the load of a shared machine falls on both alike."""
    names = list(calls)
    n = len(calls[names[0]])
    block = 1 if cold else 20
    us = {name: np.empty(n) for name in names}
    for b, lo in enumerate(range(0, n, block)):
        for name in names if b % 2 else names[::-1]:
            for i in range(lo, min(lo + block, n)):
                if cold:
                    _cool()
                t0 = time.perf_counter_ns()
                calls[name][i]()
                us[name][i] = (time.perf_counter_ns() - t0) * 1e-3
    return us


def make_cores() -> tuple:
    tracker = load_tracker()
    mount = TurntableMount(0.0, 0.0, 0.0)
    imm = make_estimator("imm", tracker.pipeline_estimator_params("mpc"), mount, tracker.sensor.noise())
    return imm, make_predictor("atp", tracker.predictor["atp"]), mount


def numpy_atp():
    """ATP with the shipped params on its numpy path (the code before its kernels, which it keeps
    for y(x), lstsq orders and refused inputs), through the template: the "before" of the kernels."""
    atp = make_predictor("atp", load_tracker().predictor["atp"])
    atp._compiled = False  # type: ignore[attr-defined]  # what ATP decides for uncompiled options
    return atp


def bench(n: int) -> dict[str, dict[str, float]]:
    cores = {"current": make_cores()}
    mount = TurntableMount(0.0, 0.0, 0.0)
    res: dict[str, dict[str, float]] = {}
    for mode in ("hot", "cold"):
        # Steady tracking (no dropouts or outliers): the per-frame path the bench measures.
        frames = tracker_frames(n + 20, seed=1, mount=mount, events=False)
        calls: dict[str, list[Callable[[], object]]] = {}
        for v, (imm, _atp, _) in cores.items():
            imm.reset()
            for frame, odom in frames[:20]:
                imm.step(frame, odom)
            calls[v] = [lambda f=f, o=o, imm=imm: imm.step(f, o) for f, o in frames[20:]]
        for v, us in _time(calls, mode == "cold").items():
            res[f"{v:7s} imm step    {mode}"] = _stats(us)
        imm = cores["current"][0]
        buf = imm._buf.copy()
        kernel_calls = [
            lambda f=f, o=o, buf=buf: imm_step(
                buf, 0, 0.1, o.yaw_rate, True, *f.position.tolist(), o.pose.x, o.pose.y, o.pose.heading
            )
            for f, o in frames[20:]
        ]
        for us in _time({"current": kernel_calls}, mode == "cold").values():
            res[f"current imm kernel  {mode}"] = _stats(us)
        hists = [atp_history(i) for i in range(n + 20)]
        calls = {}
        atps = {v: atp for v, (_imm, atp, _) in cores.items()} | {"numpy": numpy_atp()}
        for v, atp in atps.items():
            calls[v] = [
                lambda t=t, xy=xy, atp=atp: atp.predict(History(t, xy), t[-1] + FORECAST_OFFSETS)
                for t, xy in hists
            ]
            for c in calls[v][:20]:
                c()
            calls[v] = calls[v][20:]
        for v, us in _time(calls, mode == "cold").items():
            res[f"{v:7s} atp predict {mode}"] = _stats(us)
    return res


def _stats(us: np.ndarray) -> dict[str, float]:
    return {"p50": float(np.median(us)), "p99": float(np.percentile(us, 99)), "min": float(us.min())}


def main(argv: list[str]) -> int:
    nums = [a for a in argv if a.isdigit()]
    n = int(nums[0]) if nums else 300
    res = bench(n)
    print(f"{n} calls each; microseconds per call")
    for name, r in sorted(res.items(), key=lambda kv: (kv[0].split()[1:], kv[0])):
        print(f"  {name}  p50 {r['p50']:8.1f}  p99 {r['p99']:8.1f}  min {r['min']:8.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
