"""Controller node: target/prediction + vehicle/pose in, control/command out, 20 Hz on average.

Ticks follow runtime/nodes/tick_schedule.py (docs/latency.md): one as each prediction arrives,
in the subscriber's callback, and the follow-ups and coast ticks from the main loop.

Watchdog: when the newest prediction or pose is older than its timeout, or the prediction's
times do not cover the tick (a re-stamped old forecast, a predictor's time-base slip), the node
commands a stop (speed 0, mode standby) instead of steering on stale data; the ECU stops by
itself as well when commands stop coming. A controller exception never escapes: the tick commands
a stop. Once a tick has stopped the vehicle, the controller's memory is cleared (and the speed
governor's cap lowered to the measured speed), so that the vehicle sets off again from the speed
it has, under the acceleration limits, not from the command it had before the stop. A stop the
node does not see (the ECU held by an E-stop, frames lost while the CAN driver restarts) ends the
same way: the speed cascade keeps its command within an envelope around the measured speed
(runtime/controller/cascade.py).

Wall clock steps: what the node holds (pose, prediction, the estimate's last update) and its tick
schedule follow its own wall clock's steps against the monotonic one (`HeldInputs`), and what
arrives after a step stamped before it is put on the new clock with them
(docs/reliability.md "Wall clock steps").
"""

from __future__ import annotations

import logging
import math
import threading
import time
from typing import NamedTuple

import numpy as np

from runtime.controller import make_controller
from runtime.controller.base import VehicleState
from runtime.drivers.can.codec import COMMAND, CanCodec
from runtime.errors import ConfigError
from runtime.messages import ControlCommand, TargetEstimate, TargetPrediction, VehiclePose
from runtime.nodes import pose_history
from runtime.nodes.diag import logged_at
from runtime.nodes.rehearsal import FRAME_CUES, Rehearsal
from runtime.nodes.settings import Deployment, NodeContext
from runtime.nodes.spans import SpanBuffer, Spans
from runtime.nodes.stamp_step import MIN_WALL_STEP_S, Arrival, WallClockWatch, read_clocks
from runtime.nodes.tick_schedule import TickReason, TickSchedule
from runtime.predictor.base import Forecast
from runtime.safety import SpeedGovernor
from runtime.safety.hooks import UPDATED, govern_command
from runtime.tracker_config import TrackerConfig, load_tracker, vehicle_path
from runtime.vehicle.params import VehicleParams, load_vehicle

log = logging.getLogger(__name__)

# How far a forecast's first time may lie after the tick: a prediction is stamped with its
# detection, which the subscription admits up to 0.25 s ahead of the clock (runtime/messages.py).
FORECAST_START_SLACK_S = 0.25


def standby_command(now: float, pose: VehiclePose | None) -> ControlCommand | None:
    """Stop and hold the steering; None if even that cannot be built (a corrupt pose)."""
    try:
        steer = pose.steering if pose is not None else 0.0
        return ControlCommand(
            stamp=now, speed=0.0, steer=steer, mode="standby", qp_status="error", solve_ms=0.0
        )
    except Exception:
        log.exception("standby command failed")
        return None


def state_at(pose: VehiclePose, t: float) -> VehicleState:
    """The vehicle's state at time t, dead-reckoned from its pose (runtime/nodes/pose_history.py):
    the pose comes at 50 Hz over a hop and is 1-25 ms old at a tick, and the lockstep loop gives
    its controller the state at the tick."""
    return pose_history.state_at((pose,), t)


# The controller restamps what it holds once its wall clock moved this far against the monotonic
# one since it was stamped (stamp_step's MIN_WALL_STEP_S, 0.1 s, is too coarse here): a pose held
# across a step back it does not restamp reads that much ahead of the new clock, and the tick takes
# a pose more than POSE_MAX_FUTURE_S ahead for one that never aged (0.065-0.08 s back: a standby
# tick on the pose received just before the step). On Linux slewing moves the monotonic clock
# with the wall clock (pose_history.FOLLOW_STEP_S): what else moves their offset between two reads
# is the reads' skew, under 0.5 ms with `read_clocks` (runtime/nodes/stamp_step.py). From the pose
# history's threshold (a smaller step leaves what is held up to 10 ms off, the forecast until the
# next prediction; at 25 ms, 15-20 ms steps left the forecast off at 11 of 25 instants within a frame).
RESTAMP_FROM_S = pose_history.FOLLOW_STEP_S


