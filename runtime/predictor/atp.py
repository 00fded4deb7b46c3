"""Adaptive Trajectory Prediction, ATP (paper Sec. III-B, Eq. 10-19).

Per call, on the newest N_L estimates L_M (Eq. 10):

1. Fit a polynomial of order M to L_M (Eq. 11) and score the disturbance J_LM from its residuals
   (Eq. 12): J = sqrt(sum_i (H + r_i^2) / (H + k - N_L - i)); the denominators run from H-1
   (oldest) down to H-N_L (newest), so H must exceed N_L.
2. Roll two motion models forward from the newest estimate k0 with step dt (Eq. 15):
   CLAV (Eq. 13: speed v and turn rate omega fitted on L_M) and CV (Eq. 14: the velocity observed
   at the mirrored past time k0 - (k - k0)).
3. Keep anchors every N_p/N_x steps up to N_p (Eq. 16-17) and blend the two anchor sets with the
   weights ((J_max - J)/(J_max - J_min), (J - J_min)/(J_max - J_min)), J clipped (Eq. 18).
4. Fit one polynomial through L_M and the anchors (Eq. 19) and evaluate it at the query times.

Decisions on the paper's ambiguities (docs/predictors.md): the fits are x(t), y(t) against time
by default (fit="time"; Eq. 11's literal y(x) is fit="y_of_x"), J uses the Euclidean residual of
the time fit in units of `residual_unit_m`, J is clipped before weighting, the CV velocity is the
literal mirrored one (cv_velocity="latest" holds the newest velocity instead).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import Field, model_validator

from runtime.config import Frozen
from runtime.predictor import atp_kernel
from runtime.predictor.base import Forecast, History
from runtime.predictor.common import (
    SAME_STAMP_S,
    Output,
    PredictorBase,
    TurnState,
    clav_recursion,
    clean_query,
    cv_recursion,
    fit_poly,
    fit_poly_vander,
    turn_from_velocity,
)


class ATPParams(Frozen):
    """Parameters of ATP; symbols are the paper's (Sec. III-B)."""

    n_l: int = Field(20, ge=2, le=500, description="N_L: estimates in the window L_M (Eq. 10), points")
    order: int = Field(2, ge=1, le=6, description="M: order of the window fit (Eq. 11), dimensionless")
    final_order: int | None = Field(
        None, ge=1, le=6, description="order of the final fit through L_M and anchors (Eq. 19); None: M"
    )
    h: float | None = Field(
        None, description="H of Eq. 12 (dimensionless), must exceed N_L; None: N_L + 1 (steepest valid)"
    )
    residual_unit_m: float = Field(
        0.01, gt=0.0, description="unit of the residuals r_i in Eq. 12 (m); J depends on it through H + r^2"
    )
    j_min: float | None = Field(
        None,
        gt=0.0,
        description="J_min of Eq. 18 (dimensionless); None: the J of a perfect fit, sqrt(sum H/d_i)",
    )
    j_max: float = Field(
        14.0, gt=0.0, description="J_max of Eq. 18 (dimensionless): J at or above it is all CV"
    )
    clip_j: bool = Field(
        True, description="clip J into [J_min, J_max] before Eq. 18 (False: literal, weights may leave [0,1])"
    )
    n_p: int = Field(
        30, ge=1, le=1000, description="N_p: recursion steps over the prediction horizon (Eq. 16), steps"
    )
    n_x: int = Field(
        6, ge=1, le=1000, description="N_x: interval coefficient, an anchor every N_p/N_x steps (Eq. 16)"
    )
    dt: float = Field(0.1, gt=0.0, le=1.0, description="step of the CLAV/CV recursions (Eq. 15), s")
    fit: Literal["time", "y_of_x"] = Field(
        "time", description="Eq. 11/19 fit: x(t), y(t) against time, or the literal y(x)"
    )
    cv_velocity: Literal["mirrored", "latest"] = Field(
        "mirrored", description="Eq. 14 velocity: literal mirrored past k0-(k-k0), or the newest one held"
    )
    origin: Literal["estimate", "fit"] = Field(
        "estimate", description="recursion start: the newest estimate (literal) or the window fit at k0"
    )
    omega_max: float = Field(1.5, gt=0.0, description="bound on the fitted turn rate of CLAV, rad/s")
    min_x_span_m: float = Field(
        0.05, ge=0.0, description="fit='y_of_x' only: below this x extent of L_M, y(x) is ill-posed (m)"
    )

    @property
    def h_eff(self) -> float:
        return float(self.n_l + 1) if self.h is None else float(self.h)

    @property
    def j_min_eff(self) -> float:
        return j_floor(self.n_l, self.h_eff) if self.j_min is None else float(self.j_min)

    @model_validator(mode="after")
    def _consistent(self) -> ATPParams:
        if self.h_eff <= self.n_l:
            raise ValueError(f"H ({self.h_eff}) must exceed N_L ({self.n_l}): Eq. 12 divides by H - N_L")
        if self.n_p % self.n_x:
            raise ValueError(f"N_p ({self.n_p}) must be a multiple of N_x ({self.n_x}) (Eq. 16)")
        if self.j_max <= self.j_min_eff:
            raise ValueError(f"J_max ({self.j_max}) must exceed J_min ({self.j_min_eff:.4g})")
        return self


