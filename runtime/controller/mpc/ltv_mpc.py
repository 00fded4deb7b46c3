"""Lateral LTV-MPC (paper Eq. 20) with the longitudinal position-speed cascade.

Every control step (docs/control.md, "LTV-MPC"):

1. reference: the forecast as a path (arc length, heading, curvature); the vehicle's foot point on
   it gives the lateral error e_y and the heading error e_theta (for the kinematic model the
   course's, i.e. heading plus the measured sideslip, when moving: `use_course`; the dynamic
   model holds the lateral velocity and takes the body's);
2. speed: the cascade gives the speed command; the horizon's speed plan v_k approaches it with the
   ECU's time constant, and the reference point advances s_k = s_0 + sum v_j dt along the path;
3. linearize: the error model is discretized at (v_k, kappa(s_k)) for k = 0..N_p-1 (linear
   time-varying along the predicted reference); beyond `trust_horizon` seconds the reference is
   taken straight (kappa = 0), if set;
4. condense: with u_k = u_prev + sum_{j<=min(k, N_c-1)} du_j (incremental form, inputs held after
   the control horizon), the stacked states are X = X_free + M dU, from the lifted recursion
   X_k = A_{k-1} X_{k-1} + R_k;
5. QP over z = [dU (N_c), eps]:
       min  sum_k q_y e_y,k^2 + q_th e_theta,k^2 (x q_T at k = N_p) + r_du |dU|^2 + r_u |U - U_ff|^2
            + rho eps^2 + rho_1 eps
       s.t. u_min <= u_prev + T_c dU <= u_max              (steering bounds, hard)
            -du_max <= du_j <= du_max                       (increment bounds = rate limit x dt, hard)
            -c - eps <= e_y,k <= c + eps,  eps >= 0         (soft lateral corridor)
   which is always feasible (dU = 0 with a large enough eps);
6. apply the first increment: u = u_prev + du_0 (Eq. 20's u_ang(t) = u_ang(t-1) + du(t)).

Steps 2-5 and the reference's geometry run as compiled kernels (mpc_kernel, reference_kernel,
cascade_kernel: one control step is ~60 small-array operations, each a cold numpy call path at
10-20 Hz otherwise), loaded when the controller is constructed.

Beyond Eq. 20, on by default: a lateral error larger than `approach_heading` x the horizon's
distance is planned with that much (the linear model's e_y' = v e_theta does not saturate, and
asked to close a larger gap within the horizon the plan turned the vehicle past 90 deg to the path;
docs/control.md "A gap beyond the horizon's reach"); and a vehicle facing away from the path's
direction is planned to turn round whichever way joins sooner, which may be the larger angle (the
wrapped heading error names the smaller one; `turn_round`, docs/control.md "Which way round").

Options beyond Eq. 20 (docs/control.md "Formulation"; off by default): the reference heading from
a chord (`heading_window`), the errors about a smooth nominal arc with the forecast's points as
offsets (`nominal = "arc"`), and an integrated curvature bias for a forecast that bends less than
the target (`curvature_gain`, offset-free MPC).

Fallback (never an exception): if the reference is unusable the vehicle brakes to a stop and holds
its steering (status "stop"). If the vehicle state is not finite (the speed then ramps down), or
the QP is invalid, fails, or the optional deadline is already missed before solving, the previous
plan's input for this step is used while that plan is at most N_c steps old, else the previous
command is held and the speed ramps down at the deceleration limit (status "fallback"); all are
counted in the diagnostics (`bad_states`, `qp_failures`, `qp_late`, `fallback`, `fallback_steps`)
and still obey the bounds.
"""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import replace
from typing import Literal

import numpy as np
from pydantic import Field, field_validator, model_validator

from runtime.config import Frozen
from runtime.controller import reference_kernel as rk
from runtime.controller.base import Command, ControlOutput, VehicleState, steering_memory
from runtime.controller.cascade import CascadeOutput, CascadeParams, SpeedCascade, forward_only, stands
from runtime.controller.mpc import mpc_kernel
from runtime.controller.mpc.qp import PiqpDenseSolver, PiqpSettings, QPProblem, QPResult, QPSolver
from runtime.controller.mpc.turn_round import TurnRound
from runtime.controller.mpc.vehicle_model import ErrorModel, KinematicErrorModel, make_error_model
from runtime.controller.reference import (
    Projection,
    ReferencePath,
    build_path,
    forecast_is_usable,
    load_kernels,
    project,
    state_is_usable,
    target_at,
)
from runtime.predictor.base import Forecast
from runtime.vehicle.params import VehicleParams, within_vehicle

# Shorter forecast paths carry no direction (a hovering target): drive straight at it instead.
MIN_PATH_M = 0.05
# Closer than this to a hovering target the vehicle just holds its steering.
ARRIVED_M = 0.15

FALLBACK_NONE, FALLBACK_PLAN, FALLBACK_HOLD = 0.0, 1.0, 2.0