class HeldClocks:
    """The wall clock each input the node holds (the pose, the prediction, the estimate's last
    update) is stamped on, a WallClockWatch from RESTAMP_FROM_S each, and the node's own clock as
    it reads it at every call (`read`, another watch): its steps, and the clock an input arriving
    after one was stamped on (`stamped_on`). One watch per input, so that a step is measured from
    that input's own clock: with one watch marked at every pose, the steps under the threshold
    between poses were forgotten at each while the prediction held across them moved by all."""

    def __init__(self) -> None:
        self.pose, self.pred, self.update = (WallClockWatch(RESTAMP_FROM_S) for _ in range(3))
        self.node = WallClockWatch(RESTAMP_FROM_S)  # marked at every read: its latest step

    def stamped_on(self, stamp: float, now: Arrival) -> Arrival:
        """The clock `stamp`, arriving at `now` (read already: `read(now)`), was made on: the one
        before the node's latest step if it was made before that step, else now's; as the instant
        `now` on that clock. The bounds are `WallClockWatch.lag_of`'s, from the last read before the
        step and the read that saw it: a stamp of the old clock is no later than that read on the
        old clock, one of the new lies between the read before plus the step and its arrival.

        Why: a lidar frame stamped just before the machine's clock stepped reaches the controller
        after it, as a prediction stamped with the frame (~30 ms before), and a pose published then
        arrives a millisecond later. Forward, each read a step old, stale (0.5-2 s, which perception
        lets through: two standby commands, the ECU braking, at 9 of 25 instants within a frame).
        Back by less than the subscriptions' future bounds, which the bus's stamp guard admits, the
        prediction was held on the new clock, its forecast read the step late until the next one
        (0.09 s: 9 cm behind a target at 1 m/s, at 7 of 25 instants), the pose the step ahead, not
        dead-reckoned. Stamped on the clock before the step, each is restamped as what was held
        then. Within both bounds (a step back smaller than the stamp's latency) it is taken on the
        new clock, at most the step off. The latest step only: a step back after a step forward
        ends what that one tells (1 s forward, then 3 s back: a stamp on the clock stepped back to
        read as made before the step forward, 2 s old)."""
        lag = self.node.lag_of(stamp, now)
        return Arrival(now.mono, now.wall - lag) if lag else now

    def read(self, now: Arrival) -> float:
        """The node's clock at `now`; how far it stepped since the previous read (0.0 for no more
        than RESTAMP_FROM_S)."""
        step = self.node.step(now)
        self.node.mark(now)
        return step


def restamped(
    state: dict[str, object], seen: dict[str, float | None], clock: HeldClocks, now: Arrival
) -> float:
    """Move what the node holds onto its wall clock's new time if that stepped since it was
    stamped: the pose, the prediction (stamp and forecast times) with its arrival, and the last
    update the governor counts from, each by its own watch in `clock`. The largest step moved by,
    or 0.0.

    Why: through a step of the whole machine's clock (NTP) the held prediction read 3 s ahead of
    the new clock (or behind it), stale for one tick: a standby command, the ECU braking for it.
    What was held is as old as the monotonic clock says whichever clock stepped; restamped, it is
    judged by that. What arrives after the step carries its sender's clock (`HeldClocks.stamped_on`)."""
    pose_step, pred_step, update_step = clock.pose.step(now), clock.pred.step(now), clock.update.step(now)
    pose, pred, update = state["pose"], state["pred"], seen["update"]
    if pose_step and isinstance(pose, VehiclePose):
        state["pose"] = pose.model_copy(update={"stamp": pose.stamp + pose_step})
    if pred_step:
        if isinstance(pred, TargetPrediction):
            t = tuple(v + pred_step for v in pred.t)
            state["pred"] = pred.model_copy(update={"stamp": pred.stamp + pred_step, "t": t})
        state["arrival"] = float(state["arrival"]) + pred_step  # type: ignore[arg-type]
    if update_step and update is not None:
        seen["update"] = update + update_step
    return max((pose_step, pred_step, update_step), key=abs)


