"""Transition models for the velocity-state estimators (physics only: matrices, no filtering).

Both carry s = (x_D, y_D, u_x, u_y) with the target's global position first, and differ in what the
velocity part u means:
- `GlobalCv`: u is the target's velocity in Sigma_G (the textbook constant-velocity model).
- `RelativeCv`: u is ^T v_D, the velocity relative to the turntable, and the vehicle's odometry is
  a known input (the paper's Eq. 5): X' = X + dt [R_T u + omega J (X - P_B) + v_B e(theta)].
  When the UGV turns to follow the target, the prior turns with it.
Each is driven by white acceleration of PSD q in its own frame, discretised exactly for the
position/velocity pair (Q = q [[dt^3/3, dt^2/2], [dt^2/2, dt]]).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from runtime.estimator.base import Odometry
from runtime.geometry import TurntableMount, rotation

J90 = np.array([[0.0, -1.0], [1.0, 0.0]])  # d R(theta) / d theta = R(theta) @ J90


def _wna_blocks(q: float, dt: float, r: np.ndarray) -> np.ndarray:
    """Process covariance of white acceleration q, applied along the axes of rotation r."""
    qq = np.zeros((4, 4))
    qq[:2, :2] = np.eye(2) * q * dt**3 / 3.0
    qq[:2, 2:] = r * q * dt**2 / 2.0
    qq[2:, :2] = qq[:2, 2:].T
    qq[2:, 2:] = np.eye(2) * q * dt
    return qq


def _wna_axes(q: float, dt: float) -> np.ndarray:
    """`_wna_blocks(q, dt, I)` in one array construction (the IMM predicts with it every frame)."""
    pp, pv, vv = q * dt**3 / 3.0, q * dt**2 / 2.0, q * dt
    return np.array([[pp, 0.0, pv, 0.0], [0.0, pp, 0.0, pv], [pv, 0.0, vv, 0.0], [0.0, pv, 0.0, vv]])


class MotionModel(Protocol):
    dim: int

    def predict(
        self, s: np.ndarray, p: np.ndarray, dt: float, odom: Odometry
    ) -> tuple[np.ndarray, np.ndarray]:
        """State and covariance dt later (new arrays; the inputs are not mutated)."""
        ...

    def absolute_velocity(self, s: np.ndarray, odom: Odometry) -> np.ndarray: ...


@dataclass(frozen=True)
class GlobalCv:
    accel_psd: float
    dim = 4
    # Turn the velocity with the vehicle's measured yaw rate: a follower turns as its target does, so
    # the gyro is a low-noise prior on the target's turn rate (0 when the vehicle drives straight).
    follow_turn: bool = False

    def transition(self, dt: float, odom: Odometry) -> np.ndarray:
        """F: the same for every process noise, so the IMM's models share it."""
        turn = odom.yaw_rate * dt
        c, s = (math.cos(turn), math.sin(turn)) if self.follow_turn else (1.0, 0.0)
        return np.array([[1.0, 0.0, dt, 0.0], [0.0, 1.0, 0.0, dt], [0.0, 0.0, c, -s], [0.0, 0.0, s, c]])

    def process_noise(self, dt: float) -> np.ndarray:
        return _wna_axes(self.accel_psd, dt)

    def predict(
        self, s: np.ndarray, p: np.ndarray, dt: float, odom: Odometry
    ) -> tuple[np.ndarray, np.ndarray]:
        f = self.transition(dt, odom)
        return f @ s, f @ p @ f.T + self.process_noise(dt)

    def absolute_velocity(self, s: np.ndarray, odom: Odometry) -> np.ndarray:
        return s[2:].copy()


@dataclass(frozen=True)
class RelativeCv:
    accel_psd: float
    dim = 4
    mount: TurntableMount
    speed_std: float = 0.0  # odometry speed error (xi_xB, xi_yB of Eq. 2), m/s
    yaw_rate_std: float = 0.0  # odometry yaw-rate error (xi_thetaB), rad/s

    def _parts(self, s: np.ndarray, odom: Odometry) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        pose = odom.pose
        r_t = rotation(pose.heading) @ rotation(self.mount.yaw)
        rel = s[:2] - pose.position
        v = (
            r_t @ s[2:]
            + odom.yaw_rate * (J90 @ rel)
            + odom.speed * np.array([np.cos(pose.heading), np.sin(pose.heading)])
        )
        return r_t, rel, v

    def predict(
        self, s: np.ndarray, p: np.ndarray, dt: float, odom: Odometry
    ) -> tuple[np.ndarray, np.ndarray]:
        r_t, rel, v = self._parts(s, odom)
        f = np.eye(4)
        f[:2, :2] += dt * odom.yaw_rate * J90
        f[:2, 2:] = dt * r_t
        qq = _wna_blocks(self.accel_psd, dt, r_t)
        big_l = dt * np.column_stack([np.eye(2), J90 @ rel])  # L of Eq. 9 for the odometry noise
        q_odom = np.diag([self.speed_std**2] * 2 + [self.yaw_rate_std**2])
        qq[:2, :2] += big_l @ q_odom @ big_l.T
        return np.concatenate([s[:2] + dt * v, s[2:]]), f @ p @ f.T + qq

    def absolute_velocity(self, s: np.ndarray, odom: Odometry) -> np.ndarray:
        return self._parts(s, odom)[2]


