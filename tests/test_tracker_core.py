"""The tracker node's core without I/O: what it publishes when the estimator starts a new track
and when a payload cannot or must not be built."""

from __future__ import annotations

import math

import numpy as np
import pytest

from runtime.estimator.base import Estimate
from runtime.messages import MAX_SPEED_MPS, Detection, VehiclePose
from runtime.nodes.tracker import FORECAST_SLACK_M, TrackerCore
from runtime.predictor.base import Forecast

T0 = 1_800_000_000.0
# Seeds of _moving_target on which a re-acquisition 0.14 m off made the old tracker start a new track
REACQUIRED_OFF_SEEDS = (0, 3, 4)


def _core() -> TrackerCore:
    from runtime.demo import SIM_DEPLOYMENT
    from runtime.nodes.settings import load_deployment, mount_of
    from runtime.tracker_config import load_tracker

    dep = load_deployment(SIM_DEPLOYMENT)
    return TrackerCore(dep, load_tracker(dep.resolve(dep.tracker)), mount_of(dep.perception))


def _still(t: float) -> VehiclePose:
    return VehiclePose(stamp=t, x=0.0, y=0.0, heading=0.0, speed=0.0, steering=0.0)


def test_a_new_track_is_forecast_from_its_own_estimates_only() -> None:
    """The shipped IMM re-initialises on its own after rejections; fitted across the jump, the
    blend forecast a target standing still at 300 m 1-2 km away. Now the forecasts are withheld
    until the new track is warm, and each published one stays by its target."""
    core = _core()
    statuses, ends = [], []
    for k in range(80):
        x = 3.0 if k < 40 else 300.0  # a target standing still, then the track switches
        det = Detection.hit(T0 + 0.1 * k, x, 0.0).model_copy(update={"seq": k})
        pred, finish = core.step_prediction_first(det, _still(det.stamp))
        est = finish()
        statuses.append(est.status if est is not None else None)
        ends.append(None if pred is None else (pred.x[-1], pred.y[-1]))
    first_init = statuses.index("init", 40)
    assert ends[first_init] is None  # the new track's first estimate: nothing to fit yet
    published = [e for e in ends[first_init:] if e is not None]
    assert published, "the new track never got a forecast"
    assert all(math.dist(e, (300.3, 0.0)) < 1.0 for e in published), published  # 0.3: the mount


class _Wild:
    """A predictor whose forecast ends far off, as an extrapolation of wild inputs does."""

    def predict(self, history, query_t):
        xy = np.column_stack([np.linspace(0.0, 5e4, len(query_t)), np.zeros(len(query_t))])
        return Forecast(np.asarray(query_t), xy)


def test_an_implausible_forecast_is_withheld_and_the_estimate_still_goes_out() -> None:
    core = _core()
    core.predictor = _Wild()
    counted: list[tuple[str, str]] = []
    core.on_refuse = lambda key, reason, msg: counted.append((key, reason))
    for k in range(3):
        det = Detection.hit(T0 + 0.1 * k, 3.0, 0.0).model_copy(update={"seq": k})
        pred, finish = core.step_prediction_first(det, _still(det.stamp))
        assert pred is None
        assert finish() is not None
    assert core.refused["prediction_implausible"] == 3
    assert counted == [("target/prediction", "implausible")] * 3  # the node's drops report
    # What a forecast may reach: the fastest target the bus carries over the horizon, plus slack.
    reach = MAX_SPEED_MPS * float(core.offsets[-1]) + FORECAST_SLACK_M
    assert reach < 5e4 and core.refused["prediction_invalid"] == 0


class _Turning:
    """An estimator that reports an absurd velocity (a relative-frame filter's first frames)."""

    def step(self, frame, odom):
        return Estimate(frame.t, np.array([3.0, 0.0]), np.eye(2) * 1e-3, np.array([24.0, 0.0]), "updated")

    def reset(self) -> None:
        pass


def test_an_estimate_with_an_implausible_velocity_goes_out_without_it() -> None:
    core = _core()
    core.estimator = _Turning()
    det = Detection.hit(T0, 3.0, 0.0)
    _pred, finish = core.step_prediction_first(det, _still(T0))
    est = finish()
    assert est is not None and (est.x, est.y) == (3.0, 0.0)
    assert est.vx is None and est.vy is None
    assert core.refused["estimate_velocity_implausible"] == 1


