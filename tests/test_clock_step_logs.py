"""The perception node and the controller log the steps of their machine's wall clock as the
tracker logs its (runtime/nodes/tracker.py): each step from 0.1 s (StampStep's MIN_WALL_STEP_S),
and the smaller ones, which add up as they come and which a preempted read could fake, at the
1st, 10th, 100th and every 1000th (diag.logged_at). Before, the perception node logged none
and the controller every one.

One machine's clocks: monotonic MONO0 + real time, wall T0 + real time + the steps so far; poses
at 50 Hz arriving 1 ms after their stamps; 12 steps of +20 ms, one a second, then one of +0.5 s.
"""

from __future__ import annotations

import logging

import pytest

from runtime.messages import VehiclePose
from runtime.nodes.stamp_step import Arrival

T0 = 1_800_000_000.0
MONO0 = 1000.0
STEPS = [(1.0 + k, 0.02) for k in range(12)] + [(13.5, 0.5)]


def _wall(r: float) -> float:
    return T0 + r + sum(s for at, s in STEPS if r >= at)


def _poses():
    """(real arrival time, pose) at 50 Hz over 14 s."""
    for j in range(700):
        r = 0.02 * j
        yield r + 0.001, VehiclePose(stamp=_wall(r), seq=j, x=r, y=0.0, heading=0.0, speed=1.0, steering=0.0)


def _stepped(caplog: pytest.LogCaptureFixture, logger: str) -> list[str]:
    return [
        r.getMessage() for r in caplog.records if r.name == logger and "wall clock stepped" in r.getMessage()
    ]


def test_the_perception_node_logs_its_small_clock_steps_throttled(caplog: pytest.LogCaptureFixture) -> None:
    from runtime.nodes.perception import BridgeAdapter
    from runtime.nodes.settings import PerceptionSection

    now = {"r": 0.0}
    ad = BridgeAdapter(PerceptionSection(), clock=lambda: _wall(now["r"]), mono=lambda: MONO0 + now["r"])
    with caplog.at_level(logging.INFO, logger="runtime.nodes.perception"):
        for arrive, pose in _poses():
            now["r"] = arrive
            ad.on_pose(pose)
    lines = _stepped(caplog, "runtime.nodes.perception")
    assert len(lines) == 3, lines  # the 1st and 10th small one, the 0.5 s one; before: none
    assert "+0.020 s (1 so far, 1 of them under" in lines[0] and "(10 so far, 10 of them" in lines[1]
    assert "+0.500 s (13 so far, 12 of them" in lines[2]
    assert (ad.clock_steps, ad.small_clock_steps) == (13, 12)


def test_the_controller_logs_its_small_clock_steps_throttled(caplog: pytest.LogCaptureFixture) -> None:
    from runtime.nodes.controller import HeldInputs
    from runtime.nodes.tick_schedule import TickSchedule

    held = HeldInputs(TickSchedule(0.05))
    with caplog.at_level(logging.INFO, logger="runtime.nodes.controller"):
        for arrive, pose in _poses():
            held.on_pose(pose, Arrival(MONO0 + arrive, _wall(arrive)))
    lines = _stepped(caplog, "runtime.nodes.controller")
    assert len(lines) == 3, lines  # before: 13, one per step
    assert "+0.020 s (1 so far, 1 of them under" in lines[0] and "(10 so far, 10 of them" in lines[1]
    assert "+0.500 s (13 so far, 12 of them" in lines[2]
    assert (held.steps, held.small_steps) == (13, 12)
