"""Estimator and predictor in one process: perception/detection + vehicle/pose in,
target/estimate and target/prediction out.

Why one process: the predictor consumes every estimate the moment it exists and nothing else
consumes estimates on the vehicle, so a bus hop between them would add latency to every control
cycle and buy no isolation (a crash of either stops the same pipeline). The two stay separate
cores and publish separate keys, so a deployment can still split them.

Each detection is placed with the vehicle's pose at the detection's own stamp, interpolated
between the poses around it or dead-reckoned past the newest (runtime/nodes/pose_history.py), as
the lockstep loop places each frame; a frame no pose within `control.pose_timeout_s` brackets or
precedes is not placed: counted on diag/tracker/drops (reason no_pose), and the controller's pose
watchdog sees the silence.

The forecast history is of one track: when the estimator starts a new track on its own (status
"init": after rejections in a row far from its estimate or disagreeing, another object; or a gap
longer than its max_dt) it is cleared, as after a divergence reset, and the forecasts are withheld
until the predictor is warm again (the controller stops meanwhile): fitted across the jump, a
target standing still was forecast 2 km away. A gated filter that drifted a few tenths of a metre
off its own target (an outlier taken, the good detections after it rejected) re-anchors on them
instead (runtime/estimator/kalman.py): status "updated", the track and its history carry on and
no forecast is withheld (until session 21 it re-initialised, and the vehicle stopped ~1 s). The
history's estimates of the drifted frames (from the last detection the filter took) are replaced
by the detections it turned away meanwhile (`Reanchoring.rewrite`): fitted, those estimates put
the next forecasts' ends 0.3-0.9 m off (session 22). Until the re-anchoring, the forecast of the
second rejection in a row on is fitted to the history before the last detection taken (session
23). Those rules are runtime/predictor/history.py's `ForecastHistory`, the lockstep loop's too
(runtime/sim/closed_loop.py).

Counters: a payload refused (below) and a detection not placed are drops, in the node's drops
document (docs/bus.md "Counters"); what the drops do not carry goes out as diag/tracker/stats
every STATS_PERIOD_S and once more on the way out (`TrackerCore.stats`): re-anchorings, rejected
detections, forecasts withheld as not ok, and the times the lidar's frame rate left the rate the
predictors' windows were tuned at (runtime/predictor/frame_rate.py, logged as a warning), cumulative
since the node started.

Through a dropout the estimator predicts on and the forecasts keep coming, fresh by their stamps,
with nothing the bus carries to tell that no detection stands behind them. Our controller's speed
governor stops the vehicle (runtime/safety/governor.py: its stop begins at most 2 s into the loss;
the shipped one is at rest by 2.6-3.2 s from 1-2.5 m/s); a controller that is not ours need not.
A forecast whose newest detection taken is older than `tracking.forecast_max_lost_s` (4 s) is
withheld (counted: target/prediction, lost): such a consumer then sees the silence the bus's
contract makes staleness. Blind for 8 s on a curve in the lockstep loop (no governor there),
the MPC drove 8.3 m on forecasts whose end was 5.9 m off by then (docs/reliability.md); the
lockstep loop withholds them too since session 23.

A step of the frames' clock is not a new track: told from a gap by the monotonic time between
arrivals (runtime/nodes/stamp_step.py), the belief's and the history's times move with it and the
track carries on; after a step under StampStep's 0.1 s, by the steps the poses it is placed with
followed (`small_steps`), at the first frame on the new clock. A payload the core
cannot build (a forecast or an estimate beyond the bus's bounds) is withheld and counted in
`refused`, never raised into the node's callback, which would lose the frame's other payload too.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import Counter
from collections.abc import Callable
from typing import NamedTuple

import numpy as np
from pydantic import ValidationError

from runtime.controller.base import VehicleState
from runtime.estimator.base import LidarFrame, Odometry
from runtime.geometry import Pose2D
from runtime.messages import MAX_SPEED_MPS, Detection, TargetEstimate, TargetPrediction, VehiclePose
from runtime.nodes import diag
from runtime.nodes.diag import logged_at
from runtime.nodes.pose_history import POSE_MAX_FUTURE_S, FramePlacer
from runtime.nodes.rehearsal import FRAME_CUES, Rehearsal
from runtime.nodes.settings import NodeContext, mount_of
from runtime.nodes.spans import SpanBuffer, Spans
from runtime.nodes.stamp_step import MIN_STEP_S, Arrival, SmallSteps, StampStep, Verdict, read_clocks
from runtime.predictor import make_predictor
from runtime.predictor.frame_rate import FrameRateWatch, departure_message
from runtime.predictor.history import ForecastHistory
from runtime.safety import DivergenceDetector
from runtime.safety.hooks import check_estimate
from runtime.tracker_config import load_tracker

log = logging.getLogger(__name__)

# A forecast whose end lies farther from the estimate than the fastest target the bus carries
# (MAX_SPEED_MPS) covers in the horizon, plus this, is a predictor's wild extrapolation, not a
# forecast: withheld like one that is not ok.
FORECAST_SLACK_M = 10.0
# A frame's small steps when the caller passes none (the lockstep loop, a core fed without a placer).
NO_SMALL_STEPS = SmallSteps()
# diag/tracker/stats goes out this often (the perception and MAVLink bridges' period).
STATS_PERIOD_S = 1.0


class TrackerCore:
    """The node's logic without I/O: a detection and the latest pose in, two payloads out."""

    def __init__(self, ctx_deployment, tracker, mount) -> None:
        pipe = tracker.pipeline(ctx_deployment.control.pipeline)
        noise = tracker.sensor.noise()
        from runtime.estimator import make_estimator

        self.estimator = make_estimator(
            pipe.estimator, tracker.pipeline_estimator_params(ctx_deployment.control.pipeline), mount, noise
        )
        self.method = pipe.predictor
        self.predictor = make_predictor(
            pipe.predictor, tracker.pipeline_predictor_params(ctx_deployment.control.pipeline)
        )
        self.offsets = np.arange(
            0.0, tracker.tracking.forecast_horizon_s + 1e-9, tracker.tracking.forecast_step_s
        )
        # The track's estimates for the predictor and its newest detection taken (`last_taken`)
        self.history = ForecastHistory(tracker.prediction.history_len)
        self.max_lost_s = tracker.tracking.forecast_max_lost_s
        # The lidar's rate against the one the predictors' windows were tuned at (off the hot path)
        self.frame_rate = FrameRateWatch(
            tracker.prediction.frame_rate_hz, tracker.prediction.frame_rate_tolerance
        )
        self.tracker_file = str(tracker.source)
        self.stamp_step = StampStep()  # fed only when the caller gives arrival times (the node)
        self.last_stamp: float | None = None  # the newest frame stepped
        self.small_steps_followed = 0.0  # by the belief: the SmallSteps.stamp of the clock it is on
        self.small_steps = 0  # the frames at which the belief followed such a step
        self.behind_track = 0  # frames dropped as older than the track (below)
        self.ahead_of_clock = 0  # frames dropped as ahead of this machine's clock by a step (below)
        self.last_ms: dict[str, float] = {}  # the last step's stage times (diag/tracker/span)
        self.withheld = 0  # forecasts not published because the predictor said they are not ok
        # Payloads withheld because they cannot or must not be built, by reason: prediction_invalid,
        # prediction_implausible, prediction_lost, estimate_invalid, estimate_velocity_implausible
        # (sent without the velocity). `on_refuse(key, reason, message)` also counts each where the
        # node reports drops (Node.count_drop, under the output key); `quiet`: neither that nor a log
        # line (the rehearsal's twin, whose refusals repeat the core's).
        self.refused: Counter[str] = Counter()
        self.on_refuse: Callable[[str, str, str], None] | None = None
        self.quiet = False

    def stats(self) -> dict[str, int]:
        """diag/tracker/stats (module docstring; docs/bus.md "Counters"): `reanchored`, times the
        estimator lost its lock on its own target and re-anchored on it, the track kept
        (docs/estimators.md "Re-anchoring"); `rejected`, detections its gate turned away; `withheld`,
        forecasts not published as not ok (a predictor's warm-up); `frame_rate_departures`, times
        the lidar's rate left the one the predictors were tuned at (`watch_rate`). 0 for an estimator
        without the counter (the mean filter)."""
        return {
            "reanchored": int(getattr(self.estimator, "reanchored_total", 0)),
            "rejected": int(getattr(self.estimator, "rejected_total", 0)),
            "withheld": self.withheld,
            "frame_rate_departures": self.frame_rate.departures,
        }

    def watch_rate(self, stamp: float) -> None:
        """A frame's stamp for the frame-rate watch (runtime/predictor/frame_rate.py): logged when the
        lidar's rate leaves the predictors' tuned rate, and when it comes back. The node calls it
        after the frame's payloads are out."""
        change = self.frame_rate.add(stamp)
        if change is None or self.quiet:
            return
        if change.departed:
            log.warning(
                "tracker: %s",
                departure_message(change.rate_hz, self.frame_rate.expected_hz, self.tracker_file),
            )
        else:
            log.info(
                "tracker: the lidar's frames come at %.1f Hz again, within %.0f %% of the predictors' %g Hz",
                change.rate_hz, 100 * self.frame_rate.tolerance, self.frame_rate.expected_hz,
            )  # fmt: skip

    def reset(self) -> None:
        """Forget the target (a diverged estimator): the next detection re-initialises."""
        self.estimator.reset()
        self.history.clear()

    def shift_clock(self, dt: float) -> None:
        """The frames' clock stepped by dt: the belief and the forecast history move with it."""
        self.estimator.shift_clock(dt)
        self.history.shift(dt)
        if self.last_stamp is not None:
            self.last_stamp += dt

    def judge(self, stamp: float, arrived: Arrival, small: SmallSteps) -> Verdict:
        """StampStep's judgement of a frame before it is observed, on the clock StampStep is fed:
        its `lag` places the frame (`place_frame`), and `step_prediction_first` observes it."""
        return self.stamp_step.judge(*_without_small_steps(stamp, arrived, small))

    def step(
        self, det: Detection, pose: VehiclePose | VehicleState
    ) -> tuple[TargetEstimate | None, TargetPrediction | None]:
        prediction, finish = self.step_prediction_first(det, pose)
        return finish(), prediction

    def step_prediction_first(
        self,
        det: Detection,
        pose: VehiclePose | VehicleState,
        seq: int = 0,
        arrived: Arrival | None = None,
        small: SmallSteps = NO_SMALL_STEPS,
        verdict: Verdict | None = None,
    ) -> tuple[TargetPrediction | None, Callable[[], TargetEstimate | None]]:
        """`step` for the node's hot path: the prediction, and a function that builds the estimate.

        The controller waits for the prediction; nothing on the vehicle waits for the estimate, so
        its payload is built after the prediction is published (`finish()`, pure). `seq`: the
        prediction's number, the publisher's next_seq in the node (then put sends it uncopied).
        `arrived`: when the detection arrived, to tell a step of the frames' clock from a gap
        (None: the stamps are taken as they come, as the lockstep loop takes them); `small`: the
        steps under 0.1 s the poses it was placed with followed (`small_steps`; none: as before);
        `verdict`: `judge(det.stamp, arrived, small)`'s, if the caller judged the frame to place it
        (`place_frame`: once per frame; None: judged here).
        """
        if arrived is not None:
            if small.stamp != self.small_steps_followed:
                # This machine's wall clock stepped by less than StampStep sees: the belief moves
                # with the poses held, at the first frame on the new clock (one stamped before the
                # step is of the belief's). Left, the frames' stamps were the step closer together
                # (back) or further apart than the time that passed, and the filter integrated it:
                # at 1 m/s after 0.09 s back the estimate 0.13 m and the forecast 1.03 m off, a
                # detection rejected; at 2.5 m/s a new track at +-0.09 s (docs/reliability.md).
                self.shift_clock(small.stamp - self.small_steps_followed)
                self.small_steps += 1
                if not self.quiet and logged_at(self.small_steps):
                    # Logged as they add up: a run shows them (a preempted read can fake one).
                    log.info(
                        "tracker: followed a wall clock step of %+.3f s under 0.1 s at detection %d"
                        " (%d so far, %+.3f s in all)",
                        small.stamp - self.small_steps_followed, det.seq, self.small_steps, small.stamp,
                    )  # fmt: skip
                self.small_steps_followed = small.stamp
            step = self.stamp_step.observe(*_without_small_steps(det.stamp, arrived, small), verdict)
            if step:
                self.shift_clock(step)
                if not self.quiet:
                    log.warning(
                        "tracker: the detections' clock stepped by %+.3f s at detection %d (%d so far): "
                        "the track's times moved with it",
                        step, det.seq, self.stamp_step.steps,
                    )  # fmt: skip
            if self.stamp_step.early:
                # Its sender stepped forward a moment before us (runtime/nodes/stamp_step.py):
                # fused, the track took in the step once and then again when our clock made it,
                # and stood ~1 s; dropped, the next frame matches the step and all held moves.
                self.ahead_of_clock += 1
                return None, lambda: None
            last = self.last_stamp
            if last is not None and 0.0 < last - det.stamp < MIN_STEP_S:
                # Older than the track by less than a step tells from a stall: a sender's clock a
                # moment ahead of ours in stepping back (runtime/nodes/stamp_step.py), or a late
                # frame past the stamp guard. Started anew on it the track stood ~1 s; dropped,
                # the next frame matches the step or carries on.
                self.behind_track += 1
                return None, lambda: None
        self.last_stamp = det.stamp  # a frame older than that by more is a new track's first
        odom = Odometry(Pose2D(pose.x, pose.y, pose.heading), pose.speed, pose.yaw_rate)
        z = np.array([det.x, det.y]) if det.detected else None
        t0 = time.perf_counter()
        est = self.estimator.step(LidarFrame(det.stamp, z), odom)
        t1 = time.perf_counter()
        self.last_ms = {"estimator": (t1 - t0) * 1e3}
        if not est.valid:
            return None, lambda: None
        # math on the floats, not np.isfinite: two numpy calls cost tens of us on a cold cache
        if not all(map(math.isfinite, [*est.position.tolist(), *est.covariance.ravel().tolist()])):
            # A belief that is not a number does not recover by itself, and its payload is refused
            # before the divergence detector could see it: reset here, the next detection starts anew
            self._refuse("estimate_non_finite", det, f"position {est.position.tolist()}: estimator reset")
            self.reset()
            return None, lambda: None
        # Cleared on a new track, rewritten after a re-anchoring (module docstring), then appended
        reanchoring = getattr(self.estimator, "reanchoring", None)
        self.history.add(det.stamp, est.position, est.status, reanchoring)
        if reanchoring is not None and est.status != "init":
            n = self.estimator.reanchored_total
            if not self.quiet and logged_at(n):
                log.info("tracker: re-anchored on the target at detection %d (%d so far)", det.seq, n)

        def finish() -> TargetEstimate | None:
            return self._estimate_payload(det, est)

        lost = self.history.lost_s(det.stamp)
        if not lost <= self.max_lost_s:  # nothing seen for too long (module docstring)
            self._refuse("prediction_lost", det, f"the newest detection taken {lost:.1f} s before it")
            self.last_ms.update(history=(time.perf_counter() - t1) * 1e3)
            return None, finish
        t2 = time.perf_counter()
        # From the second rejection on, fitted to the history before the last detection taken
        # (runtime/predictor/history.py): not to a filter's that may have taken an outlier
        fc = self.history.forecast(self.predictor, det.stamp + self.offsets)
        t3 = time.perf_counter()
        if not fc.ok:
            # Not fit to act on (a warm-up, a numerical failure): TargetPrediction's contract is
            # silence, which the controller treats as staleness (standby), as the lockstep loop
            # brakes on a forecast that is not ok. Acting on it drove the demo's vehicle 0.5 m
            # past the hovering drone on a two-point extrapolation.
            self.withheld += 1
            self.last_ms.update(history=(t2 - t1) * 1e3, predictor=(t3 - t2) * 1e3)
            return None, finish
        x, y = fc.xy[:, 0].tolist(), fc.xy[:, 1].tolist()  # the same floats as float(v), one C call
        reach = MAX_SPEED_MPS * (float(fc.t[-1]) - det.stamp) + FORECAST_SLACK_M
        if not math.hypot(x[-1] - float(est.position[0]), y[-1] - float(est.position[1])) <= reach:
            self._refuse("prediction_implausible", det, f"its end at ({x[-1]:.0f}, {y[-1]:.0f}) m")
            return None, finish
        try:
            prediction = TargetPrediction(
                stamp=det.stamp,
                t=tuple(fc.t.tolist()),
                x=tuple(x),
                y=tuple(y),
                j_score=fc.j_score,
                weights=fc.weights,
                method=self.method,
                detection_seq=det.seq,
                seq=seq,
            )
        except ValidationError as exc:
            self._refuse("prediction_invalid", det, str(exc.errors()[0]["msg"]))
            return None, finish
        self.last_ms.update(
            history=(t2 - t1) * 1e3,
            predictor=(t3 - t2) * 1e3,
            prediction_msg=(time.perf_counter() - t3) * 1e3,
        )

        return prediction, finish

    def _refuse(self, reason: str, det: Detection, detail: str) -> None:
        """Count a payload withheld for `reason`; logged at the 1st, 10th, 100th and every 1000th."""
        self.refused[reason] += 1
        if self.quiet:
            return
        key, _, why = reason.partition("_")
        if self.on_refuse is not None:
            self.on_refuse(f"target/{key}", why, f"{key} of detection {det.seq}: {why}: {detail}")
        if logged_at(self.refused[reason]):
            log.warning(
                "tracker: %s for detection %d (%s); %d so far", reason, det.seq, detail, self.refused[reason]
            )

    def _estimate_payload(self, det: Detection, est) -> TargetEstimate | None:
        cov, vel = est.covariance, est.velocity
        speed = None if vel is None else math.hypot(float(vel[0]), float(vel[1]))
        if speed is not None and not speed <= MAX_SPEED_MPS:
            # Faster than any target the bus carries (a relative-frame filter's first frames
            # report the vehicle's turn as the target's motion): the position is still good.
            self._refuse("estimate_velocity_implausible", det, f"|v| {speed:.1f} m/s")
            vel = None
        try:
            return TargetEstimate(
                stamp=det.stamp,
                x=float(est.position[0]),
                y=float(est.position[1]),
                vx=None if vel is None else float(vel[0]),
                vy=None if vel is None else float(vel[1]),
                covariance=((float(cov[0, 0]), float(cov[0, 1])), (float(cov[0, 1]), float(cov[1, 1]))),
                status=est.status if est.status != "waiting" else "predicted",
            )
        except ValidationError as exc:
            self._refuse("estimate_invalid", det, str(exc.errors()[0]["msg"]))
            return None


