"""The IMM's heavy-tailed detection noise (`robust_dof`, off by default; runtime/estimator/imm_kernel.py
`_robust_noise`): a detection the gate passes several sigma off moves a model's state by less than
its Gaussian gain, one the model explains (NIS <= 2) moves it as before, and the mode probabilities
keep the Gaussian likelihood (docs/estimators.md "A heavy-tailed detection noise")."""

from __future__ import annotations

import numpy as np
import pytest

from runtime.errors import ConfigError
from runtime.estimator import imm_kernel as ker
from runtime.estimator import make_estimator
from runtime.estimator.base import LidarFrame, Odometry
from runtime.geometry import Pose2D, TurntableMount
from runtime.tracker_config import load_tracker

MOUNT = TurntableMount(0.3, 0.0, 0.0)


def _imm(robust_dof: float):
    tracker = load_tracker(None)
    params = {**tracker.pipeline_estimator_params("mpc"), "robust_dof": robust_dof}
    return make_estimator("imm", params, MOUNT, tracker.sensor.noise())


def _last_step(last_offset: np.ndarray, robust_dof: float):
    """A target at 1 m/s along x, the vehicle's turntable over it, 4 s of detections with 1.5 cm
    noise taken with the Gaussian noise; then one detection `last_offset` off (Sigma_T), taken
    with `robust_dof` (set in the kernel's configuration: the same belief, one update either way)."""
    est = _imm(0.0)
    rng = np.random.default_rng(7)
    out = None
    for k in range(41):
        t = 0.1 * k
        if k == 40:
            est._buf[ker.CFG_ROBUST_DOF] = robust_dof
        z = rng.normal(0.0, 0.015, 2) if k < 40 else last_offset
        out = est.step(LidarFrame(t, z), Odometry(Pose2D(1.0 * t - 0.3, 0.0, 0.0), 1.0, 0.0))
    return out


def test_a_detection_several_sigma_off_moves_the_estimate_less():
    off = np.array([0.0, 0.08])  # several sigma across the track, inside the gate
    gaussian, robust = _last_step(off, 0.0), _last_step(off, 2.0)
    assert gaussian.status == robust.status == "updated"
    assert gaussian.extras["nis"] > 4.0  # far enough out for the tail to act
    moved_g, moved_r = abs(gaussian.position[1]), abs(robust.position[1])
    assert moved_r < 0.8 * moved_g, (moved_r, moved_g)
    # Whether the target manoeuvres is judged on the Gaussian likelihood: the same mode probability
    assert robust.extras["mu_manoeuvre"] == pytest.approx(gaussian.extras["mu_manoeuvre"], abs=1e-12)
    # The covariance it reports is at least the Gaussian update's: it took the detection as noisier
    assert robust.covariance[1, 1] >= gaussian.covariance[1, 1]


def test_a_detection_the_models_explain_is_taken_as_before():
    on_track = np.array([0.002, -0.003])
    gaussian, robust = _last_step(on_track, 0.0), _last_step(on_track, 2.0)
    assert gaussian.extras["nis"] < 2.0
    np.testing.assert_allclose(robust.position, gaussian.position, rtol=0, atol=1e-12)
    np.testing.assert_allclose(robust.covariance, gaussian.covariance, rtol=0, atol=1e-15)


def test_off_by_default():
    tracker = load_tracker(None)
    assert tracker.pipeline_estimator_params("mpc").get("robust_dof", 0.0) == 0.0
    est = make_estimator("imm", tracker.pipeline_estimator_params("mpc"), MOUNT, tracker.sensor.noise())
    assert est._buf[ker.CFG_ROBUST_DOF] == 0.0


def test_a_whole_run_with_the_tail_differs_only_where_a_model_saw_nis_above_2():
    """With robust_dof every model update at NIS > 2 is softened, on clean data too: a run moves."""
    rng = np.random.default_rng(3)
    a, b = _imm(0.0), _imm(2.0)
    for k in range(30):
        t = 0.1 * k
        z = rng.normal(0.0, 0.015, 2)
        odom = Odometry(Pose2D(1.0 * t - 0.3, 0.0, 0.0), 1.0, 0.0)
        ea, eb = a.step(LidarFrame(t, z), odom), b.step(LidarFrame(t, z), odom)
    assert ea.status == eb.status == "updated"
    assert 0.0 < float(np.max(np.abs(ea.position - eb.position))) < 0.01


def test_a_negative_dof_is_refused():
    with pytest.raises(ConfigError, match="robust_dof"):
        _imm(-1.0)
