"""Estimator cores: hand-computed steps, Jacobians, dropouts, irregular dt, gating, consistency."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import chi2

from runtime.errors import ConfigError
from runtime.estimator import ESTIMATORS, make_estimator
from runtime.estimator.base import LidarFrame, Odometry
from runtime.estimator.observation import SensorNoise, h, jacobians
from runtime.geometry import Pose2D, TurntableMount, global_to_turntable

ORIGIN = Odometry(Pose2D(0.0, 0.0, 0.0))
NO_MOUNT = TurntableMount()


def frame(t, z=None):
    return LidarFrame(t, None if z is None else np.asarray(z, dtype=float))


def test_paper_ekf_update_by_hand():
    noise = SensorNoise(detection_std_m=0.1)
    ekf = make_estimator("ekf", {"rel_velocity_std": 0.5}, NO_MOUNT, noise)
    first = ekf.step(frame(0.0, [1.0, 0.0]), ORIGIN)
    assert first.status == "init"
    np.testing.assert_allclose(first.covariance, 0.01 * np.eye(2))
    out = ekf.step(frame(0.1, [1.1, 0.05]), ORIGIN)
    # E- = E + dt^2 sigma_v^2 I = 0.0125 I; S = 0.0225 I; K = 5/9 I (Eq. 9 by hand).
    k = 0.0125 / 0.0225
    np.testing.assert_allclose(out.position, [1.0 + k * 0.1, k * 0.05], atol=1e-12)
    np.testing.assert_allclose(out.covariance, (1 - k) * 0.0125 * np.eye(2), atol=1e-12)


def test_paper_ekf_prediction_with_turning_vehicle_by_hand():
    noise = SensorNoise(detection_std_m=0.1)
    ekf = make_estimator("ekf", {"rel_velocity_std": 0.5}, NO_MOUNT, noise)
    moving = Odometry(Pose2D(0.0, 0.0, 0.0), speed=1.0, yaw_rate=0.5)
    ekf.step(frame(0.0, [1.0, 0.0]), moving)
    out = ekf.step(frame(0.2), moving)  # a dropped frame: prediction only
    assert out.status == "predicted"
    # Eq. 5: X- = X + dt (omega J (X - P_B) + v_B e_x) = (1, 0) + 0.2 ((0, 0.5) + (1, 0)).
    np.testing.assert_allclose(out.position, [1.2, 0.1], atol=1e-12)
    f = np.array([[1.0, -0.1], [0.1, 1.0]])
    expected = f @ (0.01 * np.eye(2)) @ f.T + 0.04 * 0.25 * np.eye(2)
    np.testing.assert_allclose(out.covariance, expected, atol=1e-12)


def test_cv_ekf_step_by_hand_with_irregular_dt():
    noise = SensorNoise(detection_std_m=0.1)
    est = make_estimator("cv_ekf", {"accel_psd": 0.3, "initial_speed_std": 1.0}, NO_MOUNT, noise)
    est.step(frame(0.0, [1.0, 0.0]), ORIGIN)
    dt, q = 0.13, 0.3
    out = est.step(frame(dt, [1.1, -0.1]), ORIGIN)
    f = np.eye(4)
    f[0, 2] = f[1, 3] = dt
    qq = np.kron(np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]]) * q, np.eye(2))
    p = f @ np.diag([0.01, 0.01, 1.0, 1.0]) @ f.T + qq
    hh = np.hstack([np.eye(2), np.zeros((2, 2))])
    k = p @ hh.T @ np.linalg.inv(hh @ p @ hh.T + 0.01 * np.eye(2))
    s = np.array([1.0, 0.0, 0.0, 0.0]) + k @ (np.array([1.1, -0.1]) - np.array([1.0, 0.0]))
    np.testing.assert_allclose(out.position, s[:2], atol=1e-12)
    np.testing.assert_allclose(out.velocity, s[2:], atol=1e-12)
    i_kh = np.eye(4) - k @ hh
    np.testing.assert_allclose(out.covariance, (i_kh @ p @ i_kh.T + k @ (0.01 * np.eye(2)) @ k.T)[:2, :2])


def test_observation_jacobians_match_finite_differences():
    pose, mount = Pose2D(0.4, -0.2, 0.8), TurntableMount(0.3, 0.05, 0.2)
    x = np.array([2.0, 1.0])
    big_h, big_m = jacobians(x, pose, mount)
    eps = 1e-6
    for i in range(2):
        d = np.zeros(2)
        d[i] = eps
        num = (h(x + d, pose, mount) - h(x - d, pose, mount)) / (2 * eps)
        np.testing.assert_allclose(big_h[:, i], num, atol=1e-7)
    # Pose-noise columns: the pose is perturbed, the observation moves by M's columns 2-4.
    for i, delta in enumerate([(eps, 0, 0), (0, eps, 0), (0, 0, eps)]):
        up = Pose2D(pose.x + delta[0], pose.y + delta[1], pose.heading + delta[2])
        dn = Pose2D(pose.x - delta[0], pose.y - delta[1], pose.heading - delta[2])
        num = (h(x, up, mount) - h(x, dn, mount)) / (2 * eps)
        np.testing.assert_allclose(big_m[:, 2 + i], num, atol=1e-7)
    np.testing.assert_allclose(big_m[:, :2], np.eye(2))


@pytest.mark.parametrize("name", sorted(ESTIMATORS))
def test_dropped_frames_grow_covariance_and_coast(name):
    noise = SensorNoise(detection_std_m=0.05)
    est = make_estimator(name, {}, NO_MOUNT, noise)
    t = 0.0
    for k in range(30):  # a target moving at 1 m/s along x
        t = 0.1 * k
        est.step(frame(t, [1.0 + t, 0.0]), ORIGIN)
    traces, positions = [], []
    for j in range(1, 6):
        out = est.step(frame(t + 0.1 * j), ORIGIN)
        assert out.status in ("predicted", "updated")  # mean filter holds, others predict
        traces.append(np.trace(out.covariance))
        positions.append(out.position)
    assert np.all(np.isfinite(positions))
    if name != "mean_filter":
        assert np.all(np.diff(traces) > 0), traces
        # Coasting keeps the motion: after 0.5 s the estimate is near where the target went.
        assert abs(positions[-1][0] - (1.0 + t + 0.5)) < 0.15


@pytest.mark.parametrize("dropout_frames", [50, 100, 300])
@pytest.mark.parametrize("hovers", [True, False])
def test_paper_ekf_reacquires_after_a_long_dropout_without_swinging_away(dropout_frames, hovers):
    # The target flies 1 m/s for 10 s, then is not seen for `dropout_frames` frames (hovering, or
    # flying on); the vehicle is parked. The coast drifts (by the velocity the EKF last fitted) and
    # the first detection pulls the estimate back. With the coasted frames in the ^T v_D window that
    # pull-back was read as a velocity: 0.53 / 1.11 / 3.33 m worst error within 2 s of hovering
    # after 50 / 100 / 300 frames. With the coast's predictions leaving the window when the
    # detection comes (D1): ~0.06 m.
    mount = TurntableMount(0.3, 0.0, 0.0)
    noise = SensorNoise(0.015, 0.01, math.radians(0.2), 0.02, math.radians(0.5))
    ekf = make_estimator("ekf", {"velocity_window": 12, "rel_velocity_std": 0.15}, mount, noise)
    pose = Pose2D(0.0, -2.0, 0.0)
    odom, rng, lost = Odometry(pose), np.random.default_rng(1), 100
    errors = []
    for k in range(lost + dropout_frames + 20):
        t = 0.1 * k
        truth = np.array([(min(t, 0.1 * lost) if hovers else t) - 5.0, 0.0])
        seen = not lost <= k < lost + dropout_frames
        z = global_to_turntable(truth, pose, mount) + rng.normal(0.0, 0.015, 2) if seen else None
        out = ekf.step(frame(t, z), odom)
        assert out.status == ("init" if k == 0 else "updated" if seen else "predicted")
        errors.append(float(np.hypot(*(out.position - truth))))
    after = np.array(errors[lost + dropout_frames :])
    # The first update's own error is the measurement against a prior metres off (K < 1): ~0.2 m
    # when hovering; it must shrink from there, never grow by a spurious fitted velocity.
    assert after[1:].max() < 0.1, after.round(3)
    assert after[-1] < 0.02, after.round(3)


@pytest.mark.parametrize("tau", [0.5, 2.0])
@pytest.mark.parametrize("dt_over_tau", [0.2, 3.0, 10.0, 40.0, 80.0, 400.0])
def test_singer_discretisation_is_exact_and_positive_semidefinite_at_any_dt(tau, dt_over_tau):
    # Van Loan's block exponential over the whole dt lost Q's positive semi-definiteness beyond
    # ~36 tau (min eigenvalue -7.8 at 40 tau, -4e19 at 80 tau). The reference: F = exp(A dt) and Q
    # the integral of exp(A s) G q G^T exp(A s)^T, which only involves decaying exponentials.
    from scipy.integrate import quad_vec
    from scipy.linalg import expm

    from runtime.estimator.motion import SingerCa

    sigma_a, dt = 0.3, dt_over_tau * tau
    f, q = SingerCa(sigma_a, tau)._discrete(dt)
    a = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, -1.0 / tau]])
    g = np.array([[0.0], [0.0], [1.0]]) * math.sqrt(2.0 * sigma_a**2 / tau)
    q_ref = quad_vec(lambda u: expm(a * u) @ g @ g.T @ expm(a * u).T, 0.0, dt, epsrel=1e-13)[0]
    np.testing.assert_allclose(f, np.kron(expm(a * dt), np.eye(2)), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(q, np.kron(q_ref, np.eye(2)), rtol=1e-9, atol=1e-12 * np.abs(q_ref).max())
    assert np.linalg.eigvalsh(q).min() > 0.0


def test_singer_ekf_coasts_a_long_gap_with_a_positive_covariance():
    """max_dt has no upper bound: a 40 s gap (80 tau) is a prediction, and the belief stays a belief."""
    est = make_estimator("singer_ekf", {"tau": 0.5, "max_dt": 60.0}, NO_MOUNT, SensorNoise(0.05))
    for k in range(20):
        est.step(frame(0.1 * k, [1.0 + 0.1 * k, 0.0]), ORIGIN)
    coast = est.step(frame(1.9 + 40.0), ORIGIN)
    assert coast.status == "predicted"
    assert np.linalg.eigvalsh(coast.covariance).min() > 0.0
    back = est.step(frame(2.0 + 40.0, [5.0, 1.0]), ORIGIN)
    assert back.status == "updated" and np.all(np.isfinite(back.position))
    assert np.abs(back.position - [5.0, 1.0]).max() < 0.01  # the prior is wide: the detection wins
    assert np.linalg.eigvalsh(back.covariance).min() > 0.0


@pytest.mark.parametrize("name", sorted(ESTIMATORS))
def test_contract_every_estimator(name):
    est = make_estimator(name, {}, TurntableMount(0.3, 0.0, 0.0), SensorNoise(0.05, 0.01, 0.003))
    assert not est.step(frame(0.0), ORIGIN).valid  # nothing seen yet: waiting, not a guess
    assert not est.step(frame(0.1, [np.nan, 1.0]), ORIGIN).valid  # NaN is no detection
    first = est.step(frame(0.2, [1.0, 0.0]), ORIGIN)
    assert first.valid and np.all(np.isfinite(first.position))
    again = est.step(frame(0.2, [1.0, 0.01]), ORIGIN)  # a repeated stamp: no prediction, no crash
    assert np.all(np.isfinite(again.position)) and np.all(np.isfinite(again.covariance))
    rng = np.random.default_rng(0)
    for k in range(50):
        z = None if rng.random() < 0.2 else rng.normal([1.0, 0.0], 0.05)
        if rng.random() < 0.05:
            z = np.array([np.inf, 0.0])
        out = est.step(frame(0.3 + 0.1 * k + rng.uniform(-0.03, 0.03), z), ORIGIN)
        assert np.all(np.isfinite(out.position))
        assert np.all(np.linalg.eigvalsh(0.5 * (out.covariance + out.covariance.T)) > 0)
    est.reset()
    assert not est.step(frame(10.0), ORIGIN).valid


@pytest.mark.parametrize("stamp", [math.nan, math.inf, -math.inf])
def test_a_frame_with_a_non_finite_stamp_is_refused_where_it_is_made(stamp):
    # Inside a filter a stamp of inf froze its clock for good: no later frame was newer than it.
    with pytest.raises(ValueError, match=r"lidar frame stamp .* is not finite"):
        LidarFrame(stamp, np.array([1.0, 0.0]))


@pytest.mark.parametrize("position", [[1.0], 1.0, [[1.0], [0.0]], [1.0, 0.0, 0.0]])
def test_a_frame_whose_position_is_not_two_numbers_is_refused(position):
    # The paper EKF took a one-element position, broadcast to both axes, as a detection.
    with pytest.raises(ValueError, match="position must be 2 numbers"):
        LidarFrame(1.0, position)
    assert LidarFrame(1.0, [1.0, 2.0]).position.tolist() == [1.0, 2.0]  # a sequence is converted


@pytest.mark.parametrize("name", sorted(set(ESTIMATORS) - {"mean_filter"}))  # it has no motion to restart
def test_a_frame_older_than_the_belief_starts_a_new_track(name):
    """What reaches an estimator older than its belief is a clock stepped back (the node's stamp
    guard drops late frames and forgets its last stamp when the clock steps back): the stamps no
    longer compare, so the track restarts there. Fused as current, a frame 1 s old and 5 m off
    moved the paper EKF's estimate 1.5 m."""
    est = make_estimator(name, {}, NO_MOUNT, SensorNoise(0.05, 0.01, 0.003))
    for k in range(20):
        est.step(frame(10.0 + 0.1 * k, [1.0 + 0.1 * k, 0.0]), ORIGIN)
    late = est.step(frame(11.0, [8.0, 0.0]), ORIGIN)
    assert late.status == "init" and late.position.tolist() == pytest.approx([8.0, 0.0])
    after = est.step(frame(11.1, [8.1, 0.0]), ORIGIN)
    assert after.status == "updated"
    assert not est.step(frame(5.0), ORIGIN).valid  # older and nothing seen: waiting, not a coast


