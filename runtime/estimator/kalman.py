"""Shared Kalman machinery for the velocity-state estimators: initialisation, update, gating.

`GatedEkf` is one estimator parametrised by a transition model (runtime.estimator.motion): swap the
model, keep the filter. The observation is Eq. 6 with the pose-noise Jacobian M; a detection whose
normalised innovation squared exceeds the chi-square gate is rejected and counted, and after
`max_rejections` rejections in a row the filter re-initialises from the detection (it has lost the
target, not the sensor). Whether that is a new track is the newest detection's distance from the
estimate: within `reanchor_m` the filter drifted off its own target (it took an outlier, ran ahead
with its velocity jumped, and turned the good detections after it away) and re-anchors on it, the
track carrying on (status "updated"; the tracker keeps its forecast history); farther, it is
another object (a swap), a new track (status "init"; the tracker starts its history anew). A
re-anchoring also says which of the filter's earlier estimates were its drifted belief and where
the detections it turned away put the target meanwhile (`GatedFilter.reanchoring`): a forecast
history of the track replaces the first by the second (`Reanchoring.rewrite`).
Prediction runs through frames without a target; a gap longer than `max_dt` re-initialises.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from pydantic import Field

from runtime.config import Frozen
from runtime.estimator.base import Estimate, LidarFrame, Odometry
from runtime.estimator.motion import GlobalCv, MotionModel, RelativeCv, SingerCa
from runtime.estimator.observation import SensorNoise, h, innovation_covariance, invert
from runtime.geometry import TurntableMount


@dataclass(frozen=True)
class Reanchoring:
    """What a re-anchoring (`GatedFilter._reanchor_or_restart`) says of the frames before it: the
    belief drifted after the frame of the last detection it took (stamp `since`), and the
    detections it turned away since were its target's, at stamps `t` (k,), positions `xy` (k, 2)
    in Sigma_G, oldest first.

    Why a forecast history takes them in place of its estimates of those frames: left, the
    predictor fitted the drifted estimates (0.1-0.5 m off, ahead of the target) for the next
    frames, and the forecasts' ends after a re-anchoring were 0.3-0.9 m off, where the detections
    are the sensor's few centimetres off; dropped, the fit lost those frames of the target's path
    where the forecast starts, and twice as many re-anchorings' forecasts came out worse than left
    (docs/estimators.md "The forecast history after a re-anchoring")."""

    since: float
    t: np.ndarray
    xy: np.ndarray

    def rewrite(self, t: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A history of the track (stamps t (N,) increasing, positions xy (N, 2)) with its entries
        after `since` (the drifted estimates, and the frames without a detection between them)
        replaced by the rejected detections."""
        keep = int(np.searchsorted(t, self.since, side="right"))
        return np.concatenate([t[:keep], self.t]), np.concatenate([xy[:keep], self.xy])


@dataclass(frozen=True)
class Update:
    s: np.ndarray
    p: np.ndarray
    nis: float
    log_likelihood: float


