"""The paper's EKF (Sec. III-A, Eq. 2-9): the target's global position as the only state.

Process model, Eq. 5 discretised over the frame interval dt:
    X_k^- = X + dt [ R_T  ^T v_D  +  omega J (X - P_B)  +  v_B (cos theta, sin theta) ]
where ^T v_D is the target's velocity relative to the turntable (Eq. 3) and J the 90-degree
rotation. Nothing measures ^T v_D, so (docs/decisions.md, D1) it is the least-squares slope of the
last `velocity_window` posterior estimates seen in Sigma_T: the literal model fed by differences of
recent estimates. On a frame without a detection Eq. 9's posterior is the prediction, and it enters
the window as such; the detection that ends the dropout supersedes that coast's predictions, which
then leave it. Kept, the pull-back from the coast to the detection was fitted as a velocity (~0.385
m/s per metre of correction with 12 points) and, after seconds unseen, threw the filter metres away.
The noise xi = [xi_xB, xi_yB, xi_thetaB, xi_Tvx, xi_Tvy] enters through
L = df/dxi (Eq. 9); the observation (Eq. 6) carries the detection noise and the vehicle's pose noise
through M. Missing frames are prediction-only steps; dt is the sensor's own stamp difference.
The covariance update is Joseph's form with M R M^T (Eq. 9 prints K R K^T, which only matches when
M = I).
"""

from __future__ import annotations

from collections import deque

import numpy as np
from pydantic import Field

from runtime.config import Frozen
from runtime.estimator.base import Estimate, LidarFrame, Odometry
from runtime.estimator.observation import SensorNoise, h, innovation_covariance, invert
from runtime.geometry import TurntableMount, rotation

_J = np.array([[0.0, -1.0], [1.0, 0.0]])


class PaperEkfParams(Frozen):
    velocity_window: int = Field(5, ge=2, le=50, description="estimates in the ^T v_D slope fit")
    rel_velocity_std: float = Field(
        0.3, gt=0, description="xi_Tv: std of the relative-velocity error, m/s (per axis)"
    )
    max_dt: float = Field(1.0, gt=0, description="longer gaps re-initialise from the next detection, s")


class PaperEkf:
    """Eq. 9, literally: state X = (x_D, y_D) in Sigma_G, covariance E."""

    Params = PaperEkfParams

    def __init__(self, params: PaperEkfParams, mount: TurntableMount, noise: SensorNoise) -> None:
        self.params, self.mount, self.noise = params, mount, noise
        self.q = np.diag(
            [
                noise.speed_std_mps**2,
                noise.speed_std_mps**2,
                noise.yaw_rate_std_rad**2,
                params.rel_velocity_std**2,
                params.rel_velocity_std**2,
            ]
        )
        self.reset()

    def reset(self) -> None:
        self.x: np.ndarray | None = None
        self.e = np.eye(2)
        self.t = 0.0
        self._odom: Odometry | None = None
        # (stamp, estimate in Sigma_T): the detected frames' posteriors, and the predictions of the
        # frames since the last detection (the coast under way); the fit takes the newest
        # `velocity_window` of the two in order (D1)
        self._rel: deque[tuple[float, np.ndarray]] = deque(maxlen=self.params.velocity_window)
        self._coast: deque[tuple[float, np.ndarray]] = deque(maxlen=self.params.velocity_window)

    def _relative_velocity(self) -> np.ndarray:
        window = [*self._rel, *self._coast][-self.params.velocity_window :]
        if len(window) < 2:
            return np.zeros(2)
        t = np.array([a for a, _ in window])
        p = np.array([b for _, b in window])
        tc = t - t.mean()
        denom = float(tc @ tc)
        return (tc @ (p - p.mean(axis=0))) / denom if denom > 1e-9 else np.zeros(2)

    def _predict(self, dt: float, odom: Odometry) -> None:
        assert self.x is not None
        pose = odom.pose
        r_t = rotation(pose.heading) @ rotation(self.mount.yaw)  # Sigma_T -> Sigma_G
        rel = self.x - pose.position
        v_rel = self._relative_velocity()
        heading = np.array([np.cos(pose.heading), np.sin(pose.heading)])
        f = r_t @ v_rel + odom.yaw_rate * (_J @ rel) + odom.speed * heading
        big_f = np.eye(2) + dt * odom.yaw_rate * _J
        big_l = dt * np.column_stack([np.eye(2), _J @ rel, r_t])
        self.x = self.x + dt * f
        self.e = big_f @ self.e @ big_f.T + big_l @ self.q @ big_l.T

    def _initialise(self, frame: LidarFrame, odom: Odometry) -> Estimate:
        assert frame.position is not None
        self.x = invert(frame.position, odom.pose, self.mount)
        h_x, mrm, _ = innovation_covariance(self.x, np.zeros((2, 2)), odom.pose, self.mount, self.noise)
        h_inv = np.linalg.inv(h_x)
        self.e = h_inv @ mrm @ h_inv.T
        self.t, self._odom = frame.t, odom
        self._rel.clear()
        self._coast.clear()
        self._rel.append((frame.t, np.asarray(frame.position, dtype=float)))
        return Estimate(frame.t, self.x.copy(), self.e.copy(), status="init")

    def shift_clock(self, dt: float) -> None:
        self.t += dt
        for window in (self._rel, self._coast):  # the velocity fit's stamps
            shifted = [(t + dt, p) for t, p in window]
            window.clear()
            window.extend(shifted)

    def step(self, frame: LidarFrame, odom: Odometry) -> Estimate:
        z = frame.position
        has_z = z is not None and bool(np.all(np.isfinite(z)))
        # A frame older than the belief starts a new track, as a long gap does (GatedFilter.step)
        if self.x is None or frame.t - self.t > self.params.max_dt or frame.t < self.t:
            if not has_z:
                self.x = None
                return Estimate(frame.t, np.full(2, np.nan), np.full((2, 2), np.nan), status="waiting")
            return self._initialise(frame, odom)
        dt = frame.t - self.t
        if dt > 0:
            assert self._odom is not None
            self._predict(dt, self._odom)  # Eq. 9 propagates with the previous input U_{k-1}
            self.t = frame.t
        self._odom = odom
        status = "predicted"
        if has_z:
            assert z is not None
            h_x, mrm, s = innovation_covariance(self.x, self.e, odom.pose, self.mount, self.noise)
            k = self.e @ h_x.T @ np.linalg.inv(s)
            self.x = self.x + k @ (z - h(self.x, odom.pose, self.mount))
            i_kh = np.eye(2) - k @ h_x
            self.e = i_kh @ self.e @ i_kh.T + k @ mrm @ k.T
            status = "updated"
        estimate = (frame.t, h(self.x, odom.pose, self.mount))
        if has_z:
            # The coast is over and the detection showed how far off its predictions were: they
            # leave the window, or the step back to the detection would be fitted as a velocity
            self._coast.clear()
            self._rel.append(estimate)
        else:
            self._coast.append(estimate)
        return Estimate(frame.t, self.x.copy(), self.e.copy(), status=status)
