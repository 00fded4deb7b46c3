"""What every trajectory predictor shares: input cleaning, the degrading `predict` template, fits.

A predictor subclasses `PredictorBase` and implements one hook, `_predict(tr, xy, qr)`, on inputs
that are already clean: times `tr` strictly increasing and relative to the newest estimate (so the
newest is at 0 s and epoch-sized stamps lose no precision), positions finite. The template turns
whatever the caller passes (NaN rows, repeated or unsorted stamps, too few points, NaN query
times) into such inputs, and turns whatever the hook returns into a finite Forecast.

The fitting helpers work on small Vandermonde matrices in scaled time, so a 20-point quadratic fit
costs a few tens of microseconds and stays well conditioned whatever the window's span.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from runtime.config import Frozen
from runtime.predictor.base import Forecast, History

# Stamps closer than this are one stamp: the estimator published twice for one lidar frame.
SAME_STAMP_S = 1e-9


@dataclass(frozen=True)
class Output:
    """What a predictor hook returns: positions at the query times and its diagnostics."""

    xy: np.ndarray  # (Q, 2), may contain non-finite rows: the template replaces them
    ok: bool = True
    reason: str = ""
    j_score: float | None = None
    weights: tuple[float, float] | None = None


@dataclass(frozen=True)
class Cleaned:
    t: np.ndarray  # (n,) strictly increasing, absolute seconds
    xy: np.ndarray  # (n, 2) finite
    notes: tuple[str, ...]  # what was changed, for Forecast.reason
    corrupt: bool  # rows were dropped because they were not finite


def clean_history(history: History) -> Cleaned:
    """Finite rows only, sorted by time, one row per stamp (the newest of a repeated stamp).

    Never mutates the history's arrays: every step below builds new arrays.
    """
    try:
        t = np.asarray(history.t, dtype=float)
        if t.ndim != 1:
            t = t.reshape(-1)
        xy = np.asarray(history.xy, dtype=float)
    except (TypeError, ValueError):
        return Cleaned(np.zeros(0), np.zeros((0, 2)), ("history is not numeric",), True)
    if xy.ndim != 2 or xy.shape[1] != 2 or xy.shape[0] != t.shape[0]:
        return Cleaned(
            np.zeros(0), np.zeros((0, 2)), (f"history shapes t{t.shape} xy{xy.shape} do not match",), True
        )
    # The common case, a clean history, in three array calls: the sums are finite only if every
    # value is (finite values that overflow the sum take the full path below, which is exact).
    clean = t.size > 1 and math.isfinite(float(t.sum()) + float(xy.sum()))
    if clean and float((t[1:] - t[:-1]).min()) > SAME_STAMP_S:
        return Cleaned(t, xy, (), False)
    notes: list[str] = []
    finite = np.isfinite(t) & np.isfinite(xy).all(axis=1)
    corrupt = not bool(finite.all())
    if corrupt:
        notes.append(f"dropped {int((~finite).sum())} non-finite row(s)")
        t, xy = t[finite], xy[finite]
    if t.size > 1:
        dt = np.diff(t)
        if (dt < 0).any():
            # A stable sort keeps the arrival order of equal stamps, so "the newest" stays the last.
            order = np.argsort(t, kind="stable")
            t, xy = t[order], xy[order]
            notes.append("sorted out-of-order stamps")
            dt = np.diff(t)
        same = dt <= SAME_STAMP_S
        if same.any():
            keep = np.append(~same, True)  # keep the last row of each run of equal stamps
            notes.append(f"merged {int(same.sum())} repeated stamp(s)")
            t, xy = t[keep], xy[keep]
    return Cleaned(t, xy, tuple(notes), corrupt)


def clean_query(query_t: np.ndarray) -> np.ndarray:
    """Query times as a 1-D float array (a copy: the caller's array is never touched)."""
    try:
        q = np.array(query_t, dtype=float)
    except (TypeError, ValueError):
        return np.zeros(0)
    return q if q.ndim == 1 else q.reshape(-1)  # reshape is a call of its own: the hot path's q is 1-D


class PredictorBase:
    """Template for a pure predictor: cleaning and fallbacks here, the method in `_predict`.

    `min_points` is the fewest estimates with which the method runs at all; with fewer, the
    forecast holds the last valid point (ok=False). Hooks report their own warm-up (more points
    than `min_points` but fewer than the configured window) through `Output.ok` and `reason`.
    """

    Params: ClassVar[type[Frozen]]
    min_points: ClassVar[int] = 2

    def __init__(self, params: Frozen | None = None) -> None:
        if params is None:
            params = self.Params()
        elif not isinstance(params, self.Params):
            raise TypeError(
                f"{type(self).__name__} takes {self.Params.__name__}, got {type(params).__name__}"
            )
        self.params = params

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.params!r})"

    def predict(self, history: History, query_t: np.ndarray) -> Forecast:
        q = clean_query(query_t)
        cl = clean_history(history)
        notes = list(cl.notes)
        if cl.t.size == 0:
            # Nothing to hold: the origin is as good a guess as any, and ok=False says so.
            notes.append("no valid estimate")
            return Forecast(q, np.zeros((q.size, 2)), ok=False, reason="; ".join(notes))
        t0 = float(cl.t[-1])
        last = cl.xy[-1]
        q_ok = np.isfinite(q)
        qr = np.where(q_ok, q - t0, 0.0)
        if cl.t.size < self.min_points:
            notes.append(f"{cl.t.size} estimate(s), {self.min_points} needed: holding the last")
            return Forecast(q, np.tile(last, (q.size, 1)), ok=False, reason="; ".join(notes))
        ok = not cl.corrupt
        j_score: float | None = None
        weights: tuple[float, float] | None = None
        with np.errstate(all="ignore"):
            try:
                out = self._predict(cl.t - t0, cl.xy, qr)
            except (np.linalg.LinAlgError, ValueError, FloatingPointError, ZeroDivisionError) as exc:
                # A numerical failure in a core must not take the node down: hold the last point.
                out = Output(np.tile(last, (q.size, 1)), ok=False, reason=f"{type(exc).__name__}: {exc}")
        xy = np.array(out.xy, dtype=float).reshape(q.size, 2)
        ok = ok and out.ok
        if out.reason:
            notes.append(out.reason)
        if out.j_score is not None and np.isfinite(out.j_score):
            j_score = float(out.j_score)
        if out.weights is not None and all(math.isfinite(w) for w in out.weights):
            weights = (float(out.weights[0]), float(out.weights[1]))
        bad = ~(np.isfinite(xy).all(axis=1) & q_ok)
        if bad.any():
            xy[bad] = last
            ok = False
            notes.append(f"{int(bad.sum())} non-finite point(s) replaced by the last estimate")
        return Forecast(q, xy, ok=ok, reason="; ".join(notes), j_score=j_score, weights=weights)

    def _predict(self, tr: np.ndarray, xy: np.ndarray, qr: np.ndarray) -> Output:
        raise NotImplementedError


