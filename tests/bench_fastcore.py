"""Per-call time of the tracker's two cores, hot (back to back) and cold (as at 10 Hz).

    .venv/bin/python -m tests.bench_fastcore            # the current code
    .venv/bin/python -m tests.bench_fastcore --legacy   # the code before the fast-core work

The cores: the IMM estimator step as the "mpc" pipeline runs it (deploy/tracker.toml) and ATP's
predict() with the shipped [predictor.atp] params on a 150-point history and 21 query times, as
TrackerCore calls them. "Cold" sleeps 60 ms and walks 8 MB between calls, so caches and the branch
predictor have moved on, as they have between two lidar frames on the vehicle.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable

import numpy as np

from runtime.estimator.observation import SensorNoise
from runtime.geometry import TurntableMount
from runtime.predictor import History, make_predictor
from runtime.tracker_config import load_tracker
from tests.fastcore_inputs import FORECAST_OFFSETS, atp_history, tracker_frames

_SCRATCH = np.ones(1 << 20)  # 8 MB


def _cool() -> None:
    time.sleep(0.06)
    _SCRATCH.sum()  # evicts the core's data and code from the caches


def _time(calls: list[Callable[[], object]], cold: bool) -> np.ndarray:
    us = np.empty(len(calls))
    for i, call in enumerate(calls):
        if cold:
            _cool()
        t0 = time.perf_counter_ns()
        call()
        us[i] = (time.perf_counter_ns() - t0) * 1e-3
    return us


def make_cores(legacy: bool):
    tracker = load_tracker()
    noise = tracker.sensor.noise()
    params = tracker.pipeline_estimator_params("mpc")
    mount = TurntableMount(0.0, 0.0, 0.0)
    if legacy:
        from tests.legacy_fastcore.atp import ATP, ATPParams
        from tests.legacy_fastcore.imm import Imm, ImmParams
        from tests.legacy_fastcore.observation import SensorNoise as LegacyNoise

        noise = LegacyNoise(*(getattr(noise, f) for f in SensorNoise.__dataclass_fields__))
        imm = Imm(ImmParams(**params), mount, noise)
        atp = ATP(ATPParams(**tracker.predictor["atp"]))
    else:
        from runtime.estimator import make_estimator

        imm = make_estimator("imm", params, mount, noise)
        atp = make_predictor("atp", tracker.predictor["atp"])
    return imm, atp, mount


def bench(legacy: bool, n: int) -> dict[str, dict[str, float]]:
    imm, atp, mount = make_cores(legacy)
    res: dict[str, dict[str, float]] = {}
    for mode in ("hot", "cold"):
        # Steady tracking (no dropouts or outliers): the per-frame path the bench measures.
        frames = tracker_frames(n + 20, seed=1, mount=mount, events=False)
        imm.reset()
        for frame, odom in frames[:20]:
            imm.step(frame, odom)
        us = _time([lambda f=f, o=o: imm.step(f, o) for f, o in frames[20:]], mode == "cold")
        res[f"imm step {mode}"] = {"p50": float(np.median(us)), "p99": float(np.percentile(us, 99))}
        hists = [atp_history(i) for i in range(n + 20)]
        calls = [
            lambda t=t, xy=xy: atp.predict(History(t, xy), t[-1] + FORECAST_OFFSETS) for t, xy in hists
        ]
        for c in calls[:20]:
            c()
        us = _time(calls[20:], mode == "cold")
        res[f"atp predict {mode}"] = {"p50": float(np.median(us)), "p99": float(np.percentile(us, 99))}
    return res


def main(argv: list[str]) -> int:
    legacy = "--legacy" in argv
    nums = [a for a in argv if a.isdigit()]
    n = int(nums[0]) if nums else 300
    res = bench(legacy, n)
    print(f"{'legacy' if legacy else 'current'} code, {n} calls each; microseconds per call")
    for name, r in res.items():
        print(f"  {name:18s} p50 {r['p50']:8.1f}  p99 {r['p99']:8.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