def test_a_forecast_grid_finer_than_a_message_holds_is_refused_at_load() -> None:
    """The tracker publishes its forecast as one target/prediction message: a grid of more points
    than the message carries loaded, and then every prediction was withheld as invalid."""
    import pytest

    from runtime.errors import ConfigError
    from runtime.messages import MAX_PREDICTION_POINTS
    from runtime.tracker_config import load_tracker

    edge = 2.0 / (MAX_PREDICTION_POINTS - 1)  # the shipped 2 s horizon in exactly 500 points
    cfg = load_tracker(overrides={"tracking.forecast_step_s": edge})
    core = _core()
    core.offsets = np.arange(0.0, cfg.tracking.forecast_horizon_s + 1e-9, edge)
    assert core.offsets.size == MAX_PREDICTION_POINTS
    for k in range(20):  # the largest grid the file allows goes out
        det = Detection.hit(T0 + 0.1 * k, 3.0, 0.0).model_copy(update={"seq": k})
        pred, finish = core.step_prediction_first(det, _still(det.stamp))
        finish()
    assert pred is not None and len(pred.t) == MAX_PREDICTION_POINTS
    assert core.refused["prediction_invalid"] == 0
    with pytest.raises(ConfigError, match=r"tracking.forecast_step_s: .*572 forecast points .* at most 500"):
        load_tracker(overrides={"tracking.forecast_step_s": 0.0035})


class _Broken:
    """An estimator whose belief went non-finite (a numerical failure)."""

    def __init__(self) -> None:
        self.resets = 0

    def step(self, frame, odom):
        return Estimate(frame.t, np.array([np.nan, 0.0]), np.eye(2), status="updated")

    def reset(self) -> None:
        self.resets += 1


def test_a_non_finite_estimate_resets_the_estimator():
    """Its payload was refused before the divergence detector ran, so nothing reset the estimator
    and the tracker stayed silent for good."""
    core = _core()
    core.estimator = _Broken()
    for k in range(5):
        det = Detection.hit(T0 + 0.1 * k, 3.0, 0.0).model_copy(update={"seq": k})
        pred, finish = core.step_prediction_first(det, _still(det.stamp))
        assert pred is None and finish() is None
    assert core.estimator.resets == 5 and core.refused["estimate_non_finite"] == 5


def test_a_frame_out_late_and_its_backlog_replaced_keep_the_track() -> None:
    """No clock stepped: frame 40 out 1.2 s late (a stall of the perception bridge), the frames
    behind it replaced in its one-slot mailbox by the newest. The stamps ran 1.2 s ahead of the
    monotonic time, which was taken for a step forward: the belief moved 1.2 s on, the next
    detections were rejected 1.7 m off and a new track began."""
    from runtime.nodes.stamp_step import Arrival

    core, statuses, last = _core(), {}, None
    for k in [*range(41), *range(52, 70)]:
        t = T0 + 0.1 * k
        mono = 50.0 + 0.1 * k + 0.003 + (1.2 if k == 40 else 0.0)
        det = Detection.hit(t, 4.0, -2.0 + 0.1 * k).model_copy(update={"seq": k})
        _pred, finish = core.step_prediction_first(det, _still(t), arrived=Arrival(mono, mono - 50.0 + T0))
        last = finish()
        statuses[k] = None if last is None else last.status
    assert core.stamp_step.steps == 0
    assert all(s not in ("init", "rejected", None) for k, s in statuses.items() if k > 0), statuses
    assert last is not None and math.dist((last.x, last.y), (4.3, -2.0 + 0.1 * 69)) < 0.05  # 0.3: the mount