def initial_state(
    frame: LidarFrame,
    odom: Odometry,
    mount: TurntableMount,
    noise: SensorNoise,
    speed_std: float,
    dim: int = 4,
    accel_std: float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
    """From one detection: the position through Eq. 4, its covariance through H^-1 M R M^T H^-T."""
    assert frame.position is not None
    pos = invert(frame.position, odom.pose, mount)
    h_x, mrm, _ = innovation_covariance(pos, np.zeros((2, 2)), odom.pose, mount, noise)
    h_inv = np.linalg.inv(h_x)
    p = np.zeros((dim, dim))
    p[:2, :2] = h_inv @ mrm @ h_inv.T
    p[2:4, 2:4] = np.eye(2) * speed_std**2
    if dim > 4:
        p[4:, 4:] = np.eye(dim - 4) * accel_std**2
    return np.concatenate([pos, np.zeros(dim - 2)]), p


def innovation(
    s: np.ndarray, p: np.ndarray, z: np.ndarray, odom: Odometry, mount: TurntableMount, noise: SensorNoise
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """nu, S, H (2x2) and M R M^T at state s."""
    h_x, mrm, s_cov = innovation_covariance(s[:2], p[:2, :2], odom.pose, mount, noise)
    return z - h(s[:2], odom.pose, mount), s_cov, h_x, mrm


def update(
    s: np.ndarray, p: np.ndarray, z: np.ndarray, odom: Odometry, mount: TurntableMount, noise: SensorNoise
) -> Update:
    """The EKF update of Eq. 9 (Joseph form with M R M^T) on the position part of s."""
    nu, s_cov, h_x, mrm = innovation(s, p, z, odom, mount, noise)
    s_inv = np.linalg.inv(s_cov)
    nis = float(nu @ s_inv @ nu)
    big_h = np.zeros((2, s.size))
    big_h[:, :2] = h_x
    k = p @ big_h.T @ s_inv
    i_kh = np.eye(s.size) - k @ big_h
    log_l = -0.5 * nis - np.log(2.0 * np.pi) - 0.5 * float(np.log(np.linalg.det(s_cov)))
    return Update(s + k @ nu, i_kh @ p @ i_kh.T + k @ mrm @ k.T, nis, log_l)


class GateParams(Frozen):
    initial_speed_std: float = Field(1.0, gt=0, description="prior std of the velocity state, m/s")
    gate_chi2: float = Field(13.8, gt=0, description="chi-square gate, 2 dof (13.8 = 99.9 %)")
    max_rejections: int = Field(3, ge=1, description="consecutive rejections before re-initialising")
    max_dt: float = Field(1.5, gt=0, description="longer gaps re-initialise from the next detection, s")
    reanchor_m: float = Field(
        0.75,
        ge=0,
        description="a re-initialisation on a detection within this of the estimate keeps the track"
        " (the filter drifted off its own target); farther, a new track (0: always new), m",
    )


class GatedFilter:
    """The frame loop every gated filter shares: (re)initialise, predict to the frame's stamp with
    the previous frame's input, gate the detection on its NIS, update; counted rejections, and a
    re-initialisation after `max_rejections` in a row (`_reanchor_or_restart`). Subclasses give
    the filter itself: `_initialise`, `_predict`, `_gate` and `_out` (or `_advance` for the middle
    two)."""

    params: GateParams
    mount: TurntableMount
    s: np.ndarray | None
    t: float
    rejected_total: int
    reanchored_total: int  # re-initialisations that kept the track
    # The re-anchoring the latest step made (None: it made none): the drifted stretch it ended.
    reanchoring: Reanchoring | None = None
    _odom: Odometry | None
    _rejected_in_row: int
    _accepted_t: float  # the stamp of the last frame whose detection the belief took
    # The detections turned away since then, (stamp, Sigma_G position): inverted only when rejected
    _rejected_run: list[tuple[float, np.ndarray]]

    def _initialise(self, frame: LidarFrame, odom: Odometry) -> Estimate:
        raise NotImplementedError

    def _predict(self, dt: float, odom: Odometry) -> None:
        raise NotImplementedError

    def _gate(self, z: np.ndarray, odom: Odometry) -> tuple[float, Callable[[], None]]:
        """The detection's NIS, and the update to apply if it passes the gate."""
        raise NotImplementedError

    def _advance(
        self, dt: float, prev: Odometry, z: np.ndarray | None, odom: Odometry
    ) -> tuple[float, Callable[[], None]] | None:
        """To the frame: predict when dt > 0, with the previous frame's odometry `prev` (Eq. 9
        propagates with the input U_{k-1}), then `_gate` the detection z if there is one (None:
        nothing to gate). A filter that does both in one compiled call overrides this instead."""
        if dt > 0:
            self._predict(dt, prev)
        return None if z is None else self._gate(z, odom)

    def _out(self, t: float, status: str, nis: float = float("nan")) -> Estimate:
        raise NotImplementedError

    def _reset_gate(self) -> None:
        """Forget what the gate keeps, the same in every gated filter (their `reset`): the belief's
        time and odometry, the rejections in a row and the detections they turned away."""
        self.t = 0.0
        self._odom = None
        self._rejected_in_row = 0
        self._accepted_t, self._rejected_run = 0.0, []

    def shift_clock(self, dt: float) -> None:
        self.t += dt
        self._accepted_t += dt
        self._rejected_run = [(t + dt, xy) for t, xy in self._rejected_run]

    def step(self, frame: LidarFrame, odom: Odometry) -> Estimate:
        self.reanchoring = None
        z = frame.position
        # math, not np.isfinite + np.all: two numpy calls cost ~40 us more on a cold cache
        has_z = z is not None and all(map(math.isfinite, z.tolist()))
        # A frame older than the belief starts a new track, as a long gap does. The tracker node's
        # StampGuard drops late frames, so what reaches here older is a clock stepped back (the
        # guard forgets its last stamp then): fused as current, a late detection moved the
        # estimate to where the target had been, and the track's stamps no longer compare.
        if self.s is None or frame.t - self.t > self.params.max_dt or frame.t < self.t:
            if not has_z:
                self.s = None
                return Estimate(frame.t, np.full(2, np.nan), np.full((2, 2), np.nan), status="waiting")
            return self._start(frame, odom)
        assert self._odom is not None
        dt, prev = frame.t - self.t, self._odom
        if frame.t > self.t:
            self.t = frame.t
        self._odom = odom
        gated = self._advance(dt, prev, z if has_z else None, odom)
        if gated is None:
            return self._out(frame.t, "predicted")
        nis, apply_update = gated
        if nis > self.params.gate_chi2:
            self.rejected_total += 1
            self._rejected_in_row += 1
            if self._rejected_in_row >= self.params.max_rejections:
                return self._reanchor_or_restart(frame, odom)
            assert z is not None
            self._rejected_run.append((frame.t, invert(z, odom.pose, self.mount)))
            return self._out(frame.t, "rejected", nis)
        self._rejected_in_row = 0
        self._accepted_t = frame.t
        if self._rejected_run:
            self._rejected_run = []
        apply_update()
        return self._out(frame.t, "updated", nis)

    def _start(self, frame: LidarFrame, odom: Odometry) -> Estimate:
        """`_initialise` from the frame's detection, which the belief then has taken."""
        self._accepted_t, self._rejected_run = frame.t, []
        return self._initialise(frame, odom)

    def _reanchor_or_restart(self, frame: LidarFrame, odom: Odometry) -> Estimate:
        """The `max_rejections`-th rejection in a row: the filter re-initialises from the detection,
        on the same track when it lies within `reanchor_m` of the estimate (module docstring).

        Why the belief is the re-initialisation's, not one fitted to the rejected detections with
        the velocity kept: in the closed loop with outliers injected the two track alike (RMS
        within 3 %), and on clean data (Table I) the fitted one was worse where a gust had made
        the gate reject (confident again, it lagged the gust). Why no test that the rejected
        detections agree with each other: those that did not were the same target with a second
        outlier among them, and a new track there stopped the vehicle (docs/estimators.md
        "Re-anchoring")."""
        assert frame.position is not None
        estimate = self._out(frame.t, "rejected").position  # predicted to the frame, the detection not taken
        near = math.dist(invert(frame.position, odom.pose, self.mount), estimate) <= self.params.reanchor_m
        since, run = self._accepted_t, self._rejected_run
        out = self._start(frame, odom)
        if not near:
            return out
        self.reanchored_total += 1
        self.reanchoring = Reanchoring(
            since, np.array([t for t, _ in run]), np.array([xy for _, xy in run]).reshape(len(run), 2)
        )
        return self._out(frame.t, "updated")


class GatedEkf(GatedFilter):
    """A single-model EKF with gating; subclasses only say which transition model they use."""

    Params: type[GateParams] = GateParams

    def __init__(self, params: GateParams, mount: TurntableMount, noise: SensorNoise) -> None:
        self.params, self.mount, self.noise = params, mount, noise
        self.model = self.make_model(params)
        self.rejected_total = self.reanchored_total = 0
        self.reset()

    def make_model(self, params: GateParams) -> MotionModel:
        raise NotImplementedError

    def reset(self) -> None:
        self.s = None
        self.p = np.eye(self.model.dim)
        self._reset_gate()

    def _out(self, t: float, status: str, nis: float = float("nan")) -> Estimate:
        assert self.s is not None and self._odom is not None
        return Estimate(
            t,
            self.s[:2].copy(),
            self.p[:2, :2].copy(),
            velocity=self.model.absolute_velocity(self.s, self._odom),
            status=status,
            extras={"nis": nis, "rejected_total": float(self.rejected_total)},
        )

    def _initialise(self, frame: LidarFrame, odom: Odometry) -> Estimate:
        self.s, self.p = initial_state(
            frame, odom, self.mount, self.noise, self.params.initial_speed_std, self.model.dim
        )
        self.t, self._odom, self._rejected_in_row = frame.t, odom, 0
        return self._out(frame.t, "init")

    def _predict(self, dt: float, odom: Odometry) -> None:
        assert self.s is not None
        self.s, self.p = self.model.predict(self.s, self.p, dt, odom)

    def _gate(self, z: np.ndarray, odom: Odometry) -> tuple[float, Callable[[], None]]:
        assert self.s is not None
        up = update(self.s, self.p, z, odom, self.mount, self.noise)

        def apply() -> None:
            self.s, self.p = up.s, up.p

        return up.nis, apply


class CvEkfParams(GateParams):
    accel_psd: float = Field(0.01, gt=0, description="q: white-acceleration PSD in Sigma_G, m^2/s^3")


class CvEkf(GatedEkf):
    """Constant velocity in the global frame, with gating (`cv_ekf`)."""

    Params = CvEkfParams

    def make_model(self, params: GateParams) -> MotionModel:
        assert isinstance(params, CvEkfParams)
        return GlobalCv(params.accel_psd)


class EkfCvParams(GateParams):
    accel_psd: float = Field(0.005, gt=0, description="q: white relative-acceleration PSD, m^2/s^3")


class EkfCv(GatedEkf):
    """The paper's EKF with ^T v_D as a state (Eq. 5 with odometry as input), with gating (`ekf_cv`)."""

    Params = EkfCvParams

    def make_model(self, params: GateParams) -> MotionModel:
        assert isinstance(params, EkfCvParams)
        return RelativeCv(params.accel_psd, self.mount, self.noise.speed_std_mps, self.noise.yaw_rate_std_rad)


class SingerEkfParams(GateParams):
    accel_std: float = Field(0.3, gt=0, description="sigma_a: the target's acceleration std, m/s^2")
    tau: float = Field(2.0, gt=0, description="correlation time of the acceleration, s")


class SingerEkf(GatedEkf):
    """Singer's correlated-acceleration model in Sigma_G, with gating (`singer_ekf`)."""

    Params = SingerEkfParams

    def make_model(self, params: GateParams) -> MotionModel:
        assert isinstance(params, SingerEkfParams)
        return SingerCa(params.accel_std, params.tau)