def test_unknown_estimator_and_bad_params():
    with pytest.raises(ConfigError, match=r"known: .*ekf"):
        make_estimator("kalman9000", {}, NO_MOUNT, SensorNoise(0.05))
    with pytest.raises(ConfigError, match="accel_psd"):
        make_estimator("cv_ekf", {"accel_psd": -1}, NO_MOUNT, SensorNoise(0.05))
    with pytest.raises(ConfigError, match="windw: Extra inputs"):
        make_estimator("mean_filter", {"windw": 3}, NO_MOUNT, SensorNoise(0.05))


@pytest.mark.parametrize("name", ["cv_ekf", "ekf_cv", "imm"])
def test_gating_rejects_outliers_and_reinitialises_on_loss(name):
    est = make_estimator(name, {"max_rejections": 3}, NO_MOUNT, SensorNoise(0.02))
    for k in range(20):
        est.step(frame(0.1 * k, [2.0, 0.0]), ORIGIN)
    wild = est.step(frame(2.0, [6.0, 3.0]), ORIGIN)
    assert wild.status == "rejected"
    assert np.hypot(*(wild.position - [2.0, 0.0])) < 0.05
    assert est.step(frame(2.1, [2.0, 0.0]), ORIGIN).status == "updated"
    # The target really moved: after max_rejections in a row the filter starts over there.
    statuses = [est.step(frame(2.2 + 0.1 * j, [6.0, 3.0]), ORIGIN).status for j in range(3)]
    assert statuses == ["rejected", "rejected", "init"]
    assert est.rejected_total == 4