class Inputs(NamedTuple):
    """What a tick decides on (ControllerCore.tick, the governor hook)."""

    pose: VehiclePose | None
    pred: TargetPrediction | None
    arrival: float  # the prediction's, on the tick's clock
    held_s: tuple[float, float]  # how long the pose and the prediction have been held (monotonic)
    update: float | None  # the newest estimate from a detection (the governor's last_update)
    cov: float  # its position covariance's trace


class HeldInputs:
    """What the controller node holds between ticks, and the tick schedule, kept on the node's own
    wall clock: every call gives the instant it runs at (an Arrival: both clocks), and what is held
    follows that clock's steps (`restamped`, `TickSchedule.shift`) before it is used. Not
    thread-safe: the node calls it under one lock.

    Why the schedule too: it holds wall times (the last tick, the follow-ups, the frame stamps),
    and after a step back of 0.12-0.18 s, too small for it to tell from jitter, its next tick was
    due that much late: 0.18-0.19 s between two commands, beside the ECU's 0.2 s timeout (0.37 s
    through a series of steps back of 0.045-0.09 s)."""

    def __init__(self, schedule: TickSchedule) -> None:
        self.schedule = schedule
        self.clocks = HeldClocks()
        # "pose_mono", "pred_mono": when each arrived on the monotonic clock (ControllerCore.tick's held_s).
        self.state: dict[str, object] = {
            "pose": None,
            "pred": None,
            "arrival": 0.0,
            "pose_mono": 0.0,
            "pred_mono": 0.0,
        }
        self.seen: dict[str, float | None] = {"update": None, "cov": 0.0}
        self.steps = 0  # steps of the node's clock seen (diagnostics)
        self.small_steps = 0  # of which under MIN_WALL_STEP_S

    def _follow(self, now: Arrival) -> None:
        """Onto now's clock: each input by its clock's move since it was stamped, the schedule by
        the step since the previous call. Each step from MIN_WALL_STEP_S is logged; the smaller
        ones at the 1st, 10th, 100th and every 1000th, as the tracker logs its (they add up as
        they come, and a preempted read could fake one)."""
        restamped(self.state, self.seen, self.clocks, now)
        step = self.clocks.read(now)
        if step:
            self.schedule.shift(step)
            self.steps += 1
            small = abs(step) < MIN_WALL_STEP_S
            self.small_steps += small
            if not small or logged_at(self.small_steps):
                log.info(
                    "controller: the wall clock stepped by %+.3f s (%d so far, %d of them under %g s): "
                    "restamped",
                    step, self.steps, self.small_steps, MIN_WALL_STEP_S,
                )  # fmt: skip

    def _arrived(self, stamp: float, watch: WallClockWatch, now: Arrival) -> Arrival:
        """The clock an input stamped `stamp` and arriving at `now` was made on (`stamped_on`),
        marked on its watch. What is held follows now's clock first: the node's step at now, if
        any, is the one the stamp is judged against."""
        self._follow(now)
        on = self.clocks.stamped_on(stamp, now)
        watch.mark(on)
        return on

    def on_pose(self, pose: VehiclePose, now: Arrival) -> None:
        self._arrived(pose.stamp, self.clocks.pose, now)
        self.state["pose"], self.state["pose_mono"] = pose, now.mono
        self._follow(now)

    def on_prediction(self, pred: TargetPrediction, now: Arrival) -> None:
        on = self._arrived(pred.stamp, self.clocks.pred, now)
        # The arrival on the prediction's clock (`on` is now on it), so that they move together
        # onto now's.
        self.state["pred"], self.state["arrival"] = pred, on.wall
        self.state["pred_mono"] = now.mono
        self._follow(now)
        held = self.state["pred"]
        assert isinstance(held, TargetPrediction)
        self.schedule.on_prediction(held.stamp, float(self.state["arrival"]))  # type: ignore[arg-type]

    def on_estimate(self, est: TargetEstimate, now: Arrival) -> None:
        if est.status in UPDATED:
            self._arrived(est.stamp, self.clocks.update, now)
            self.seen["update"] = est.stamp
        self.seen["cov"] = est.covariance[0][0] + est.covariance[1][1]
        self._follow(now)

    def next_tick(self, now: Arrival) -> tuple[float, TickReason]:
        """The schedule's next tick (TickSchedule.next_tick), on now's clock."""
        self._follow(now)
        return self.schedule.next_tick(now.wall)

    def inputs(self, now: Arrival) -> Inputs:
        """What is held, on now's clock."""
        self._follow(now)
        st, seen = self.state, self.seen
        held = (now.mono - float(st["pose_mono"]), now.mono - float(st["pred_mono"]))  # type: ignore[arg-type]
        return Inputs(
            st["pose"],  # type: ignore[arg-type]
            st["pred"],  # type: ignore[arg-type]
            float(st["arrival"]),  # type: ignore[arg-type]
            held,
            seen["update"],
            float(seen["cov"] or 0.0),
        )

    def take(self, now: Arrival) -> tuple[float, TickReason, Inputs] | None:
        """The tick due by now (when it was due, why, its inputs), recorded as ticked; None if none is."""
        due, reason = self.next_tick(now)
        if due > now.wall:
            return None
        self.schedule.ticked(now.wall, reason)
        return due, reason, self.inputs(now)


