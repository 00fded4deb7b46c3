"""The fast cores give the results of the code they replaced, to 1e-12.

tests/data/fastcore_io.npz holds the old IMM/Kalman and ATP code's results (runtime/ at commit
4b8bfb0, recorded at commit 638f78b by tests/record_fastcore_io.py, whose docstring has the layout):
on simulated tracker inputs that visit every branch (init, predict-only, gated rejections,
re-initialisation, long gaps; regenerated here by tests/fastcore_inputs.py), and on the recorded
inputs of two full closed-loop lockstep runs of deploy/scenarios/paper.toml as the "mpc" pipeline
ran them, replayed here open loop. Each case's parameters come from the recording, not from
deploy/tracker.toml. The recording stands for the old code: it is never re-recorded to make a
change pass; a deliberate change of the cores' results needs a new reference, in its own commit.
Re-recorded so once: the IMM's mode transition over dt (session 14; the recorder's docstring).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from runtime.estimator import make_estimator
from runtime.estimator.base import Estimate, LidarFrame, Odometry
from runtime.estimator.observation import SensorNoise
from runtime.geometry import Pose2D, TurntableMount
from runtime.predictor import History, make_predictor
from runtime.predictor.base import Forecast
from tests.fastcore_inputs import atp_calls, tracker_frames

DATA = Path(__file__).resolve().parent / "data" / "fastcore_io.npz"
TOL = 1e-12

with np.load(DATA) as _npz:
    REC: dict[str, np.ndarray] = dict(_npz)
CASES: dict[str, dict] = json.loads(str(REC["cases"]))


def _cases(family: str) -> list[str]:
    return sorted(name for name, case in CASES.items() if case["family"] == family)


def _close(a, b) -> bool:
    if a is None or b is None:
        return a is None and b is None
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return a.shape == b.shape and bool(np.allclose(a, b, rtol=TOL, atol=TOL, equal_nan=True))


def assert_same_estimate(new: Estimate, old: Estimate, where: str) -> None:
    assert (new.t, new.status) == (old.t, old.status), where
    assert _close(new.position, old.position), where
    assert _close(new.covariance, old.covariance), where
    assert _close(new.velocity, old.velocity), where
    assert new.extras.keys() == old.extras.keys(), where
    for key in new.extras:
        assert _close(new.extras[key], old.extras[key]), (where, key)


def assert_same_forecast(new: Forecast, old: Forecast, where: str) -> None:
    assert (new.ok, new.reason) == (old.ok, old.reason), where
    assert _close(new.t, old.t) and _close(new.xy, old.xy), where
    assert _close(new.j_score, old.j_score) and _close(new.weights, old.weights), where


def _row(case: str, field: str, i: int) -> np.ndarray | None:
    return None if REC[f"{case}_{field}_none"][i] else REC[f"{case}_{field}"][i]


def recorded_estimates(case: str, frame_t: list[float]) -> list[Estimate]:
    """The old code's estimates; their times are their frames' (the recording checked)."""
    p = f"{case}_est_"
    names = [str(n) for n in REC[p + "extras_names"]]
    out = []
    for i, t in enumerate(frame_t):
        extras = {
            k: float(v)
            for k, v, present in zip(names, REC[p + "extras"][i], REC[p + "extras_present"][i], strict=True)
            if present
        }
        out.append(
            Estimate(
                t,
                _row(case, "est_position", i),
                _row(case, "est_covariance", i),
                _row(case, "est_velocity", i),
                str(REC[p + "status"][i]),
                extras,
            )
        )
    assert len(REC[p + "status"]) == len(frame_t)
    return out


def recorded_forecasts(case: str, queries: list[np.ndarray]) -> list[Forecast]:
    """The old code's forecasts; their times are the query times (the recording checked)."""
    p = f"{case}_fc_"
    assert len(REC[p + "ok"]) == len(queries)
    out = []
    for i, q in enumerate(queries):
        j, w = _row(case, "fc_j_score", i), _row(case, "fc_weights", i)
        out.append(
            Forecast(
                q,
                REC[p + "xy"][i],
                bool(REC[p + "ok"][i]),
                str(REC[p + "reason"][i]),
                None if j is None else float(j),
                None if w is None else (float(w[0]), float(w[1])),
            )
        )
    return out