def _wna_truth(rng, n, dt, q):
    s = np.array([2.0, 1.0, 0.5, -0.3])
    f = np.eye(4)
    f[0, 2] = f[1, 3] = dt
    qq = np.kron(np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]]) * q, np.eye(2))
    chol = np.linalg.cholesky(qq)
    out = [s]
    for _ in range(n - 1):
        s = f @ s + chol @ rng.standard_normal(4)
        out.append(s)
    return np.array(out)


def test_cv_ekf_nees_inside_chi_square_bounds():
    """Monte Carlo consistency: truth drawn from the filter's own model and noise."""
    runs, steps, dt, q = 60, 80, 0.1, 0.2
    noise = SensorNoise(detection_std_m=0.05, pose_std_m=0.01, heading_std_rad=math.radians(0.3))
    mount = TurntableMount(0.3, 0.0, 0.0)
    rng = np.random.default_rng(42)
    nees = np.zeros((runs, steps))
    for r in range(runs):
        est = make_estimator("cv_ekf", {"accel_psd": q, "initial_speed_std": 2.0}, mount, noise)
        truth = _wna_truth(rng, steps, dt, q)
        for k in range(steps):
            true_pose = Pose2D(0.0, 0.0, 0.2)
            z = h(truth[k, :2], true_pose, mount) + rng.normal(0, 0.05, 2)
            meas = Pose2D(*(rng.normal(0, 0.01, 2)), 0.2 + rng.normal(0, math.radians(0.3)))
            out = est.step(frame(k * dt, z), Odometry(meas))
            e = out.position - truth[k, :2]
            nees[r, k] = e @ np.linalg.solve(out.covariance, e)
    avg = nees[:, 5:].mean(axis=0)  # past the initial transient
    lo, hi = chi2.ppf(0.025, 2 * runs) / runs, chi2.ppf(0.975, 2 * runs) / runs
    inside = np.mean((avg > lo) & (avg < hi))
    assert inside > 0.85, (inside, avg.mean())
    assert 1.8 < avg.mean() < 2.2


