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
  counter-phase rear axle), x = [e_y, e_y', e_theta, e_theta', delta] at the CG; discretized
  exactly (matrix exponential per distinct speed: the tyre modes are stiff at low speed).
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


class DynamicErrorModel:
    """Eq. 8 about the reference path (linear tyres, counter-phase rear steer); see the module doc.

    x = [e_y, e_y', e_theta, e_theta', delta] with e_y the CG's lateral error; the reference point
    (mid-wheelbase) is d = l_r - L/2 behind the CG, so its lateral error is e_y - d e_theta.
    Speeds below `min_speed` are raised to it: Eq. 8 divides by the speed.
    """

    nx = 5
    state_names = ("e_y", "e_y_rate", "e_theta", "e_theta_rate", "delta")
    SPEED_QUANTUM = 0.05  # m/s: speeds this close share one matrix exponential
    heading_index = 2
    steer_index = 4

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

    @classmethod
    def from_vehicle(cls, p: VehicleParams) -> DynamicErrorModel:
        return cls(p)

    def feedforward(self, curvature: np.ndarray) -> np.ndarray:
        """Steady-state steering on a curve: kinematic part plus the understeer term of Eq. 8."""
        kappa = np.asarray(curvature)
        # Steady state of Eq. 8 with counter-phase steer: delta = kappa L / 2 + K_us v^2 kappa; the
        # speed-dependent term is left to the feedback (it vanishes for a neutral-steer vehicle).
        return np.clip(0.5 * self.wheelbase * kappa, -self.max_steer, self.max_steer)

    def continuous_matrices(
        self, v: np.ndarray, curvature: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """A_c, B_c, W_c of the linear error dynamics (exact in the tyres' linear range)."""
        v, kappa = np.broadcast_arrays(np.asarray(v, dtype=float), np.asarray(curvature, dtype=float))
        v = np.maximum(v, self.min_speed)
        kf, kr, lf, lr, m, iz = self.k_f, self.k_r, self.l_f, self.l_r, self.m, self.i_z
        shape = v.shape
        A = np.zeros((*shape, 5, 5))
        # alpha_f = delta - e_y'/v + e_theta - l_f e_theta'/v - l_f kappa
        # alpha_r = -delta - e_y'/v + e_theta + l_r e_theta'/v + l_r kappa
        # e_y''     = -v^2 kappa + (kf alpha_f + kr alpha_r) / m
        # e_theta'' = (lf kf alpha_f - lr kr alpha_r) / iz
        A[..., 0, 1] = 1.0
        A[..., 1, 1] = -(kf + kr) / (m * v)
        A[..., 1, 2] = (kf + kr) / m
        A[..., 1, 3] = (-lf * kf + lr * kr) / (m * v)
        A[..., 1, 4] = (kf - kr) / m
        A[..., 2, 3] = 1.0
        A[..., 3, 1] = -(lf * kf - lr * kr) / (iz * v)
        A[..., 3, 2] = (lf * kf - lr * kr) / iz
        A[..., 3, 3] = -(lf * lf * kf + lr * lr * kr) / (iz * v)
        A[..., 3, 4] = (lf * kf + lr * kr) / iz
        A[..., 4, 4] = -1.0 / self.tau
        B = np.zeros((*shape, 5))
        B[..., 4] = 1.0 / self.tau
        W = np.zeros((*shape, 5))
        W[..., 1] = -v * v * kappa + (-kf * lf * kappa + kr * lr * kappa) / m
        W[..., 3] = (-lf * lf * kf * kappa - lr * lr * kr * kappa) / iz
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
        exponential is computed once per distinct speed (speeds rounded to SPEED_QUANTUM), the
        curvature only enters the affine term."""
        from scipy.linalg import expm  # only this (optional) model needs scipy

        v = np.asarray(v, dtype=float)
        kappa = np.asarray(curvature, dtype=float)
        if v.shape != kappa.shape:
            v, kappa = np.broadcast_arrays(v, kappa)
        q = np.maximum(np.round(v / self.SPEED_QUANTUM) * self.SPEED_QUANTUM, self.min_speed)
        speeds, inverse = np.unique(q, return_inverse=True)
        A_c, B_c, _ = self.continuous_matrices(speeds, np.zeros_like(speeds))
        # [[A, B, I], [0, 0, 0]] -> [[Phi, Gamma B, Gamma], ...], Gamma = int_0^dt exp(A s) ds.
        M = np.zeros((len(speeds), 11, 11))
        M[:, :5, :5] = A_c
        M[:, :5, 5] = B_c
        M[:, :5, 6:] = np.eye(5)
        E = expm(M * dt)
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
