"""The controller node's core without I/O: the state it hands the controller at a tick."""

from __future__ import annotations

import math

import pytest

from runtime.controller.base import Command, ControlOutput, VehicleState
from runtime.messages import TargetPrediction, VehiclePose
from runtime.nodes.controller import ControllerCore, state_at

T0 = 1_800_000_000.0


def pose(stamp: float, heading: float = 0.0, speed: float = 1.0, yaw_rate: float = 0.0) -> VehiclePose:
    return VehiclePose(
        stamp=stamp, x=2.0, y=-1.0, heading=heading, speed=speed, steering=0.1, yaw_rate=yaw_rate
    )


def test_state_at_dead_reckons_a_straight_line():
    st = state_at(pose(T0, heading=math.pi / 2, speed=1.5), T0 + 0.02)
    assert (st.t, st.x, st.y, st.heading) == pytest.approx((T0 + 0.02, 2.0, -1.0 + 0.03, math.pi / 2))
    assert (st.speed, st.steer) == (1.5, 0.1)


def test_state_at_follows_an_arc_to_second_order():
    v, w, dt = 1.0, 0.8, 0.025  # a tight turn for this vehicle, a long pose age
    st = state_at(pose(T0, speed=v, yaw_rate=w), T0 + dt)
    r = v / w  # the exact arc from heading 0: centre (2, -1 + r)
    exact = (2.0 + r * math.sin(w * dt), -1.0 + r * (1.0 - math.cos(w * dt)))
    assert math.dist((st.x, st.y), exact) < 1e-6
    assert st.heading == pytest.approx(w * dt, rel=1e-5)  # (T0 + dt) - T0: float64 at epoch seconds


def test_state_at_does_not_run_backwards():
    st = state_at(pose(T0 + 0.01), T0)
    assert (st.t, st.x, st.y) == (T0, 2.0, -1.0)


class _Capture:
    params = None

    def __init__(self) -> None:
        self.states: list[VehicleState] = []

    def step(self, state: VehicleState, forecast) -> ControlOutput:
        self.states.append(state)
        return ControlOutput(Command(0.5, 0.0), "ok", {})

    def reset(self) -> None:
        pass


def test_the_tick_acts_on_the_state_at_the_tick_not_at_the_pose():
    ctl = _Capture()
    core = ControllerCore(ctl, prediction_timeout_s=1.0, pose_timeout_s=0.3)
    pred = TargetPrediction(
        stamp=T0, t=(T0, T0 + 0.1), x=(3.0, 3.1), y=(-1.0, -1.0), method="atp", detection_seq=1
    )
    cmd = core.tick(T0 + 0.018, pose(T0), pred, T0)
    assert cmd.mode == "auto"
    assert ctl.states[-1].t == T0 + 0.018
    assert ctl.states[-1].x == pytest.approx(2.018)
