"""The vehicle-model seam of the MPC: error dynamics about a reference, linearized and discretized.

A model gives its state dimension, which states are the lateral and heading errors, how to build
the initial error state from the measured vehicle, and the discrete matrices at a linearisation
point:

    x_{k+1} = A_k x_k + B_k u_k + W_k,   u_k the commanded front steering angle (rear = -u_k)

`discretize(v, curvature, dt)` is vectorized: v and curvature broadcast to a batch shape S and the
result is A (*S, n, n), B (*S, n), W (*S, n), so the MPC discretizes its whole horizon in one call
(the kinematic model's is a compiled kernel, mpc_kernel.discretize_kinematic, which the MPC calls
on its buffers directly).
The errors are taken relative to a reference point that moves along the path at the vehicle's
speed (lateral error left of the path positive, heading error = vehicle heading - path heading).

Two models:
- `KinematicErrorModel` (default): Eq. 2 about the path, with the steering servo's first-order lag
  as a state. x = [e_y, e_theta, delta]:
      e_y' = v sin(e_theta),  e_theta' = 2 v tan(delta) / L - v kappa,  delta' = (u - delta) / tau
  linearized at e = 0, delta = delta_r = atan(kappa L / 2) (the steering that drives the path's
  curvature), discretized exactly (zero-order hold, closed form: the matrix is triangular).
- `DynamicErrorModel`: Eq. 8 about the path (Rajamani's lateral error dynamics, for the
  counter-phase rear axle), x = [e_y, e_y', e_theta, e_theta', delta] at the CG, linearized at the
  reference's steady turn (delta_r = atan(kappa L / 2)); discretized exactly (matrix exponential
  per distinct speed and curvature: the tyre modes are stiff at low speed). It holds the lateral
  velocity, so it takes the body's heading error, not the course's.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from runtime.controller.base import VehicleState
from runtime.controller.mpc.mpc_kernel import discretize_kinematic
from runtime.vehicle.params import VehicleParams

# The steering lag is a state; a servo with no lag is modelled with this tiny one.
MIN_TAU = 1e-3


class ErrorModel(Protocol):
    nx: int
    state_names: tuple[str, ...]
    heading_index: int
    steer_index: int
    lateral_row: np.ndarray  # (nx,): lateral error of the reference point (mid-wheelbase) = row @ x
    # True if the state holds the lateral velocity: the initial heading error is then the body's;
    # a model without it is given the course's (heading + sideslip, MpcParams.use_course).
    has_sideslip: bool

    def discretize(
        self,
        v: np.ndarray | float,
        curvature: np.ndarray | float,
        dt: float,
        out: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...

    def initial_state(
        self, lateral: float, heading_error: float, curvature: float, state: VehicleState
    ) -> np.ndarray: ...

    def feedforward(self, curvature: np.ndarray) -> np.ndarray: ...


class KinematicErrorModel:
    """Eq. 2 about the reference path with a first-order steering lag; see the module doc."""

    nx = 3
    state_names = ("e_y", "e_theta", "delta")
    heading_index = 1
    steer_index = 2
    has_sideslip = False

    def __init__(self, wheelbase: float, steer_tau: float, max_steer: float) -> None:
        self.wheelbase = float(wheelbase)
        self.tau = max(float(steer_tau), MIN_TAU)
        self.max_steer = float(max_steer)
        self.lateral_row = np.array([1.0, 0.0, 0.0])

    @classmethod
    def from_vehicle(cls, p: VehicleParams) -> KinematicErrorModel:
        return cls(p.geometry.wheelbase, p.steering.tau, p.steering.max_angle)

    def feedforward(self, curvature: np.ndarray) -> np.ndarray:
        """delta_r: the steering whose Eq. 2 curvature 2 tan(delta) / L equals the path's."""
        return np.clip(
            np.arctan(0.5 * self.wheelbase * np.asarray(curvature)), -self.max_steer, self.max_steer
        )

    def continuous(self, x: np.ndarray, u: float, v: float, curvature: float) -> np.ndarray:
        """The nonlinear error dynamics that `discretize` linearizes (for tests and docs)."""
        _, e_th, delta = x
        return np.array(
            [
                v * np.sin(e_th),
                2.0 * v * np.tan(delta) / self.wheelbase - v * curvature,
                (u - delta) / self.tau,
            ]
        )

    def discretize(
        self,
        v: np.ndarray | float,
        curvature: np.ndarray | float,
        dt: float,
        out: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """`out`: (A, B, W) buffers of the result's shapes, written in full: the MPC's horizon,
        every step, without allocating. Compiled (runtime.controller.mpc.mpc_kernel): it runs
        every control step."""
        v = np.asarray(v, dtype=float)
        kappa = np.asarray(curvature, dtype=float)
        if v.shape != kappa.shape:
            v, kappa = np.broadcast_arrays(v, kappa)
        if out is None:
            shape = v.shape
            out = (np.empty((*shape, 3, 3)), np.empty((*shape, 3)), np.empty((*shape, 3)))
        A, B, W = out
        views = all(x.flags.c_contiguous for x in out)  # then reshape gives views of the buffers
        if views:
            flat = (A.reshape(-1, 3, 3), B.reshape(-1, 3), W.reshape(-1, 3))
        else:  # written back below
            flat = (np.empty((v.size, 3, 3)), np.empty((v.size, 3)), np.empty((v.size, 3)))
        discretize_kinematic(
            np.ascontiguousarray(v).reshape(-1),
            np.ascontiguousarray(kappa).reshape(-1),
            float(dt),
            self.wheelbase,
            self.tau,
            self.max_steer,
            *flat,
        )
        if not views:
            for x, y in zip(out, flat, strict=True):
                x[...] = y.reshape(x.shape)
        return A, B, W

    def initial_state(
        self, lateral: float, heading_error: float, curvature: float, state: VehicleState
    ) -> np.ndarray:
        return np.array([lateral, heading_error, state.steer])


# Entries of DynamicErrorModel's memo of matrix exponentials (11 x 11 each, ~1 kB): the speeds and
# curvatures a vehicle reaches, rounded, are a few thousand at most.
_EXPM_MEMO_SIZE = 20_000


class DynamicErrorModel:
    """Eq. 8 about the reference path (linear tyres, counter-phase rear steer); see the module doc.

    x = [e_y, e_y', e_theta, e_theta', delta] with e_y the CG's lateral error; the reference point
    (mid-wheelbase) is d = l_r - L/2 behind the CG, so its lateral error is e_y - d e_theta.
    Speeds below `min_speed` are raised to it: Eq. 8 divides by the speed.

    The simulator's Eq. 8 takes the slip angles from the wheels' velocity directions (atan2) and
    resolves each lateral force by its wheel's angle (runtime/vehicle/models.py), so its steady
    turn is Eq. 2's, 2 v tan(delta) / L. This model is its Jacobian about the reference's steady
    turn (e = 0: the CG on the path without sideslip, r = v kappa, delta = delta_r =
    atan(kappa L / 2)), not about a straight line: the small-angle form, linear in delta and
    kappa, predicted 8.5 % less yaw rate than the vehicle makes at the 0.5 rad lock (drifting
    outwards).
    The tyre terms then depend on kappa (the wheels' velocity angles atan(l kappa) and cos(delta_r)
    scale them), so a matrix exponential is taken per distinct (speed, curvature), both rounded.
    """

    nx = 5
    state_names = ("e_y", "e_y_rate", "e_theta", "e_theta_rate", "delta")
    SPEED_QUANTUM = 0.05  # m/s: speeds this close share one matrix exponential
    CURVATURE_QUANTUM = 0.01  # 1/m: so do curvatures this close (the affine term takes the exact one)
    heading_index = 2
    steer_index = 4
    # The lateral velocity is a state: the initial heading error is the body's, not the course's
    # (the course would count the sideslip twice).
    has_sideslip = True

    def __init__(self, p: VehicleParams, min_speed: float = 0.3) -> None:
        g, t = p.geometry, p.tyres
        self.wheelbase = g.wheelbase
        self.l_f, self.l_r = g.l_f, g.l_r
        self.k_f, self.k_r = 2.0 * t.c_cf, 2.0 * t.c_cr
        self.m, self.i_z = p.inertia.mass, p.inertia.i_z
        self.tau = max(p.steering.tau, MIN_TAU)
        self.max_steer = p.steering.max_angle
        self.min_speed = float(min_speed)
        self.d = g.cg_ahead_of_mid
        self.lateral_row = np.array([1.0, 0.0, -self.d, 0.0, 0.0])
        # The matrix exponentials already taken, by (dt, rounded speed, rounded curvature): a
        # horizon's points took up to 30 of them a step, and the same points recur from step to
        # step (the MPC's step p50 / p99 1.97 / 2.71 ms without, 0.81 / 2.20 with; the kinematic
        # model's 0.22 / 0.29, the same run).
        self._expm_memo: dict[tuple[float, float, float], np.ndarray] = {}

    @classmethod
    def from_vehicle(cls, p: VehicleParams) -> DynamicErrorModel:
        return cls(p)

    def feedforward(self, curvature: np.ndarray) -> np.ndarray:
        """delta_r: the steady-turn steering at low lateral acceleration, Eq. 2's atan(kappa L / 2)
        (also the linearisation point). The speed-dependent understeer term is left to the
        feedback (it vanishes for a neutral-steer vehicle)."""
        return np.clip(
            np.arctan(0.5 * self.wheelbase * np.asarray(curvature)), -self.max_steer, self.max_steer
        )

    def continuous_matrices(
        self, v: np.ndarray, curvature: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """A_c, B_c, W_c: the Jacobian of the error dynamics at the reference's steady turn and the
        affine term that makes A_c x + B_c u + W_c exact there (first order about it)."""
        v, kappa = np.broadcast_arrays(np.asarray(v, dtype=float), np.asarray(curvature, dtype=float))
        v = np.maximum(v, self.min_speed)
        kf, kr, lf, lr, m, iz = self.k_f, self.k_r, self.l_f, self.l_r, self.m, self.i_z
        # Error kinematics (small error angles): v_y = e_y' - v e_theta, r = e_theta' + v kappa;
        #   alpha_f = delta - atan2(v_y + l_f r, v),  alpha_r = -delta - atan2(v_y - l_r r, v)
        #   e_y''     = -v^2 kappa + (F_yf + F_yr) cos(delta) / m
        #   e_theta'' = (l_f F_yf - l_r F_yr) cos(delta) / I_z
        # At the reference the wheels' velocity angles are atan(l_f kappa) and -atan(l_r kappa);
        # d atan2(y, v) / dy there is cos^2 of that angle over v (c_f, c_r below).
        delta0 = self.feedforward(kappa)
        c_f = 1.0 / (1.0 + (lf * kappa) ** 2)
        c_r = 1.0 / (1.0 + (lr * kappa) ** 2)
        f0 = kf * (delta0 - np.arctan(lf * kappa))  # the axle forces at the linearisation point
        r0 = kr * (-delta0 + np.arctan(lr * kappa))
        cos0, sin0 = np.cos(delta0), np.sin(delta0)
        shape = v.shape
        A = np.zeros((*shape, 5, 5))
        A[..., 0, 1] = 1.0
        A[..., 1, 1] = -cos0 * (kf * c_f + kr * c_r) / (m * v)
        A[..., 1, 2] = cos0 * (kf * c_f + kr * c_r) / m
        A[..., 1, 3] = cos0 * (-lf * kf * c_f + lr * kr * c_r) / (m * v)
        A[..., 1, 4] = (cos0 * (kf - kr) - sin0 * (f0 + r0)) / m
        A[..., 2, 3] = 1.0
        A[..., 3, 1] = cos0 * (-lf * kf * c_f + lr * kr * c_r) / (iz * v)
        A[..., 3, 2] = cos0 * (lf * kf * c_f - lr * kr * c_r) / iz
        A[..., 3, 3] = -cos0 * (lf * lf * kf * c_f + lr * lr * kr * c_r) / (iz * v)
        A[..., 3, 4] = (cos0 * (lf * kf + lr * kr) - sin0 * (lf * f0 - lr * r0)) / iz
        A[..., 4, 4] = -1.0 / self.tau
        B = np.zeros((*shape, 5))
        B[..., 4] = 1.0 / self.tau
        W = np.zeros((*shape, 5))
        W[..., 1] = -v * v * kappa + cos0 * (f0 + r0) / m - A[..., 1, 4] * delta0
        W[..., 3] = cos0 * (lf * f0 - lr * r0) / iz - A[..., 3, 4] * delta0
        return A, B, W

    def discretize(
        self,
        v: np.ndarray | float,
        curvature: np.ndarray | float,
        dt: float,
        out: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Exact zero-order hold. The tyre modes (~ -4 C / (m v)) are far faster than a control
        period, where a bilinear transform would turn them into ringing discrete poles; the matrix
        exponential is computed once per distinct (speed, curvature) (rounded to SPEED_QUANTUM and
        CURVATURE_QUANTUM) and kept for the steps after; the affine term is taken at the exact
        curvature."""
        from scipy.linalg import expm  # only this (optional) model needs scipy

        v = np.asarray(v, dtype=float)
        kappa = np.asarray(curvature, dtype=float)
        if v.shape != kappa.shape:
            v, kappa = np.broadcast_arrays(v, kappa)
        q = np.maximum(np.round(v / self.SPEED_QUANTUM) * self.SPEED_QUANTUM, self.min_speed)
        qk = np.round(kappa / self.CURVATURE_QUANTUM) * self.CURVATURE_QUANTUM
        points, inverse = np.unique(np.stack([q.ravel(), qk.ravel()], axis=1), axis=0, return_inverse=True)
        keys = [(float(dt), float(a), float(b)) for a, b in points]
        missing = [i for i, key in enumerate(keys) if key not in self._expm_memo]
        if missing:
            if len(self._expm_memo) + len(missing) > _EXPM_MEMO_SIZE:
                self._expm_memo.clear()  # a bound, never reached at a vehicle's speeds and curvatures
            A_c, B_c, _ = self.continuous_matrices(points[missing, 0], points[missing, 1])
            # [[A, B, I], [0, 0, 0]] -> [[Phi, Gamma B, Gamma], ...], Gamma = int_0^dt exp(A s) ds.
            M = np.zeros((len(missing), 11, 11))
            M[:, :5, :5] = A_c
            M[:, :5, 5] = B_c
            M[:, :5, 6:] = np.eye(5)
            for i, e in zip(missing, expm(M * dt), strict=True):
                self._expm_memo[keys[i]] = e
        E = np.stack([self._expm_memo[key] for key in keys])
        inverse = inverse.reshape(q.shape)
        _, _, W_c = self.continuous_matrices(q, kappa)
        A = E[inverse, :5, :5]
        B = E[inverse, :5, 5]
        W = np.einsum("...ij,...j->...i", E[inverse, :5, 6:], W_c)
        if out is not None:  # the seam's buffers (this model allocates its own anyway)
            out[0][...], out[1][...], out[2][...] = A, B, W
            return out
        return A, B, W

    def initial_state(
        self, lateral: float, heading_error: float, curvature: float, state: VehicleState
    ) -> np.ndarray:
        v = max(state.speed, self.min_speed)
        e_y_cg = lateral + self.d * heading_error
        v_cg = state.lateral_speed + state.yaw_rate * self.d
        return np.array(
            [
                e_y_cg,
                v_cg + v * heading_error,
                heading_error,
                state.yaw_rate - v * curvature,
                state.steer,
            ]
        )


def make_error_model(name: str, p: VehicleParams) -> ErrorModel:
    """'kinematic' or 'dynamic' (the pydantic params restrict the name)."""
    if name == "dynamic":
        return DynamicErrorModel.from_vehicle(p)
    return KinematicErrorModel.from_vehicle(p)