class ControllerCore:
    """One tick's decision, without I/O."""

    def __init__(
        self, controller, prediction_timeout_s: float, pose_timeout_s: float, *, name: str = "controller"
    ) -> None:
        self.name = name  # in its log records: the node's core, or the rehearsal's twin
        self.controller = controller
        self.prediction_timeout_s = prediction_timeout_s
        self.pose_timeout_s = pose_timeout_s
        self.engaged = False  # the last tick commanded auto: the controller's memory is of motion
        self.resets = 0  # memories cleared after a stop (diagnostics)
        self._held = False  # the speed governor holds the vehicle stopped (`governed`)

    def disengage(self, cmd: ControlCommand) -> ControlCommand:
        """`cmd`, a command that stops the vehicle, after forgetting the controller's memory of
        motion (once per stop). The node calls it too when the speed governor turned the tick's
        command into a stop: the core did not see that stop, and the MPC's steering memory went
        on from commands the held wheels never followed (0.39 rad after 5 s, and the first
        command after reacquisition jumped there against a 0.06 rad increment bound)."""
        if self.engaged:
            self.controller.reset()
            self.resets += 1
            self.engaged = False
            log.info("%s: stopped (%s): memory cleared, %d so far", self.name, cmd.qp_status, self.resets)
        return cmd

    def governed(
        self,
        governor: SpeedGovernor,
        cmd: ControlCommand,
        last_update: float | None,
        cov_trace: float,
        measured: float,
        mono: float | None = None,
    ) -> ControlCommand:
        """The tick's command under the speed governor (runtime.safety.hooks.govern_command); a
        stop the governor makes disengages the controller as the core's own stops do, counted
        once per stop. The core's tick does not see that stop and computes on: the memory is
        cleared again at every tick the governor holds, or it would drift from commands the held
        wheels never follow."""
        cmd = govern_command(governor, cmd, last_update, cov_trace, measured, mono)
        if cmd.mode == "auto":
            self._held = False
            return cmd
        if self._held and self.engaged:  # the same stop, held: forget quietly
            self.controller.reset()
            self.engaged = False
            return cmd
        self._held = True
        return self.disengage(cmd)

    def tick(
        self,
        now: float,
        pose: VehiclePose | None,
        pred: TargetPrediction | None,
        pred_arrival: float,
        due: float | None = None,
        seq: int = 0,
        held_s: tuple[float, float] = (0.0, 0.0),
    ) -> ControlCommand:
        """`due`: when the schedule wanted this tick. Only the wait until then is deliberate
        (wait_ms); a late start (a thread wake-up, a busy core) counts as pipeline latency.
        `seq`: the command's number, the publisher's next_seq in the node (then put sends it
        uncopied). `held_s`: how long the node has held the pose and the prediction, on the
        monotonic clock: their timeouts hold on it too. The stamps' ages alone are the wall
        clock's: after it stepped back by 5 s, the last prediction before the step became fresh
        again once the clock re-reached its stamp, and the vehicle drove off on it, 5 s old.
        A `now` that is not a number raises ValueError before the controller sees it (no command
        can be stamped with it)."""
        if not math.isfinite(now):
            raise ValueError(f"{self.name}: the tick's time must be finite, got {now!r}")
        pose_held, pred_held = held_s
        stale = (
            pose is None
            or pred is None
            or now - pose.stamp > self.pose_timeout_s
            or now - pred.stamp > self.prediction_timeout_s
            # `not <=`: a holding time that says nothing (NaN) is no evidence of freshness
            or not pose_held <= self.pose_timeout_s
            or not pred_held <= self.prediction_timeout_s
            # Stamped ahead of the clock by more than their subscriptions admit: a wall clock that
            # stepped back. Such a pose never aged: the controller dead-reckoned a vehicle that
            # did not move from it and drove on a pose that was never refreshed.
            or pose.stamp - now > pose_history.POSE_MAX_FUTURE_S
            or pred.stamp - now > FORECAST_START_SLACK_S
            # The forecast must cover the tick: one that ends before it would be extrapolated
            # for its speed feed-forward, one that starts well after it is not about now.
            or pred.t[-1] < now
            or pred.t[0] > now + FORECAST_START_SLACK_S
        )
        detection = (
            {"detection_stamp": pred.stamp, "detection_seq": pred.detection_seq}
            if pred is not None and pred.detection_seq is not None
            else {}
        )
        until = now if due is None else min(now, due)
        # The deliberate wait of a command computed from the prediction; a stale one computes
        # nothing from it (and after a long loss its age would exceed any bound: the soak's
        # 10 s of silence made a 10 022 ms wait that failed validation and took the node down).
        fresh = pred is not None and not stale
        wait = {"wait_ms": max(0.0, (until - pred_arrival) * 1e3)} if fresh else {}
        if stale:
            steer = pose.steering if pose is not None else 0.0
            return self.disengage(
                ControlCommand(
                    stamp=now,
                    speed=0.0,
                    steer=steer,
                    mode="standby",
                    qp_status="stale",
                    solve_ms=0.0,
                    seq=seq,
                    **detection,
                    **wait,
                )
            )
        assert pose is not None and pred is not None
        state = state_at(pose, now)
        # (H, 2) filled column by column: one conversion per tuple (np.column_stack costs twice that).
        xy = np.empty((len(pred.x), 2))
        xy[:, 0] = pred.x
        xy[:, 1] = pred.y
        forecast = Forecast(np.asarray(pred.t), xy)
        try:
            out = self.controller.step(state, forecast)
            if not (math.isfinite(out.command.speed) and math.isfinite(out.command.steer)):
                # A forecast the bus admits can still overflow the arithmetic (a 1e5 m step in
                # 5e-324 s: an infinite target speed): the command message refused the NaN out of
                # the core, and the cascade kept it as its last command, with no rate limit after.
                raise FloatingPointError(f"non-finite command {out.command}")
        except Exception:  # the core must not raise; if it does, the vehicle stops, the node lives
            log.exception("%s step failed: commanding standby", self.name)
            return self.disengage(
                ControlCommand(
                    stamp=now,
                    speed=0.0,
                    steer=pose.steering,
                    mode="standby",
                    qp_status="error",
                    solve_ms=0.0,
                    seq=seq,
                    **detection,
                    **wait,
                )
            )
        d = out.diagnostics
        status = "none" if "qp_ok" not in d else ("solved" if d["qp_ok"] else "failed")
        mode = "auto" if out.status != "stop" else "standby"
        cmd = ControlCommand(
            stamp=now,
            speed=float(min(max(out.command.speed, -3.0), 3.0)),  # = np.clip, NaN kept; no ufunc call
            steer=float(out.command.steer),
            mode=mode,
            qp_status=status,
            solve_ms=float(min(d.get("mpc_step_ms", 0.0), 1000.0)),
            seq=seq,
            **detection,
            **wait,
        )
        if mode != "auto":
            return self.disengage(cmd)
        self.engaged = True
        return cmd


