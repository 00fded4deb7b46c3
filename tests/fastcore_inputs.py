"""Simulated tracker inputs shared by the fast-core equality test, its recording and its benchmark.

A drone on a gusty curve, a vehicle following it with noisy odometry, lidar detections with
noise, dropouts, outliers (single and in runs, so the gate rejects and re-initialises) and gaps
longer than the estimators' max_dt: every branch of the gated filters' frame loop is visited.

tests/data/fastcore_io.npz holds the results of the code before the fast-core work on these inputs
(tests/record_fastcore_io.py); tests/test_fastcore_equality.py regenerates them from their seeds.
That code is gone, so the recording cannot be made again: change what these functions return and
the test no longer compares against the old code's results.
"""

from __future__ import annotations

import numpy as np

from runtime.estimator.base import LidarFrame, Odometry
from runtime.geometry import Pose2D, TurntableMount, global_to_turntable
from runtime.predictor.base import History


def tracker_frames(
    n: int, seed: int = 0, mount: TurntableMount | None = None, events: bool = True
) -> list[tuple[LidarFrame, Odometry]]:
    """n (frame, odometry) pairs at ~10 Hz; `events` adds dropouts, outliers and long gaps."""
    rng = np.random.default_rng(seed)
    mount = mount or TurntableMount(0.2, 0.05, 0.03)
    t = 50.0
    out = []
    gust = np.zeros(2)
    for k in range(n):
        t += 0.1 + rng.uniform(-0.01, 0.01)
        if events and k % 97 == 96:
            t += 2.0  # a gap longer than max_dt: re-initialise
        gust = 0.9 * gust + rng.normal(0.0, 0.05, 2)
        drone = np.array([6.0 * np.sin(t / 6.0), 6.0 * (1.0 - np.cos(t / 6.0))]) + gust
        heading = t / 6.0 + rng.normal(0.0, 0.02)
        pose = Pose2D(
            float(drone[0] - 1.5 * np.cos(heading) + rng.normal(0, 0.05)),
            float(drone[1] - 1.5 * np.sin(heading) + rng.normal(0, 0.05)),
            float(heading),
        )
        odom = Odometry(pose, float(1.0 + rng.normal(0, 0.1)), float(1.0 / 6.0 + rng.normal(0, 0.05)))
        z: np.ndarray | None = global_to_turntable(drone, pose, mount) + rng.normal(0.0, 0.015, 2)
        if events:
            if k % 13 == 5 or 200 <= k % 300 < 208:
                z = None  # dropped detections, single and a 0.8 s dropout
            elif k % 37 == 20 or 150 <= k % 300 < 154:
                z = z + np.array([3.0, -2.0])  # outliers, single and a run of 4 (re-initialise)
            elif k % 71 == 33:
                z = np.array([np.nan, 1.0])
        out.append((LidarFrame(t, z), odom))
    return out


def atp_history(i: int, n: int = 150, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A 150-point history (jittered 10 Hz stamps, 2 cm noise on a wiggly curve), newest last."""
    rng = np.random.default_rng([seed, i])
    t = 100.0 + i * 0.1 + np.arange(n) / 10.0 + rng.uniform(-0.015, 0.015, n)
    s = t - t[0]
    radius = rng.uniform(3.0, 30.0) * rng.choice([-1.0, 1.0])
    xy = np.column_stack((radius * np.sin(s / radius), radius * (1.0 - np.cos(s / radius))))
    xy[:, 1] += rng.uniform(0.0, 0.3) * np.sin(0.8 * s + rng.uniform(0, 6.3))
    xy *= rng.uniform(0.0, 2.0)  # speeds 0-2 m/s, including a near-hovering target
    xy += rng.normal(0.0, rng.uniform(0.0, 0.05), xy.shape)
    return t, xy


FORECAST_OFFSETS = np.arange(0.0, 2.0 + 1e-9, 0.1)  # TrackerCore's 21 query offsets


def atp_calls() -> list[tuple[History, np.ndarray]]:
    """ATP's (history, query times): full, warm-up and short histories, then one with NaN rows,
    a repeated and an out-of-order stamp."""
    calls = []
    for i in range(150):
        t, xy = atp_history(i)
        n = [150, 150, 150, 1, 2, 5, 9, 10, 11, 40][i % 10]  # warm-up and short histories too
        calls.append((History(t[-n:], xy[-n:]), t[-1] + FORECAST_OFFSETS))
    # What the template must clean.
    t, xy = atp_history(7)
    xy[3] = np.nan
    t[100] = t[99]
    t[[50, 51]] = t[[51, 50]]
    calls.append((History(t, xy), t[-1] + FORECAST_OFFSETS))
    return calls