def _machine(step_s: float, step_at: float) -> list[tuple[float, float, str | None]]:
    """The tracker node's frame path (FramePlacer, TrackerCore) on one machine whose wall clock
    steps by step_s at step_at (real seconds): the vehicle driving at 1 m/s, its poses at 50 Hz
    and the lidar's frames at 10 Hz stamped on that clock, delivered 1 ms and 4 ms later; a
    target crossing at 1 m/s. Per detection: (real time, placement error m, estimate status)."""
    from runtime.estimator.observation import h
    from runtime.geometry import Pose2D
    from runtime.nodes.pose_history import FramePlacer
    from runtime.nodes.stamp_step import Arrival

    core = _core()
    placer = FramePlacer(0.3, small_steps_only=True)  # the tracker's: StampStep judges a step from 0.1 s

    def wall(r: float) -> float:
        return T0 + r + (step_s if r >= step_at else 0.0)

    events = [(0.02 * j + 0.001, 0.02 * j, "pose") for j in range(500)]
    events += [(0.1 * k + 0.005 + 0.004, 0.1 * k + 0.005, "det") for k in range(100)]
    out = []
    for arrive, r, kind in sorted(events):
        arrived = Arrival(50.0 + arrive, wall(arrive))
        if kind == "pose":
            placer.add(VehiclePose(stamp=wall(r), x=r, y=0.0, heading=0.0, speed=1.0, steering=0.0), arrived)
            continue
        z = h(np.array([r + 5.0, -3.0 + r]), Pose2D(r, 0.0, 0.0), core.estimator.mount)
        det = Detection.hit(wall(r), float(z[0]), float(z[1])).model_copy(update={"seq": round(r * 10)})
        placed = placer.place_at(
            det.stamp, placer.lag_by_bounds(det.stamp, arrived), core.stamp_step.lag_of(det.stamp, arrived)
        )
        if placed is None:
            out.append((r, math.inf, None))
            continue
        _pred, finish = core.step_prediction_first(det, placed[1], arrived=arrived)
        est = finish()
        out.append((r, abs(placed[1].x - r), None if est is None else est.status))
    return out


def test_a_detection_stamped_before_a_step_is_placed_with_the_pose_at_its_instant() -> None:
    """The clock steps between a lidar frame's stamp and its arrival, no pose in between: the
    poses held move with the clock at the frame's arrival, and the frame, stamped on the old
    clock, was placed at its stamp among them, with the vehicle the step's time off: 0.12-0.4 m
    after steps of 0.12-0.4 s, rejected by the gate here (with noisy detections, in the scratch
    rehearsal of the node, 0.12 s back was fused and the estimate went 0.22 m off); after 3 s no
    pose that far, dropped. Now it is placed at its instant on the new clock."""
    for step_s in (-0.12, 0.15, 0.4, 3.0):
        out = _machine(step_s, step_at=6.007)  # frame 60 stamped at 6.005, arriving at 6.009
        assert all(math.isfinite(err) for r, err, _ in out if r > 1.0), (
            f"{step_s:+} s: a frame without a pose"
        )
        placed = [(r, err, s) for r, err, s in out if r > 1.0 and s is not None]
        assert any(abs(r - 6.005) < 1e-6 for r, _, _ in placed), f"{step_s}: frame 60 not placed"
        worst = max(placed, key=lambda row: row[1])
        assert worst[1] < 0.005, f"{step_s:+} s: placed {worst[1]:.3f} m off at {worst[0]:.3f} s"
        assert all(s == "updated" for _, _, s in placed), (
            f"{step_s:+} s: {[row for row in placed if row[2] != 'updated']}"
        )


def _moving_target(
    core: TrackerCore, offset, n: int = 90, seed: int = 0, published: list | None = None
) -> list[tuple]:
    """A target at 1 m/s along x, the vehicle under it (the turntable over it), detections with
    1.5 cm noise; `offset(k)`: frame k's detection moved by (dx, dy) m, or None: dropped. Per frame
    (estimate status, the forecast's end or None when withheld, where the target is at that end);
    `published`, if given, gets every frame's TargetPrediction (or None)."""
    rng = np.random.default_rng(seed)
    mount = core.estimator.mount
    out = []
    for k in range(n):
        t = T0 + 0.1 * k
        pose = VehiclePose(stamp=t, x=0.1 * k - mount.x, y=0.0, heading=0.0, speed=1.0, steering=0.0)
        off, noise = offset(k), rng.normal(0.0, 0.015, 2)
        if off is None:
            det = Detection(stamp=t, detected=False, seq=k)
        else:
            det = Detection.hit(t, *(noise + off).tolist()).model_copy(update={"seq": k})
        pred, finish = core.step_prediction_first(det, pose)
        est = finish()
        if published is not None:
            published.append(pred)
        end = None if pred is None else (pred.x[-1], pred.y[-1])
        truth_at_end = None if pred is None else (0.1 * k + (pred.t[-1] - t), 0.0)
        out.append((None if est is None else est.status, end, truth_at_end))
    return out


def _reacquired_off(dx: float, dy: float):
    """_moving_target's offsets: frames 50 and 51 dropped, the re-acquiring 52 moved (dx, dy)."""
    return lambda k: None if k in (50, 51) else (dx, dy) if k == 52 else (0.0, 0.0)


