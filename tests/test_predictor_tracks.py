"""Synthetic paper-like tracks for the predictor tests, and accuracy checks on them.

The lead's scenario (deploy/scenarios/paper.toml) is the reference benchmark; these tracks are a
self-contained stand-in with the same shape: 1 m/s, a disturbed straight stage with band-limited
lateral drift of at most 0.33 m (strongest 8.75-16.05 s), then a smooth curve of radius 9 m, seen
as 10 Hz estimates with 2 cm noise, stamp jitter and dropped frames.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from runtime.predictor import History, make_predictor

SPEED = 1.0
T_DISTURBED = 20.25
STRONG = (8.75, 16.05)
RADIUS = 9.0


@dataclass(frozen=True)
class Track:
    truth_t: np.ndarray  # dense truth, 100 Hz
    truth_xy: np.ndarray
    est_t: np.ndarray  # 10 Hz estimates
    est_xy: np.ndarray

    def truth_at(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        return np.column_stack(
            (np.interp(t, self.truth_t, self.truth_xy[:, 0]), np.interp(t, self.truth_t, self.truth_xy[:, 1]))
        )

    def history(self, k: int, length: int = 150) -> History:
        lo = max(0, k + 1 - length)
        return History(self.est_t[lo : k + 1], self.est_xy[lo : k + 1])


def _smooth_step(t: np.ndarray, a: float, b: float, ramp: float) -> np.ndarray:
    up = np.clip((t - a) / ramp + 0.5, 0.0, 1.0)
    down = np.clip((b - t) / ramp + 0.5, 0.0, 1.0)
    return 0.5 - 0.5 * np.cos(np.pi * np.minimum(up, down))


def paper_like_track(
    seed: int,
    duration: float = 40.0,
    est_noise_m: float = 0.02,
    drop_rate: float = 0.05,
) -> Track:
    """A deterministic (per seed) track: disturbed straight stage, then a smooth left curve."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, duration + 4.0, 0.01)
    # Nominal path: along +x, then a left arc of RADIUS from T_DISTURBED on, at SPEED throughout.
    s = SPEED * t
    s0 = SPEED * T_DISTURBED
    on_arc = s > s0
    phi = np.where(on_arc, (s - s0) / RADIUS, 0.0)
    x = np.where(on_arc, s0 + RADIUS * np.sin(phi), s)
    y = np.where(on_arc, RADIUS * (1.0 - np.cos(phi)), 0.0)
    heading = phi
    # Band-limited crosswind drift: random sinusoids of 0.05-0.3 Hz under an envelope that peaks
    # over the strong interval; a few mm of high-frequency jitter on top.
    drift = np.zeros_like(t)
    for f in rng.uniform(0.05, 0.3, 6):
        drift += np.sin(2.0 * np.pi * f * t + rng.uniform(0.0, 2.0 * np.pi))
    strong = _smooth_step(t, *STRONG, ramp=2.0)
    disturbed = _smooth_step(t, -10.0, T_DISTURBED, ramp=2.0)
    env = 0.1 * disturbed + 0.9 * strong + 0.02 * (1.0 - disturbed)
    drift *= env
    drift *= 0.33 / np.max(np.abs(drift[(t > STRONG[0]) & (t < STRONG[1])]))
    hf = 0.004 * np.sin(2.0 * np.pi * rng.uniform(2.0, 3.0) * t + rng.uniform(0.0, 6.3))
    lat = drift + hf * np.maximum(disturbed, 0.3)
    truth = np.column_stack((x - np.sin(heading) * lat, y + np.cos(heading) * lat))
    # 10 Hz estimates: stamp jitter, dropped frames, white noise of est_noise_m per axis.
    stamps = np.arange(0.0, duration, 0.1) + rng.uniform(-0.015, 0.015, round(duration / 0.1))
    stamps = np.sort(np.clip(stamps, 0.0, duration))
    stamps = stamps[rng.random(stamps.size) > drop_rate]
    tr = Track(t, truth, stamps, np.zeros((stamps.size, 2)))
    est = tr.truth_at(stamps) + rng.normal(0.0, est_noise_m, (stamps.size, 2))
    return Track(t, truth, stamps, est)


def evaluate(
    name: str,
    params: dict | None,
    track: Track,
    horizon: float = 1.0,
    t_start: float = 5.0,
    history_len: int = 150,
) -> dict[str, float]:
    """RMSE (m) of the position predicted `horizon` ahead, per stage (by the time predicted for)."""
    pred = make_predictor(name, params)
    errs: list[float] = []
    when: list[float] = []
    for k in range(track.est_t.size):
        t_now = float(track.est_t[k])
        if t_now < t_start or t_now + horizon > track.truth_t[-1]:
            continue
        fc = pred.predict(track.history(k, history_len), np.array([t_now + horizon]))
        errs.append(float(np.linalg.norm(fc.xy[0] - track.truth_at(np.array([t_now + horizon]))[0])))
        when.append(t_now + horizon)
    e, w = np.array(errs), np.array(when)
    dist = w < T_DISTURBED
    return {
        "disturbed": float(np.sqrt(np.mean(e[dist] ** 2))),
        "smooth": float(np.sqrt(np.mean(e[~dist] ** 2))),
        "max_disturbed": float(e[dist].max()),
    }


def test_track_is_paper_like() -> None:
    tr = paper_like_track(0)
    strong = (tr.truth_t > STRONG[0]) & (tr.truth_t < STRONG[1])
    assert np.max(np.abs(tr.truth_xy[strong, 1])) == pytest.approx(0.33, abs=0.01)
    gaps = np.diff(tr.est_t)
    assert 0.09 < np.median(gaps) < 0.11 and gaps.max() > 0.15  # jitter and dropped frames


@pytest.fixture(scope="module")
def track() -> Track:
    return paper_like_track(1)


@pytest.mark.parametrize("name", ["atp", "kf", "cv", "clav", "bt_blend"])
def test_beats_the_stationary_floor(name: str, track: Track) -> None:
    floor = evaluate("stationary", None, track)
    got = evaluate(name, None, track)
    assert got["disturbed"] < 0.5 * floor["disturbed"]
    assert got["smooth"] < 0.5 * floor["smooth"]


def test_turning_models_win_on_the_curve(track: Track) -> None:
    # On a radius-9 m curve a straight-line extrapolation is off by v h^2 / (2 R) ~ 5.6 cm at 1 s.
    cv = evaluate("cv", {"window": 20}, track, horizon=2.0)
    clav = evaluate("clav", None, track, horizon=2.0)
    atp = evaluate("atp", None, track, horizon=2.0)
    assert clav["smooth"] < cv["smooth"]
    assert atp["smooth"] < cv["smooth"]


def test_poly5_is_unstable_but_finite(track: Track) -> None:
    poly5 = evaluate("poly5", None, track)
    atp = evaluate("atp", None, track)
    assert np.isfinite(poly5["max_disturbed"])
    assert poly5["max_disturbed"] > 3.0 * atp["max_disturbed"]


def test_ours_beats_atp_on_the_synthetic_track(track: Track) -> None:
    atp = evaluate("atp", None, track)
    ours = evaluate("bt_blend", None, track)
    assert ours["disturbed"] < atp["disturbed"]
    assert ours["smooth"] < atp["smooth"]