def j_denominators(n: int, n_l: int, h: float) -> np.ndarray:
    """H + k - N_L - i of Eq. 12 for the newest n of N_L points, oldest first: ..., H-N_L+1, H-N_L."""
    return h - n_l + np.arange(n - 1, -1, -1, dtype=float)


def j_floor(n_l: int, h: float) -> float:
    """The J of a window that the polynomial fits exactly: Eq. 12 with every residual 0."""
    return float(np.sqrt(np.sum(h / j_denominators(n_l, n_l, h))))


def j_score(residuals_m: np.ndarray, n_l: int, h: float, unit_m: float) -> float:
    """Eq. 12 on residuals (m) of the newest len(residuals) points, oldest first."""
    r = np.asarray(residuals_m, dtype=float) / unit_m
    d = j_denominators(r.size, n_l, h)
    return float(np.sqrt(np.sum((h + r * r) / d)))


def blend_weights(j: float, j_min: float, j_max: float, clip: bool = True) -> tuple[float, float]:
    """Eq. 18: (CLAV, CV) weights, J clipped into [J_min, J_max] first unless clip=False."""
    if clip:
        j = min(max(j, j_min), j_max)
    span = j_max - j_min
    return (j_max - j) / span, (j - j_min) / span


def mirrored_times(window_start: float, dt: float, n_steps: int) -> np.ndarray:
    """Times (relative to k0 = 0) whose velocity drives CV step k0+j -> k0+j+1: k0 - j dt.

    Clamped to the window start: L_M holds no velocity older than that, and extrapolating a fit
    backwards is exactly the instability ATP exists to avoid.
    """
    return np.maximum(-dt * np.arange(n_steps), window_start)


@dataclass(frozen=True)
class ATPSteps:
    """The intermediate results of one ATP call, for tests, plots and diagnostics (Fig. 5)."""

    j_score: float  # J_LM (Eq. 12), unclipped
    weights: tuple[float, float]  # (CLAV, CV), Eq. 18
    anchor_t: np.ndarray  # (N_x + 1,) anchor times relative to k0, s
    clav: np.ndarray  # (N_x + 1, 2) CLAV anchors (Eq. 13, 17)
    cv: np.ndarray  # (N_x + 1, 2) CV anchors (Eq. 14, 17)
    anchors: np.ndarray  # (N_x + 1, 2) blended anchors (Eq. 18)
    speed: float  # CLAV's v, m/s
    heading: float  # CLAV's theta at k0, rad
    omega: float  # CLAV's omega, rad/s
    mode: str  # the fit actually used: "time" or "y_of_x"
    notes: tuple[str, ...]  # warm-up and degradations; empty when ATP ran as configured