class MpcParams(Frozen):
    dt: float = Field(0.05, gt=0, le=0.5, description="control period = prediction step, s (call at 1/dt)")
    horizon: int = Field(20, ge=2, le=200, description="N_p: prediction steps")
    control_horizon: int = Field(8, ge=1, le=50, description="N_c: free steering increments (then held)")
    model: Literal["kinematic", "dynamic"] = Field("kinematic", description="error model of the prediction")
    q_lateral: float = Field(50.0, ge=0, description="q_y: weight of e_y^2, 1/m^2")
    q_heading: float = Field(40.0, ge=0, description="q_theta: weight of e_theta^2, 1/rad^2")
    q_terminal: float = Field(1.0, ge=0, description="multiplier of both weights at the last step")
    weight_decay: float | None = Field(
        None,
        gt=0,
        description="time constant of the weights along the horizon, s (None: flat)",
    )
    r_increment: float = Field(10.0, gt=0, description="r_du: weight of du^2, 1/rad^2")
    r_steer: float = Field(0.0, ge=0, description="r_u: weight of (u - u_ff)^2, 1/rad^2")
    corridor: float = Field(0.2, gt=0, description="soft bound on |e_y| over the horizon, m")
    approach_heading: float | None = Field(
        1.0,
        gt=0,
        description="the lateral error the plan is given is at most this x the horizon's distance: a "
        "larger gap is closed at a mean heading error of at most this, rad, where the linear model's "
        "e_y' = v e_theta still holds (None: the whole error)",
    )
    turn_round: bool = Field(
        True,
        description="facing more than 90 deg off the path's direction behind a moving target, the plan "
        "turns round whichever way is estimated to join it sooner, and near dead behind the way the wheels "
        "point (runtime/controller/mpc/turn_round.py; false: always the smaller angle, as the wrapped "
        "heading error names it)",
    )
    corridor_stride: int = Field(
        2, ge=1, description="the corridor is imposed every this many steps (and at the end)"
    )
    slack_quadratic: float = Field(2.0e3, ge=0, description="rho: weight of eps^2")
    slack_linear: float = Field(2.0e2, ge=0, description="rho_1: weight of eps (exact penalty)")
    max_steer: float | None = Field(
        None, gt=0, description="steering bound, rad (None, or above the vehicle's: the vehicle's)"
    )
    max_steer_rate: float | None = Field(
        None,
        gt=0,
        description="increment bound / dt, rad/s (None, or above the vehicle's steering rate limit: the"
        " vehicle's)",
    )
    min_speed: float = Field(0.3, gt=0, description="speed floor of the linearisation, m/s")
    curvature_window: float = Field(
        0.0,
        ge=0,
        description="arc length over which the reference's curvature is measured, m (0: neighbours)",
    )
    trust_horizon: float | None = Field(
        None,
        gt=0,
        description="beyond this look-ahead (s) the reference is taken straight: the far forecast "
        "is the least sure (None: the whole forecast)",
    )
    nominal: Literal["path", "arc"] = Field(
        "path",
        description="what the error states are measured about: the forecast's polyline ('path', Eq. 20's "
        "form) or a smooth arc through the foot point, the forecast's points entering as offsets ('arc')",
    )
    heading_window: float = Field(
        0.0,
        ge=0,
        description="the reference heading at the foot point is the chord's over this arc length "
        "around it, m (0: the local segment's)",
    )
    curvature_gain: float = Field(
        0.0,
        ge=0,
        description="k_i: the reference's curvature bias is integrated from the lateral error, "
        "d' = -k_i e_y, 1/(m^2 s) (0: off; see `curvature_bias_max`)",
    )
    curvature_error_clip: float | None = Field(
        None,
        gt=0,
        description="the lateral error integrated into the bias is clipped to +-this, m (None: not)",
    )
    curvature_error_gate: float | None = Field(
        None,
        gt=0,
        description="the bias is not integrated while |e_y| exceeds this, m: a gust's excursion, "
        "not a curve's steady offset (None: always)",
    )
    curvature_tail_gate: float | None = Field(
        None,
        gt=0,
        description="the bias is integrated only while the reference's low-passed tail curvature "
        "(`tail_curvature_tau`) is at least this in magnitude, 1/m: a curve persists over seconds, a "
        "gust's wobble averages out; below it the bias decays over tail_curvature_tau (None: always)",
    )
    tail_curvature_tau: float | None = Field(
        None,
        gt=0,
        description="beyond the trust horizon the reference bends with the forecasts' curvature over "
        "the trusted part, low-passed with this time constant (s): a curve persists, a gust's wobble "
        "averages out (None: straight)",
    )
    curvature_bias_max: float = Field(
        0.15, gt=0, description="anti-windup bound of the integrated curvature bias, 1/m"
    )
    use_course: bool = Field(
        True,
        description="heading error from the course (heading + sideslip at the reference point) when "
        "moving; the kinematic model only (the dynamic one has the lateral velocity as a state)",
    )
    deadline_ms: float | None = Field(
        None, gt=0, description="skip the solve if the build already took this long (None: never; lockstep)"
    )
    solver: PiqpSettings = Field(default_factory=PiqpSettings)
    cascade: CascadeParams = Field(default_factory=CascadeParams)

    @field_validator("cascade")
    @classmethod
    def _forward_only(cls, cascade: CascadeParams) -> CascadeParams:
        # The MPC does not reverse: the speed plan is floored at +min_speed (the linearisation's
        # speed) and the error models are written for forward motion, so a reversing vehicle would
        # be predicted to drive forwards and steered the wrong way.
        return forward_only(cascade, "the MPC", "its prediction assumes forward motion")

    @model_validator(mode="after")
    def _horizons(self) -> MpcParams:
        if self.control_horizon > self.horizon:
            raise ValueError(f"control_horizon {self.control_horizon} exceeds horizon {self.horizon}")
        if self.curvature_tail_gate is not None and (
            self.tail_curvature_tau is None or self.trust_horizon is None
        ):
            # The tail curvature is 0 without both: the gate would never open
            raise ValueError("curvature_tail_gate needs tail_curvature_tau and trust_horizon")
        return self