# ---------------------------------------------------------------------------------------------
# Polynomial fits in scaled time


_POWERS = tuple(np.arange(k + 1) for k in range(12))
# Normal equations are solved directly up to this order (a few microseconds, and on [-1, 1] the
# Gram matrix is still well conditioned); higher orders go through an SVD least-squares solve.
_NORMAL_EQ_MAX_ORDER = 4


@dataclass(frozen=True)
class Poly:
    """A least-squares polynomial p(u) = sum_j c_j u^j, u = (s - s0) / scale, one column per output."""

    coef: np.ndarray  # (order + 1, D), increasing powers
    s0: float
    scale: float

    @property
    def order(self) -> int:
        return self.coef.shape[0] - 1

    def __call__(self, s: np.ndarray) -> np.ndarray:
        u = (np.asarray(s, dtype=float) - self.s0) / self.scale
        return vander(u, self.order) @ self.coef

    def derivative(self, s: np.ndarray, nu: int = 1) -> np.ndarray:
        """d^nu p / ds^nu at s (units of the output per unit of s^nu)."""
        n = self.order
        if nu > n:
            return np.zeros((np.size(s), self.coef.shape[1]))
        j = _POWERS[n][nu:]
        factor = j.astype(float)
        for k in range(1, nu):
            factor = factor * (j - k)
        u = (np.asarray(s, dtype=float) - self.s0) / self.scale
        return vander(u, n - nu) @ (self.coef[nu:] * (factor / self.scale**nu)[:, None])

    def derivative_from(self, v: np.ndarray) -> np.ndarray:
        """The first derivative at the abscissae of the Vandermonde matrix v (from `fit_poly_vander`
        or `vander`, order >= self.order): `derivative(s)` without rebuilding the matrix."""
        n = self.order
        if n < 1:
            return np.zeros((v.shape[0], self.coef.shape[1]))
        return v[:, :n] @ (self.coef[1:] * (_POWERS[n][1:].astype(float) / self.scale)[:, None])


