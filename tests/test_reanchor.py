"""A gated filter that lost its lock by 0.1-0.3 m re-anchors on its own target; a new track starts
only for another object (runtime/estimator/kalman.py, GatedFilter._reanchor_or_restart).

The fault (session 21, /work/notes/s21/reanchor): after a dropout the IMM took a re-acquiring
detection 0.14 m off, ran ahead with its velocity jumped, rejected the next three good detections
and re-initialised; the tracker cleared its forecast history as for a new track and withheld its
forecasts ~1 s, and the controller stopped the vehicle.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from runtime.estimator import make_estimator
from runtime.estimator.base import LidarFrame, Odometry
from runtime.estimator.observation import SensorNoise
from runtime.geometry import Pose2D, TurntableMount
from runtime.tracker_config import load_tracker

MOUNT = TurntableMount(0.3, 0.0, 0.0)


def _pipeline_imm():
    """The shipped closed-loop pipelines' IMM (mpc and pp: frame global, gate on any model)."""
    tracker = load_tracker(None)
    return make_estimator("imm", tracker.pipeline_estimator_params("mpc"), MOUNT, tracker.sensor.noise())


def _target(t: float) -> np.ndarray:
    return np.array([1.0 * t, 0.3 * math.sin(0.5 * t)])


def _frame(t: float, z: np.ndarray | None) -> tuple[LidarFrame, Odometry]:
    """The vehicle under the target (its turntable over it), the detection z offset from the truth."""
    truth = _target(t)
    pose = Pose2D(truth[0] - 0.3, truth[1], 0.0)
    return LidarFrame(t, None if z is None else z), Odometry(pose, 1.0, 0.0)


def _reacquired_off(seed: int, shift_m: float):
    """A target at 1 m/s, detections with 1.5 cm noise, a 2-frame dropout at 5 s and the re-acquiring
    detection `shift_m` off in a random direction. The statuses from the dropout on, one letter a
    frame (p(redicted), u(pdated), r(ejected), i(nit)), and the estimator."""
    est = _pipeline_imm()
    rng = np.random.default_rng(seed)
    angle = rng.uniform(0.0, 2.0 * math.pi)
    letters, errors = "", []
    for k in range(80):
        t = 0.1 * k
        z = rng.normal(0.0, 0.015, 2)  # the truth in Sigma_T is (0, 0): the turntable is over it
        if k in (50, 51):
            z = None
        elif k == 52:
            z = z + shift_m * np.array([math.cos(angle), math.sin(angle)])
        out = est.step(*_frame(t, z))
        if k >= 50:
            letters += out.status[0]
            errors.append(math.dist(out.position, _target(t)))
    return letters, errors, est


def test_a_filter_that_ran_ahead_on_a_reacquisition_outlier_keeps_its_track():
    """The recorded fault, synthetic: the old frame loop re-initialised on 12 of these 20 seeds."""
    runs = [_reacquired_off(seed, 0.14) for seed in range(20)]
    letters = [r[0] for r in runs]
    assert not any("i" in x for x in letters), letters
    # Where the old loop re-initialised, three rejections in a row: the third re-anchors, an update
    assert sum(r[2].reanchored_total for r in runs) >= 10, letters
    # Re-anchored on the target: within 5 cm of it from the re-anchoring on
    for x, errors, est in runs:
        if est.reanchored_total:
            at = x.index("rru") + 2
            assert max(errors[at:]) < 0.05, (x, max(errors[at:]))


@pytest.mark.parametrize("name", ["cv_ekf", "ekf_cv", "imm", "singer_ekf"])
def test_each_gated_filter_re_anchors_near_its_track_and_starts_anew_far_from_it(name):
    noise = SensorNoise(0.015)
    for jump, expected in ((0.25, "rru"), (3.0, "rri")):
        est = make_estimator(name, {}, MOUNT, noise)
        still = Odometry(Pose2D(0.0, 0.0, 0.0))
        for k in range(30):
            est.step(LidarFrame(0.1 * k, np.array([2.0, 0.0])), still)
        moved = np.array([2.0 + jump, 0.0])
        outs = [est.step(LidarFrame(3.0 + 0.1 * j, moved), still) for j in range(3)]
        assert "".join(o.status[0] for o in outs) == expected, (name, jump)
        # Either way the estimate is on the detections (the sensor frame is 0.3 m ahead of the pose)
        assert math.dist(outs[-1].position, moved + np.array([0.3, 0.0])) < 0.02, (
            name,
            jump,
            outs[-1].position,
        )
        assert est.reanchored_total == (expected == "rru")
    # The track carries on from a re-anchoring: the next detection there is an update
    assert est.step(LidarFrame(3.3, moved), still).status == "updated"