class LtvMpcController:
    """`step(state, forecast)` at 1/dt; see the module doc. One QP solver for the controller's life."""

    Params = MpcParams

    def __init__(
        self,
        params: MpcParams,
        vehicle: VehicleParams,
        *,
        solver: QPSolver | None = None,
        model: ErrorModel | None = None,
    ) -> None:
        self.params = params
        self.vehicle = vehicle
        self.model: ErrorModel = model or make_error_model(params.model, vehicle)
        self.solver: QPSolver = solver or PiqpDenseSolver(params.solver)
        self.cascade = SpeedCascade(params.cascade, vehicle, params.dt)
        # The vehicle file's limits bind (`within_vehicle`, as the cascade's)
        self.max_steer = within_vehicle(vehicle.steering.max_angle, params.max_steer)
        rate = within_vehicle(vehicle.steering.max_rate, params.max_steer_rate)
        self.max_increment = rate * params.dt
        self.max_curvature = vehicle.max_curvature
        # Which way round to turn a vehicle facing away (`turn_round`): its turn at the lock at the
        # speed the cascade's turn bound allows there; a lateral gap closed at the plan's own
        # approach heading (at most 90 deg).
        self.turn_round: TurnRound | None = (
            TurnRound(
                radius=0.5 * vehicle.geometry.wheelbase / math.tan(self.max_steer),
                turn_speed=self.cascade.turn_speed_limit(self.max_steer),
                max_speed=self.cascade.max_speed,
                max_steer=self.max_steer,
                steer_rate=rate,
                max_lateral_accel=vehicle.drive.max_lateral_accel,
                approach_heading=min(params.approach_heading or 0.5 * math.pi, 0.5 * math.pi),
                min_target_speed=params.cascade.direction_speed,
            )
            if params.turn_round
            else None
        )
        self._precompute()
        self.qp_failures = 0
        self.late_solves = 0
        self.bad_states = 0
        self.reset()
        self._load_kernels()

    # -- structure, built once -------------------------------------------------------------------

    def _precompute(self) -> None:
        p, n = self.params, self.model.nx
        N, Nc = p.horizon, p.control_horizon
        self.N, self.Nc, self.n = N, Nc, n
        # U = u_prev 1 + T dU: input k accumulates increments 0..min(k, N_c - 1).
        k = np.arange(N)[:, None]
        j = np.arange(Nc)[None, :]
        self.T = (j <= k).astype(float)
        self.Tc = self.T[:Nc]
        self._learns_curvature = p.curvature_gain > 0.0
        # Speed plan: first-order approach to the command with the ECU's time constant.
        t_mid = (np.arange(N) + 0.5) * p.dt
        self.decay = np.exp(-t_mid / self.vehicle.drive.speed_tau)
        # t_mid increases: the untrusted steps are a tail, zeroed as a slice (not a boolean mask).
        self._straight_from = (
            N if p.trust_horizon is None else int(np.searchsorted(t_mid, p.trust_horizon, side="right"))
        )
        # Weights of the stacked outputs [e_y,1..N ; e_theta,1..N] (square roots: Z = sqrt(Q) Y).
        profile = (
            np.ones(N) if p.weight_decay is None else np.exp(-(np.arange(N) + 1) * p.dt / p.weight_decay)
        )
        qy = p.q_lateral * profile
        qh = p.q_heading * profile
        qy[-1] *= p.q_terminal
        qh[-1] *= p.q_terminal
        self.sqrt_q = np.sqrt(np.concatenate([qy, qh]))
        self._sqrt_q_col = self.sqrt_q[:, None]
        self.H_const = p.r_increment * np.eye(Nc) + p.r_steer * (self.T.T @ self.T)
        # Steps where the soft corridor is imposed (every corridor_stride-th and the last).
        ks = np.arange(p.corridor_stride - 1, N, p.corridor_stride)
        if ks[-1] != N - 1:
            ks = np.append(ks, N - 1)
        self.corridor_steps = ks
        nc = len(ks)
        self.nc = nc
        # QP buffers. Rows: N_c steering bounds, then nc lower and nc upper corridor rows.
        nz, m = Nc + 1, Nc + 2 * nc
        self.P = np.zeros((nz, nz))
        self.P[Nc, Nc] = 2.0 * p.slack_quadratic
        self.c = np.zeros(nz)
        self.c[Nc] = p.slack_linear
        self.G = np.zeros((m, nz), order="F")
        self.G[:Nc, :Nc] = self.Tc
        self.G[Nc : Nc + nc, Nc] = 1.0
        self.G[Nc + nc :, Nc] = -1.0
        self.h_l = np.full(m, -np.inf)
        self.h_u = np.full(m, np.inf)
        self.x_l = np.concatenate([np.full(Nc, -self.max_increment), [0.0]])
        self.x_u = np.concatenate([np.full(Nc, self.max_increment), [np.inf]])
        # The problem refers to the buffers, which every step rewrites: one object for the life.
        self._qp = QPProblem(
            P=self.P, c=self.c, G=self.G, h_l=self.h_l, h_u=self.h_u, x_l=self.x_l, x_u=self.x_u
        )
        self.R = np.zeros((N, n, 1 + Nc))
        # The horizon's linearisation points and discretization (A, B, W), written every step.
        self._plan_v, self._advance, self._kappa = np.empty(N), np.empty(N), np.empty(N)
        self._abw = (np.zeros((N, n, n)), np.zeros((N, n)), np.zeros((N, n)))
        self._Z = np.empty((2 * N, 1 + Nc))  # weighted outputs [sqrt(q_y) e_y ; sqrt(q_th) e_theta]
        self._none = np.empty(0)  # no offsets, no feed-forward
        # The shipped configuration runs steps 2-5 in one kernel (`kinematic_qp`), its arguments
        # after the step's own in this order; the other options piece by piece (`_horizon_qp`).
        self._fused: tuple[object, ...] | None = None
        self._x0 = np.empty(3)  # the fused kernel's initial state: its e_y is the one planned with
        self._approach = math.inf if p.approach_heading is None else float(p.approach_heading)
        self._fused_tail: tuple[object, ...] = ()  # after the steering bound, which each step gives
        if isinstance(self.model, KinematicErrorModel) and p.nominal == "path" and p.r_steer == 0.0:
            m = self.model
            self._fused = (
                self.decay,
                float(p.dt),
                float(p.min_speed),
                self._straight_from,
                self._plan_v,
                self._advance,
                self._kappa,
                m.wheelbase,
                m.tau,
                m.max_steer,
                *self._abw,
                self._x0,
                self.T,
                self.R,
                self.sqrt_q,
                self.corridor_steps,
                float(p.corridor),
                self._approach,
            )
            self._fused_tail = (self.H_const, self._Z, self.P, self.c, self.G, self.h_l, self.h_u)
        # The lateral output is usually one state: read directly then (-1: the row's contraction).
        row = self.model.lateral_row
        nz_idx = np.flatnonzero(row)
        self._lateral_index = int(nz_idx[0]) if len(nz_idx) == 1 and row[nz_idx[0]] == 1.0 else -1

    def _load_kernels(self) -> None:
        """Compile or load (numba's cache) the step's kernels now, not on the first real step: one
        step's build on a straight dummy path (the buffers it writes are rewritten every step)."""
        load_kernels()
        path = build_path(Forecast(t=np.array([0.0, 1.0]), xy=np.array([[0.0, 0.0], [1.0, 0.0]])), 1.0)
        assert path is not None
        self._build(VehicleState(0.0, 0.0, 0.05, 0.0, 1.0, 0.0), path, 1.0, 0.0)
        self.reset()  # the build may have integrated the curvature bias

    def reset(self) -> None:
        """Forget the steering memory, the plan and the integrators (the QP solver is kept)."""
        self._u_prev: float | None = None
        self._plan: list[float] | None = None  # the inputs of the last plan's N_c increments
        self._plan_age = 0
        self._fallback_steps = 0
        self._curvature_bias = 0.0
        self._tail = 0.0
        self._t_prev: float | None = None  # the previous step's time
        self._increment = self.max_increment  # this step's bound on the applied increment
        self._pressing = False  # the last plan pressed on the turn's steering bound (`step`)
        self.cascade.reset()

    # -- the control step ------------------------------------------------------------------------

    def step(self, state: VehicleState, reference: Forecast) -> ControlOutput:
        t0 = time.perf_counter()
        self._increment = self._increment_bound(state.t)
        u_prev = self._u_prev if self._u_prev is not None else steering_memory(state.steer)
        u_prev = min(max(u_prev, -self.max_steer), self.max_steer)
        if forecast_is_usable(reference):
            return self._stop(state, u_prev, t0)
        if state_is_usable(state):
            return self._bad_state(state, u_prev, t0)
        speed_before = self.cascade.previous_command
        # The lateral acceleration limit from both sides (runtime/controller/cascade.py): the speed
        # for the steering (measured, or the last command), and the steering for the speed
        # (commanded or measured, the larger): a turn grows only as the speed comes down. The
        # bound never unwinds the steering held (the QP stays feasible: increments from u_prev);
        # a plan pressing on it asks for the speed of one increment more, so that the speed comes
        # down as far as the turn wants (3.2 m/s^2 turning round with the speed's bound alone).
        wanted = max(abs(state.steer), abs(u_prev))
        if self._pressing:
            wanted = min(wanted + self.max_increment, self.max_steer)
        casc = self.cascade.step(state, reference, steer=wanted)
        bound = self._steer_bound(max(casc.speed, state.speed), u_prev)
        diag: dict[str, float] = {
            "along_track_error": casc.along_error,
            "speed_setpoint": casc.setpoint,
            "speed_command": casc.speed,
            "target_speed": casc.target_speed,
        }
        if stands(casc.speed, state.speed):
            # Standing and told to stand (runtime/controller/cascade.py `stands`): the plan's
            # steering would follow the forecast's noise at rest. Hold the angle; no solve.
            self._remember(u_prev, None)
            self._pressing = False
            diag["standing"] = 1.0
            diag.update(self._timing(t0, None))
            return ControlOutput(Command(casc.speed, u_prev), "ok", diag)
        path = build_path(reference, self.max_curvature, self.params.curvature_window)
        if path is None or path.length < MIN_PATH_M:
            path = self._path_to_target(state, reference)
            diag["reference_degenerate"] = 1.0
            if path is None:  # at the hovering target: nothing to steer for
                self._remember(u_prev, None)
                diag.update(self._timing(t0, None))
                return ControlOutput(Command(casc.speed, u_prev), "ok", diag)

        problem, info = self._build(state, path, casc.speed, u_prev, bound, casc)
        cost_free = info.pop("cost_free")  # the constant part of the cost, for the objective
        diag.update(info)
        late = (
            self.params.deadline_ms is not None and (time.perf_counter() - t0) * 1e3 > self.params.deadline_ms
        )
        if late:
            self.late_solves += 1
            result = QPResult(status="late", reason="deadline passed before the solve")
        else:
            result = self.solver.solve(problem)

        if result.ok:
            assert result.x is not None
            du = result.x[: self.Nc]
            u = self._bounded(u_prev + float(du[0]), bound)
            if self._increment < self.max_increment:  # sooner than a period: the QP bounds a period
                u = min(max(u, u_prev - self._increment), u_prev + self._increment)
            # The plan's inputs while the increments last (a fallback reads no further): the
            # running sums in Python, since T @ du costs ~40 us on a cold tick (docs/latency.md).
            self._remember(u, list(itertools.accumulate(du.tolist(), initial=u_prev))[1:])
            self._fallback_steps = 0
            status, fallback = "ok", FALLBACK_NONE
            diag["slack"] = float(result.x[self.Nc])
            diag["qp_objective"] = result.objective + cost_free
        else:
            self.qp_failures += 1
            u, fallback = self._fallback_input(u_prev, bound)
            self._fallback_steps += 1
            status = "fallback"
            if fallback == FALLBACK_HOLD:
                # No plan left: the steering is held, not steered, so the vehicle brakes rather
                # than drive on at the cascade's speed (with the QP failing for good it circled
                # on its last angle at up to 2.5 m/s). A solve that succeeds again sets off anew.
                self.cascade.withdraw(speed_before)
                speed = self.cascade.hold(state)
                casc = replace(casc, speed=speed)
                diag["speed_command"] = speed
        diag.update(
            {
                "steer_increment": u - u_prev,
                "qp_ok": 1.0 if result.ok else 0.0,
                "qp_iterations": float(result.iterations),
                "qp_failures": float(self.qp_failures),
                "qp_late": float(self.late_solves),
                "fallback": fallback,
                "fallback_steps": float(self._fallback_steps),
            }
        )
        diag.update(self._timing(t0, result))
        return ControlOutput(Command(casc.speed, u), status, diag)

    # -- pieces ----------------------------------------------------------------------------------

    def _build(
        self,
        state: VehicleState,
        path: ReferencePath,
        speed_cmd: float,
        u_prev: float,
        bound: float | None = None,
        target: CascadeOutput | None = None,
    ) -> tuple[QPProblem, dict[str, float]]:
        """The step's QP; `bound`: its steering bound (at most max_steer, at least |u_prev|;
        None: max_steer); `target`: the step's cascade output, where the target is (for which way
        round to turn, `turn_round`; None: the smaller angle)."""
        bound = self.max_steer if bound is None else bound
        p = self.params
        proj = project(path, state.x, state.y)
        heading = state.heading
        if p.use_course and not self.model.has_sideslip and state.speed > p.min_speed:
            # The lateral error grows with the direction of the velocity, not of the body: on a
            # real (slipping) vehicle the two differ by the sideslip angle, which the kinematic
            # model does not have. Using the course keeps its prediction unbiased in a curve.
            # The dynamic model holds the lateral velocity itself (e_y' = v_y + v e_theta): given
            # the course too, it would count the sideslip twice.
            heading += math.atan2(state.lateral_speed, state.speed)
        ref_heading = proj.heading
        if p.heading_window > 0.0:
            ref_heading = self._chord_heading(path, proj.s, proj.heading)
        e_th0 = math.remainder(heading - ref_heading, 2.0 * math.pi)
        # Horizon: speed plan, the reference point's progress, the linearisation points.
        bias = self._missed_curvature(proj.lateral, state.speed) if self._learns_curvature else 0.0
        tail = self._tail_curvature(path, proj.s, state.speed)
        if self._fused is not None:
            cost_free = mpc_kernel.kinematic_qp(
                proj.s,
                float(state.speed),
                float(speed_cmd),
                bias,
                tail,
                proj.lateral,
                self._heading_to_plan(e_th0, proj.lateral, u_prev, target),
                float(state.steer),
                float(u_prev),
                path.s,
                path.curvature,
                *self._fused,
                float(bound),
                *self._fused_tail,
            )
            measured, planned = proj.lateral, float(self._x0[0])
            heading_planned = float(self._x0[1])
        else:
            e_th0, measured, planned, heading_planned, cost_free = self._horizon_qp(
                state, path, proj, heading, e_th0, bias, tail, speed_cmd, u_prev, bound, target
            )
        kappa = self._kappa
        info = {
            "lateral_error": proj.lateral,
            "heading_error": e_th0,
            "curvature": float(kappa[0]),
            "cost_free": cost_free,
        }
        # A gap beyond the horizon's reach was planned with less (`approach_heading`): the linear
        # model's e_y' = v e_theta does not saturate as v sin(e_theta) does, so to close 5-7 m
        # within a horizon of 2.2 m (1.5 s at the lateral limit's 1.48 m/s at the lock) the plan
        # asked for a heading error of 2-3 rad and turned the vehicle past 90 deg to the path,
        # which it then unwound at 2-2.5 m/s, where the lateral limit allows 0.19-0.27 rad
        # (docs/control.md "Rejoining"). Reported only then: the paper's runs never see it.
        if abs(planned) < abs(measured):
            info["lateral_planned"] = planned
        # Turned round the other way than the wrapped heading error names (`turn_round`): the larger
        # angle towards a path metres off, or near dead behind the way the wheels point. Reported
        # only then, as lateral_planned: the paper's runs never see it.
        if heading_planned != e_th0 and heading_planned == heading_planned:
            info["heading_planned"] = heading_planned
        if self._learns_curvature:  # only then: the diagnostics of the MPC without it are unchanged
            info["curvature_bias"] = bias
        # NaN/inf anywhere (a corrupt state) is caught by the solver seam's validation.
        return self._qp, info

    def _horizon_qp(
        self,
        state: VehicleState,
        path: ReferencePath,
        proj: Projection,
        course: float,
        e_th0: float,
        bias: float,
        tail: float,
        speed_cmd: float,
        u_prev: float,
        bound: float,
        target: CascadeOutput | None,
    ) -> tuple[float, float, float, float, float]:
        """Steps 2-5 piece by piece: the options that `mpc_kernel.kinematic_qp` leaves out (the
        dynamic model, nominal = "arc", r_steer > 0). Returns (e_theta0 and the lateral error
        measured about the nominal, the lateral and heading errors planned with, the free cost)."""
        p = self.params
        arc = p.nominal == "arc"
        v_lin, advance, kappa = self._plan_v, self._advance, self._kappa
        mpc_kernel.speed_plan(
            proj.s,
            float(state.speed),
            float(speed_cmd),
            self.decay,
            p.dt,
            p.min_speed,
            path.s,
            path.curvature,
            self._straight_from,
            0.0 if arc else bias,
            tail,
            v_lin,
            advance,
            kappa,
        )
        lateral0, offsets = proj.lateral, self._none
        if arc:  # numpy: an option, off by default
            lateral0, e_th0, offsets = self._arc_offsets(path, proj.s, course, state, advance, kappa)
            if bias != 0.0:
                # The missed curvature bends the reference points, not the nominal (which only
                # carries the linearisation): an arc's offset grows as b s^2 / 2.
                ahead = advance.cumsum()
                offsets += 0.5 * bias * ahead * ahead
        planned = mpc_kernel.planned_lateral(lateral0, advance, self._approach)
        heading_planned = self._heading_to_plan(e_th0, lateral0, u_prev, target)
        A, B, W = self._abw
        if isinstance(self.model, KinematicErrorModel):  # its kernel straight on the buffers
            m = self.model
            mpc_kernel.discretize_kinematic(v_lin, kappa, p.dt, m.wheelbase, m.tau, m.max_steer, A, B, W)
        else:
            self.model.discretize(v_lin, kappa, p.dt, out=self._abw)
        x0 = self.model.initial_state(planned, heading_planned, float(kappa[0]), state)
        u_ff = self.model.feedforward(kappa) if p.r_steer > 0 else self._none
        cost_free = mpc_kernel.qp_build(
            A,
            B,
            W,
            np.ascontiguousarray(x0, dtype=float),
            float(u_prev),
            self.T,
            self.R,
            self.model.lateral_row,
            self._lateral_index,
            self.model.heading_index,
            self.sqrt_q,
            offsets,
            self.corridor_steps,
            p.corridor,
            bound,
            self.H_const,
            p.r_steer,
            u_ff,
            self._Z,
            self.P,
            self.c,
            self.G,
            self.h_l,
            self.h_u,
        )
        return e_th0, lateral0, planned, heading_planned, cost_free

    def _arc_offsets(
        self,
        path: ReferencePath,
        s0: float,
        course: float,
        state: VehicleState,
        advance: np.ndarray,
        kappa: np.ndarray,
    ) -> tuple[float, float, np.ndarray]:
        """(e_y0, e_theta0, offsets) about a smooth nominal arc (`nominal = "arc"`).

        The nominal starts at the foot point with the chord's heading (`_chord_heading`) and turns
        with the horizon's (windowed, possibly straightened) curvature: the error model is exact
        about it, and the forecast's point-to-point wobble, which about the polyline enters the
        initial heading error and the model's curvature, enters only as the reference points'
        signed offsets from the arc (n_k . (r_k - c_k) at the end of each step)."""
        h0 = self._chord_heading(path, s0, path.heading_at(s0))
        p0 = path.point(s0)
        e_y0 = -math.sin(h0) * (state.x - p0[0]) + math.cos(h0) * (state.y - p0[1])
        e_th0 = math.remainder(course - h0, 2.0 * math.pi)
        dh = kappa * advance
        h_end = h0 + dh.cumsum()
        h_mid = h_end - 0.5 * dh
        c = np.empty((len(advance), 2))
        (advance * np.cos(h_mid)).cumsum(out=c[:, 0])
        (advance * np.sin(h_mid)).cumsum(out=c[:, 1])
        c += p0
        r = path.points(s0 + advance.cumsum())
        d = r - c
        offsets = np.cos(h_end) * d[:, 1] - np.sin(h_end) * d[:, 0]
        return e_y0, e_th0, offsets

    def _heading_to_plan(
        self, heading_error: float, lateral: float, u_prev: float, target: CascadeOutput | None
    ) -> float:
        """The heading error the plan is given: the measured one, or facing away from the path's
        direction the other way round (`turn_round`, runtime/controller/mpc/turn_round.py)."""
        if self.turn_round is None or target is None:
            return heading_error
        return self.turn_round.heading_error_to_plan(
            heading_error, lateral, target.along_error, target.target_speed, u_prev
        )

    def _chord_heading(self, path: ReferencePath, s: float, local: float) -> float:
        """The path's direction at s from the chord over `heading_window` (on `local`'s branch).

        The forecast's points are 0.1 s apart, 10 cm at 1 m/s: the target's 1-2 Hz wobble of a few
        millimetres turns a segment's direction by several degrees, and an initial heading error
        of 0.07 rad puts the prediction 2 cm off after 0.25 s (measured with the true future as
        the forecast). The chord over a window averages that. Near the path's ends the window is
        moved inside the path (before its start the path is only a straight extension) and the
        heading carried from the chord's middle to s with the curvature there: exact on a circle."""
        half = 0.5 * max(self.params.heading_window, MIN_PATH_M)
        centre = min(max(s, half), path.length - half) if path.length > 2.0 * half else 0.5 * path.length
        (x0, y0), (x1, y1) = path.points(np.array([centre - half, centre + half])).tolist()
        kappa = float(path.curvature_at(np.array([0.5 * (s + centre)]))[0])
        chord = math.atan2(y1 - y0, x1 - x0) + kappa * (s - centre)
        return local + math.remainder(chord - local, 2.0 * math.pi)

    def _tail_curvature(self, path: ReferencePath, s0: float, speed: float) -> float:
        """The curvature the reference keeps beyond the trust horizon: 0, or the path's curvature
        in the middle of each forecast's trusted stretch, low-passed over `tail_curvature_tau`."""
        p = self.params
        if p.tail_curvature_tau is None or p.trust_horizon is None:
            return 0.0
        end = s0 + max(speed, p.min_speed) * p.trust_horizon
        now = rk.interp(0.5 * (s0 + end), path.s, path.curvature)  # np.interp's arithmetic, compiled
        if now == now:  # a NaN path is the seam's to catch, not the filter's to keep
            self._tail += min(1.0, p.dt / p.tail_curvature_tau) * (now - self._tail)
        return self._tail

    def _missed_curvature(self, lateral: float, speed: float) -> float:
        """The curvature the forecast misses, integrated from the lateral error (offset-free MPC).

        A forecast that bends less than the target's path (ATP in paper.toml's curve: the truth
        is ~4 cm inside its path 0.5 s ahead, ~9 cm 1 s ahead) makes each new forecast start
        inside the last one's straighter extension: the path turns faster than its own curvature
        says, and a path follower that trusts that curvature sits outside it in steady state
        (6 cm on the curve). b' = -k_i e_y (bounded, anti-windup) is the disturbance state of an
        offset-free MPC; it is integrated only while moving (a standing vehicle does not turn)."""
        p = self.params
        if speed > p.min_speed:
            if p.curvature_tail_gate is not None and abs(self._tail) < p.curvature_tail_gate:
                # No curve persists: a gust's excursion is not the forecast's missed curvature, and
                # a bias left from the last curve unwinds as the tail's own low-pass does
                assert p.tail_curvature_tau is not None  # the model's validator
                self._curvature_bias -= min(1.0, p.dt / p.tail_curvature_tau) * self._curvature_bias
                return self._curvature_bias
            if p.curvature_error_gate is not None and abs(lateral) > p.curvature_error_gate:
                return self._curvature_bias  # held: a gust's excursion, not the curve's offset
            if p.curvature_error_clip is not None:
                lateral = min(max(lateral, -p.curvature_error_clip), p.curvature_error_clip)
            b = self._curvature_bias - p.curvature_gain * lateral * p.dt
            self._curvature_bias = min(max(b, -p.curvature_bias_max), p.curvature_bias_max)
        return self._curvature_bias

    def _fallback_input(self, u_prev: float, bound: float) -> tuple[float, float]:
        """The previous plan's input for this step while it is fresh enough, else hold; within
        `bound`, this step's steering bound (at most max_steer, at least |u_prev|)."""
        self._plan_age += 1
        plan = self._plan
        if plan is not None and self._plan_age < self.Nc:
            u, kind = float(plan[self._plan_age]), FALLBACK_PLAN
        else:
            u, kind = u_prev, FALLBACK_HOLD
        # The plan was feasible when made; the bounds are applied again against the current memory.
        # The turn's bound too: the plan's was of its own speed, and played back while the speed
        # rose its inputs steered up to 0.04 rad beyond this step's (2.28 m/s^2 against 2).
        u = min(max(u, u_prev - self._increment), u_prev + self._increment)
        u = self._bounded(u, bound)
        self._u_prev = u
        return u, kind

    def _increment_bound(self, t: float) -> float:
        """The applied increment's bound for a step at `t`: the QP's per-period bound, scaled down
        when this step comes sooner than a period after the last (the distributed controller's
        phase-locked ticks may come a quarter period apart: the per-tick bound then commanded
        4.8 rad/s against the servo's 1.2). A time that is not after the last (a repeated call,
        a clock stepped back) says nothing of the elapsed time: the QP's bound."""
        prev, self._t_prev = self._t_prev, t if math.isfinite(t) else self._t_prev
        if prev is None or not math.isfinite(t):
            return self.max_increment
        gap = t - prev
        if gap <= 0.0 or gap >= self.params.dt * (1.0 - 1e-9):  # a period's float rounding is a period
            return self.max_increment
        return self.max_increment * gap / self.params.dt

    def _bad_state(self, state: VehicleState, u_prev: float, t0: float) -> ControlOutput:
        """A non-finite vehicle state: steer as on a QP failure, ramp the speed down."""
        self.bad_states += 1
        prev = self.cascade.previous_command
        speed = self.cascade.hold(replace(state, speed=prev if prev is not None else 0.0))
        # The turn's bound of the last command, which the speed ramps down from (the measured
        # speed is not to be trusted here).
        u, fallback = self._fallback_input(
            u_prev, self._steer_bound(prev if prev is not None else 0.0, u_prev)
        )
        self._fallback_steps += 1
        diag = {
            "speed_command": speed,
            "bad_states": float(self.bad_states),
            "qp_failures": float(self.qp_failures),
            "fallback": fallback,
            "fallback_steps": float(self._fallback_steps),
        }
        diag.update(self._timing(t0, None))
        return ControlOutput(Command(speed, u), "fallback", diag)

    def _steer_bound(self, speed: float, u_prev: float) -> float:
        """The step's steering bound: the turn's at `speed`, at most max_steer, and never below the
        angle held (the QP stays feasible: its increments start there)."""
        return max(min(self.max_steer, self.cascade.turn_steer_limit(speed)), abs(u_prev))

    def _bounded(self, u: float, bound: float) -> float:
        """`u` within +-bound, noting whether it presses on a turn's bound below max_steer (the next
        step's speed then reads one increment more: `step`)."""
        u = min(max(u, -bound), bound)
        self._pressing = bound < self.max_steer and abs(u) >= bound - 1e-6
        return u

    def _remember(self, u: float, plan: list[float] | None) -> None:
        self._u_prev = u
        self._plan = plan
        self._plan_age = 0

    def _stop(self, state: VehicleState, u_prev: float, t0: float) -> ControlOutput:
        speed = self.cascade.hold(state)
        self._u_prev = u_prev
        self._plan_age += 1  # the plan ages while no QP runs, so a later fallback cannot reuse it
        diag = {"speed_command": speed, "reference_ok": 0.0, "qp_failures": float(self.qp_failures)}
        diag.update(self._timing(t0, None))
        return ControlOutput(Command(speed, u_prev), "stop", diag)

    def _path_to_target(self, state: VehicleState, reference: Forecast) -> ReferencePath | None:
        """A straight path from the vehicle to a (nearly) stationary target; None when there."""
        gx, gy, _, _ = target_at(reference, state.t)
        if math.hypot(gx - state.x, gy - state.y) < ARRIVED_M:
            return None
        xy = np.array([[state.x, state.y], [gx, gy]])
        return build_path(Forecast(t=np.array([state.t, state.t + 1.0]), xy=xy), self.max_curvature)

    @staticmethod
    def _timing(t0: float, result: QPResult | None) -> dict[str, float]:
        out = {"mpc_step_ms": (time.perf_counter() - t0) * 1e3}
        if result is not None:
            out["qp_solve_ms"] = result.solve_time_s * 1e3
        return out


def condense(
    A: np.ndarray,
    B: np.ndarray,
    W: np.ndarray,
    x0: np.ndarray,
    u_prev: float,
    T: np.ndarray,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """Stacked predictions of x_{k+1} = A_k x_k + B_k u_k + W_k, u = u_prev + T dU, k = 0..N-1.

    Returns X (N, n, 1 + N_c): x_{k+1} = X[k, :, 0] + X[k, :, 1:] @ dU. `out` (same shape) is
    used as the work buffer when given (no allocation in the control loop). The step's own
    condensing runs inside `mpc_kernel.qp_build`; this is the same kernel on its own.
    """
    N, n = B.shape
    R = np.empty((N, n, 1 + T.shape[1])) if out is None else out
    f64 = np.ascontiguousarray
    return mpc_kernel.condense_into(f64(A), f64(B), f64(W), f64(x0, dtype=float), float(u_prev), f64(T), R)


def lifted_solve(A: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Solve X_0 = R_0, X_k = A_k X_{k-1} + R_k for all k (R, C-contiguous, is overwritten with X)."""
    return mpc_kernel.lifted_solve(np.ascontiguousarray(A), R)