def check_forecast_covers_timeout(tracker: TrackerConfig, prediction_timeout_s: float) -> None:
    """ConfigError unless the forecast reaches past the prediction timeout: a tick on a forecast
    that ended is stale, so a shorter horizon would stop the vehicle between predictions."""
    horizon = tracker.tracking.forecast_horizon_s
    if horizon <= prediction_timeout_s:
        raise ConfigError(
            f"{tracker.source}: tracking.forecast_horizon_s ({horizon:g} s) must exceed the deployment's"
            f" control.prediction_timeout_s ({prediction_timeout_s:g} s): a forecast must cover the ticks"
            " until its prediction is stale"
        )


def check_vehicle_fits_can(vehicle: VehicleParams, vehicle_source: str, codec: CanCodec) -> None:
    """ConfigError unless the command frame carries the vehicle's whole steering and speed range:
    the CAN driver clamps a command to the DBC's range (and counts it), so a vehicle file whose
    limits exceed it would have the controller plan with steering the wheels are never sent."""
    checks = (
        ("steering.max_angle", vehicle.steering.max_angle, "SteerFront"),
        ("steering.max_angle", vehicle.steering.max_angle, "SteerRear"),
        ("drive.max_speed", vehicle.drive.max_speed, "SpeedSetpoint"),
    )
    for field, limit, signal in checks:
        rng = codec.range(COMMAND, signal)
        if not rng.contains(limit) or not rng.contains(-limit):
            raise ConfigError(
                f"{vehicle_source}: {field} ({limit:g}) exceeds what {codec.dbc_path} carries in"
                f" {COMMAND}.{signal} ([{rng.minimum:g}, {rng.maximum:g}]): the CAN driver would clamp"
                " the controller's commands"
            )