def test_a_track_that_ran_ahead_on_a_reacquisition_outlier_keeps_its_forecasts() -> None:
    """Session 21 (/work/notes/s21/reanchor): after a dropout the shipped IMM took the re-acquiring
    detection 0.14 m off, ran ahead, rejected the next good detections and re-initialised; the
    forecast history was cleared and 9 forecasts withheld (the controller stopped ~1 s). Now the
    filter re-anchors on its own target: the track and its forecasts carry on."""
    for seed in REACQUIRED_OFF_SEEDS:
        core = _core()
        angle = 2.0 * math.pi * np.random.default_rng(seed + 100).random()
        out = _moving_target(core, _reacquired_off(0.14 * math.cos(angle), 0.14 * math.sin(angle)), seed=seed)
        statuses = [s for s, _, _ in out]
        assert "init" not in statuses[1:] and statuses.count("rejected") >= 2, (seed, statuses)
        assert core.estimator.reanchored_total == 1, seed
        first = next(k for k, (_, end, _) in enumerate(out) if end is not None)
        assert all(end is not None for _, end, _ in out[first:]), (seed, "a forecast withheld")
        # The forecasts' ends (2 s ahead) from the re-anchoring on: no farther off than while the
        # filter ran ahead (0.6-1.3 m: the history holds those estimates), within 0.3 m from 0.3 s on
        at = 53 + statuses[53:].index("rejected") + 2
        off = [math.nan if end is None else math.dist(end, truth) for _, end, truth in out]
        assert max(off[at:]) < max(off[52:at]), seed
        assert max(off[at + 3 :]) < 0.3, seed


def test_a_swap_to_another_target_still_clears_the_history() -> None:
    """The detections jump 2 m aside (another object): rejected, then a new track, whose forecasts
    are withheld until it is warm, and then fitted to the new object only."""
    core = _core()
    out = _moving_target(core, lambda k: (0.0, 2.0) if k >= 60 else (0.0, 0.0))
    statuses = [s for s, _, _ in out]
    assert statuses[60:63] == ["rejected", "rejected", "init"]
    withheld = [k for k, (_, end, _) in enumerate(out) if k >= 62 and end is None]
    assert withheld[0] == 62 and len(withheld) >= 8, withheld  # the new track warms up afresh
    published = [(end, truth) for _, end, truth in out[62:] if end is not None]
    assert published and all(math.dist(end, (truth[0], 2.0)) < 0.5 for end, truth in published)


def test_after_a_reanchoring_the_forecasts_are_not_fitted_to_the_drifted_estimates() -> None:
    """Session 22 (issue 4's notes, tracker/): after the re-anchoring the history still held the
    estimates of the frames the filter had drifted through (0.1-0.5 m off, ahead of the target),
    and the forecasts' ends (2 s ahead) fitted to them were 0.3-0.9 m off for 2-3 frames (mean
    0.34 m over these seeds' re-anchoring frame and the two after it; a clean run's 0.02-0.15 m).
    Now those entries are the detections the filter turned away meanwhile."""
    ends = []
    for seed in REACQUIRED_OFF_SEEDS:
        core = _core()
        angle = 2.0 * math.pi * np.random.default_rng(seed + 100).random()
        out = _moving_target(core, _reacquired_off(0.14 * math.cos(angle), 0.14 * math.sin(angle)), seed=seed)
        statuses = [s for s, _, _ in out]
        assert core.estimator.reanchored_total == 1, seed
        at = 53 + statuses[53:].index("rejected") + 2  # the re-anchoring frame
        t, xy = core.history.arrays()
        # The target is at x = 0.1 k at frame k (y = 0); the detections' noise is 1.5 cm per axis
        drifted = [(stamp, p) for stamp, p in zip(t, xy, strict=True) if 53 <= round((stamp - T0) / 0.1) < at]
        assert len(drifted) == at - 53, (seed, len(drifted))
        for stamp, p in drifted:
            assert math.dist(p, (stamp - T0, 0.0)) < 0.06, (seed, stamp - T0, p)
        ends += [math.dist(end, truth) for _, end, truth in out[at : at + 3]]
    assert np.mean(ends) < 0.2, ends


