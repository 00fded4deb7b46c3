"""Controller node: target/prediction + vehicle/pose in, control/command out, 20 Hz on average.

Ticks follow runtime/nodes/tick_schedule.py (docs/latency.md): one as each prediction arrives,
in the subscriber's callback, and the follow-ups and coast ticks from the main loop.

Watchdog: when the newest prediction or pose is older than its timeout, or the prediction's
times do not cover the tick (a re-stamped old forecast, a predictor's time-base slip), the node
commands a stop (speed 0, mode standby) instead of steering on stale data; the ECU stops by
itself as well when commands stop coming. A controller exception never escapes: the tick commands
a stop. Once a tick has stopped the vehicle, the controller's memory is cleared (and the speed
governor's cap lowered to the measured speed), so that the vehicle sets off again from the speed
it has, under the acceleration limits, not from the command it had before the stop.
"""

from __future__ import annotations

import logging
import math
import threading
import time

import numpy as np

from runtime.controller import make_controller
from runtime.controller.base import VehicleState
from runtime.drivers.can.codec import COMMAND, CanCodec
from runtime.errors import ConfigError
from runtime.messages import ControlCommand, TargetEstimate, TargetPrediction, VehiclePose
from runtime.nodes import pose_history
from runtime.nodes.rehearsal import FRAME_CUES, Rehearsal
from runtime.nodes.settings import NodeContext
from runtime.nodes.spans import SpanBuffer, Spans
from runtime.nodes.stamp_step import Arrival, WallClockWatch
from runtime.nodes.tick_schedule import TickSchedule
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


def restamped(
    state: dict[str, object], seen: dict[str, float | None], clock: WallClockWatch, now: Arrival
) -> float:
    """Move what the node holds onto its wall clock's new time if that stepped since it arrived
    (runtime/nodes/stamp_step.py): the pose, the prediction (stamp and forecast times), the
    prediction's arrival and the last update the governor counts from. The step, or 0.0.

    Why: through a step of the whole machine's clock (NTP) the held prediction read 3 s ahead of
    the new clock (or behind it), stale for one tick: a standby command, the ECU braking for it.
    What was held is as old as the monotonic clock says whichever clock stepped; restamped, it is
    judged by that. What arrives after the step carries its sender's clock, judged as before."""
    step = clock.step(now)
    if not step:
        return 0.0
    pose, pred = state["pose"], state["pred"]
    if isinstance(pose, VehiclePose):
        state["pose"] = pose.model_copy(update={"stamp": pose.stamp + step})
    if isinstance(pred, TargetPrediction):
        t = tuple(v + step for v in pred.t)
        state["pred"] = pred.model_copy(update={"stamp": pred.stamp + step, "t": t})
    state["arrival"] = float(state["arrival"]) + step  # type: ignore[arg-type]
    update = seen["update"]
    if update is not None:
        seen["update"] = update + step
    return step


