"""`ugv bench rejoin`: the closed loop started away from the drone, as after a loss long enough
for the vehicle to stop while the drone flew on.

The paper's runs start with the vehicle under the hovering drone; a vehicle that lost its target
(a long dropout, a stale clock, an operator's stop) finds it again metres off, beside or behind,
perhaps facing away. Each start here puts the vehicle at rest at an offset from the drone's start
in the track's own frame (along its first heading, to its left) with a heading relative to it,
and runs the lockstep loop of each pipeline on the scenario: how long until the error stays
below JOIN_M, and how far off the vehicle gets meanwhile. Session 18 found Pure Pursuit driving
straight on, 64 m off in 36 s, from a target behind it (docs/control.md "Pure Pursuit").
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from runtime.bench.tracking import run_pipeline
from runtime.scenario.model import Scenario, load_scenario
from runtime.scenario.tracks import build_track
from runtime.tracker_config import load_tracker

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"

# Rejoined: the error stays below this from then on (the paper's largest tracking error is 0.346 m).
JOIN_M = 0.5

# name: (along, left, heading) of the vehicle's start relative to the drone's start: metres along
# the track's first heading and to its left, degrees from that heading.
STARTS: dict[str, tuple[float, float, float]] = {
    "beside": (0.0, -5.0, 0.0),
    "beside_facing_away": (0.0, -6.0, -90.0),
    "beside_facing_back": (0.0, -5.0, 180.0),
    "left_facing_away": (0.0, 5.0, 90.0),
    "behind_facing_away": (-5.0, 0.0, 180.0),
    "ahead": (6.0, 0.0, 0.0),
    "ahead_facing_back": (8.0, 4.0, 180.0),
    "ahead_across": (8.0, -4.0, 90.0),
    "far_ahead": (10.0, 3.0, 0.0),
    "near_oblique": (3.0, 3.0, -135.0),
}


def started_at(scenario: Scenario, name: str) -> Scenario:
    """The scenario with the vehicle at rest at start `name` (STARTS), placed in the frame of the
    drone's nominal track as it sets off: its start and its first direction of motion. That is
    `track.heading_deg` only for a shape that leaves along +x in its own frame; a waypoint
    track's first leg, a figure eight (45 deg), a sine (its slope) or a recorded track
    (heading_deg rotates the recording) leave elsewhere."""
    along, left, rel_deg = STARTS[name]
    nominal = build_track(scenario)
    x0, y0 = (float(v) for v in nominal.position(0.0))
    h = float(nominal.heading(0.0))  # the first moving sample's while the drone hovers
    x = x0 + along * math.cos(h) - left * math.sin(h)
    y = y0 + along * math.sin(h) + left * math.cos(h)
    start = scenario.vehicle.start.model_copy(
        update={"x": x, "y": y, "heading_deg": math.degrees(h) + rel_deg}
    )
    return scenario.model_copy(update={"vehicle": scenario.vehicle.model_copy(update={"start": start})})


def rejoin_figures(t: np.ndarray, error: np.ndarray, from_s: float) -> dict[str, Any]:
    """From `from_s` on: the time from which the error stays below JOIN_M (`from_s` if it never
    left; None if it is not below at the run's end), and the largest error."""
    keep = t >= from_s
    if not keep.any():
        # Nothing to judge: "never left" would report a join the run never showed.
        span = f"{t[0]:g}-{t[-1]:g} s" if t.size else "no ticks"
        raise ValueError(f"no tick from {from_s:g} s on (the run spans {span}): nothing to judge a rejoin on")
    t, e = t[keep], error[keep]
    off = np.nonzero(~(e < JOIN_M))[0]  # NaN counts as off
    if off.size == 0:
        join_s: float | None = from_s
    elif off[-1] == e.size - 1:
        join_s = None
    else:
        join_s = float(t[off[-1] + 1])
    return {"join_s": join_s, "max_error_m": float(np.nanmax(e))}


def compare(
    seeds: Sequence[int],
    *,
    starts: Sequence[str] = tuple(STARTS),
    pipelines: Sequence[str] = ("mpc", "pp"),
    scenario_path: Path = DEPLOY / "scenarios" / "paper.toml",
    tracker_path: Path = DEPLOY / "tracker.toml",
    tracker_overrides: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """`tracker_overrides`: dotted keys set in the tracker file before validation (`load_tracker`)."""
    scenario = load_scenario(scenario_path)
    tracker = load_tracker(tracker_path, tracker_overrides)
    hover = scenario.track.hold_s  # the drone starts moving here: the clock of every figure
    out: dict[str, Any] = {"seeds": list(seeds), "join_m": JOIN_M, "from_s": hover, "starts": {}}
    for name in starts:
        sc = started_at(scenario, name)
        row: dict[str, Any] = {"pose": list(STARTS[name])}
        for pipe in pipelines:
            runs = [
                rejoin_figures(r.t, r.error, hover)
                for r in (run_pipeline(sc, tracker, s, pipe) for s in seeds)
            ]
            joins = [r["join_s"] for r in runs if r["join_s"] is not None]
            row[pipe] = {
                "joined": len(joins),
                "join_s_mean": float(np.mean(joins)) if joins else None,
                "join_s_max": float(np.max(joins)) if joins else None,
                "max_error_m": max(r["max_error_m"] for r in runs),
                "runs": runs,
            }
        out["starts"][name] = row
    return out