def _without_small_steps(stamp: float, arrived: Arrival, small: SmallSteps) -> tuple[float, Arrival]:
    """A frame's stamp and arrival on the clock StampStep is fed: this machine's less the small
    steps the belief follows by itself, so that StampStep sees each step from 0.1 s as before and
    none of those (six of 0.09 s 45 ms apart add up to 0.18-0.27 s between two frames: taken again,
    the belief moved twice). With no small step seen, as they are."""
    if not (small.stamp or small.arrival):
        return stamp, arrived
    return stamp - small.stamp, Arrival(arrived.mono, arrived.wall - small.arrival)


def small_steps(placer: FramePlacer, stamp: float, arrived: Arrival) -> SmallSteps:
    """The steps under 0.1 s the placer's poses followed, on a frame's clock and at its arrival
    (the frame just placed): the belief follows the steps of the poses it is placed with, told by
    the one watch that moved them)."""
    return placer.watch.small_steps_of(stamp, arrived)


def frame_placer(max_age_s: float) -> FramePlacer:
    """The node's FramePlacer: its watch's bounds judge the steps under 0.1 s, StampStep the larger
    ones, whose lag `place_frame` passes it (`small_steps_only`)."""
    return FramePlacer(max_age_s, small_steps_only=True)


class PlacedFrame(NamedTuple):
    """A detection placed (`place_frame`): the poses used and the vehicle's state at its instant,
    the steps under 0.1 s those poses followed, and StampStep's judgement of it."""

    used: tuple[VehiclePose, ...]
    state: VehicleState
    small: SmallSteps
    verdict: Verdict