def vander(u: np.ndarray, order: int) -> np.ndarray:
    """Vandermonde matrix with increasing powers, (len(u), order + 1).

    Built by a running product along the row, which is a few times faster than a float power.
    """
    u = np.asarray(u, dtype=float).reshape(-1, 1)
    out = np.empty((u.shape[0], order + 1))
    out[:, :1] = 1.0
    if order:
        out[:, 1:] = u
        np.multiply.accumulate(out, axis=1, out=out)
    return out


def fit_poly(s: np.ndarray, y: np.ndarray, order: int, s0: float | None = None) -> Poly:
    """Least-squares fit of y (n,) or (n, D) against s, order reduced to n - 1 if n is too small.

    The abscissa is centred on s0 (default: the middle of its range) and scaled by its largest
    distance from it, so every power stays within [-1, 1] and the Vandermonde matrix is well
    conditioned for any window length, time unit or epoch.
    """
    return fit_poly_vander(s, y, order, s0)[0]


def fit_poly_vander(
    s: np.ndarray, y: np.ndarray, order: int, s0: float | None = None, ascending: bool = False
) -> tuple[Poly, np.ndarray]:
    """`fit_poly`, and its Vandermonde matrix V at s: the fit at s is V @ coef, its derivative
    V[:, :order] @ ... (`Poly.derivative_from`), with no second matrix built for the same s.
    `ascending`: the caller knows s is sorted (times), so its range is its ends, not two reductions."""
    s = np.asarray(s, dtype=float)
    y2 = np.asarray(y, dtype=float).reshape(s.size, -1)
    order = clip_order(order, s.size)
    lo, hi = (float(s[0]), float(s[-1])) if ascending else (float(s.min()), float(s.max()))
    if s0 is None:
        s0 = 0.5 * (lo + hi)
    scale = max(hi - s0, s0 - lo)
    if not scale > 0.0:
        scale = 1.0
    v = vander((s - s0) / scale, order)
    if order <= _NORMAL_EQ_MAX_ORDER:
        vt = v.T
        try:
            return Poly(np.linalg.solve(vt @ v, vt @ y2), s0, scale), v
        except np.linalg.LinAlgError:
            pass  # repeated abscissae leave the Gram matrix singular: the SVD copes
    return Poly(np.linalg.lstsq(v, y2, rcond=None)[0], s0, scale), v


def clip_order(order: int, n: int) -> int:
    return max(0, min(order, n - 1))


def unwrap(angle: np.ndarray) -> np.ndarray:
    """np.unwrap for a 1-D array, in four array operations instead of a dozen."""
    d = angle[1:] - angle[:-1]  # np.diff and np.round, as the ufuncs beneath their wrappers
    d -= 2.0 * np.pi * np.rint(d / (2.0 * np.pi))
    out = np.empty_like(angle)
    out[0] = angle[0]
    d.cumsum(out=out[1:])  # the method: np.cumsum adds a Python wrapper
    out[1:] += angle[0]
    return out


# ---------------------------------------------------------------------------------------------
# Motion models shared by ATP and the baselines