def _expm(a: np.ndarray) -> np.ndarray:
    """Matrix exponential by scaling and squaring of a Taylor series (small, well-scaled matrices)."""
    norm = float(np.abs(a).sum(axis=1).max())
    k = max(0, int(np.ceil(np.log2(norm))) + 1) if norm > 0.5 else 0
    m = a / 2.0**k
    out, term = np.eye(a.shape[0]), np.eye(a.shape[0])
    for i in range(1, 12):
        term = term @ m / i
        out = out + term
    for _ in range(k):
        out = out @ out
    return out


@dataclass(frozen=True)
class SingerCa:
    """Singer's model: s = (x, y, vx, vy, ax, ay) in Sigma_G, acceleration a Gauss-Markov process.

    a' = -a / tau + w, with w white of PSD 2 sigma_a^2 / tau, so the acceleration has standard
    deviation sigma_a and correlation time tau. A crosswind gust pushes the drone with an
    acceleration that persists for seconds: white acceleration (CV) forgets it at once, constant
    acceleration never does; Singer's model sits between. Discretised exactly: Van Loan over a step
    of at most `VAN_LOAN_MAX_TAUS` tau, doubled up to dt.
    """

    accel_std: float  # sigma_a, m/s^2
    tau: float  # correlation time, s
    dim = 6
    # The longest step Van Loan takes, in tau: its exponential holds exp(+h/tau) (the -A block)
    # beside an O(1) result and loses digits to the cancellation as h/tau grows. Q relative to an
    # integral of the model: ~5e-15 at 3 tau, 2e-9 at 20 tau; beyond ~36 tau it was no longer
    # positive semi-definite (min eigenvalue -7.8 at 40 tau, -4e19 at 80 tau), which max_dt >= 36 tau
    # (a short tau or a long max_dt) reached
    VAN_LOAN_MAX_TAUS = 4.0

    def _van_loan(self, h: float) -> tuple[np.ndarray, np.ndarray]:
        """One axis' F and (unsymmetrised) Q over h, both 3x3 (pos, vel, acc)."""
        a1 = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, -1.0 / self.tau]])
        q1 = np.zeros((3, 3))
        q1[2, 2] = 2.0 * self.accel_std**2 / self.tau
        big = np.zeros((6, 6))
        big[:3, :3] = -a1
        big[:3, 3:] = q1
        big[3:, 3:] = a1.T
        e = _expm(big * h)
        f1 = e[3:, 3:].T
        return f1, f1 @ e[:3, 3:]

    def _discrete(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        # Past VAN_LOAN_MAX_TAUS, Van Loan over dt / 2^k, then doubled k times: the noise of
        # [0, 2h] is that of [h, 2h] plus that of [0, h] carried over h, Q(2h) = F(h) Q(h) F(h)^T +
        # Q(h), exact and a sum of PSD terms: nothing cancels, whatever dt (a gap is bounded only
        # by max_dt, which has no upper bound). At dt <= 4 tau this is Van Loan's single step
        ratio = dt / (self.VAN_LOAN_MAX_TAUS * self.tau)
        k = math.ceil(math.log2(ratio)) if ratio > 1.0 else 0
        f1, qd1 = self._van_loan(dt / 2.0**k)
        for _ in range(k):
            qd1 = f1 @ qd1 @ f1.T + qd1
            f1 = f1 @ f1
        # One axis' (pos, vel, acc) blocks, applied to x and y alike: state order (x, y, vx, vy, ax, ay).
        return np.kron(f1, np.eye(2)), np.kron(0.5 * (qd1 + qd1.T), np.eye(2))

    def predict(
        self, s: np.ndarray, p: np.ndarray, dt: float, odom: Odometry
    ) -> tuple[np.ndarray, np.ndarray]:
        f, q = self._discrete(dt)
        return f @ s, f @ p @ f.T + q

    def absolute_velocity(self, s: np.ndarray, odom: Odometry) -> np.ndarray:
        return s[2:4].copy()