def _estimator(case: dict):
    """The case's estimator as the recorded frame loop ran it: a new track at every
    re-initialisation (`reanchor_m` 0, session 21; the re-anchoring gives the same numbers with the
    status "updated" where the detection is within `reanchor_m` of the estimate)."""
    mount = TurntableMount(*case["mount"])
    params = {**case["params"], "reanchor_m": 0.0}
    return make_estimator(case["estimator"], params, mount, SensorNoise(**case["noise"])), mount


@pytest.mark.parametrize("case", _cases("imm"))
def test_imm_matches_legacy(case):
    est, mount = _estimator(CASES[case])
    frames = tracker_frames(**CASES[case]["frames"], mount=mount)
    ref = recorded_estimates(case, [f.t for f, _ in frames])
    statuses = set()
    for i, ((frame, odom), old) in enumerate(zip(frames, ref, strict=True)):
        new = est.step(frame, odom)
        assert_same_estimate(new, old, f"{case} frame {i}")
        statuses.add(new.status)
    assert statuses == {"init", "updated", "predicted", "rejected", "waiting"}


@pytest.mark.parametrize("case", _cases("ekf"))
def test_gated_ekfs_match_legacy(case):
    """The shared Kalman and motion code changed under these too."""
    est, mount = _estimator(CASES[case])
    frames = tracker_frames(**CASES[case]["frames"], mount=mount)
    ref = recorded_estimates(case, [f.t for f, _ in frames])
    for i, ((frame, odom), old) in enumerate(zip(frames, ref, strict=True)):
        assert_same_estimate(est.step(frame, odom), old, f"{case} frame {i}")


@pytest.mark.parametrize("case", _cases("atp"))
def test_atp_matches_legacy(case):
    """Full, warm-up and short histories, and one with NaN rows and bad stamps to clean."""
    atp = make_predictor("atp", CASES[case]["params"])
    calls = atp_calls()
    ref = recorded_forecasts(case, [q for _, q in calls])
    for i, ((history, query), old) in enumerate(zip(calls, ref, strict=True)):
        assert_same_forecast(atp.predict(history, query), old, f"{case} call {i}")


@pytest.mark.parametrize("case", _cases("lockstep"))
def test_closed_loop_lockstep_matches_legacy(case):
    """Every frame and odometry the IMM got in a lockstep run of paper.toml, and every history and
    query ATP got, replayed in order through the current cores."""
    c, p = CASES[case], f"{case}_in_"
    est, _ = _estimator(c)
    est.reset()  # as run_tracking does
    frame_t = [float(t) for t in REC[p + "frame_t"]]
    ref_est = recorded_estimates(case, frame_t)
    for i, t in enumerate(frame_t):
        z = None if REC[p + "frame_z_none"][i] else REC[p + "frame_z"][i].copy()
        x, y, heading, speed, yaw_rate = (float(v) for v in REC[p + "odom"][i])
        new = est.step(LidarFrame(t, z), Odometry(Pose2D(x, y, heading), speed, yaw_rate))
        assert_same_estimate(new, ref_est[i], f"{case} frame {i}")
    atp = make_predictor("atp", c["atp_params"])
    hist_t, hist_xy, offsets = REC[p + "hist_t"], REC[p + "hist_xy"], REC[p + "offsets"]
    windows = list(zip(REC[p + "hist_end"], REC[p + "hist_len"], strict=True))
    queries = [hist_t[end - 1] + offsets for end, _ in windows]
    ref_fc = recorded_forecasts(case, queries)
    for i, ((end, n), query) in enumerate(zip(windows, queries, strict=True)):
        history = History(hist_t[end - n : end].copy(), hist_xy[end - n : end].copy())
        assert_same_forecast(atp.predict(history, query), ref_fc[i], f"{case} forecast {i}")
    assert len(frame_t) > 100 and len(queries) > 100