@pytest.mark.parametrize(("reanchor_m", "expected"), [(0.0, "init"), (0.2, "init"), (0.3, "updated")])
def test_reanchor_m_is_the_distance_that_keeps_the_track(reanchor_m, expected):
    """0.25 m off (the detections' noise-free jump): a new track below it, the same one above;
    0 is the frame loop before session 21, a new track at every re-initialisation."""
    est = make_estimator("imm", {"reanchor_m": reanchor_m}, MOUNT, SensorNoise(0.015))
    still = Odometry(Pose2D(0.0, 0.0, 0.0))
    for k in range(30):
        est.step(LidarFrame(0.1 * k, np.array([2.0, 0.0])), still)
    statuses = [est.step(LidarFrame(3.0 + 0.1 * j, np.array([2.25, 0.0])), still).status for j in range(3)]
    assert statuses == ["rejected", "rejected", expected]


# Seeds of the paper scenario cut to 12 s with 5 % outliers of 0.1 m std (the scenario's own
# lidar.outlier_* settings) on which the old frame loop started a new track and the MPC row's
# vehicle stopped 18-20 ticks (0.9-1.0 s) after the warm-up, its max error 0.84, 1.53, 1.32 m
# (0.25-0.57 m now).
STOPPED_SEEDS = (4, 14, 29)


def test_the_closed_loop_does_not_stop_for_a_lost_lock():
    from runtime.bench.tracking import run_pipeline
    from runtime.scenario.model import load_scenario

    scenario = load_scenario(
        None, {"duration_s": 12.0, "lidar.outlier_probability": 0.05, "lidar.outlier_std_m": 0.1}
    )
    tracker = load_tracker(None)
    for seed in STOPPED_SEEDS:
        run = run_pipeline(scenario, tracker, seed, "mpc")
        after = run.t >= tracker.tracking.warmup_s
        stopped = [s for s in np.array(run.status)[after] if s != "ok"]
        assert not stopped, (seed, len(stopped))
        assert float(run.error[after].max()) < 0.7, seed


def _held_then_moved(name: str, moved_frames: list[np.ndarray | None]):
    """A gated filter on a still target at (2, 0) in Sigma_T for 3 s (30 frames), then the frames
    `moved_frames` (None: no detection) from 3.0 s; the statuses of those and the re-anchoring seen
    after each step."""
    est = make_estimator(name, {}, MOUNT, SensorNoise(0.015))
    still = Odometry(Pose2D(0.0, 0.0, 0.0))
    for k in range(30):
        est.step(LidarFrame(0.1 * k, np.array([2.0, 0.0])), still)
    letters, seen = "", []
    for j, z in enumerate(moved_frames):
        letters += est.step(LidarFrame(3.0 + 0.1 * j, z), still).status[0]
        seen.append(est.reanchoring)
    return letters, seen, est


@pytest.mark.parametrize("name", ["cv_ekf", "ekf_cv", "imm", "singer_ekf"])
def test_a_reanchoring_gives_the_drifted_frames_and_the_detections_turned_away(name):
    """Session 22: what the tracker's forecast history needs to replace its drifted estimates.
    The last detection taken at 2.9 s; the two rejected ones (3.0, 3.1 s) in Sigma_G (the sensor
    0.3 m ahead of the pose); nothing on any other step."""
    moved = np.array([2.25, 0.0])
    letters, seen, _ = _held_then_moved(name, [moved, moved, moved, moved])
    assert letters == "rruu", (name, letters)
    assert seen[0] is None and seen[1] is None and seen[3] is None
    r = seen[2]
    assert r is not None
    assert r.since == pytest.approx(2.9)
    np.testing.assert_allclose(r.t, [3.0, 3.1])
    np.testing.assert_allclose(r.xy, [[2.55, 0.0], [2.55, 0.0]], atol=1e-12)


