"""The IMM's compiled step (runtime.estimator.imm_kernel): loaded at construction, one signature
whatever the inputs' number types, the gate's tentative update kept apart, bad input as before.

Its results against the numpy code's are tests/test_fastcore_equality.py's (recorded, 1e-12).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm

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


@pytest.mark.parametrize("dt", [0.1, 1.4, 5.5, 30.0])
def test_mode_probabilities_after_dt_are_the_continuous_time_chains(dt):
    """Mixing over dt moves mu by exp(G dt), G the two-mode generator of a mean holding time
    `sojourn_s`: towards the stationary [0.5, 0.5], never past it. The old stay = exp(-dt/sojourn)
    (no switch at all) swapped the beliefs beyond dt = 0.69 sojourn: [0.99, 0.01] -> [0.01, 0.99]
    after 30 s."""
    sojourn = 8.0
    buf = _imm(sojourn_s=sojourn, frame="relative")._buf.copy()
    _, _, mu, _, _ = ker.slot(buf, 0)
    mu[:] = 0.99, 0.01
    ker.imm_mix(buf, 0, dt)
    expected = np.array([0.99, 0.01]) @ expm(np.array([[-1.0, 1.0], [1.0, -1.0]]) / sojourn * dt)
    np.testing.assert_allclose(mu, expected, rtol=0, atol=1e-14)
    assert 0.5 <= mu[0] < 0.99 and mu.sum() == pytest.approx(1.0, abs=1e-15)


def test_a_silent_gap_relaxes_the_mode_belief_towards_even_odds_without_reversing_it():
    """A hover seen for 6 s (the quiet model favoured), then 1.4 s without a frame, inside max_dt:
    with sojourn 1 s the old transition (stay 0.25) turned mu_manoeuvre 0.24 into 0.63."""
    est = _imm(sojourn_s=1.0)
    rng = np.random.default_rng(0)
    for k in range(60):
        out = est.step(LidarFrame(0.1 * k, np.array([2.0, 0.0]) + rng.normal(0.0, 0.015, 2)), ORIGIN)
    before = out.extras["mu_manoeuvre"]
    after = est.step(LidarFrame(5.9 + 1.4, None), ORIGIN).extras["mu_manoeuvre"]
    assert before < 0.3
    assert after == pytest.approx(0.5 - (0.5 - before) * np.exp(-2.0 * 1.4 / 1.0), abs=1e-12)
    assert before < after < 0.5
