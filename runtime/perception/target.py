"""Target selection: which candidate of a frame is the drone, gated against the tracker's prediction.

State is only what a gate needs (the last accepted position and the run of misses), so the core
stays pure and replayable. Policy (docs/perception.md, "Selection and loss"):
- with a prediction (the tracker's estimate carried to the frame and seen from the vehicle), the
  nearest candidate within the gate; the gate spans `gate_sigma` predicted std, at least `gate_m`,
  at most `max_gate_m`. A candidate outside it (clutter, the decoy) never captures the track;
  The prediction is used even after a loss: the tracker's covariance grows while it coasts;
- when that gate holds none, the nearest candidate within `gate_m` of the selector's own last
  take, until the target is lost (`followed`): the tracker's estimate can run off a target
  plainly in the cloud (it rejected a detection and coasted on);
- without one, the selector's own last position, the gate grown by the distance the target can
  fly since (MAX_SPEED_MPS), until the target is lost (`lost_after_frames` misses in a row);
- with neither: acquisition, the nearest target-like candidate within `acquire_range_m` of the
  sensor (the UGV starts under the drone and follows it, so the target is the one close by);
- after `reacquire_after_frames` misses in a row, whatever the gates say: the one target-like
  candidate within `reacquire_range_m` that moves like a drone (runtime/perception/reacquire.py);
  or, with `reacquire_cue = "truth"` and the drone's own position fresh, the candidate nearest
  that within `reacquire_cue_radius_m`, at any range (`cued`). From then on the selector's own
  gate follows it until the tracker's prediction has come to it (the tracker rejects the first
  detections far from where it coasted).
A frame without the target is a result with `position=None` and a reason; `lost` says when the
misses have lasted long enough to distrust any prediction.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from runtime.perception.detector import DetectorConfig
from runtime.perception.reacquire import TRACK_GAP_S, MotionReacquirer

REASONS = (
    "tracked",
    "followed",
    "acquired",
    "sole_object",
    "reacquired",
    "cued",
    "no_candidate",
    "gated_out",
    "not_acquired",
)
MAX_SPEED_MPS = 5.0  # the selector's own coasting gate: a small quadrotor's top ground speed


@dataclass(frozen=True)
class Prediction:
    """Where the tracker expects the target in this frame: Sigma_T position and its std."""

    position: np.ndarray  # (2,)
    std_m: float = 0.0


@dataclass(frozen=True)
class TargetResult:
    """The planar target of one frame (Sigma_T, the sensor's stamp), or an explicit miss."""

    stamp: float
    position: np.ndarray | None  # (2,) m in Sigma_T
    z: float | None  # m in Sigma_T (height of the cluster / object)
    reason: str  # one of REASONS
    lost: bool  # misses in a row >= lost_after_frames
    misses: int  # misses in a row, this frame included
    n_candidates: int
    gate_m: float | None  # the gate used (None: acquisition)

    @property
    def detected(self) -> bool:
        return self.position is not None


class TargetSelector:
    """One verb: `select(stamp, candidates, prediction)`; `reset()` forgets the track."""

    def __init__(self, cfg: DetectorConfig) -> None:
        self.cfg = cfg
        self._reacquirer = MotionReacquirer(
            cfg.reacquire_frames, cfg.reacquire_motion_m, MAX_SPEED_MPS, TRACK_GAP_S
        )
        self.reset()

    def reset(self) -> None:
        self._last: np.ndarray | None = None
        self._last_t = 0.0
        self.misses = 0
        # After a re-acquisition the selector follows the target by its own memory until the
        # tracker's prediction has come to it (_gate).
        self._own_track = False
        self._reacquirer.reset()

    @property
    def lost(self) -> bool:
        return self.misses >= self.cfg.lost_after_frames

    def _gate(self, stamp: float, prediction: Prediction | None) -> tuple[np.ndarray | None, float | None]:
        cfg = self.cfg
        own = None
        if self._last is not None and not self.lost:
            own = min(cfg.gate_m + MAX_SPEED_MPS * max(0.0, stamp - self._last_t), cfg.max_gate_m)
        if prediction is not None:
            # Even once lost: the tracker's covariance grows while it coasts, and so does the gate.
            gate = min(max(cfg.gate_m, cfg.gate_sigma * prediction.std_m), cfg.max_gate_m)
            centre = np.asarray(prediction.position, dtype=float)
            if self._own_track and own is not None and self._last is not None:
                if float(np.hypot(*(centre - self._last))) > max(gate, own):
                    # The tracker still coasts on the old track (it takes the re-acquired target
                    # only after a few detections, its chi-square gate's rejections): gated on
                    # that, the target was a miss again the next frame and taken once per wait.
                    return self._last, own
                self._own_track = False  # the tracker is on the target: its prediction gates again
            return centre, gate
        if own is not None:
            return self._last, own
        return None, None

    def select(
        self,
        stamp: float,
        centers: np.ndarray,
        prediction: Prediction | None = None,
        *,
        classified: bool = False,
        to_fixed: Callable[[np.ndarray], np.ndarray] | None = None,
        cue: np.ndarray | None = None,
    ) -> TargetResult:
        """centers: (C, 3) target-like candidates of the frame in Sigma_T.

        `to_fixed`: (C, 2) Sigma_T -> a frame fixed to the ground (Sigma_G, with the vehicle's
        pose), where a re-acquisition tells moving candidates from static ones (None: Sigma_T
        itself, right for a vehicle at rest).

        `cue`: (2,) the target's own position in that frame, fresh (the drone's telemetry; the
        caller checks its age), for `reacquire_cue = "truth"`: after the wait, the candidate
        nearest it within `reacquire_cue_radius_m` is taken (`cued`), hovering or not, and no
        other; the motion rule only without one. Why: the motion rule cannot tell a hovering
        drone from a static object, and while the drone hovers it takes a decoy flying by.

        `classified`: the candidates are an external detector's objects (already classified as
        the target, not clusters of a cloud). A sole one is then taken whatever the gate says:
        the gates only choose among several. Why: the bench's 30-minute soak showed the double
        gate lock out the real target. A coasting estimate gated the drone's detections out here,
        so the tracker saw only misses, could not re-initialise, and its stale estimate kept the
        gate on the wrong spot; once the drone was farther than `acquire_range_m` from the
        stopped vehicle nothing re-acquired it for tens of seconds. The tracker has its own
        chi-square gate and re-initialisation for a sole wrong object.
        """
        cfg = self.cfg
        centers = np.asarray(centers, dtype=float).reshape(-1, 3)
        centre, gate = self._gate(stamp, prediction)
        if classified and len(centers) == 1:
            self._last, self._last_t, self.misses = centers[0, :2].copy(), stamp, 0
            pos = centers[0, :2].copy()
            return TargetResult(stamp, pos, float(centers[0, 2]), "sole_object", False, 0, 1, gate)
        if centre is not None and gate is not None:
            d = np.hypot(*(centers[:, :2] - centre).T) if len(centers) else np.zeros(0)
            i = int(np.argmin(d)) if d.size else -1
            ok = i >= 0 and d[i] <= gate
            reason = "tracked" if ok else ("gated_out" if len(centers) else "no_candidate")
        else:
            d = np.hypot(centers[:, 0], centers[:, 1]) if len(centers) else np.zeros(0)
            i = int(np.argmin(d)) if d.size else -1
            ok = i >= 0 and d[i] <= cfg.acquire_range_m
            reason = "acquired" if ok else ("not_acquired" if len(centers) else "no_candidate")
        if ok:
            return self._take(stamp, centers, i, reason, gate)
        k = self._followed(centers, centre, gate)
        if k is not None:
            return self._take(stamp, centers, k, "followed", gate)
        self.misses += 1
        if self.lost:
            self._own_track = False  # its memory is too old to gate on: the prediction's turn
        if cfg.reacquire_after_frames > 0 and not classified:
            # Followed through the whole loss, so that the tracks are warm when the wait is over.
            near = np.nonzero(np.hypot(centers[:, 0], centers[:, 1]) <= cfg.reacquire_range_m)[0]
            xy = centers[near, :2]
            fixed = xy if to_fixed is None or not len(xy) else to_fixed(xy)
            k = self._reacquirer.observe(stamp, fixed)
            waited = self.misses > cfg.reacquire_after_frames
            if cfg.reacquire_cue == "truth" and cue is not None:
                # The target says where it is: the nearest candidate to that, or none (a mover
                # elsewhere is not it). Every candidate, not only those within reacquire_range_m:
                # that range keeps the motion rule off the far canopy's flickering fragments, the
                # cue's radius does it here (a drone hovering 20 m off was never taken).
                if waited and len(centers):
                    xy_all = centers[:, :2]
                    every = xy_all if to_fixed is None else to_fixed(xy_all)
                    dist = np.hypot(*(every - np.asarray(cue, dtype=float)).T)
                    c = int(np.argmin(dist))
                    if dist[c] <= cfg.reacquire_cue_radius_m:
                        return self._take(stamp, centers, c, "cued", gate)
            elif k is not None and waited:
                return self._take(stamp, centers, int(near[k]), "reacquired", gate)
        return TargetResult(stamp, None, None, reason, self.lost, self.misses, len(centers), gate)

    def _followed(self, centers: np.ndarray, centre: np.ndarray | None, gate: float | None) -> int | None:
        """The candidate to take when the prediction's gate held none: the nearest to the selector's
        own last take within `gate_m` (the gate while tracking, not grown), or None.

        Why: the tracker's estimate can run off a target that is plainly there (it rejected a
        detection, e.g. the first after a dropout, and coasted on). Gated on that estimate alone,
        the target was a miss frame after frame while the gate grew, until a decoy came inside it
        first (lockstep clouds with the dropout shift, seed 152: the drone seen 2-3 cm from its
        cluster, the prediction 0.54-0.86 m off it with a 0.5-0.74 m gate; the decoy 1.2 m off the
        drone was taken at the sixth frame and followed for good). Not grown with the prediction's
        std nor with the time since the take: grown, it took a decoy 1.1 m from a take 0.6 s old
        while the drone was hidden (seed 191, a gate of 1.33 m), and the tracker followed that."""
        if centre is None or gate is None or self._last is None or self.lost or not len(centers):
            return None
        d = np.hypot(*(centers[:, :2] - self._last).T)
        k = int(np.argmin(d))
        return k if d[k] <= self.cfg.gate_m else None

    def _take(
        self, stamp: float, centers: np.ndarray, i: int, reason: str, gate: float | None
    ) -> TargetResult:
        """Candidate i of a cloud's frame is the target: the selector's memory follows it."""
        self._last, self._last_t, self.misses = centers[i, :2].copy(), stamp, 0
        # A hit gated on the selector's own memory keeps following it; on the prediction, the
        # tracker is with it again (_gate cleared the flag).
        self._own_track = reason in ("reacquired", "cued") or (reason == "tracked" and self._own_track)
        self._reacquirer.reset()
        return TargetResult(
            stamp, centers[i, :2].copy(), float(centers[i, 2]), reason, False, 0, len(centers), gate
        )