def test_a_frame_without_a_detection_among_the_rejections_is_dropped_from_the_history():
    """r, p (no detection), r, re-anchored: the predicted frame's estimate is of the drifted belief
    too, and no detection stands in for it: `rewrite` drops it."""
    moved = np.array([2.25, 0.0])
    letters, seen, _ = _held_then_moved("imm", [moved, None, moved, moved])
    assert letters == "rpru", letters
    r = seen[3]
    assert r is not None and r.since == pytest.approx(2.9)
    np.testing.assert_allclose(r.t, [3.0, 3.2])
    t = np.round(np.arange(2.5, 3.25, 0.1), 10)  # a history through 3.2 s, the drifted 3.0-3.2
    xy = np.column_stack([t, np.ones_like(t)])
    t_new, xy_new = r.rewrite(t, xy)
    np.testing.assert_allclose(t_new, [2.5, 2.6, 2.7, 2.8, 2.9, 3.0, 3.2])
    np.testing.assert_allclose(xy_new[:5], xy[:5])
    np.testing.assert_allclose(xy_new[5:], [[2.55, 0.0], [2.55, 0.0]], atol=1e-12)


def test_a_clock_step_during_the_rejections_moves_the_drifted_frames_with_it():
    """The tracker shifts its history and the belief's times together (a step of the frames'
    clock): the re-anchoring's stamps are on the new clock, the history's."""
    est = make_estimator("imm", {}, MOUNT, SensorNoise(0.015))
    still = Odometry(Pose2D(0.0, 0.0, 0.0))
    for k in range(30):
        est.step(LidarFrame(0.1 * k, np.array([2.0, 0.0])), still)
    moved = np.array([2.25, 0.0])
    est.step(LidarFrame(3.0, moved), still)
    est.shift_clock(100.0)
    est.step(LidarFrame(103.1, moved), still)
    assert est.step(LidarFrame(103.2, moved), still).status == "updated"
    r = est.reanchoring
    assert r is not None and r.since == pytest.approx(102.9)
    np.testing.assert_allclose(r.t, [103.0, 103.1])


def test_the_lockstep_loop_forecasts_a_second_rejection_from_before_the_last_detection_taken(monkeypatch):
    """The tracker node's rule in the lockstep loop (runtime/predictor/history.py, sessions 22-23): on
    a frame whose detection is the second or later rejected since the last one taken, the predictor
    is given the history before that detection; on every other frame, all of it. Here every
    re-acquisition after a dropout is shifted 0.15 m (12 s of the paper scenario, seed 1; its
    tracking RMS 0.176 -> 0.147 m)."""
    import runtime.bench.tracking as bt
    import runtime.sim.closed_loop as cl
    from runtime.scenario.model import load_scenario
    from runtime.sim.lockstep import DirectDetections

    real_run_tracking = cl.run_tracking
    rng = np.random.default_rng(1)
    state = {"missing": False}
    # (stamp, status, [(the newest stamp the predictor was given, whether its forecast was ok)])
    frames: list[tuple[float, str, list[tuple[float, bool]]]] = []

    class Shifted(DirectDetections):
        def frame(self, i, truth_xy, true_pose, odom, previous):
            frame = super().frame(i, truth_xy, true_pose, odom, previous)
            missing = frame.position is None
            if not missing and state["missing"]:
                angle = rng.uniform(0.0, 2.0 * math.pi)
                shift = 0.15 * np.array([math.cos(angle), math.sin(angle)])
                frame = LidarFrame(frame.t, frame.position + shift)
            state["missing"] = missing
            return frame

    def run_tracking(scenario, seed, estimator, predictor, *args, **kw):
        step, predict = estimator.step, predictor.predict

        def stepped(frame, odom):
            est = step(frame, odom)
            frames.append((frame.t, est.status, []))
            return est

        def predicted(history, query_t):
            forecast = predict(history, query_t)
            frames[-1][2].append((float(history.t[-1]), forecast.ok))
            return forecast

        estimator.step, predictor.predict = stepped, predicted
        return real_run_tracking(scenario, seed, estimator, predictor, *args, **kw)

    monkeypatch.setattr(bt, "run_tracking", run_tracking)
    bt.run_pipeline(load_scenario(None, {"duration_s": 12.0}), load_tracker(None), 1, "mpc", source=Shifted)
    last_taken, rejections, seconds = None, 0, 0
    for stamp, status, calls in frames:
        if status in ("updated", "init"):
            last_taken, rejections = stamp, 0
        rejections += status == "rejected"
        if not calls:
            continue  # not forecast (the estimator waiting)
        if status == "rejected" and rejections >= 2:
            assert calls[0][0] < last_taken, (stamp, calls, last_taken)
            # all of it only when the shorter history was not enough (a young track)
            assert [newest for newest, _ in calls[1:]] == ([] if calls[0][1] else [stamp]), (stamp, calls)
            seconds += calls[0][1]
        else:
            assert [newest for newest, _ in calls] == [stamp], (stamp, status, calls)
    assert seconds >= 5, seconds
