"""Re-acquisition after a long loss: the one target-like candidate that moves like a drone.

Why: from clouds, once the target has been lost long enough for the vehicle to stop and the drone
to fly on, nothing took it back until it came within `acquire_range_m` of the sensor: the gate
stays on the coasting estimate (at most `max_gate_m`), and a cloud's lone cluster is not taken
whatever the gates say (a detector's classified objects are: `sole_object`). Measured with the
clock-step phases on clouds (session 17): the drone ~9 m off after 9 s stopped, not re-acquired
within 15 s. What tells the drone from the static target-like things a cloud holds (a sign, a
lamp, a branch end) is that it moves: each candidate is followed from frame to frame in Sigma_G
(the vehicle's pose applied; at rest, as after a loss, Sigma_T is as good), and once exactly one
candidate within `reacquire_range_m` has been seen through `reacquire_frames` frames and gone
`reacquire_motion_m`, straight on, it is the target again (a static object's centroid stays, a
flickering fragment of a canopy's edge jumps about). Two moving candidates are ambiguous and
neither is taken. What it cannot tell: a hovering drone from a static object, so while the drone
hovers a decoy flying by (another drone, a bird) is the one mover and is taken; two small drones
cannot be told apart by a lidar alone (the drone's own position can: `reacquire_cue = "truth"`,
TargetSelector).
`reacquire_after_frames = 0` turns it off.

Pure: positions and stamps in, the index of the candidate to take (or None) out.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# A candidate's track continues to the nearest candidate of the next frame within this plus the
# distance the fastest drone flies in between; a near drone's centroid jitters by centimetres.
ASSOCIATE_M = 0.3
# A candidate's track ends when nothing continued it for this long: a few dropped frames at 10 Hz.
TRACK_GAP_S = 0.35
# Of the window's frames a track must have been seen in this share: the drone is seen in nearly
# every frame (its dropouts are bursts of a few), the fragments at a canopy's sparse edge flicker
# (in 50-90 % of frames on the paper scenario's trees, 30-38 m off).
MIN_FILL = 0.8
# Its net displacement over the window at least this share of the path it took: the drone flies
# on (0.7-0.9 over 10 s with its jitter and a hover), a flickering fragment's centroid jumps
# about (0.02-0.58).
MIN_STRAIGHTNESS = 0.6


@dataclass
class _Track:
    born: int  # the reacquirer's frame count at the first point
    frame: list[int] = field(default_factory=list)  # ... and at each point kept
    t: list[float] = field(default_factory=list)
    xy: list[np.ndarray] = field(default_factory=list)


class MotionReacquirer:
    """`observe(stamp, positions)` each frame of a loss; `reset()` once the target is back.

    A track moves like a drone when, over its last `frames` frames, it was seen in MIN_FILL of
    them, went at least `motion_m` from where it was, and straight on (MIN_STRAIGHTNESS)."""

    def __init__(self, frames: int, motion_m: float, max_speed_mps: float, max_gap_s: float) -> None:
        self.frames = frames
        self.motion_m = motion_m
        self.max_speed_mps = max_speed_mps
        self.max_gap_s = max_gap_s  # a track not continued for this long ends (dropped frames)
        self.reset()

    def reset(self) -> None:
        self._tracks: list[_Track] = []
        self._frame = 0

    def observe(self, stamp: float, positions: np.ndarray) -> int | None:
        """positions: (C, 2) the frame's target-like candidates in a frame fixed to the ground.
        The index of the one to take as the target, or None."""
        self._frame += 1
        positions = np.asarray(positions, dtype=float).reshape(-1, 2)
        # A track stamped after this frame is of a clock that stepped back: its times no longer
        # compare, so it ends (as the estimator starts anew on a frame older than its belief).
        live = [tr for tr in self._tracks if 0.0 <= stamp - tr.t[-1] <= self.max_gap_s]
        owner: list[_Track | None] = [None] * len(positions)
        # Greedy nearest pairs, each track and each candidate used once.
        pairs = sorted(
            (float(np.hypot(*(p - tr.xy[-1]))), ti, ci)
            for ti, tr in enumerate(live)
            for ci, p in enumerate(positions)
        )
        used: set[int] = set()
        for d, ti, ci in pairs:
            tr = live[ti]
            if ti in used or owner[ci] is not None:
                continue
            if d <= ASSOCIATE_M + self.max_speed_mps * (stamp - tr.t[-1]):
                owner[ci] = tr
                used.add(ti)
        # A track nothing continued in this frame lives on until TRACK_GAP_S: the drone's dropouts
        # are bursts of a few frames, which MIN_FILL allows for. Ended at its first miss, a drone
        # missed once in every five frames was never taken, and of two movers the one seen in a
        # frame where the other was missed was taken as "the one".
        tracks = list(live)
        for ci, p in enumerate(positions):
            tr = owner[ci]
            if tr is None:
                tr = owner[ci] = _Track(self._frame)
                tracks.append(tr)
            tr.frame.append(self._frame)
            tr.t.append(stamp)
            tr.xy.append(p.copy())
        for tr in tracks:  # the window: the points of the last `frames` frames
            k = next((i for i, f in enumerate(tr.frame) if f > self._frame - self.frames), len(tr.frame))
            del tr.frame[:k], tr.t[:k], tr.xy[:k]
        self._tracks = [tr for tr in tracks if tr.frame]
        # Ambiguous while any other live track moves too, seen in this frame or not.
        moving = [tr for tr in self._tracks if self._moving(tr)]
        if len(moving) != 1:
            return None
        return next((ci for ci, tr in enumerate(owner) if tr is moving[0]), None)

    def _moving(self, tr: _Track) -> bool:
        if self._frame - tr.born + 1 < self.frames:
            return False  # not followed through a whole window yet
        if len(tr.frame) < MIN_FILL * self.frames:
            return False
        xy = np.asarray(tr.xy)
        net = float(np.hypot(*(xy[-1] - xy[0])))
        path = float(np.sum(np.hypot(*np.diff(xy, axis=0).T)))
        return net >= self.motion_m and net >= MIN_STRAIGHTNESS * path