def checked_files(dep: Deployment) -> tuple[TrackerConfig, VehicleParams]:
    """The tracker and vehicle files the controller runs on, with the checks it makes before it
    starts (ConfigError naming the file and the field); `ugv launch --check` makes the same."""
    tracker = load_tracker(dep.resolve(dep.tracker))
    check_forecast_covers_timeout(tracker, dep.control.prediction_timeout_s)
    tracker.pipeline(dep.control.pipeline)  # an unknown pipeline
    vehicle = load_vehicle(vehicle_path(tracker))
    check_vehicle_fits_can(vehicle, str(vehicle_path(tracker)), CanCodec(str(dep.resolve(dep.can.dbc))))
    return tracker, vehicle


def run(ctx: NodeContext) -> int:
    from runtime.bus.node import Node

    dep = ctx.deployment
    tracker, vehicle = checked_files(dep)
    pipe = tracker.pipeline(dep.control.pipeline)
    params = tracker.pipeline_controller_params(dep.control.pipeline)

    def new_core(name: str) -> ControllerCore:
        ctl = make_controller(pipe.controller, params, vehicle)
        return ControllerCore(ctl, dep.control.prediction_timeout_s, dep.control.pose_timeout_s, name=name)

    core = new_core("controller")
    period = float(getattr(core.controller.params, "dt", 0.05))
    # The rehearsal's own controller (runtime/nodes/rehearsal.py): never commands.
    rehearsing = "controller" in dep.control.rehearse
    twin = new_core("rehearsal twin (its command is discarded)") if rehearsing else None
    schedule = TickSchedule(
        period,
        dep.control.tick_schedule,
        coast_after=dep.control.coast_after_periods,
        lead=dep.control.follow_lead_ms / 1e3,
    )
    held = HeldInputs(schedule)  # the inputs and the schedule, on the node's own clock
    lock = threading.Lock()  # held
    tick_lock = threading.Lock()  # one tick at a time: the controller core keeps memory
    wake = threading.Event()  # a hint that the schedule changed; the schedule itself is the truth
    # Safety hook (runtime/safety): the governor slows the vehicle while the target is unseen.
    # Its ramps within the vehicle file's drive limits, as the controller's.
    governor = SpeedGovernor(dep.safety.governor, vehicle)
    twin_governor = SpeedGovernor(dep.safety.governor, vehicle)

    with ctx.open_session() as session, Node("controller", ctx.vehicle_id, session) as node:
        pub = node.publisher("control/command")
        span_log = SpanBuffer(session, ctx.vehicle_id, "controller")

        def tick_if_due() -> bool:
            """Tick now if the schedule says so (the caller holds tick_lock); True if it ticked."""
            now = read_clocks()  # t_in on both clocks, before the lock (a wait between them reads as a step)
            spans = Spans(now.wall)
            with lock:
                taken = held.take(now)
            if taken is None:
                return False
            due, reason, (pose, pred, arrival, held_s, update, cov) = taken
            try:
                cmd = core.tick(spans.t_in, pose, pred, arrival, due, pub.next_seq, held_s)
                # Safety hook (runtime/safety): the governor caps the speed while the target is unseen.
                measured = pose.speed if isinstance(pose, VehiclePose) else 0.0
                cmd = core.governed(governor, cmd, update, cov, measured, time.monotonic())
            except Exception:  # never out of the node: a bug here must stop the vehicle, not the node
                log.exception("controller tick failed: commanding standby")
                cmd = standby_command(spans.t_in, pose)  # type: ignore[arg-type]
                if cmd is None:
                    return True  # nothing valid to send: the CAN driver's watchdog stops the vehicle
                try:
                    core.disengage(cmd)  # what the failed tick left in the controller is not kept
                except Exception:
                    log.exception("controller reset failed")
            spans.mark("step")
            sent = pub.put(cmd)
            spans.mark("put")
            rehearsed = rehearsal.span_fields(arrival)
            span_log.add(
                spans.doc(
                    reason=reason, seq=sent.seq, detection_seq=cmd.detection_seq, arrival=arrival, **rehearsed
                )
            )
            return True

        def rehearse() -> bool:
            """The arrival tick's work on the twin, on the inputs the node already has."""
            assert twin is not None
            at = read_clocks()
            with lock:
                pose, pred, arrival, held_s, update, cov = held.inputs(at)
            if pose is None or pred is None:
                return False
            pred_sub.rehearse()  # the decode and validation of the prediction to come
            now = at.wall
            cmd = twin.tick(now, pose, pred, arrival, now, held_s=held_s)
            pub.rehearse(twin.governed(twin_governor, cmd, update, cov, pose.speed, time.monotonic()))
            return True

        def on_pose(pose: VehiclePose) -> None:
            now = read_clocks()
            with lock:
                held.on_pose(pose, now)

        def on_prediction(pred: TargetPrediction) -> None:
            now = read_clocks()
            rehearsal.served()
            with lock:
                held.on_prediction(pred, now)
            # The arrival tick runs right here, in zenoh's callback thread: handing it to the main
            # thread would add a thread wake-up (~0.1 ms, more on a loaded machine) to every
            # detection's latency. It blocks this subscriber for one tick (~1 ms) at the lidar rate.
            with tick_lock:
                tick_if_due()
            wake.set()  # the main loop re-reads the schedule (follow-ups, or a deferred arrival)

        def on_estimate(est: TargetEstimate) -> None:
            now = read_clocks()
            with lock:
                held.on_estimate(est, now)

        # Below the tracker's, if it rehearses too: on two cores it waits for the bridge and the
        # tracker's rehearsal, whose inputs come first (runtime/nodes/rehearsal.py).
        prio = dep.control.rehearsal_priority - (1 if "tracker" in dep.control.rehearse else 0)
        rehearsal = Rehearsal("controller", rehearse if twin is not None else None, priority=prio)
        node.subscribe("vehicle/pose", on_pose, max_future_s=pose_history.POSE_MAX_FUTURE_S)
        pred_sub = node.subscribe("target/prediction", on_prediction)
        node.subscribe("target/estimate", on_estimate)
        rehearsal.cue_on(node, FRAME_CUES)  # the lidar frame: the prediction follows in ~1.8 ms
        while not ctx.stop.is_set():
            with lock:
                due, _ = held.next_tick(read_clocks())
            delay = due - time.time()
            if delay > 0.01 and span_log.due():  # an idle moment: nothing downstream is running
                span_log.flush()
                continue
            if delay > 0:
                # Bounded, so a stop request is seen within 0.1 s even with no data at all.
                if wake.wait(min(delay, 0.1)):
                    wake.clear()
                continue  # re-read the schedule: a prediction may have arrived
            with tick_lock:
                tick_if_due()  # re-checked under the lock: the callback may have ticked meanwhile
        rehearsal.close()
        span_log.flush()
    return 0
