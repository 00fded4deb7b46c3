"""Where a detection's milliseconds go: per-stage figures from the nodes' spans (pure, no I/O).

Inputs are the decoded documents of one recording: perception/detection (its `sent` is the bridge's
publication time), diag/tracker/span, diag/controller/span and diag/can_driver/tx (runtime/nodes/
spans.py). Every node stamps wall time on the same clock, so a hop is the receiver's `t_in` minus
the sender's time after its put. For each detection, the stages of the *first* CAN command frame
computed from it (issue 5's "pipeline") are:

    hop_bridge_tracker   bridge publication -> tracker callback (zenoh via the router, decode, checks)
    tracker_estimator    the estimator's step
    tracker_predictor    the predictor (ATP), plus the estimate/prediction payloads and the put
    hop_tracker_ctl      prediction put -> controller callback
    wait                 prediction arrival -> control tick start; its deliberate part (until the
                         tick was due: the command's wait_ms) is not in "pipeline", the rest is
    controller           the tick: watchdog checks, the MPC step, the command payload, the put
    hop_ctl_can          command put -> CAN driver callback
    can_send             encode, counter and checksum, bus write
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

STAGES = (
    "hop_bridge_tracker",
    "tracker_estimator",
    "tracker_predictor",
    "hop_tracker_ctl",
    "wait",
    "controller",
    "hop_ctl_can",
    "can_send",
)

# The nodes that can rehearse (runtime/nodes/rehearsal.py), in pipeline order: their spans carry
# `rehearsed_ms_ago`.
REHEARSING = ("tracker", "controller", "can_driver")


def stats(values: Iterable[float]) -> dict[str, float]:
    a = np.asarray(list(values), dtype=float)
    if a.size == 0:
        return {"p50": float("nan"), "p99": float("nan"), "max": float("nan"), "n": 0}
    return {
        "p50": float(np.percentile(a, 50)),
        "p99": float(np.percentile(a, 99)),
        "max": float(a.max()),
        "n": int(a.size),
    }


def _by(docs: Iterable[Mapping[str, Any]], key: str) -> dict[Any, Mapping[str, Any]]:
    out: dict[Any, Mapping[str, Any]] = {}
    for d in docs:
        k = d.get(key)
        if k is not None and k not in out:  # the first one: a restarted node reuses numbers later
            out[k] = d
    return out


def stage_rows(
    detections: Iterable[Mapping[str, Any]],
    tracker: Iterable[Mapping[str, Any]],
    controller: Iterable[Mapping[str, Any]],
    can_tx: Iterable[Mapping[str, Any]],
) -> list[dict[str, float]]:
    """One row of stage times (ms) per detection whose first command frame has every span."""
    sent = {d["seq"]: d["sent"] for d in detections if d.get("sent") is not None}
    trk = _by(tracker, "detection_seq")
    ctl = _by(controller, "seq")
    rows: list[dict[str, float]] = []
    seen: set[int] = set()
    for tx in can_tx:
        dseq = tx.get("detection_seq")
        if dseq is None or dseq in seen or dseq not in sent:
            continue
        seen.add(dseq)
        t, c = trk.get(dseq), ctl.get(tx.get("command_seq"))
        if t is None or c is None or "t_in" not in tx:
            continue
        t_pred_out = t["t_in"] + (t["step_ms"] + t["put_prediction_ms"]) / 1e3
        t_cmd_out = c["t_in"] + (c["step_ms"] + c["put_ms"]) / 1e3
        row = {
            "hop_bridge_tracker": (t["t_in"] - sent[dseq]) * 1e3,
            "tracker_estimator": t.get("estimator_ms", 0.0),
            "tracker_predictor": t["step_ms"] + t["put_prediction_ms"] - t.get("estimator_ms", 0.0),
            "hop_tracker_ctl": (c["arrival"] - t_pred_out) * 1e3,
            "wait": (c["t_in"] - c["arrival"]) * 1e3,
            "controller": c["step_ms"] + c["put_ms"],
            "hop_ctl_can": (tx["t_in"] - t_cmd_out) * 1e3,
            "can_send": tx["send_ms"],
        }
        row["pipeline"] = (tx["t_send"] - sent[dseq]) * 1e3 - (tx.get("wait_ms") or 0.0)
        # How long before each node's real input its rehearsal ended (runtime/nodes/rehearsal.py).
        for node, doc in zip(REHEARSING, (t, c, tx), strict=True):
            ago = doc.get("rehearsed_ms_ago")
            if ago is not None:
                row[f"rehearsed_{node}"] = float(ago)
        rows.append(row)
    return rows


# A rehearsal that ended longer ago than this before the real input was not this frame's: it ran
# after the previous frame's input (its cue came late) or was skipped.
REHEARSAL_AHEAD_MS = 10.0


def rehearsal_report(rows: list[dict[str, float]]) -> dict[str, dict[str, float]]:
    """Per rehearsing node, over the pipeline's rows: the share of real steps its rehearsal ran
    ahead of (ended within REHEARSAL_AHEAD_MS before the input came), and how long before."""
    out: dict[str, dict[str, float]] = {}
    for node in REHEARSING:
        ago = np.array([r[f"rehearsed_{node}"] for r in rows if f"rehearsed_{node}" in r], dtype=float)
        if ago.size == 0:
            continue
        ahead = ago[(ago >= 0.0) & (ago <= REHEARSAL_AHEAD_MS)]
        out[node] = {
            "ahead_share": float(ahead.size / ago.size),
            "gap_p50_ms": float(np.median(ahead)) if ahead.size else float("nan"),
            "n": int(ago.size),
        }
    return out


def stage_table(rows: list[dict[str, float]]) -> dict[str, dict[str, float | None]]:
    """p50 / p99 / max of every stage, and each stage's share of the median pipeline: None for
    `wait`, whose deliberate part the pipeline leaves out (no share: null in JSON, where NaN made
    every demo's summary.json invalid JSON); NaN when there is no pipeline to share."""
    out: dict[str, dict[str, float | None]] = {}
    total = float(np.median([r["pipeline"] for r in rows])) if rows else float("nan")
    for name in (*STAGES, "pipeline"):
        s = stats(r[name] for r in rows)
        share = None if name == "wait" else s["p50"] / total if total > 0 else float("nan")
        out[name] = {**s, "share_of_p50": share}
    return out


def tick_report(controller: Iterable[Mapping[str, Any]]) -> dict[str, Any]:
    """The control ticks: rate, intervals (the MPC assumes its dt) and why each tick happened."""
    docs = list(controller)
    t = np.array([d["t_in"] for d in docs], dtype=float)
    reasons: dict[str, int] = {}
    for d in docs:
        reasons[str(d.get("reason", "?"))] = reasons.get(str(d.get("reason", "?")), 0) + 1
    if t.size < 2:
        return {"rate_hz": float("nan"), "interval_ms": stats([]), "reasons": reasons}
    dt = np.diff(t) * 1e3
    return {
        "rate_hz": float((t.size - 1) / (t[-1] - t[0])),
        "interval_ms": {**stats(dt), "p1": float(np.percentile(dt, 1)), "mean": float(dt.mean())},
        "reasons": reasons,
    }
