"""Our predictor: a bank of simple motion models blended by their measured recent errors.

Why this should beat ATP. ATP blends a turning model (CLAV) and a straight one (CV) by J_LM, the
residual of a polynomial fit on the last N_L estimates. J is a proxy: it measures how wiggly the
*past* window is, in units that have to be tuned (H, the residual unit, J_min, J_max), and it says
nothing about which model predicts better. A slow crosswind drift is fitted by the window's
polynomial (small J, so ATP trusts CLAV, which then extrapolates the drift's curvature), noise on
a straight reads as disturbance, and both of ATP's models share one window, so ATP cannot be
smooth (long window) on a jittery straight and agile (short window) in a turn. What we want to
know is cheap to measure directly: how wrong each model has just been when it predicted ahead.
That is a backtest, and combining forecasts by their measured errors is classical: inverse-MSE
weights (Bates and Granger 1969), or minimum-variance weights from the error covariances
(Granger and Ramanathan 1984), which also see that two members err together. Each member keeps
its own window. The default bank is what the paper scenario needs: a line through the last 10 s
(`cv`, 100 estimates: on a straight it is the mean path, and a drift that is unpredictable at
the horizon averages out), and two constant-turn models (`ct`, cubic fits on 2 s and 4 s) that
follow the curve.

Per call:
1. Fit every member at the newest estimate and at backtest origins in the past. cv: a polynomial
   of x(t), y(t) on its window, extrapolated with position and velocity at the origin. ct
   (constant speed and turn rate, the closed form of Eq. 13): speed, heading and turn rate from
   the fitted velocity over its window, exactly as the `clav` baseline. The lags share most
   origins, so each member is fitted once per distinct origin: the windows are gathered into one
   array and the normal equations solved as a batch.
2. For each backtest lag lambda in `lags_s` and each of the newest `n_backtest` estimates (every
   `stride`-th), predict that estimate from the latest origin at least lambda older and record
   every member's error. The reference is the estimate, not the truth: only estimates exist
   online. Older errors fade with `half_life_s`.
3. Per lag, weights from the error Gram matrix G_ij = mean <e_i, e_j> (`combine`), interpolated
   over the query offset (held before the first and after the last lag).
4. The forecast at offset tau is sum_m w_m(tau) member_m(tau).

The default lag is short (0.3 s): a backtest at lag lambda can only judge forecasts made lambda
ago, so the shorter the lag, the sooner the weights notice that the straight has become a curve.
Longer lags judge the horizon itself but react later (docs/predictors.md has the measurements).

History needed: the longest window + max(lags_s) + n_backtest * stride estimates, about 12.5 s
at the defaults (10 Hz); the bench hands predictors 15 s. With less, the backtest uses the lags it
can check; with none, equal weights (ok=False, reason "no backtest yet").

Forecast.weights reports (sum of ct weights, sum of cv weights) at the largest query offset, in
the (turning, straight) order of ATP's (CLAV, CV).

The closed loop's main rows and the vehicle's tracker run this predictor, so its call is compiled
(runtime/predictor/bt_blend_kernel.py: the same steps, equal to this module's numpy code to
rounding), with a memo of the previous call's member states that the next call reuses where a
window's estimates are unchanged. `_predict_numpy` is the reference and takes what the kernel
refuses. A clean history (the tracker's, every frame) skips the template's cleaning as well:
`predict` hands the raw arrays to one kernel that checks what the template would and answers
only when the template would have changed nothing (bt_blend_kernel.btb_predict, as ATP's
atp_predict).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from typing import Literal

import numpy as np
from pydantic import Field, field_validator

from runtime.config import Frozen
from runtime.predictor import bt_blend_kernel
from runtime.predictor.base import Forecast, History
from runtime.predictor.common import SAME_STAMP_S, Output, PredictorBase


class ModelSpec(Frozen):
    """One member of the bank."""

    kind: Literal["cv", "ct"] = Field(description="cv: extrapolate position and velocity; ct: constant turn")
    window: int = Field(ge=2, le=500, description="estimates in this model's fit, points")
    order: int = Field(1, ge=1, le=4, description="order of the x(t), y(t) fit (ct needs >= 2 to turn)")


class BacktestBlendParams(Frozen):
    models: tuple[ModelSpec, ...] = Field(
        (
            ModelSpec(kind="cv", window=100, order=1),
            ModelSpec(kind="ct", window=20, order=3),
            ModelSpec(kind="ct", window=40, order=3),
        ),
        min_length=1,
        description="the bank of models blended by their backtested errors",
    )
    omega_max: float = Field(0.15, gt=0.0, description="bound on a CT member's fitted turn rate, rad/s")
    lags_s: tuple[float, ...] = Field(
        (0.3,),
        min_length=1,
        description="backtest lags, s, increasing; weights interpolate between them",
    )
    n_backtest: int = Field(
        20, ge=1, le=500, description="backtest targets per lag (the newest estimates), points"
    )
    stride: int = Field(1, ge=1, le=50, description="spacing of the backtest targets, points")
    min_window: int = Field(
        3,
        ge=2,
        le=500,
        description="warm-up: the fewest estimates a member's window is capped to while the history "
        "is too short for its window and the backtest, points",
    )
    half_life_s: float | None = Field(
        1.0,
        gt=0.0,
        description="backtest errors fade with this half-life (age of the target), s; None: equal",
    )
    combine: Literal["min_variance", "inverse_mse"] = Field(
        "min_variance",
        description="weights from the error covariances (min w'Gw, sum w = 1) or from each MSE alone",
    )
    correlation_shrink: float = Field(
        0.0,
        ge=0.0,
        le=1.0,
        description="min_variance: shrink of the error covariances toward 0 (1: ignore them)",
    )
    power: float = Field(
        2.0,
        gt=0.0,
        le=10.0,
        description="inverse_mse: weights ~ mse^-power (1: Bates-Granger; large: best only)",
    )
    floor_m: float = Field(
        0.01, gt=0.0, description="error floor added to each RMSE so no weight is infinite, m"
    )

    @field_validator("lags_s")
    @classmethod
    def _increasing(cls, v: tuple[float, ...]) -> tuple[float, ...]:
        if any(x <= 0.0 for x in v) or any(b <= a for a, b in itertools.pairwise(v)):
            raise ValueError(f"lags must be positive and increasing, got {v}")
        return v


def _powers(u: np.ndarray, order: int) -> np.ndarray:
    """u[..., None] ** [0..order] by repeated products (a float power is ten times slower)."""
    out = np.empty((*u.shape, order + 1))
    out[..., 0] = 1.0
    for k in range(1, order + 1):
        np.multiply(out[..., k - 1], u, out=out[..., k])
    return out


def batched_fits(
    tr: np.ndarray, xy: np.ndarray, origins: np.ndarray, window: int, order: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Polynomial fits of x(t), y(t) on the `window` estimates ending at each origin index.

    Returns (coef (n_o, order+1, 2), u (n_o, W), span (n_o, 1)): p(u) = sum_j coef_j u^j with
    u = (t - t_origin) / span in [-1, 0]. Centring and scaling per origin keeps every normal
    matrix equally well conditioned; all are solved as one batch.
    """
    idx = origins[:, None] + np.arange(1 - window, 1)[None, :]
    tt = tr[idx] - tr[origins][:, None]  # (n_o, W), <= 0
    span = np.maximum(-tt[:, :1], 1e-6)
    u = tt / span
    v = _powers(u, order)  # (n_o, W, K)
    vt = np.swapaxes(v, 1, 2)
    coef = np.linalg.solve(vt @ v, vt @ xy[idx])  # (n_o, K, 2)
    return coef, u, span


