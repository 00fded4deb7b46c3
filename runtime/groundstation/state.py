"""The monitor's core: bus samples and liveliness events in, a snapshot (plain dict) out.

Pure: every method takes the time explicitly, nothing here touches zenoh or the terminal
(runtime.groundstation.monitor is the adapter). One `GroundState` watches one vehicle or, with
vehicle "*", every vehicle it hears of.

The snapshot's top-level keys `nodes` and `keys` are a contract (`ugv monitor --once --json`):

    {"nodes": {"<node>": {"alive": true, "vehicle": "ugv1", "since_s": 3.1, "changes": 1,
                          "dropped": {...}}, ...},
     "keys": {"ugv/<id>/<key>": {"rate_hz": 10.0, "expected_hz": 10.0, "rate_ok": true,
                                 "count": 52, "age_s": 0.04, "invalid": 0}, ...},
     "vehicles": {"<id>": {"target": ..., "ugv": ..., "errors": ..., "control": ...,
                           "can": ..., "mavlink": ..., "perception": ...}}, ...}

While nodes of several vehicles are known, the node names are `<id>/<node>` (their nodes share
names); with one vehicle in view they are the plain node names.
"""

from __future__ import annotations

import json
import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from runtime.groundstation.rates import RateMeter, within
from runtime.messages import (
    AUX_KEYS,
    KEYS,
    ControlCommand,
    PayloadRejected,
    StampGuard,
    TargetEstimate,
    TargetPrediction,
    TargetTruth,
    VehiclePose,
    decode,
)

__all__ = ["MAX_TRUTH_GAP_S", "GroundState", "covered_truth", "lateral_error", "truth_at"]

TRUTH_HISTORY_S = 10.0  # how much truth is kept to interpolate estimates and poses against
# How far ahead of the ground station's clock a stamp may be: the ground station is another
# machine, its clock may be off the vehicle's by seconds to minutes; a stamp beyond is nonsense
# (one truth stamped 9.9e9 s blanked the errors for good and stopped the truth's trimming).
MAX_CLOCK_OFFSET_S = 300.0


# Truth samples farther apart than this are a truth outage, not a path to interpolate along (a
# drone circling through a 20 s silence of its telemetry made a perfect estimator's error 1.9 m).
# Above the example flight log's longest interval between positions (1.13 s; median 0.40 s).
MAX_TRUTH_GAP_S = 1.5


