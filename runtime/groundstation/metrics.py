"""The paper's error series from a recording (pure: records in, arrays and figures out).

Definitions (the same as `ugv demo`'s summary, so the two agree on one run):
- estimation error: |estimate - truth| at the estimate's stamp (truth interpolated, never
  extrapolated nor across an outage of more than 1.5 s: `MAX_TRUTH_GAP_S`), for estimates from
  `warmup_s` after the bench's epoch (or the first truth);
- prediction error: for each prediction, |predicted point - truth| at the point's time, at the
  last point of the horizon ("final") and over every point ("all");
- tracking error: the Euclidean distance from the UGV's pose to the drone's ground position
  (truth), and the lateral error: the drone's offset in the UGV's body y (the paper's Fig. 6(b)
  "error in Y");
- MPC solve time and QP status from control/command.
Times in the series are seconds from the epoch (the bench's t = 0; else the first truth).

Every record of those keys is validated as the bus validates it (runtime.messages.decode): one
that fails (a field missing, an empty prediction, another schema version) is skipped and counted
per key in `Series.invalid` (the summary's "invalid"), never a crash of the whole report; a
sample recorded twice (the same key, stamp and seq) is counted once and the repeat in
`Series.duplicates` (the summary's "duplicates").
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from runtime.groundstation.mcapfile import Record
from runtime.groundstation.state import covered_truth
from runtime.messages import (
    ControlCommand,
    PayloadRejected,
    SimEpoch,
    TargetEstimate,
    TargetPrediction,
    TargetTruth,
    VehiclePose,
    decode,
)

__all__ = ["Series", "error_series", "summarize", "to_series"]

WARMUP_S = 2.0  # as runtime.demo.summarize: the estimator's first frames are not the figure
# The keys the series are made of (diagnostics, liveliness and the rest are counted only).
_READ = frozenset(
    {"sim/epoch", "target/truth", "target/estimate", "vehicle/pose", "target/prediction", "control/command"}
)


@dataclass
class Series:
    """The recording's contract keys as arrays, one vehicle."""

    vehicle: str
    epoch: float | None = None
    truth: np.ndarray = field(default_factory=lambda: np.empty((0, 3)))  # stamp, x, y
    estimates: np.ndarray = field(default_factory=lambda: np.empty((0, 3)))
    poses: np.ndarray = field(default_factory=lambda: np.empty((0, 4)))  # stamp, x, y, heading
    predictions: list[tuple[float, np.ndarray, np.ndarray]] = field(default_factory=list)  # stamp, t, xy
    commands: list[dict[str, Any]] = field(default_factory=list)
    counts: dict[str, int] = field(default_factory=dict)  # records per short key
    invalid: dict[str, int] = field(default_factory=dict)  # of those, refused by the bus's validation
    duplicates: dict[str, int] = field(default_factory=dict)  # of those, a (stamp, seq) again: skipped


def to_series(records: Iterable[Record], vehicle: str | None = None) -> Series:
    """Collect one vehicle's keys (the first vehicle seen when `vehicle` is None)."""
    rows: dict[str, list] = {"truth": [], "est": [], "pose": []}
    s: Series | None = None
    counts: Counter[str] = Counter()
    invalid: Counter[str] = Counter()
    duplicates: Counter[str] = Counter()
    seen: set[tuple[str, float, int]] = set()
    for r in records:
        parts = r.key.split("/")
        if len(parts) < 3 or parts[0] != "ugv":
            continue
        if vehicle is None:
            vehicle = parts[1]
        if parts[1] != vehicle:
            continue
        if s is None:
            s = Series(vehicle)
        short = r.short
        counts[short] += 1
        if short not in _READ:
            continue
        try:
            msg = decode(short, r.data)
        except PayloadRejected:
            invalid[short] += 1
            continue
        # The same sample twice (a recorder fed by two routes, a merged file): the bus's stamp
        # guard refuses it as a duplicate; counted twice it weighed 50 frames double in a mean.
        if (short, msg.stamp, msg.seq) in seen:
            duplicates[short] += 1
            continue
        seen.add((short, msg.stamp, msg.seq))
        if isinstance(msg, SimEpoch):
            if s.epoch is None:
                s.epoch = msg.epoch
        elif isinstance(msg, TargetTruth):
            rows["truth"].append((msg.stamp, msg.x, msg.y))
        elif isinstance(msg, TargetEstimate):
            rows["est"].append((msg.stamp, msg.x, msg.y))
        elif isinstance(msg, VehiclePose):
            rows["pose"].append((msg.stamp, msg.x, msg.y, msg.heading))
        elif isinstance(msg, TargetPrediction):  # decode refuses an empty one or unequal lengths
            s.predictions.append((msg.stamp, np.asarray(msg.t), np.column_stack([msg.x, msg.y])))
        elif isinstance(msg, ControlCommand):
            s.commands.append(msg.model_dump())
    if s is None:
        return Series(vehicle or "")
    s.truth = np.asarray(sorted(rows["truth"]), dtype=float).reshape(-1, 3)
    s.estimates = np.asarray(rows["est"], dtype=float).reshape(-1, 3)
    s.poses = np.asarray(rows["pose"], dtype=float).reshape(-1, 4)
    s.counts = dict(counts)
    s.invalid = dict(invalid)
    s.duplicates = dict(duplicates)
    if s.epoch is None and s.truth.size:
        s.epoch = float(s.truth[0, 0])
    return s


