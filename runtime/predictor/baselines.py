"""The paper's baselines for Table II, plus a floor: poly5, kf, cv, clav, stationary.

Each is tunable for its own best (window, order, noise levels): a comparison with ATP is fair
only when every baseline has been searched over its grid (runtime.predictor.TUNING_GRID).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field

from runtime.config import Frozen
from runtime.predictor.common import Output, PredictorBase, TurnState, fit_poly, fit_turn, turn_closed_form


def _warmup(n: int, window: int) -> tuple[bool, str]:
    if n < window:
        return False, f"warm-up: {n} of {window} estimates"
    return True, ""


# ---------------------------------------------------------------------------------------------


class Poly5Params(Frozen):
    window: int = Field(20, ge=2, le=500, description="estimates in the fitted window, points")
    order: int = Field(
        5, ge=1, le=8, description="polynomial order of x(t) and y(t); 5 is the paper's quintic"
    )


class Poly5(PredictorBase):
    """Quintic fit of x(t), y(t) on the newest `window` estimates, extrapolated to the query times.

    x(t) = sum_{j<=5} a_j t^j, y(t) = sum_{j<=5} b_j t^j by least squares. Extrapolating a quintic
    amplifies every wiggle of the window by (horizon / window span)^5: under disturbance it is
    expected to be unstable (Table II). It is finite, though: the fit is done in scaled time.
    """

    Params = Poly5Params

    def _predict(self, tr: np.ndarray, xy: np.ndarray, qr: np.ndarray) -> Output:
        p: Poly5Params = self.params  # type: ignore[assignment]
        tw, pw = tr[-p.window :], xy[-p.window :]
        ok, reason = _warmup(tw.size, p.window)
        if tw.size < p.order + 1 and ok:
            ok, reason = False, f"{tw.size} estimates for order {p.order}: order reduced"
        return Output(fit_poly(tw, pw, p.order)(qr), ok=ok, reason=reason)


# ---------------------------------------------------------------------------------------------


class CVParams(Frozen):
    window: int = Field(10, ge=2, le=500, description="estimates in the fitted window, points")
    order: int = Field(
        1, ge=1, le=3, description="order of the window fit whose derivative at now is the velocity"
    )
    origin: Literal["fit", "estimate"] = Field(
        "fit", description="start of the extrapolation: the fit at now, or the newest estimate"
    )


class CV(PredictorBase):
    """Constant velocity: p(t) = p0 + v (t - t_k), v the slope of a fit of x(t), y(t) on the window.

    With order 1 this is the least-squares line through the window; order 2 takes the derivative
    at now of a quadratic (less lag in a turn, more noise).
    """

    Params = CVParams

    def _predict(self, tr: np.ndarray, xy: np.ndarray, qr: np.ndarray) -> Output:
        p: CVParams = self.params  # type: ignore[assignment]
        tw, pw = tr[-p.window :], xy[-p.window :]
        ok, reason = _warmup(tw.size, p.window)
        fit = fit_poly(tw, pw, p.order)
        zero = np.zeros(1)
        p0 = fit(zero)[0] if p.origin == "fit" else pw[-1]
        v = fit.derivative(zero)[0]
        return Output(p0 + qr[:, None] * v, ok=ok, reason=reason)


# ---------------------------------------------------------------------------------------------


class CLAVParams(Frozen):
    window: int = Field(20, ge=3, le=500, description="estimates in the fitted window, points")
    order: int = Field(
        2, ge=1, le=4, description="order of the x(t), y(t) fit that gives speed, heading, turn rate"
    )
    omega_max: float = Field(1.5, gt=0.0, description="bound on the fitted turn rate, rad/s")
    origin: Literal["fit", "estimate"] = Field(
        "fit", description="start of the extrapolation: the fit at now, or the newest estimate"
    )


class CLAV(PredictorBase):
    """Constant longitudinal and angular velocity (Eq. 13) fitted on a window, solved exactly.

    v = mean fitted speed on the window, omega = slope of the fitted heading, theta0 its value now;
    p(tau) = p0 + v tau sinc(omega tau / 2) [cos, sin](theta0 + omega tau / 2).
    """

    Params = CLAVParams
    min_points = 3

    def _predict(self, tr: np.ndarray, xy: np.ndarray, qr: np.ndarray) -> Output:
        p: CLAVParams = self.params  # type: ignore[assignment]
        tw, pw = tr[-p.window :], xy[-p.window :]
        ok, reason = _warmup(tw.size, p.window)
        fit = fit_poly(tw, pw, p.order)
        p0 = fit(np.zeros(1))[0] if p.origin == "fit" else pw[-1]
        speed, heading, omega = fit_turn(tw, fit, p.omega_max)
        return Output(turn_closed_form(TurnState(p0, heading, speed, omega), qr), ok=ok, reason=reason)


# ---------------------------------------------------------------------------------------------


class KFParams(Frozen):
    window: int = Field(
        30, ge=2, le=1000, description="estimates filtered on each call (oldest first), points"
    )
    accel_psd: float = Field(
        0.5, gt=0.0, description="q: white-acceleration spectral density of the CV model, m^2/s^3"
    )
    meas_std: float = Field(
        0.03, gt=0.0, description="r: standard deviation of an estimate as a measurement, m"
    )
    init_speed_std: float = Field(
        2.0, gt=0.0, description="prior standard deviation of the initial velocity, m/s"
    )


class KF(PredictorBase):
    """Linear Kalman filter, constant-velocity model, run over the window each call, extrapolated.

    Per axis, state [p, v]: F = [[1, dt], [0, 1]], Q = q [[dt^3/3, dt^2/2], [dt^2/2, dt]], H = [1, 0],
    R = r^2. The model, H, R and Q are the same for x and y and so is the time grid, hence one
    covariance serves both axes: the loop is scalar arithmetic on (P11, P12, P22), a few
    microseconds per estimate. The forecast is p + v (t - t_k).
    """

    Params = KFParams

    def _predict(self, tr: np.ndarray, xy: np.ndarray, qr: np.ndarray) -> Output:
        p: KFParams = self.params  # type: ignore[assignment]
        tw, pw = tr[-p.window :], xy[-p.window :]
        ok, reason = _warmup(tw.size, p.window)
        q, r2 = p.accel_psd, p.meas_std**2
        ts = tw.tolist()
        xs, ys = pw[:, 0].tolist(), pw[:, 1].tolist()
        px, py, vx, vy = xs[0], ys[0], 0.0, 0.0
        p11, p12, p22 = r2, 0.0, p.init_speed_std**2
        for k in range(1, len(ts)):
            dt = ts[k] - ts[k - 1]
            # predict
            px += vx * dt
            py += vy * dt
            dt2 = dt * dt
            p11 = p11 + 2.0 * dt * p12 + dt2 * p22 + q * dt2 * dt / 3.0
            p12 = p12 + dt * p22 + q * dt2 / 2.0
            p22 = p22 + q * dt
            # update with H = [1, 0]
            s = p11 + r2
            k1, k2 = p11 / s, p12 / s
            ex, ey = xs[k] - px, ys[k] - py
            px += k1 * ex
            py += k1 * ey
            vx += k2 * ex
            vy += k2 * ey
            p11, p12, p22 = (1.0 - k1) * p11, (1.0 - k1) * p12, p22 - k2 * p12
        pos = np.array([px, py])
        vel = np.array([vx, vy])
        return Output(pos + qr[:, None] * vel, ok=ok, reason=reason)


# ---------------------------------------------------------------------------------------------


class StationaryParams(Frozen):
    window: int = Field(
        1, ge=1, le=500, description="newest estimates averaged into the held position, points"
    )


class Stationary(PredictorBase):
    """The target stays where it is (the mean of the newest `window` estimates): a floor to beat."""

    Params = StationaryParams
    min_points = 1

    def _predict(self, tr: np.ndarray, xy: np.ndarray, qr: np.ndarray) -> Output:
        p: StationaryParams = self.params  # type: ignore[assignment]
        return Output(np.tile(xy[-p.window :].mean(axis=0), (qr.size, 1)))