def _hover_then_set_off(gate_on: str, seed: int, **more: float) -> tuple[str, object]:
    """The tracker pipelines' IMM: a 3 s hover, then the drone sets off at 0.5 m/s^2 (paper.toml's
    start), detections with 1.5 cm noise. One letter per frame of the set-off: u(pdated),
    r(ejected), i(nit). `more`: further parameters of the IMM."""
    params = {"frame": "global", "quiet_accel_psd": 1e-4, "manoeuvre_accel_psd": 0.1, "sojourn_s": 8.0}
    est = make_estimator("imm", {**params, "gate_on": gate_on, **more}, NO_MOUNT, SensorNoise(0.015))
    rng = np.random.default_rng(seed)
    for k in range(31):
        est.step(frame(0.1 * k, np.array([2.0, 0.0]) + rng.normal(0.0, 0.015, 2)), ORIGIN)
    letters = ""
    for k in range(1, 16):
        t = 0.1 * k
        z = np.array([2.0 + 0.25 * t * t, 0.0]) + rng.normal(0.0, 0.015, 2)
        letters += est.step(frame(3.0 + t, z), ORIGIN).status[0]
    return letters, est


def test_the_any_model_gate_keeps_a_manoeuvre_onset_and_still_rejects_outliers():
    # The combined gate (the quiet model's, after a calm) turns the set-off away on some seeds:
    # seed 3 rejects twice and re-initialises, as the distributed demo's tracker did (before the
    # re-anchoring of session 21, reanchor_m = 0).
    combined = [_hover_then_set_off("combined", seed, reanchor_m=0.0)[0] for seed in range(6)]
    assert "rri" in combined[3] and sum(c.count("r") for c in combined) >= 3, combined
    # The set-off is the same target, near the track: the third re-anchors it, the track carries on.
    reanchored, est = _hover_then_set_off("combined", 3)
    assert reanchored == combined[3].replace("rri", "rru") and est.reanchored_total == 1, reanchored
    for seed in range(6):
        letters, est = _hover_then_set_off("any_model", seed)
        assert letters == "u" * 15, (seed, letters)
        # A wild detection is still turned away: no model explains it.
        assert est.step(frame(4.6, [6.0, 3.0]), ORIGIN).status == "rejected"