def place_frame(placer: FramePlacer, core: TrackerCore, stamp: float, arrived: Arrival) -> PlacedFrame | None:
    """The node's frame path up to the step (the caller's lock held): the frame placed at its stamp
    plus the bounds' lag of a step under 0.1 s, else StampStep's (`frame_placer`), judged once, and
    what `step_prediction_first` then takes (`small`, `verdict`); None when no pose places it. Why
    once: placed by `FramePlacer.place` with a callback for StampStep's lag, then `small_steps`, the
    watch's bounds were read three times per frame and StampStep judged the frame twice (for its
    lag, then again to observe it), the same inputs each time."""
    bounds_lag = placer.lag_by_bounds(stamp, arrived)
    small = placer.watch.small_steps_of(stamp, arrived, bounds_lag)
    verdict = core.judge(stamp, arrived, small)
    placed = placer.place_at(stamp, bounds_lag, verdict.lag)
    return None if placed is None else PlacedFrame(*placed, small, verdict)


def run(ctx: NodeContext) -> int:
    from runtime.bus.node import Node

    dep = ctx.deployment
    tracker = load_tracker(dep.resolve(dep.tracker))
    core = TrackerCore(dep, tracker, mount_of(dep.perception))
    # The rehearsal's own core (runtime/nodes/rehearsal.py), fed each detection once, a frame late.
    twin = TrackerCore(dep, tracker, mount_of(dep.perception)) if "tracker" in dep.control.rehearse else None
    if twin is not None:
        twin.quiet = True
    # The newest detection and the pose it was placed with; the last one the twin was given.
    latest: dict[str, object] = {"det": None, "pose": None, "arrived": None, "small": None, "twin_seq": None}
    lock = threading.Lock()
    max_pose_age = dep.control.pose_timeout_s
    placer = frame_placer(max_pose_age)
    # Safety hook (runtime/safety): a diverged estimator is reset and re-initialises.
    divergence, mount = DivergenceDetector(dep.safety.divergence), mount_of(dep.perception)
    # A warm spare runs the same core on the same inputs in the shadow of the active tracker
    # (unannounced, publishing nothing), so that once promoted its filter and forecast history are
    # warm: a tracker started fresh withholds forecasts until ATP's warm-up is over, longer than
    # the controller's prediction timeout, which stops the vehicle.
    shadow = ctx.await_promotion is not None
    live = threading.Event()
    if not shadow:
        live.set()
    with (
        ctx.open_session() as session,
        Node("tracker", ctx.vehicle_id, session, announce=not shadow) as node,
    ):
        pub_est = node.publisher("target/estimate")
        # Withheld payloads in the drops report, under their own key (the core logs them, throttled).
        core.on_refuse = lambda key, reason, msg: node.count_drop(key, reason, msg, log=False)
        pub_pred = node.publisher("target/prediction")
        span_log = SpanBuffer(session, ctx.vehicle_id, "tracker")

        def tracker_stats() -> dict[str, int]:
            with lock:
                return core.stats()

        stats = diag.PeriodicDoc(
            session, ctx.vehicle_id, "tracker", "stats", tracker_stats, period_s=STATS_PERIOD_S
        )

        def on_pose(pose: VehiclePose) -> None:
            arrived = read_clocks()  # a read preempted between the two clocks would be a step
            with lock:
                placer.add(pose, arrived)

        def checked_estimate(
            det: Detection, pose: VehicleState, finish: Callable[[], TargetEstimate | None]
        ) -> TargetEstimate | None:
            """The frame's estimate, or None once the divergence detector resets the estimator."""
            est = finish()
            if est is not None and check_estimate(divergence, det, pose, est, mount).diverged:
                if live.is_set():
                    log.warning("estimator diverged (reset %d): re-initialising", divergence.resets)
                with lock:
                    core.reset()
                    if twin is not None:
                        twin.reset()
                return None
            return est

        def rehearse() -> bool:
            """The next frame's work on the twin, with the newest detection the node has."""
            assert twin is not None
            if not live.is_set():
                return False  # a shadow spare needs no warm caches until it is promoted
            with lock:
                det, pose, arrived, small = latest["det"], latest["pose"], latest["arrived"], latest["small"]
                if not isinstance(det, Detection) or det.seq == latest["twin_seq"]:
                    return False  # nothing new: the twin must not see a frame twice
                latest["twin_seq"] = det.seq
            assert isinstance(pose, VehicleState) and isinstance(arrived, Arrival)
            assert isinstance(small, SmallSteps)
            det_sub.rehearse()  # the decode and validation of the detection to come
            pred, finish = twin.step_prediction_first(det, pose, arrived=arrived, small=small)
            if pred is not None:
                pub_pred.rehearse(pred)
            est = finish()
            if est is not None:
                pub_est.rehearse(est)
            return True

        def on_detection(det: Detection) -> None:
            handle_detection(det)
            # After the frame's payloads are out: the lidar's rate against the predictors' tuned rate
            with lock:
                core.watch_rate(det.stamp)

        def handle_detection(det: Detection) -> None:
            arrived = read_clocks()
            spans = Spans(arrived.wall)  # t_in: the wall clock at arrival
            rehearsal.served()
            with lock:
                # The pose at the frame's own instant (runtime/nodes/pose_history.py), as lockstep.
                placed = place_frame(placer, core, det.stamp, arrived)
                behind, ahead = core.behind_track, core.ahead_of_clock
                if placed is not None:
                    used, pose, small = placed.used, placed.state, placed.small
                    pred, finish = core.step_prediction_first(
                        det, pose, pub_pred.next_seq, arrived, small, placed.verdict
                    )
                    latest.update(det=det, pose=pose, arrived=arrived, small=small)
                behind, ahead = core.behind_track - behind, core.ahead_of_clock - ahead
            if not live.is_set():  # the shadow: state only (its drops are the active one's too)
                if placed is not None:
                    checked_estimate(det, pose, finish)
                return
            if placed is None:  # no trustworthy pose for this frame: it cannot be placed
                node.count_drop(
                    "perception/detection", "no_pose", f"detection {det.seq}: no pose within {max_pose_age} s"
                )
                return
            if behind:  # older than the track (TrackerCore.step_prediction_first)
                node.count_drop(
                    "perception/detection", "behind_track", f"detection {det.seq}: older than the track"
                )
                return
            if ahead:  # ahead of this machine's clock by a step it has not made yet (the same)
                node.count_drop(
                    "perception/detection",
                    "ahead_of_clock",
                    f"detection {det.seq}: ahead of this machine's clock by a step",
                )
                return
            spans.mark("step")
            # The prediction first: the controller waits for it, nothing on the vehicle for the estimate.
            if pred is not None:
                pub_pred.put(pred)
            spans.mark("put_prediction")
            # Checked after the prediction went out (off the hot path): the detector needs
            # several frames in a row beyond the gate, so one more forecast changes nothing.
            est = checked_estimate(det, pose, finish)
            if est is not None:
                pub_est.put(est)
            spans.mark("put_estimate")
            stages = {f"{k}_ms": v for k, v in core.last_ms.items()}
            # pose_seqs: the poses the frame was placed with, so that a replay can use the same ones.
            seqs = [p.seq for p in used]
            rehearsed = rehearsal.span_fields(spans.t_in)
            span_log.add(spans.doc(detection_seq=det.seq, pose_seqs=seqs, **rehearsed, **stages))

        prio = dep.control.rehearsal_priority
        rehearsal = Rehearsal("tracker", rehearse if twin is not None else None, priority=prio)
        node.subscribe("vehicle/pose", on_pose, max_future_s=POSE_MAX_FUTURE_S)
        det_sub = node.subscribe("perception/detection", on_detection)
        rehearsal.cue_on(node, FRAME_CUES)  # the bridge's input: its detection follows within 1 ms
        if ctx.await_promotion is not None:
            if not ctx.await_promotion():
                rehearsal.close()
                return 0
            ctx.go_realtime()  # the shadow ran under the default scheduler, below the hot path
            node.announce()
            live.set()
            log.info("promoted: the shadow's filter and history carry on")
        # The live tracker's counters only: a shadow spare returns above unless it is promoted
        stats.tick()
        while not ctx.stop.wait(span_log.interval_s):
            span_log.flush()
            stats.tick()
        rehearsal.close()
        span_log.flush()
        stats.put()  # the final counts
    return 0