class ATP(PredictorBase):
    """The paper's ATP; see the module docstring for the steps and docs/predictors.md for the choices.

    The shipped configuration (fit="time", orders up to atp_kernel.MAX_ORDER: normal equations)
    runs as compiled kernels (runtime/predictor/atp_kernel.py). The y(x) fit and higher orders
    (lstsq) stay on numpy (`_steps_numpy`, `_predict_numpy`), which also takes the inputs the
    kernels refuse: a singular Gram matrix (numpy's solve raised, lstsq took over) and an
    overflow (numpy decides which points are lost, as before).
    """

    Params = ATPParams
    min_points = 2

    def __init__(self, params: ATPParams | None = None) -> None:
        super().__init__(params)
        p: ATPParams = self.params  # type: ignore[assignment]
        self._n_l = p.n_l
        self._h = p.h_eff
        self._j_min = p.j_min_eff
        stride = p.n_p // p.n_x
        self._anchor_idx = np.arange(0, p.n_p + 1, stride)
        self._anchor_t = self._anchor_idx * p.dt
        self._final_order = p.order if p.final_order is None else p.final_order
        # Eq. 12's weights 1 / (H + k - N_L - i) for the full window, newest last, and its
        # H sum(1/d) term for each window length n <= N_L (index n).
        self._inv_d = 1.0 / j_denominators(p.n_l, p.n_l, self._h)
        self._h_sums = np.array([0.0] + [self._h * self._inv_d[-n:].sum() for n in range(1, p.n_l + 1)])
        self._mirrored = -p.dt * np.arange(p.n_p)
        self._compiled = p.fit == "time" and max(p.order, self._final_order) <= atp_kernel.MAX_ORDER
        if self._compiled:
            self._icfg, self._fcfg = atp_kernel.config(
                order=p.order,
                final_order=self._final_order,
                n_p=p.n_p,
                stride=stride,
                cv_mirrored=p.cv_velocity == "mirrored",
                origin_fit=p.origin == "fit",
                clip_j=p.clip_j,
                dt=p.dt,
                residual_unit_m=p.residual_unit_m,
                j_min=self._j_min,
                j_max=p.j_max,
                omega_max=p.omega_max,
                same_stamp_s=SAME_STAMP_S,
            )
            atp_kernel.compile_kernels()

    def _warm_up_note(self, n: int) -> tuple[str, ...]:
        return (f"warm-up: {n} of N_L={self._n_l} estimates",) if n < self._n_l else ()

    def _window(self, tr: np.ndarray, xy: np.ndarray) -> tuple[int, np.ndarray, np.ndarray]:
        """The newest min(N_L, n) estimates as the kernels take them: C-contiguous and writable
        (a read-only or strided array would be a new signature for numba to compile)."""
        n = min(tr.size, self._n_l)
        tw, pw = tr[-n:], xy[-n:]
        if not (tw.flags.c_contiguous and tw.flags.writeable):
            tw = np.array(tw, dtype=float, order="C")
        if not (pw.flags.c_contiguous and pw.flags.writeable):
            pw = np.array(pw, dtype=float, order="C")
        return n, tw, pw

    def predict(self, history: History, query_t: np.ndarray) -> Forecast:
        """PredictorBase.predict, its common case (a clean history, finite query times) in one
        compiled call (atp_kernel.atp_predict), anything else through the template."""
        if self._compiled and atp_kernel.JIT:
            q = clean_query(query_t)
            try:
                out, j, w0, w1, n, status = atp_kernel.atp_predict(
                    history.t, history.xy, q, self._inv_d, self._h_sums, self._icfg, self._fcfg
                )
            except (TypeError, np.linalg.LinAlgError):  # arrays of an uncompiled type; a singular fit
                status = atp_kernel.REFUSED
            if status == atp_kernel.OK:
                notes = self._warm_up_note(n)
                return Forecast(q, out, ok=not notes, reason="; ".join(notes), j_score=j, weights=(w0, w1))
        return super().predict(history, query_t)

    def steps(self, tr: np.ndarray, xy: np.ndarray) -> ATPSteps:
        """Eq. 10-18 on clean estimates (times relative to the newest, increasing; finite)."""
        if self._compiled and tr.size >= 2:
            n, tw, pw = self._window(tr, xy)
            try:
                j, w0, w1, speed, heading, omega, clav, cv, anchors, status = atp_kernel.atp_steps(
                    tw, pw, self._inv_d, self._h_sums[n], self._icfg, self._fcfg
                )
            except np.linalg.LinAlgError:
                status = atp_kernel.REFUSED
            if status == atp_kernel.OK:
                notes = self._warm_up_note(n)
                return ATPSteps(
                    j, (w0, w1), self._anchor_t, clav, cv, anchors, speed, heading, omega, "time", notes
                )
        return self._steps_numpy(tr, xy)

    def _predict(self, tr: np.ndarray, xy: np.ndarray, qr: np.ndarray) -> Output:
        if self._compiled:  # the template calls with >= min_points = 2 estimates
            n, tw, pw = self._window(tr, xy)
            try:
                out, j, w0, w1, status = atp_kernel.atp_forecast(
                    tw, pw, qr, self._inv_d, self._h_sums[n], self._icfg, self._fcfg
                )
            except np.linalg.LinAlgError:  # a singular or non-finite Gram matrix
                status = atp_kernel.REFUSED
            if status == atp_kernel.OK:
                notes = self._warm_up_note(n)
                return Output(out, ok=not notes, reason="; ".join(notes), j_score=j, weights=(w0, w1))
        return self._predict_numpy(tr, xy, qr)

    def _steps_numpy(self, tr: np.ndarray, xy: np.ndarray) -> ATPSteps:
        """`steps` in numpy, for what the kernels do not take (see the class docstring)."""
        p: ATPParams = self.params  # type: ignore[assignment]
        n = min(tr.size, p.n_l)
        tw, pw = tr[-n:], xy[-n:]
        notes = list(self._warm_up_note(n))
        mode = p.fit
        if mode == "y_of_x" and float(np.ptp(pw[:, 0])) < p.min_x_span_m:
            # y(x) has no solution when x barely changes (motion along y); degrade to the time
            # fit rather than return a curve from a singular system.
            notes.append(f"y(x) ill-posed (x span {np.ptp(pw[:, 0]):.3g} m): time fit used")
            mode = "time"

        # Eq. 11: the window fit. The time fit also drives both recursions in either mode: a path
        # y(x) carries no timing, so v, omega and the CV velocities can only come from x(t), y(t).
        tfit, v = fit_poly_vander(tw, pw, p.order, ascending=True)  # clean_history sorted the stamps
        if mode == "time":
            d = pw - v @ tfit.coef  # tfit(tw), from the matrix the fit was solved with
            r2 = d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]
        else:
            yfit = fit_poly(pw[:, 0], pw[:, 1], p.order, s0=float(pw[-1, 0]))
            r2 = (pw[:, 1] - yfit(pw[:, 0])[:, 0]) ** 2
        # Eq. 12 with precomputed 1/d: sqrt(sum (H + r^2) / d).
        j = math.sqrt(self._h_sums[n] + float(r2 @ self._inv_d[-n:]) / p.residual_unit_m**2)
        weights = blend_weights(j, self._j_min, p.j_max, p.clip_j)

        # Eq. 13-17: recursions from k0, anchors every N_p/N_x steps.
        origin = pw[-1] if p.origin == "estimate" else tfit(np.zeros(1))[0]
        speed, heading, omega = turn_from_velocity(tw, tfit.derivative_from(v), p.omega_max)
        clav = clav_recursion(TurnState(origin, heading, speed, omega), p.dt, p.n_p)[self._anchor_idx]
        if p.cv_velocity == "mirrored":
            # mirrored_times(tw[0], dt, N_p), its -j dt precomputed
            vel = tfit.derivative(np.maximum(self._mirrored, float(tw[0])))
        else:
            vel = np.repeat(tfit.derivative(np.zeros(1)), p.n_p, axis=0)
        cv = cv_recursion(origin, vel, p.dt)[self._anchor_idx]
        anchors = weights[0] * clav + weights[1] * cv  # Eq. 18
        return ATPSteps(
            j, weights, self._anchor_t, clav, cv, anchors, speed, heading, omega, mode, tuple(notes)
        )

    def _predict_numpy(self, tr: np.ndarray, xy: np.ndarray, qr: np.ndarray) -> Output:
        """`_predict` in numpy, for what the kernels do not take (see the class docstring)."""
        st = self._steps_numpy(tr, xy)
        n = min(tr.size, self._n_l)
        # Eq. 19: one fit through the history window and the anchors.
        t_all = np.concatenate((tr[-n:], st.anchor_t))
        p_all = np.concatenate((xy[-n:], st.anchors))
        # The window (times <= 0, increasing) then the anchors (0 s upwards): t_all is sorted.
        out = fit_poly_vander(t_all, p_all, self._final_order, ascending=True)[0](qr)
        if st.mode == "y_of_x":
            path = fit_poly(p_all[:, 0], p_all[:, 1], self._final_order, s0=float(st.anchors[0, 0]))
            out = np.column_stack((out[:, 0], path(out[:, 0])[:, 0]))
        return Output(
            out, ok=not st.notes, reason="; ".join(st.notes), j_score=st.j_score, weights=st.weights
        )
