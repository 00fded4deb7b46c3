"""Controller node: target/prediction + vehicle/pose in, control/command out every control period.

Watchdog: when the newest prediction or pose is older than its timeout the node commands a stop
(speed 0, mode standby) instead of steering on stale data; the ECU stops by itself as well when
commands stop coming. A controller exception never escapes: the tick commands a stop.
"""

from __future__ import annotations

import logging
import threading
import time

import numpy as np

from runtime.controller import make_controller
from runtime.controller.base import VehicleState
from runtime.messages import ControlCommand, TargetPrediction, VehiclePose
from runtime.nodes import diag
from runtime.nodes.settings import NodeContext
from runtime.nodes.spans import Spans
from runtime.nodes.tick_schedule import TickSchedule
from runtime.predictor.base import Forecast
from runtime.tracker_config import load_tracker, vehicle_path
from runtime.vehicle.params import load_vehicle

log = logging.getLogger(__name__)


class ControllerCore:
    """One tick's decision, without I/O."""

    def __init__(self, controller, prediction_timeout_s: float, pose_timeout_s: float) -> None:
        self.controller = controller
        self.prediction_timeout_s = prediction_timeout_s
        self.pose_timeout_s = pose_timeout_s

    def tick(
        self, now: float, pose: VehiclePose | None, pred: TargetPrediction | None, pred_arrival: float
    ) -> ControlCommand:
        stale = (
            pose is None
            or pred is None
            or now - pose.stamp > self.pose_timeout_s
            or now - pred.stamp > self.prediction_timeout_s
        )
        detection = (
            {"detection_stamp": pred.stamp, "detection_seq": pred.detection_seq}
            if pred is not None and pred.detection_seq is not None
            else {}
        )
        wait = {"wait_ms": max(0.0, (now - pred_arrival) * 1e3)} if pred is not None else {}
        if stale:
            steer = pose.steering if pose is not None else 0.0
            return ControlCommand(
                stamp=now,
                speed=0.0,
                steer=steer,
                mode="standby",
                qp_status="stale",
                solve_ms=0.0,
                **detection,
                **wait,
            )
        assert pose is not None and pred is not None
        state = VehicleState(now, pose.x, pose.y, pose.heading, pose.speed, pose.steering, pose.yaw_rate)
        forecast = Forecast(np.asarray(pred.t), np.column_stack([pred.x, pred.y]))
        try:
            out = self.controller.step(state, forecast)
        except Exception:  # the core must not raise; if it does, the vehicle stops, the node lives
            log.exception("controller step failed: stopping")
            return ControlCommand(
                stamp=now,
                speed=0.0,
                steer=pose.steering,
                mode="standby",
                qp_status="error",
                solve_ms=0.0,
                **detection,
                **wait,
            )
        d = out.diagnostics
        status = "none" if "qp_ok" not in d else ("solved" if d["qp_ok"] else "failed")
        mode = "auto" if out.status != "stop" else "standby"
        return ControlCommand(
            stamp=now,
            speed=float(np.clip(out.command.speed, -3.0, 3.0)),
            steer=float(out.command.steer),
            mode=mode,
            qp_status=status,
            solve_ms=float(min(d.get("mpc_step_ms", 0.0), 1000.0)),
            **detection,
            **wait,
        )


def run(ctx: NodeContext) -> int:
    from runtime.bus.node import Node

    dep = ctx.deployment
    tracker = load_tracker(dep.resolve(dep.tracker))
    pipe = tracker.tracking.pipelines[dep.control.pipeline]
    controller = make_controller(
        pipe.controller, tracker.controller.get(pipe.controller, {}), load_vehicle(vehicle_path(tracker))
    )
    period = float(getattr(controller.params, "dt", 0.05))
    core = ControllerCore(controller, dep.control.prediction_timeout_s, dep.control.pose_timeout_s)
    schedule = TickSchedule(period, dep.control.tick_schedule, coast_after=dep.control.coast_after_periods)
    lock = threading.Lock()
    wake = threading.Event()  # a hint that the schedule changed; the schedule itself is the truth
    state: dict[str, object] = {"pose": None, "pred": None, "arrival": 0.0}
    with ctx.open_session() as session, Node("controller", ctx.vehicle_id, session) as node:
        pub = node.publisher("control/command")

        def on_pose(pose: VehiclePose) -> None:
            with lock:
                state["pose"] = pose

        def on_prediction(pred: TargetPrediction) -> None:
            arrival = time.time()
            with lock:
                state["pred"], state["arrival"] = pred, arrival
                schedule.on_prediction(pred.stamp, arrival)
            wake.set()

        node.subscribe("vehicle/pose", on_pose)
        node.subscribe("target/prediction", on_prediction)
        while not ctx.stop.is_set():
            with lock:
                due, reason = schedule.next_tick(time.time())
            delay = due - time.time()
            if delay > 0:
                # Bounded, so a stop request is seen within 0.1 s even with no data at all.
                if wake.wait(min(delay, 0.1)):
                    wake.clear()
                continue  # re-read the schedule: a prediction may have arrived
            spans = Spans()
            with lock:
                pose, pred, arrival = state["pose"], state["pred"], float(state["arrival"])
                schedule.ticked(spans.t_in, reason)
            cmd = core.tick(spans.t_in, pose, pred, arrival)  # type: ignore[arg-type]
            spans.mark("step")
            sent = pub.put(cmd)
            spans.mark("put")
            diag.put(
                session,
                ctx.vehicle_id,
                "controller",
                "span",
                spans.doc(reason=reason, seq=sent.seq, detection_seq=cmd.detection_seq, arrival=arrival),
            )
    return 0