def test_a_second_rejection_is_forecast_from_the_history_before_the_outlier() -> None:
    """Session 22 (issue 4's notes, hold/): the filter took the re-acquiring outlier (frame 52), ran
    ahead and rejected the good detections of frames 53 and 54; the forecasts of those frames,
    fitted to its drifted estimates, ended 0.6-1.3 m off the target and drove the vehicle until the
    re-anchoring (frame 55). From the second rejection on the forecast is fitted to the history
    before the outlier's frame (runtime/predictor/history.py): frame 54's ends 0.04-0.05 m off."""
    from runtime.predictor import History

    for seed in REACQUIRED_OFF_SEEDS:
        core = _core()
        angle = 2.0 * math.pi * np.random.default_rng(seed + 100).random()
        published: list = []
        offset = _reacquired_off(0.14 * math.cos(angle), 0.14 * math.sin(angle))
        out = _moving_target(core, offset, n=55, seed=seed, published=published)
        assert [s for s, _, _ in out[50:55]] == ["predicted", "predicted", "updated", "rejected", "rejected"]
        t, xy = core.history.arrays()  # no re-anchoring yet: the history as the frame fitted it
        before = t < T0 + 0.1 * 52  # the stamps are T0 + 0.1 k
        expected = _core().predictor.predict(History(t[before], xy[before]), T0 + 0.1 * 54 + core.offsets)
        fc = published[54]
        assert fc is not None and expected.ok, seed
        np.testing.assert_allclose(np.column_stack([fc.x, fc.y]), expected.xy, rtol=0, atol=1e-9)
        assert math.dist(out[54][1], out[54][2]) < 0.15, (seed, out[54])
        # A lone rejection (frame 53) is forecast as before: from the whole history
        assert math.dist(out[53][1], out[53][2]) > 0.5, (seed, out[53])


def test_the_stats_count_the_reanchorings_rejections_and_withheld_forecasts() -> None:
    """diag/tracker/stats's document (TrackerCore.stats): the re-anchoring of the recorded fault,
    the rejections before it, the forecasts withheld while the predictor warmed up."""
    core = _core()
    assert core.stats() == {"reanchored": 0, "rejected": 0, "withheld": 0, "frame_rate_departures": 0}
    angle = 2.0 * math.pi * np.random.default_rng(100).random()
    out = _moving_target(core, _reacquired_off(0.14 * math.cos(angle), 0.14 * math.sin(angle)), seed=0)
    withheld = sum(end is None for _, end, _ in out)
    statuses = [s for s, _, _ in out]
    assert core.stats() == {
        "reanchored": 1,
        "rejected": statuses.count("rejected") + 1,  # the third rejection re-anchored: "updated"
        "withheld": withheld,
        "frame_rate_departures": 0,  # the node's watch_rate is not fed here
    }


def test_a_forecast_with_no_detection_for_longer_than_the_bound_is_withheld() -> None:
    """Session 22: through a dropout the forecasts kept coming, fresh by their stamps, for as long
    as it lasted (our controller's governor stops the vehicle by 2.6-3.2 s; one that is not ours
    drove 8.3 m blind on them in 8 s). From `forecast_max_lost_s` (4 s) after the newest detection
    taken they are withheld and counted; the estimates still go out; a detection brings them back."""
    core = _core()
    assert core.max_lost_s == 4.0
    mount = core.estimator.mount
    rows = []
    for k in range(140):  # seen for 5 s, unseen for 6 s, seen again
        t = T0 + 0.1 * k
        pose = VehiclePose(stamp=t, x=0.1 * k - mount.x, y=0.0, heading=0.0, speed=1.0, steering=0.0)
        if 50 <= k < 110:
            det = Detection(stamp=t, detected=False, seq=k)
        else:
            det = Detection.hit(t, 0.0, 0.0).model_copy(update={"seq": k})
        pred, finish = core.step_prediction_first(det, pose)
        est = finish()
        rows.append((k, pred is not None, None if est is None else est.status))
    blind = [(k, published) for k, published, _ in rows if 50 <= k < 110]
    # The newest detection taken is frame 49's: published through 4 s after it (frame 89), not after
    assert all(published for k, published in blind if k <= 89), blind
    assert not any(published for k, published in blind if k >= 90), blind
    assert core.refused["prediction_lost"] == 20
    assert all(status == "predicted" for k, _, status in rows if 50 <= k < 110)  # the estimates go on
    assert all(published for k, published, _ in rows if k >= 110), rows[110:]


def test_the_forecast_age_bound_is_a_positive_tracker_setting() -> None:
    from runtime.errors import ConfigError
    from runtime.tracker_config import load_tracker

    assert load_tracker(None).tracking.forecast_max_lost_s == 4.0
    assert load_tracker(None, {"tracking.forecast_max_lost_s": 2.5}).tracking.forecast_max_lost_s == 2.5
    with pytest.raises(ConfigError, match="forecast_max_lost_s"):
        load_tracker(None, {"tracking.forecast_max_lost_s": 0.0})
