"""The selector against a tracker's estimate that has run off a target plainly in the cloud.

Recorded in the lockstep loop on clouds with the dropout shift (`--inject dropout:0.15:0.5`, seed
152, frames 112-117, Sigma_T): the estimate coasted through a dropout and rejected the first
detection after it, so its prediction drifted 0.46 -> 0.80 m off the drone while the drone's
cluster stayed 1-3 cm from the truth; the decoy flew 1.2-1.3 m off the drone. Gated on the
prediction alone (0.5-0.66 m), the drone was a miss in frames 113-117, and at frame 118 the grown
gate took the decoy, which the tracker then followed for good (max error 14.8 m).
"""

from __future__ import annotations

import numpy as np

from runtime.perception.detector import DetectorConfig
from runtime.perception.target import Prediction, TargetSelector

# frame: stamp, the drone (its cluster at the truth), the tracker's prediction, its std
RECORDED = [
    (11.372, (-0.350, -0.032), (0.049, 0.191), 0.089),
    (11.492, (-0.408, -0.085), (0.070, 0.166), 0.105),
    (11.611, (-0.477, -0.145), (0.034, 0.127), 0.133),
    (11.727, (-0.557, -0.206), (0.022, 0.091), 0.163),
    (11.819, (-0.634, -0.257), (-0.011, 0.070), 0.194),
    (11.913, (-0.718, -0.313), (-0.003, 0.043), 0.219),
]
# The decoy taken at frame 118 at (-0.068, 0.664), going (-0.10, -0.044) m a frame (frames 118-122):
# carried back to frames 112-117.
DECOY_118 = np.array([-0.068, 0.664])
DECOY_STEP = np.array([-0.10, -0.044])


def frame_candidates(k: int, drone: tuple[float, float]) -> np.ndarray:
    decoy = DECOY_118 - (len(RECORDED) - k) * DECOY_STEP
    return np.array([[*drone, 2.2], [*decoy, 2.7]])


def test_a_target_in_the_cloud_is_followed_while_the_estimate_runs_off_it():
    """Fails on the old code: frames 113-117 were misses ("gated_out")."""
    sel = TargetSelector(DetectorConfig())
    for k, (stamp, drone, pred, std) in enumerate(RECORDED):
        r = sel.select(stamp, frame_candidates(k, drone), Prediction(np.array(pred), std))
        assert r.detected, (k, r.reason)
        assert np.hypot(*(r.position - drone)) < 0.01, (k, r.reason, r.position)
        assert r.reason == ("tracked" if k == 0 else "followed")


def test_the_selector_follows_no_decoy_while_the_drone_is_hidden():
    """The rule's radius is the prediction's: a decoy 0.9 m from the last take is not taken in a
    dropout, the prediction on the drone or run off it."""
    sel = TargetSelector(DetectorConfig())
    assert sel.select(0.0, np.array([[0.2, 0.1, 2.2]]), Prediction(np.array([0.2, 0.1]), 0.02)).detected
    decoy = np.array([[1.1, 0.1, 2.7]])
    for k, pred in enumerate([(0.2, 0.1), (-0.5, 0.1), (-0.8, 0.1)], start=1):
        r = sel.select(0.1 * k, decoy, Prediction(np.array(pred), 0.02))
        assert not r.detected and r.reason == "gated_out"


def test_the_selector_follows_only_what_it_took_recently():
    """Once lost (lost_after_frames misses), its memory is too old: the prediction's gate alone."""
    sel = TargetSelector(DetectorConfig(lost_after_frames=3))
    assert sel.select(0.0, np.array([[0.0, 0.0, 2.2]]), Prediction(np.array([0.0, 0.0]), 0.02)).detected
    for k in range(1, 4):
        assert not sel.select(0.1 * k, np.zeros((0, 3)), Prediction(np.array([0.0, 0.0]), 0.02)).detected
    assert sel.lost
    r = sel.select(0.4, np.array([[0.05, 0.0, 2.2]]), Prediction(np.array([1.0, 0.0]), 0.02))
    assert not r.detected and r.reason == "gated_out"


def test_the_selector_does_not_grow_its_memory_s_radius_with_the_prediction_s():
    """Recorded (seed 191, frame 144): the drone hidden, the last take 0.58 s old, the prediction
    0.58 m off it with a 1.33 m gate (std 0.44) and the decoy 1.1 m from the take, 1.6 m from the
    prediction. A radius grown like that gate took the decoy, and the tracker followed it."""
    sel = TargetSelector(DetectorConfig())
    assert sel.select(0.0, np.array([[0.0, 0.0, 2.2]]), Prediction(np.array([0.0, 0.0]), 0.02)).detected
    for k in range(1, 5):
        sel.select(0.116 * k, np.zeros((0, 3)), Prediction(np.array([-0.1 * k, 0.0]), 0.1 * k))
    r = sel.select(0.58, np.array([[1.1, 0.0, 2.7]]), Prediction(np.array([-0.5, 0.0]), 0.44))
    assert r.gate_m is not None and r.gate_m > 1.3
    assert not r.detected and r.reason == "gated_out"