@dataclass(frozen=True)
class TurnState:
    """A constant speed / constant turn rate state (CLAV, Eq. 13) at the origin time 0."""

    xy: np.ndarray  # (2,)
    heading: float  # rad
    speed: float  # m/s
    omega: float  # rad/s


def fit_turn(tr: np.ndarray, poly: Poly, omega_max: float) -> tuple[float, float, float]:
    """Speed, heading at 0 and turn rate of a motion fitted on a window (Eq. 13: "fitted by L_M").

    The fitted velocity p'(t) is evaluated at every window time; speed is its mean magnitude and
    the turn rate the slope of a line through the unwrapped headings. The line is weighted by
    speed: where the target barely moves its heading is noise and must not steer the fit.
    Returns (speed, heading at 0, omega), omega clipped to +-omega_max.
    """
    return turn_from_velocity(tr, poly.derivative(tr), omega_max)


def turn_from_velocity(tr: np.ndarray, vel: np.ndarray, omega_max: float) -> tuple[float, float, float]:
    """`fit_turn` given the fitted velocity (n, 2) at the window times tr."""
    vx, vy = vel[:, 0], vel[:, 1]
    speed = np.sqrt(vx * vx + vy * vy)
    heading = unwrap(np.arctan2(vy, vx))
    sw = float(speed.sum())
    v_mean = sw / speed.size
    if not sw > 1e-9 or tr.size < 2:
        return v_mean, float(heading[-1]), 0.0
    tm = float(speed @ tr) / sw
    hm = float(speed @ heading) / sw
    dt = tr - tm
    wdt = speed * dt
    stt = float(wdt @ dt)
    omega = float(wdt @ (heading - hm)) / stt if stt > 1e-12 else 0.0
    omega = min(max(omega, -omega_max), omega_max)
    return v_mean, hm - omega * tm, omega


def turn_closed_form(state: TurnState, tau: np.ndarray) -> np.ndarray:
    """Exact solution of Eq. (13) without noise at times tau (s after the origin), (len(tau), 2).

    Uses the chord form: displacement = v * tau * sinc(omega tau / 2) along heading + omega tau / 2,
    which is exact and has no 1/omega singularity as omega -> 0.
    """
    tau = np.asarray(tau, dtype=float)
    half = 0.5 * state.omega * tau
    chord = state.speed * tau * np.sinc(half / np.pi)  # np.sinc(x) = sin(pi x) / (pi x)
    ang = state.heading + half
    return state.xy + np.column_stack((chord * np.cos(ang), chord * np.sin(ang)))


def clav_recursion(state: TurnState, dt: float, n_steps: int) -> np.ndarray:
    """Eq. (13) discretised by forward Euler (Eq. 15), states 0..n_steps: (n_steps + 1, 2).

    chi(k+1) = chi(k) + dt [v cos theta(k), v sin theta(k), omega]. Vectorised as a cumulative sum:
    theta(k) = theta0 + k omega dt is known in closed form, so only the positions accumulate.
    """
    theta = state.heading + state.omega * dt * np.arange(n_steps)
    steps = np.empty((n_steps, 2))  # v dt (cos theta, sin theta), without column_stack's wrapper
    np.cos(theta, out=steps[:, 0])
    np.sin(theta, out=steps[:, 1])
    steps *= state.speed * dt
    out = np.empty((n_steps + 1, 2))
    out[0] = state.xy
    steps.cumsum(axis=0, out=out[1:])
    out[1:] += state.xy
    return out


def cv_recursion(origin: np.ndarray, velocities: np.ndarray, dt: float) -> np.ndarray:
    """Eq. (14) discretised by forward Euler: x(k+1) = x(k) + dt v(k), states 0..n: (n + 1, 2).

    `velocities[k]` is the velocity used for step k -> k+1 (for ATP's literal CV, the velocity
    observed at the mirrored past time k0 - (k - k0)).
    """
    out = np.empty((velocities.shape[0] + 1, 2))
    out[0] = origin
    (velocities * dt).cumsum(axis=0, out=out[1:])
    out[1:] += origin
    return out
