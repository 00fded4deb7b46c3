"""The IMM's compiled step (runtime.estimator.imm_kernel): loaded at construction, one signature
whatever the inputs' number types, the gate's tentative update kept apart, bad input as before.

Its results against the numpy code's are tests/test_fastcore_equality.py's (recorded, 1e-12).
"""

from __future__ import annotations

import numpy as np
import pytest

from runtime.estimator import imm_kernel as ker
from runtime.estimator import make_estimator
from runtime.estimator.base import LidarFrame, Odometry
from runtime.estimator.observation import SensorNoise
from runtime.geometry import Pose2D, TurntableMount

ORIGIN = Odometry(Pose2D(0.0, 0.0, 0.0))
PIPELINE = {"frame": "global", "gate_on": "any_model"}  # deploy/tracker.toml's closed-loop pipelines


def _imm(noise: float = 0.015, **params):
    return make_estimator("imm", {**PIPELINE, **params}, TurntableMount(0.2, 0.05, 0.03), SensorNoise(noise))


def test_kernels_are_loaded_at_construction_and_int_inputs_do_not_compile_anew():
    _imm()
    assert len(ker.imm_step.signatures) == 1  # compiled (or loaded) before any frame
    est = _imm()
    est.step(LidarFrame(0, np.array([2, 0])), Odometry(Pose2D(0, 0, 0), 1, 0))
    est.step(LidarFrame(1, np.array([2, 1])), Odometry(Pose2D(1, 0, 0), 1, 0))
    est.step(LidarFrame(2, np.array([2.0, 1.5], dtype=np.float32)), ORIGIN)
    assert len(ker.imm_step.signatures) == 1


@pytest.mark.parametrize("frame", ["global", "global_turn", "relative"])
def test_a_rejected_detection_leaves_the_prediction(frame):
    """The gate's update goes to the other slot: dropped, the belief is the prediction's."""
    a, b = _imm(frame=frame), _imm(frame=frame)
    turning = Odometry(Pose2D(0.1, 0.0, 0.2), 1.0, 0.3)
    for k in range(10):
        z = np.array([2.0 + 0.05 * k, 0.01 * k])
        for est in (a, b):
            est.step(LidarFrame(0.1 * k, z), turning)
    wild = a.step(LidarFrame(1.0, np.array([9.0, -4.0])), turning)
    blind = b.step(LidarFrame(1.0, None), turning)
    assert (wild.status, blind.status) == ("rejected", "predicted")
    np.testing.assert_array_equal(wild.position, blind.position)
    np.testing.assert_array_equal(wild.covariance, blind.covariance)
    np.testing.assert_array_equal(wild.velocity, blind.velocity)
    assert wild.extras["mu_manoeuvre"] == blind.extras["mu_manoeuvre"]
    z = np.array([2.5, 0.1])
    after_wild, after_blind = a.step(LidarFrame(1.1, z), turning), b.step(LidarFrame(1.1, z), turning)
    np.testing.assert_array_equal(after_wild.position, after_blind.position)


def test_estimates_do_not_alias_the_belief():
    est = _imm()
    first = est.step(LidarFrame(0.0, np.array([2.0, 0.0])), ORIGIN)
    kept = (first.position.copy(), first.covariance.copy(), first.velocity.copy())
    for k in range(1, 5):
        est.step(LidarFrame(0.1 * k, np.array([2.0 + 0.1 * k, 0.0])), ORIGIN)
    for now, then in zip((first.position, first.covariance, first.velocity), kept, strict=True):
        np.testing.assert_array_equal(now, then)


@pytest.mark.parametrize("gate_on", ["combined", "any_model"])
@pytest.mark.parametrize("frame", ["global", "relative"])
def test_a_singular_innovation_covariance_raises_as_the_numpy_code_did(frame, gate_on):
    """No detection noise and no prediction since the initialisation: S = 0. Python's float
    division raised there; the kernel's gives inf, so the estimator raises it."""
    est = _imm(noise=0.0, frame=frame, gate_on=gate_on)
    est.step(LidarFrame(0.0, np.array([2.0, 0.0])), ORIGIN)
    with pytest.raises(ZeroDivisionError):
        est.step(LidarFrame(0.0, np.array([2.0, 0.0])), ORIGIN)
    assert est.step(LidarFrame(0.1, np.array([2.0, 0.0])), ORIGIN).status == "updated"


def test_nan_input_behaves_as_before():
    """A NaN detection is no detection; a NaN pose gives NaN estimates (NaN NIS passes the gate),
    which the tracker's divergence check resets."""
    est = _imm()
    est.step(LidarFrame(0.0, np.array([2.0, 0.0])), ORIGIN)
    assert est.step(LidarFrame(0.1, np.array([np.nan, 1.0])), ORIGIN).status == "predicted"
    out = est.step(LidarFrame(0.2, np.array([2.0, 0.0])), Odometry(Pose2D(np.nan, 0.0, 0.0)))
    assert out.status == "updated" and np.isnan(out.extras["nis"])
    assert np.isnan(out.position).all() and np.isnan(out.extras["mu_manoeuvre"])