def _truth_at(s: Series, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(covered mask, truth xy at t): interpolation inside the truth's span, not across an outage
    (runtime.groundstation.state.covered_truth)."""
    return covered_truth(t, s.truth[:, 0], s.truth[:, 1:3])


def error_series(s: Series, warmup_s: float = WARMUP_S) -> dict[str, np.ndarray]:
    """Time (s from epoch) and error arrays: estimation, prediction (final point), tracking."""
    epoch = s.epoch or 0.0
    out: dict[str, np.ndarray] = {}
    if s.estimates.size and s.truth.size:
        t = s.estimates[:, 0]
        inside, g = _truth_at(s, t)
        keep = inside & (t >= epoch + warmup_s)
        out["estimation_t"] = t[keep] - epoch
        out["estimation"] = np.hypot(*(s.estimates[keep, 1:] - g[keep]).T)
    if s.predictions and s.truth.size:
        tf, ef, ea = [], [], []
        for stamp, t, xy in s.predictions:
            if stamp < epoch + warmup_s:
                continue
            inside, g = _truth_at(s, t)
            if not inside.any():
                continue
            e = np.hypot(*(xy[inside] - g[inside]).T)
            ea.append(float(e.mean()))
            if inside[-1]:  # the horizon's last point is covered by the truth
                tf.append(stamp - epoch)
                ef.append(float(e[-1]))
        out["prediction_t"], out["prediction"] = np.asarray(tf), np.asarray(ef)
        out["prediction_all"] = np.asarray(ea)
    if s.poses.size and s.truth.size:
        t = s.poses[:, 0]
        inside, g = _truth_at(s, t)
        keep = inside & (t >= epoch + warmup_s)
        d = g[keep] - s.poses[keep, 1:3]
        h = s.poses[keep, 3]
        out["tracking_t"] = t[keep] - epoch
        out["tracking"] = np.hypot(d[:, 0], d[:, 1])
        out["tracking_lateral"] = -np.sin(h) * d[:, 0] + np.cos(h) * d[:, 1]
    return out


def _stats(e: np.ndarray) -> dict[str, float | int]:
    if e.size == 0:
        return {"n": 0}
    return {
        "n": int(e.size),
        "mean": float(e.mean()),
        "rmse": float(np.sqrt(np.mean(e**2))),
        "max": float(np.abs(e).max()),
    }


def by_stage(e: dict[str, np.ndarray], stage_of: Callable[[float], str]) -> dict[str, dict[str, Any]]:
    """The error figures split by the scenario's stage of each time (the paper's table columns)."""
    out: dict[str, dict[str, Any]] = {}
    for name, label in (
        ("estimation", "estimation_m"), ("prediction", "prediction_final_m"), ("tracking", "tracking_m"),
        ("tracking_lateral", "tracking_lateral_m"),
    ):  # fmt: skip
        t = e.get(f"{name.split('_')[0]}_t")
        if t is None or name not in e:
            continue
        kinds = np.array([stage_of(float(x)) for x in t])
        for kind in dict.fromkeys(kinds):
            out.setdefault(str(kind), {})[label] = _stats(e[name][kinds == kind])
    return out


def summarize(
    s: Series, warmup_s: float = WARMUP_S, stage_of: Callable[[float], str] | None = None
) -> dict[str, Any]:
    """The summary table's figures (m; ms for solve times). `stage_of(t)` (t from the epoch, e.g.
    `Scenario.stage_kind`) adds the figures per stage ("disturbed", "smooth")."""
    e = error_series(s, warmup_s)
    out: dict[str, Any] = {
        "vehicle": s.vehicle,
        "counts": s.counts,
        "invalid": s.invalid,
        "duplicates": s.duplicates,
    }
    out["estimation_m"] = _stats(e.get("estimation", np.empty(0)))
    out["prediction_final_m"] = _stats(e.get("prediction", np.empty(0)))
    out["prediction_all_m"] = _stats(e.get("prediction_all", np.empty(0)))
    out["tracking_m"] = _stats(e.get("tracking", np.empty(0)))
    out["tracking_lateral_m"] = _stats(e.get("tracking_lateral", np.empty(0)))
    if s.predictions:
        out["prediction_horizon_s"] = float(s.predictions[-1][1][-1] - s.predictions[-1][0])
    solve = np.array([c["solve_ms"] for c in s.commands if c.get("qp_status") not in ("stale", "none")])
    out["solve_ms"] = {}
    if solve.size:
        p50, p99 = np.percentile(solve, [50, 99])
        out["solve_ms"] = {"p50": float(p50), "p99": float(p99), "max": float(solve.max())}
    out["qp_status"] = dict(Counter(c.get("qp_status", "?") for c in s.commands))
    if stage_of is not None:
        out["stages"] = by_stage(e, stage_of)
    return out
