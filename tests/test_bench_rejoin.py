"""`ugv bench rejoin`: the closed loop started at rest off the drone (runtime/bench/rejoin.py)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from runtime.bench.rejoin import DEPLOY, JOIN_M, STARTS, compare, rejoin_figures, started_at
from runtime.cli import main
from runtime.scenario.model import load_scenario


def test_a_start_is_placed_in_the_tracks_own_frame() -> None:
    base = load_scenario(DEPLOY / "scenarios" / "paper.toml")
    track = base.track.model_copy(
        update={"heading_deg": 90.0, "start": base.track.start.model_copy(update={"x": 1.0, "y": 2.0})}
    )
    sc = started_at(base.model_copy(update={"track": track}), "ahead_across")  # 8 along, -4 left, +90 deg
    along, left, rel = STARTS["ahead_across"]
    start = sc.vehicle.start
    # Along the track's heading (+y here) and to its left (-x): (1 - left, 2 + along).
    assert (start.x, start.y) == pytest.approx((1.0 - left, 2.0 + along))
    assert start.heading_deg == pytest.approx(90.0 + rel)
    assert sc.track == track and sc.lidar == base.lidar  # nothing else moves


def test_a_start_is_placed_along_the_drones_first_direction_of_motion() -> None:
    """`track.heading_deg` is the first direction of a straight or an arc only: a waypoint track
    leaves along its first leg (a figure eight at 45 deg, a recorded track wherever it flew). The
    starts were placed by heading_deg: "ahead" of a drone setting off north was 6 m east of it."""
    base = load_scenario(DEPLOY / "scenarios" / "paper.toml")
    track = base.track.model_copy(
        update={
            "kind": "waypoints",
            "points": [(0.0, 0.0), (0.0, 10.0), (10.0, 10.0)],  # north first, then east
            "heading_deg": 0.0,
            "start": base.track.start.model_copy(update={"x": 1.0, "y": 2.0}),
        }
    )
    sc = started_at(base.model_copy(update={"track": track}), "ahead")  # 6 m along, facing along
    start = sc.vehicle.start
    assert (start.x, start.y) == pytest.approx((1.0, 8.0))
    assert start.heading_deg == pytest.approx(90.0)


def test_a_run_with_no_tick_to_judge_is_a_clear_error() -> None:
    """No tick from `from_s` on (a run shorter than the hover): "never left" reported a join at
    `from_s`, then numpy's reduction failed on the empty window."""
    t = np.arange(0.0, 10.0, 1.0)
    with pytest.raises(ValueError, match=r"no tick from 20 s on \(the run spans 0-9 s\)"):
        rejoin_figures(t, np.full(t.shape, 0.1), 20.0)


def test_the_join_is_when_the_error_stays_below_the_bound() -> None:
    t = np.arange(0.0, 10.0, 1.0)
    e = np.array([3.0, 2.0, 0.4, 0.6, 0.3, 0.2, 0.2, 0.1, 0.1, 0.1])
    assert rejoin_figures(t, e, 0.0) == {"join_s": 4.0, "max_error_m": 3.0}  # back at 4 s for good
    assert rejoin_figures(t, e, 5.0)["join_s"] == 5.0  # never off from 5 s on
    e[-1] = JOIN_M
    assert rejoin_figures(t, e, 0.0)["join_s"] is None  # off at the end: never came back
    e[-1], e[6] = 0.1, math.nan
    assert rejoin_figures(t, e, 0.0)["join_s"] == 7.0  # a NaN error is not a join


def test_both_laws_come_back_to_a_drone_behind_them(tmp_path) -> None:
    """Facing away from the drone, 6 m to its side: Pure Pursuit drove straight on before the
    goal-behind rule (64 m off after 36 s)."""
    r = compare([1], starts=["beside_facing_away"])
    for pipe in ("mpc", "pp"):
        f = r["starts"]["beside_facing_away"][pipe]
        assert f["joined"] == 1 and f["join_s_max"] < 16.0, f
        assert f["max_error_m"] < 10.0, f


def test_the_command_prints_and_writes_the_figures(tmp_path, capsys) -> None:
    out = tmp_path / "rejoin.json"
    args = ["bench", "rejoin", "--seeds", "1", "--starts", "beside", "--pipelines", "pp", "--json", str(out)]
    assert main(args) == 0
    assert "beside" in capsys.readouterr().out
    r = json.loads(out.read_text())
    assert r["seeds"] == [1] and set(r["starts"]) == {"beside"}
    f = r["starts"]["beside"]["pp"]
    assert f["joined"] == 1 and 2.0 < f["join_s_mean"] < 20.0 and len(f["runs"]) == 1


def test_the_mpc_turns_round_towards_the_path_it_faces_away_from() -> None:
    """near_oblique (3 m ahead of the drone, 3 m to its left, facing back across its path), tuning
    seed 1002: turning round the smaller angle, away from the path, the MPC joined after 12.25 s;
    turning round whichever way is estimated to join sooner (`controller.mpc.turn_round`, session
    21): 9.45 s. (The case first chosen, ahead_facing_back seed 1001, 14.4 -> 10.4 s, no longer
    decides: since the cascade ramps at the vehicle's 1 m/s^2, session 21, both ways join at 13.1 s.)"""
    new = compare([1002], starts=["near_oblique"], pipelines=["mpc"])["starts"]["near_oblique"]["mpc"]
    assert new["joined"] == 1 and new["join_s_max"] < 10.5, new
    old = compare(
        [1002],
        starts=["near_oblique"],
        pipelines=["mpc"],
        tracker_overrides={"controller.mpc.turn_round": False},
    )["starts"]["near_oblique"]["mpc"]
    assert old["join_s_max"] > 11.5, old  # the case is one the choice decides