def covered_truth(t: np.ndarray, times: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(covered mask, truth xy at each t): interpolated between the two samples around t when they
    are at most MAX_TRUTH_GAP_S apart (or t is a sample's own stamp), never extrapolated."""
    t = np.asarray(t, dtype=float)
    if times.size < 2:
        return np.zeros(t.shape, bool), np.zeros((*t.shape, 2))
    hi = np.clip(np.searchsorted(times, t), 1, times.size - 1)
    gap = times[hi] - times[hi - 1]
    exact = (times[hi] == t) | (times[hi - 1] == t)
    covered = (t >= times[0]) & (t <= times[-1]) & ((gap <= MAX_TRUTH_GAP_S) | exact)
    g = np.stack([np.interp(t, times, xy[:, 0]), np.interp(t, times, xy[:, 1])], axis=-1)
    return covered, g


def truth_at(t: float, times: np.ndarray, xy: np.ndarray) -> np.ndarray | None:
    """The truth interpolated at t; None outside its span or inside an outage (`covered_truth`).

    Never extrapolated: the truth arrives on its own link and often a little after the estimate
    of the same instant, and at 1 m/s a 0.1 s extrapolation would be a 0.1 m error of its own.
    """
    covered, g = covered_truth(np.array(t), times, xy)
    return g if bool(covered) else None


def lateral_error(pose_xy: np.ndarray, heading: float, target_xy: np.ndarray) -> float:
    """The target's offset to the UGV's left (body y), m: the paper's Fig. 6(b) error in Y."""
    d = target_xy - pose_xy
    return float(-math.sin(heading) * d[0] + math.cos(heading) * d[1])


def _no_constant(name: str) -> float:
    """json's NaN, Infinity and -Infinity are not JSON: a document with one is invalid (kept, it
    made `ugv monitor --json` print them, which no JSON reader takes)."""
    raise ValueError(f"{name} is not JSON")


def _is_count(v: object) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= 0


def _drops_ok(doc: dict[str, Any]) -> bool:
    """A drops document as runtime.bus.node's drop_report() makes it: {"dropped": {short: {reason:
    n}}, "delivered": {short: n}}. The snapshot sums its counts, so another shape (a node of
    another version, a bug) must be refused here, not crash every snapshot after it."""
    dropped, delivered = doc.get("dropped", {}), doc.get("delivered", {})
    return isinstance(dropped, dict) and all(map(_counts_ok, dropped.values())) and _counts_ok(delivered)


def _counts_ok(v: object) -> bool:
    """A dict of counts ({reason: n})."""
    return isinstance(v, dict) and all(map(_is_count, v.values()))


def _perception_stats_ok(doc: dict[str, Any]) -> bool:
    """diag/perception/stats as runtime.nodes.perception's stats_doc() makes it: {"frames": n,
    "outcomes": {reason: n}, "losses": n, "overruns": n, "unplaced": {reason: n}}. The view prints
    these as counts, so each must be one (more fields, of a newer node, are kept)."""
    return (
        all(_is_count(doc.get(k)) for k in ("frames", "losses", "overruns"))
        and _counts_ok(doc.get("outcomes"))
        and _counts_ok(doc.get("unplaced"))
    )


def _diag_ok(what: str, doc: dict[str, Any]) -> bool:
    """Whether a diagnostics document (what: "<node>/<what>") has the shape the snapshot and the
    view rely on. Only the documents they compute with or format are checked; the others (the CAN
    driver's and MAVLink bridge's stats) are shown key by key as they come."""
    if what.endswith("/drops"):
        return _drops_ok(doc)
    if what == "perception/stats":
        return _perception_stats_ok(doc)
    if what == "tracker/stats":  # runtime.nodes.tracker's TrackerCore.stats(): counts only
        # frame_rate_departures: a newer tracker's (session 24), shown when present
        return all(_is_count(doc.get(k)) for k in ("reanchored", "rejected", "withheld")) and (
            "frame_rate_departures" not in doc or _is_count(doc["frame_rate_departures"])
        )
    return True


@dataclass
class _Node:
    alive: bool
    since: float
    changes: int = 0


@dataclass
class _Vehicle:
    truth: deque[tuple[float, float, float]] = field(default_factory=deque)
    estimate: TargetEstimate | None = None
    prediction: TargetPrediction | None = None
    pose: VehiclePose | None = None
    command: ControlCommand | None = None
    estimates: deque[tuple[float, float, float]] = field(default_factory=deque)  # stamp, x, y
    poses: deque[tuple[float, float, float, float]] = field(default_factory=deque)  # stamp, x, y, heading
    diag: dict[str, dict[str, Any]] = field(default_factory=dict)  # "<node>/<what>" -> doc
    last_seen: float | None = None


class GroundState:
    """What the ground station knows of one vehicle (or all: `vehicle="*"`)."""

    def __init__(
        self,
        vehicle: str = "*",
        expected: dict[str, float] | None = None,
        *,
        window_s: float = 5.0,
        tolerance: float = 0.10,
    ) -> None:
        self.vehicle = vehicle
        self.expected = dict(expected or {})
        self.window_s = window_s
        self.tolerance = tolerance
        self._rates: dict[str, RateMeter] = {}
        self._invalid: dict[str, int] = {}
        # Per key, the bus's own ordering rules: a late or repeated sample is refused, counted in
        # `invalid` (a late truth appended to the history broke its interpolation)
        self._guards: dict[str, StampGuard] = {}
        self._nodes: dict[tuple[str, str], _Node] = {}
        self._vehicles: dict[str, _Vehicle] = {}
        self.ignored = 0  # samples outside ugv/<id>/... or of another vehicle
        self.errors = 0  # samples the adapter could not hand over (a bug: reported, not hidden)

    # -- input ---------------------------------------------------------------------------

    def _split(self, key: str) -> tuple[str, str] | None:
        parts = key.split("/")
        if len(parts) < 3 or parts[0] != "ugv" or (self.vehicle != "*" and parts[1] != self.vehicle):
            return None
        return parts[1], "/".join(parts[2:])

    def _veh(self, vid: str) -> _Vehicle:
        return self._vehicles.setdefault(vid, _Vehicle())

    def on_sample(self, key: str, data: bytes, t: float) -> None:
        """A sample of `key` that arrived at `t` (wall clock, s)."""
        split = self._split(key)
        if split is None:
            self.ignored += 1
            return
        vid, short = split
        veh = self._veh(vid)
        veh.last_seen = t
        # Rates count valid payloads only: an invalid one is a drop, counted in `invalid`.
        meter = self._rates.setdefault(key, RateMeter(self.window_s))
        if short.startswith("diag/"):
            try:
                doc = json.loads(data, parse_constant=_no_constant)
            except ValueError:
                doc = None
            what = short[len("diag/") :]
            if not isinstance(doc, dict) or not _diag_ok(what, doc):
                self._invalid[key] = self._invalid.get(key, 0) + 1
                return
            meter.add(t)
            veh.diag[what] = doc
            return
        if short not in KEYS and short not in AUX_KEYS:
            meter.add(t)
            return  # a key of a newer version of the table: rated, not interpreted
        try:
            msg = decode(short, data)
            guard = self._guards.get(key)
            if guard is None:
                guard = self._guards[key] = StampGuard(max_future_s=MAX_CLOCK_OFFSET_S, key=short)
            guard.check(msg.stamp, msg.seq, now=t)
        except PayloadRejected:
            self._invalid[key] = self._invalid.get(key, 0) + 1
            return
        meter.add(t)
        if isinstance(msg, TargetTruth):
            veh.truth.append((msg.stamp, msg.x, msg.y))
            while veh.truth and veh.truth[0][0] < msg.stamp - TRUTH_HISTORY_S:
                veh.truth.popleft()
        elif isinstance(msg, TargetEstimate):
            veh.estimate = msg
            veh.estimates.append((msg.stamp, msg.x, msg.y))
            while veh.estimates and veh.estimates[0][0] < msg.stamp - self.window_s:
                veh.estimates.popleft()
        elif isinstance(msg, TargetPrediction):
            veh.prediction = msg
        elif isinstance(msg, VehiclePose) and short == "vehicle/pose":
            veh.pose = msg
            veh.poses.append((msg.stamp, msg.x, msg.y, msg.heading))
            # Truth is stamped at its sample instant and arrives a radio link's delay later (up to
            # 2.2 s on the real flight log): keep the poses as long as the truth it meets.
            while veh.poses and veh.poses[0][0] < msg.stamp - TRUTH_HISTORY_S:
                veh.poses.popleft()
        elif isinstance(msg, ControlCommand):
            veh.command = msg

    def on_liveliness(self, key: str, alive: bool, t: float) -> None:
        """A token of ugv/<id>/health/<node> appeared (alive) or went (not alive)."""
        split = self._split(key)
        if split is None or not split[1].startswith("health/"):
            self.ignored += 1
            return
        vid, node = split[0], split[1][len("health/") :]
        self._veh(vid)
        cur = self._nodes.get((vid, node))
        if cur is None:
            self._nodes[(vid, node)] = _Node(alive, t)
        elif cur.alive != alive:
            cur.alive, cur.since, cur.changes = alive, t, cur.changes + 1

    # -- output --------------------------------------------------------------------------

    def _truth(self, veh: _Vehicle) -> tuple[np.ndarray, np.ndarray]:
        if not veh.truth:
            return np.empty(0), np.empty((0, 2))
        a = np.array(veh.truth)
        return a[:, 0], a[:, 1:]

    def _errors(self, veh: _Vehicle, now: float) -> dict[str, Any]:
        times, xy = self._truth(veh)
        out: dict[str, Any] = {"truth": bool(times.size)}
        # The estimates of the window that the truth covers: the newest one and their mean.
        errors = []
        for stamp, x, y in veh.estimates:
            g = truth_at(stamp, times, xy)
            if g is not None:
                errors.append(float(np.hypot(x - g[0], y - g[1])))
        if errors:
            out["estimation_m"] = errors[-1]
            out["estimation_mean_m"] = float(np.mean(errors))
        # The newest pose that the truth covers (poses come at 50 Hz, the truth at 10 Hz).
        for stamp, x, y, heading in reversed(veh.poses):
            g = truth_at(stamp, times, xy)
            if g is not None:
                p = np.array([x, y])
                # Euclidean: the UGV to the drone's ground position; lateral: the drone's offset in
                # the UGV's body y (the paper's Fig. 6(b) "error in Y").
                out["tracking_m"] = float(np.hypot(*(g - p)))
                out["tracking_lateral_m"] = lateral_error(p, heading, g)
                break
        return out

    def _vehicle_doc(self, vid: str, veh: _Vehicle, now: float) -> dict[str, Any]:
        doc: dict[str, Any] = {"last_seen_s": None if veh.last_seen is None else now - veh.last_seen}
        if (e := veh.estimate) is not None:
            doc["estimate"] = {
                "stamp": e.stamp, "x": e.x, "y": e.y, "vx": e.vx, "vy": e.vy, "status": e.status,
            }  # fmt: skip
        if (p := veh.prediction) is not None:
            doc["prediction"] = {
                "stamp": p.stamp, "method": p.method, "points": len(p.t), "horizon_s": p.t[-1] - p.stamp,
                "end": [p.x[-1], p.y[-1]], "j_score": p.j_score, "weights": p.weights,
            }  # fmt: skip
        if (q := veh.pose) is not None:
            doc["pose"] = {"stamp": q.stamp, "x": q.x, "y": q.y, "heading": q.heading, "speed": q.speed}
        if (c := veh.command) is not None:
            doc["command"] = {
                "stamp": c.stamp, "speed": c.speed, "steer": c.steer, "mode": c.mode,
                "qp_status": c.qp_status, "solve_ms": c.solve_ms,
            }  # fmt: skip
        doc["errors"] = self._errors(veh, now)
        doc["can"] = veh.diag.get("can_driver/stats", {})
        doc["mavlink"] = veh.diag.get("mavlink/stats", {})
        doc["perception"] = veh.diag.get("perception/stats", {})
        doc["tracker"] = veh.diag.get("tracker/stats", {})
        return doc

    def snapshot(self, now: float) -> dict[str, Any]:
        # Node names alone while one vehicle is in view (the common case, and the contract's
        # "<node>"); `<id>/<node>` once several are, since their nodes share names.
        fleet = len({vid for vid, _ in self._nodes}) > 1
        nodes: dict[str, Any] = {}
        for (vid, name), n in sorted(self._nodes.items()):
            report = self._vehicles.get(vid, _Vehicle()).diag.get(f"{name}/drops", {})
            nodes[f"{vid}/{name}" if fleet else name] = {
                "alive": n.alive,
                "vehicle": vid,
                "since_s": now - n.since,
                "changes": n.changes,
                "dropped": report.get("dropped", {}),
                "dropped_total": sum(sum(r.values()) for r in report.get("dropped", {}).values()),
            }
        keys: dict[str, Any] = {}
        names = set(self._rates)
        for vid in self._vehicles:  # every contract key of a vehicle we know of, seen or not
            names |= {f"ugv/{vid}/{short}" for short in KEYS}
        for key in sorted(names):
            short = key.split("/", 2)[2]
            meter = self._rates.get(key)
            rate = meter.rate(now) if meter is not None else 0.0
            expected = self.expected.get(short)
            entry: dict[str, Any] = {
                "rate_hz": rate,
                "expected_hz": expected,
                "count": meter.count if meter is not None else 0,
                "age_s": meter.age(now) if meter is not None else None,
                "invalid": self._invalid.get(key, 0),
            }
            if expected is not None:
                entry["rate_ok"] = within(rate, expected, self.tolerance)
            keys[key] = entry
        vehicles = {vid: self._vehicle_doc(vid, v, now) for vid, v in sorted(self._vehicles.items())}
        return {
            "time": now,
            "vehicle": self.vehicle,
            "window_s": self.window_s,
            "tolerance": self.tolerance,
            "errors": self.errors,
            "nodes": nodes,
            "keys": keys,
            "vehicles": vehicles,
        }