def _held(state: dict[str, object]) -> tuple[float, float]:
    """How long the node has held its pose and prediction (ControllerCore.tick's held_s)."""
    mono = time.monotonic()
    return mono - float(state["pose_mono"]), mono - float(state["pred_mono"])  # type: ignore[arg-type]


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
        again once the clock re-reached its stamp, and the vehicle drove off on it, 5 s old."""
        pose_held, pred_held = held_s
        stale = (
            pose is None
            or pred is None
            or now - pose.stamp > self.pose_timeout_s
            or now - pred.stamp > self.prediction_timeout_s
            or pose_held > self.pose_timeout_s
            or pred_held > self.prediction_timeout_s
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


def run(ctx: NodeContext) -> int:
    from runtime.bus.node import Node

    dep = ctx.deployment
    tracker = load_tracker(dep.resolve(dep.tracker))
    check_forecast_covers_timeout(tracker, dep.control.prediction_timeout_s)
    pipe = tracker.pipeline(dep.control.pipeline)
    params = tracker.pipeline_controller_params(dep.control.pipeline)
    vehicle = load_vehicle(vehicle_path(tracker))
    check_vehicle_fits_can(vehicle, str(vehicle_path(tracker)), CanCodec(str(dep.resolve(dep.can.dbc))))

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
    lock = threading.Lock()  # the shared inputs and the schedule
    tick_lock = threading.Lock()  # one tick at a time: the controller core keeps memory
    wake = threading.Event()  # a hint that the schedule changed; the schedule itself is the truth
    # "pose_mono", "pred_mono": when each arrived on the monotonic clock (ControllerCore.tick's held_s).
    state: dict[str, object] = {
        "pose": None,
        "pred": None,
        "arrival": 0.0,
        "pose_mono": 0.0,
        "pred_mono": 0.0,
    }
    held_clock = WallClockWatch()  # the clock the newest of them arrived on (`restamped`)
    # Safety hook (runtime/safety): the governor slows the vehicle while the target is unseen.
    governor = SpeedGovernor(dep.safety.governor)
    twin_governor = SpeedGovernor(dep.safety.governor)
    seen: dict[str, float | None] = {"update": None, "cov": 0.0}
    with ctx.open_session() as session, Node("controller", ctx.vehicle_id, session) as node:
        pub = node.publisher("control/command")
        span_log = SpanBuffer(session, ctx.vehicle_id, "controller")

        def tick_if_due() -> bool:
            """Tick now if the schedule says so (the caller holds tick_lock); True if it ticked."""
            spans = Spans()
            with lock:
                due, reason = schedule.next_tick(spans.t_in)
                if due > spans.t_in:
                    return False
                restamped(state, seen, held_clock, Arrival(time.monotonic(), spans.t_in))
                pose, pred, arrival = state["pose"], state["pred"], float(state["arrival"])
                held = _held(state)
                update, cov = seen["update"], float(seen["cov"] or 0.0)
                schedule.ticked(spans.t_in, reason)
            try:
                cmd = core.tick(spans.t_in, pose, pred, arrival, due, pub.next_seq, held)  # type: ignore[arg-type]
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
            with lock:
                pose, pred, arrival = state["pose"], state["pred"], float(state["arrival"])
                held = _held(state)
                update, cov = seen["update"], float(seen["cov"] or 0.0)
            if not isinstance(pose, VehiclePose) or not isinstance(pred, TargetPrediction):
                return False
            pred_sub.rehearse()  # the decode and validation of the prediction to come
            now = time.time()
            cmd = twin.tick(now, pose, pred, arrival, now, held_s=held)
            pub.rehearse(twin.governed(twin_governor, cmd, update, cov, pose.speed, time.monotonic()))
            return True

        def on_pose(pose: VehiclePose) -> None:
            mono, wall = time.monotonic(), time.time()
            with lock:
                restamped(state, seen, held_clock, Arrival(mono, wall))  # onto the clock of what comes
                state["pose"], state["pose_mono"] = pose, mono
                held_clock.mark(Arrival(mono, wall))

        def on_prediction(pred: TargetPrediction) -> None:
            arrival, mono = time.time(), time.monotonic()
            rehearsal.served()
            with lock:
                restamped(state, seen, held_clock, Arrival(mono, arrival))
                state["pred"], state["arrival"], state["pred_mono"] = pred, arrival, mono
                held_clock.mark(Arrival(mono, arrival))
                schedule.on_prediction(pred.stamp, arrival)
            # The arrival tick runs right here, in zenoh's callback thread: handing it to the main
            # thread would add a thread wake-up (~0.1 ms, more on a loaded machine) to every
            # detection's latency. It blocks this subscriber for one tick (~1 ms) at the lidar rate.
            with tick_lock:
                tick_if_due()
            wake.set()  # the main loop re-reads the schedule (follow-ups, or a deferred arrival)

        def on_estimate(est: TargetEstimate) -> None:
            with lock:
                restamped(state, seen, held_clock, Arrival(time.monotonic(), time.time()))
                if est.status in UPDATED:
                    seen["update"] = est.stamp
                seen["cov"] = est.covariance[0][0] + est.covariance[1][1]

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
                due, _ = schedule.next_tick(time.time())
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