def cv_state(coef: np.ndarray, span: np.ndarray) -> np.ndarray:
    """[x, y, vx, vy] at each origin: the fit's position and velocity there, (n_o, 4)."""
    return np.concatenate((coef[:, 0], coef[:, 1] / span), axis=1)


def cv_eval(state: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """p + v tau; state (n, 4), tau (n, m) -> (n, m, 2)."""
    return state[:, None, :2] + tau[..., None] * state[:, None, 2:]


def ct_state(coef: np.ndarray, u: np.ndarray, span: np.ndarray, omega_max: float) -> np.ndarray:
    """[x, y, heading, speed, omega] at each origin, fitted on its window, (n_o, 5).

    As runtime.predictor.common.fit_turn, batched: speed is the mean fitted speed on the window,
    the turn rate the speed-weighted slope of the unwrapped fitted heading, the heading that
    line's value at the origin.
    """
    k = coef.shape[1] - 1
    # p'(u) = sum_j j c_j u^(j-1) / span
    dcoef = coef[:, 1:] * (np.arange(1, k + 1, dtype=float)[None, :, None] / span[:, :, None])
    vel = _powers(u, k - 1) @ dcoef  # (n_o, W, 2)
    vx, vy = vel[..., 0], vel[..., 1]
    speed = np.sqrt(vx * vx + vy * vy)
    heading = np.arctan2(vy, vx)
    d = np.diff(heading, axis=1)
    d -= 2.0 * np.pi * np.round(d / (2.0 * np.pi))
    heading[:, 1:] = heading[:, :1] + np.cumsum(d, axis=1)  # unwrapped along each window
    t = u * span
    sw = np.maximum(speed.sum(axis=1), 1e-12)
    tm = (speed * t).sum(axis=1) / sw
    hm = (speed * heading).sum(axis=1) / sw
    dt = t - tm[:, None]
    wdt = speed * dt
    stt = (wdt * dt).sum(axis=1)
    slope = (wdt * (heading - hm[:, None])).sum(axis=1) / np.maximum(stt, 1e-12)
    omega = np.clip(np.where(stt > 1e-12, slope, 0.0), -omega_max, omega_max)
    return np.column_stack((coef[:, 0], hm - omega * tm, sw / speed.shape[1], omega))


def ct_eval(state: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """Constant speed and turn rate; state (n, 5), tau (n, m) -> (n, m, 2).

    The chord form of the exact solution of Eq. 13 has no 1/omega singularity.
    """
    half = 0.5 * state[:, 4:5] * tau
    chord = state[:, 3:4] * tau * np.sinc(half / np.pi)
    ang = state[:, 2:3] + half
    return state[:, None, :2] + np.stack((chord * np.cos(ang), chord * np.sin(ang)), axis=-1)


class BacktestBlend(PredictorBase):
    """A bank of CV / constant-turn models blended per horizon by backtested errors (module doc)."""

    Params = BacktestBlendParams
    min_points = 2

    def __init__(self, params: BacktestBlendParams | None = None) -> None:
        super().__init__(params)
        p: BacktestBlendParams = self.params  # type: ignore[assignment]
        self._lags = np.asarray(p.lags_s, dtype=float)
        self._floor2 = p.floor_m**2
        self._longest = max(m.window for m in p.models)
        self._kinds = np.array(
            [bt_blend_kernel.KIND_CT if m.kind == "ct" else bt_blend_kernel.KIND_CV for m in p.models],
            dtype=np.int64,
        )
        self._is_ct = self._kinds == bt_blend_kernel.KIND_CT
        self._windows = np.array([m.window for m in p.models], dtype=np.int64)
        self._orders = np.array([m.order for m in p.models], dtype=np.int64)
        self._icfg, self._fcfg = bt_blend_kernel.config(
            n_backtest=p.n_backtest,
            stride=p.stride,
            min_window=p.min_window,
            combine=p.combine,
            half_life_s=p.half_life_s,
            omega_max=p.omega_max,
            floor_m=p.floor_m,
            power=p.power,
            correlation_shrink=p.correlation_shrink,
        )
        # The previous call's history and member states: the next call refits only the origins
        # whose windows changed (bt_blend_kernel.btb_forecast). A cache, not a state: with or
        # without it the forecast is the same to rounding.
        self._memo = bt_blend_kernel.empty_memo(len(p.models))
        self._ispec, self._fspec = bt_blend_kernel.spec(
            self._kinds, self._windows, self._orders, self._lags, self._icfg, self._fcfg, SAME_STAMP_S
        )
        bt_blend_kernel.compile_kernels()

    def predict(self, history: History, query_t: np.ndarray) -> Forecast:
        """The template's forecast (PredictorBase.predict); a clean history in one compiled call."""
        if bt_blend_kernel.JIT and self.min_points <= 2:
            try:
                q, out, w_ct, n_have, status, states, wins, tr, xy = bt_blend_kernel.btb_predict(
                    history.t, history.xy, query_t, self._ispec, self._fspec, *self._memo
                )
            except TypeError:  # not float arrays of the compiled layout: the template converts them
                status = bt_blend_kernel.NOT_CLEAN
            if status == bt_blend_kernel.OK or status == bt_blend_kernel.NO_BACKTEST:
                self._memo = (tr, xy, states, wins)
                o = self._output(tr.size, out, w_ct, n_have, status)
                return Forecast(q, out, ok=o.ok, reason=o.reason, weights=o.weights)
        return super().predict(history, query_t)

    def _member(
        self, spec: ModelSpec, tr: np.ndarray, xy: np.ndarray, origins: np.ndarray, cap: int
    ) -> tuple[np.ndarray, Callable[[np.ndarray, np.ndarray], np.ndarray]]:
        """One member's state at each origin, and the function that extrapolates it."""
        p: BacktestBlendParams = self.params  # type: ignore[assignment]
        window = min(spec.window, tr.size, cap)
        order = min(spec.order, window - 1)
        coef, u, span = batched_fits(tr, xy, origins, window, order)
        if spec.kind == "ct" and order >= 2:
            return ct_state(coef, u, span, p.omega_max), ct_eval
        return cv_state(coef, span), cv_eval

    def _predict(self, tr: np.ndarray, xy: np.ndarray, qr: np.ndarray) -> Output:
        """The compiled forecast (bt_blend_kernel), or the numpy one for what it refuses."""
        if bt_blend_kernel.JIT:
            tr = np.array(tr, dtype=float)  # copies: the memo must not alias the caller's arrays
            xy = np.array(xy, dtype=float)
            try:
                out, w, n_have, status, states, wins = bt_blend_kernel.btb_forecast(
                    tr, xy, np.ascontiguousarray(qr, dtype=float),
                    self._kinds, self._windows, self._orders, self._lags, self._icfg, self._fcfg,
                    *self._memo,
                )  # fmt: skip
            except TypeError:  # arrays of a type the kernel was not compiled for
                status = bt_blend_kernel.REFUSED
            if status != bt_blend_kernel.REFUSED:
                self._memo = (tr, xy, states, wins)
                return self._output(tr.size, out, self._ct_share(w), n_have, status)
            self._memo = bt_blend_kernel.empty_memo(len(self._kinds))
        return self._predict_numpy(tr, xy, qr)

    def _output(self, n: int, out: np.ndarray, w_ct: float, n_have: int, status: int) -> Output:
        """Either path's forecast with its notes and flags: `n` estimates, the turn members' share
        of the weights `w_ct`, `n_have` lags with a backtest, status OK or NO_BACKTEST
        (bt_blend_kernel's codes)."""
        # The warm-up is a note, not a failure: the capped members are backtested like the others,
        # so the blend is as fit to act on as its backtest says (the controller may use it).
        notes = [f"warm-up: {n} of {self._longest} estimates, windows capped"] if n < self._longest else []
        # (turning, straight), as ATP's (CLAV, CV); a non-finite share is dropped, as the template does
        weights = (w_ct, 1.0 - w_ct) if math.isfinite(w_ct) else None
        if status == bt_blend_kernel.NO_BACKTEST:
            notes.append("no backtest yet: equal weights")
            return Output(out, ok=False, reason="; ".join(notes), weights=weights)
        ok = n_have == self._lags.size
        if not ok:
            notes.append(f"backtest at {n_have} of {self._lags.size} lags")
        return Output(out, ok=ok, reason="; ".join(notes), weights=weights)

    def _predict_numpy(self, tr: np.ndarray, xy: np.ndarray, qr: np.ndarray) -> Output:
        p: BacktestBlendParams = self.params  # type: ignore[assignment]
        n = tr.size
        # While the history is short, every window is capped so that the members can still be
        # backtested: a long-window member then runs as a shorter one instead of blending in
        # blind (at a start from hover, a 10 s line through the hover is badly wrong, and without
        # a backtest nothing would say so).
        dt = float(np.median(np.diff(tr))) if n > 1 else 0.1
        lag_pts = int(np.ceil(float(self._lags.max()) / max(dt, 1e-3))) + 1
        cap = max(min(n, p.min_window), n - (p.stride * p.n_backtest + lag_pts))
        need = min(self._longest, n, cap) - 1  # the oldest index at which every window fits

        # Backtest pairs (origin, target): the target is one of the newest estimates, the origin
        # the latest estimate at least `lag` older than it.
        tgt = (n - 1) - p.stride * np.arange(p.n_backtest)
        tgt = tgt[tgt > need]
        lag_of = np.repeat(np.arange(self._lags.size), tgt.size)
        tgt_all = np.tile(tgt, self._lags.size)
        org_all = np.searchsorted(tr, tr[tgt_all] - self._lags[lag_of], side="right") - 1
        valid = org_all >= need
        lag_of, tgt_all, org_all = lag_of[valid], tgt_all[valid], org_all[valid]
        nb = org_all.size

        # Each member is fitted once per distinct origin (the lags share most of theirs): the
        # newest estimate, for the forecast, and every backtest origin.
        origins, inv = np.unique(np.append(org_all, n - 1), return_inverse=True)
        dtau = (tr[tgt_all] - tr[org_all])[:, None]
        now_list, bt_list = [], []
        for spec in p.models:
            state, extrapolate = self._member(spec, tr, xy, origins, cap)
            now_list.append(extrapolate(state[-1:], qr[None, :])[0])
            bt_list.append(extrapolate(state[inv[:-1]], dtau)[:, 0])
        now = np.stack(now_list)  # (n_models, Q, 2)

        if nb == 0:
            w = np.full(len(now_list), 1.0 / len(now_list))
            out = np.tensordot(w, now, axes=1)
            return self._output(n, out, self._ct_share(w), 0, bt_blend_kernel.NO_BACKTEST)

        truth = xy[tgt_all]
        # tr <= 0 is each target's age: older backtest errors fade with the half-life.
        age_w = np.ones(nb) if p.half_life_s is None else 0.5 ** (-tr[tgt_all] / p.half_life_s)
        err = np.stack([b - truth for b in bt_list], axis=1)  # (nb, n_models, 2)
        # Per lag, the age-weighted error Gram matrix G_ij = mean <e_i, e_j>; its diagonal is
        # each model's MSE.
        n_lags = self._lags.size
        wsum = np.bincount(lag_of, age_w, minlength=n_lags)
        have = wsum > 0
        cross = np.einsum("s,sid,sjd->sij", age_w, err, err)  # (nb, M, M)
        gram = np.zeros((n_lags, len(now_list), len(now_list)))
        np.add.at(gram, lag_of, cross)
        gram = gram[have] / wsum[have][:, None, None]
        w_lag = self._combine(gram).T  # (n_models, n_lags with data)
        lags = self._lags[have]
        w_q = np.stack([np.interp(qr, lags, wl) for wl in w_lag])  # (n_models, Q)
        out = np.einsum("mq,mqd->qd", w_q, now)
        w_rep = w_q[:, -1] if qr.size else w_lag[:, -1]
        return self._output(n, out, self._ct_share(w_rep), int(have.sum()), bt_blend_kernel.OK)

    def _combine(self, gram: np.ndarray) -> np.ndarray:
        """Weights per lag (n_lags, M) from the error Gram matrices (n_lags, M, M).

        inverse_mse: (mse + floor^2)^-power, normalised (Bates-Granger at power 1).
        min_variance: minimise w' G w subject to sum w = 1, the minimum-variance combination
        (Granger-Ramanathan with weights summing to one). Unlike inverse-MSE it sees that two
        models err together and moves weight to the one whose errors are not a copy of another's;
        correlation_shrink blends G toward its diagonal (1 gives inverse-MSE at power 1).
        Negative weights are clipped and the rest renormalised.
        """
        p: BacktestBlendParams = self.params  # type: ignore[assignment]
        m = gram.shape[-1]
        diag = np.einsum("lii->li", gram) + self._floor2
        if p.combine == "inverse_mse":
            a = diag**-p.power
            return a / a.sum(axis=1, keepdims=True)
        eye = np.eye(m)
        g = (1.0 - p.correlation_shrink) * gram + p.correlation_shrink * gram * eye + self._floor2 * eye
        a = np.linalg.solve(g, np.ones((gram.shape[0], m, 1)))[..., 0]
        a = np.maximum(a, 0.0)
        total = a.sum(axis=1, keepdims=True)
        a = np.where(total > 0, a / np.where(total > 0, total, 1.0), 1.0 / m)
        return a

    def _ct_share(self, w: np.ndarray) -> float:
        """The turn members' share of the weights `w` (the members' order)."""
        return float(w[self._is_ct].sum())
