"""The simulated truth: the drone's ground position over time, with crosswind drift and jitter.

Disturbances follow the scenario's stages: a band-limited random drift across the track, scaled so
that its peak inside each stage equals the stage's `drift_amplitude_m` (the paper's "maximum
lateral drift of 0.33 m"), and a high-frequency jitter of each stage's standard deviation. With
`stage_blend = "glide"` each is one sum of seeded sinusoids over the whole run whose band and scale
glide from stage to stage; with "crossfade" each stage owns its signals and neighbours are
cross-faded. Either way the truth is continuous and differentiable. Evaluated on a fine grid once
and interpolated.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from runtime.scenario.model import Scenario, Stage
from runtime.scenario.tracks import NominalTrack, build_track

_N_TONES = 16
_CROSSFADE_S = 1.0


def _tones(rng: np.random.Generator, t: np.ndarray, f_lo: float, f_hi: float) -> np.ndarray:
    """A unit-RMS random signal made of tones spread over [f_lo, f_hi]."""
    f = rng.uniform(f_lo, f_hi, _N_TONES)
    phase = rng.uniform(0.0, 2.0 * np.pi, _N_TONES)
    amp = rng.uniform(0.5, 1.0, _N_TONES)
    sig = np.sin(2.0 * np.pi * np.outer(t, f) + phase) @ amp
    return sig / max(float(np.sqrt(np.mean(sig**2))), 1e-12)


def _gliding_tones(
    rng: np.random.Generator, t: np.ndarray, weights: np.ndarray, bands: list[tuple[float, float]]
) -> np.ndarray:
    """A sum of tones whose frequencies glide from each stage's band to the next's.

    Tone k sits at the same place u_k of every stage's band and keeps its phase across a stage
    boundary: its instantaneous frequency is the stages' frequencies under the cross-fade weights,
    its phase their integral. So the signal is one process whose band follows the stages. Summing
    two independent signals under the cross-fade instead (until session 15) moved the drone sideways
    at up to 0.75 m/s at the end of the strongest gusts, over twice what a drift of 0.33 m within
    0.15 Hz can do (Bernstein: |d'| <= 2 pi f_max max|d| = 0.31 m/s).
    """
    u = rng.uniform(0.0, 1.0, _N_TONES)
    phase = rng.uniform(0.0, 2.0 * np.pi, _N_TONES)
    amp = rng.uniform(0.5, 1.0, _N_TONES)
    lo, hi = np.asarray(bands, dtype=float).T
    f_stage = lo[:, None] + u[None, :] * (hi - lo)[:, None]  # (stages, tones)
    f_t = weights.T @ f_stage  # (samples, tones): the instantaneous frequency
    cycles = np.zeros_like(f_t)
    cycles[1:] = np.cumsum(0.5 * (f_t[1:] + f_t[:-1]) * np.diff(t)[:, None], axis=0)
    return np.sin(2.0 * np.pi * cycles + phase) @ amp


def _stage_gain(signal: np.ndarray, t: np.ndarray, stage: Stage, target: float, stat: str) -> float:
    """The factor that gives `signal` the stage's peak (stat "peak") or RMS ("rms") inside its window."""
    inside = (t >= stage.start_s) & (t < stage.end_s)
    if target == 0.0 or not inside.any():
        return target  # a stage the run never reaches has no level to match
    s = signal[inside]
    level = float(np.max(np.abs(s))) if stat == "peak" else float(np.sqrt(np.mean(s**2)))
    return target / max(level, 1e-12)


def _stage_weights(stages: list[Stage], t: np.ndarray) -> np.ndarray:
    """Partition of unity over the stages: each weight is 1 inside its window, cross-faded at edges."""
    w = np.zeros((len(stages), t.size))
    for i, s in enumerate(stages):
        rise = np.clip((t - s.start_s) / _CROSSFADE_S + 0.5, 0.0, 1.0) if s.start_s > 0 else 1.0
        fall = np.clip((s.end_s - t) / _CROSSFADE_S + 0.5, 0.0, 1.0)
        w[i] = 0.5 - 0.5 * np.cos(np.pi * rise * fall)
    total = w.sum(axis=0)
    # After the last stage its disturbance keeps acting, so the tail is never undisturbed by accident.
    last = int(np.argmax([s.end_s for s in stages]))
    w[last] = np.where(total < 1e-9, 1.0, w[last])
    return w / np.maximum(w.sum(axis=0), 1e-9)


@dataclass(frozen=True)
class World:
    """Truth of one seeded run: the drone's disturbed ground position, sampled every dt."""

    scenario: Scenario
    nominal: NominalTrack
    t: np.ndarray
    xy: np.ndarray  # (N, 2) true drone ground position
    drift: np.ndarray  # (N,) lateral drift actually applied, m

    def drone_position(self, t: np.ndarray | float) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        return np.stack([np.interp(t, self.t, self.xy[:, 0]), np.interp(t, self.t, self.xy[:, 1])], -1)

    def drone_velocity(self, t: np.ndarray | float) -> np.ndarray:
        v = np.gradient(self.xy, self.t, axis=0)
        t = np.asarray(t, dtype=float)
        return np.stack([np.interp(t, self.t, v[:, 0]), np.interp(t, self.t, v[:, 1])], -1)

    def drone_heading(self, t: np.ndarray | float) -> np.ndarray:
        """Direction of the nominal track (the 'path' against which lateral errors are measured)."""
        return self.nominal.heading(t)


def _glided(rng: np.random.Generator, t: np.ndarray, stages: list[Stage]) -> tuple[np.ndarray, np.ndarray]:
    """(drift, jitter) as one signal each whose band and scale glide under the stage weights."""
    weights = _stage_weights(stages, t)
    d = _gliding_tones(rng, t, weights, [(s.drift_bandwidth_hz / 8.0, s.drift_bandwidth_hz) for s in stages])
    # The scale glides under the same weights: each stage's peak is its amplitude.
    drift = (weights.T @ np.asarray([_stage_gain(d, t, s, s.drift_amplitude_m, "peak") for s in stages])) * d
    jitter = np.zeros((t.size, 2))
    for axis in range(2):
        j = _gliding_tones(rng, t, weights, [s.noise_band_hz for s in stages])
        gains = [_stage_gain(j, t, s, s.noise_std_m, "rms") for s in stages]
        jitter[:, axis] = (weights.T @ np.asarray(gains)) * j
    return drift, jitter


def _crossfaded(
    rng: np.random.Generator, t: np.ndarray, stages: list[Stage]
) -> tuple[np.ndarray, np.ndarray]:
    """(drift, jitter) with each stage's own signals, cross-faded at the boundaries (sessions 1-14)."""
    drift = np.zeros_like(t)
    jitter = np.zeros((t.size, 2))
    for w, stage in zip(_stage_weights(stages, t), stages, strict=True):
        d = _tones(rng, t, stage.drift_bandwidth_hz / 8.0, stage.drift_bandwidth_hz)
        inside = (t >= stage.start_s) & (t < stage.end_s)
        peak = float(np.max(np.abs(d[inside]))) if inside.any() else 1.0
        drift += w * stage.drift_amplitude_m * d / max(peak, 1e-12)
        lo, hi = stage.noise_band_hz
        for axis in range(2):
            jitter[:, axis] += w * stage.noise_std_m * _tones(rng, t, lo, hi)
    return drift, jitter


def drifted_track(nominal: NominalTrack, drift: np.ndarray) -> np.ndarray:
    """The nominal track moved across itself by `drift` (left of the motion positive), sampled as
    the track: the truth without its jitter."""
    heading = nominal.heading(nominal.t)
    return nominal.xy + drift[:, None] * np.stack([-np.sin(heading), np.cos(heading)], -1)


def make_world(scenario: Scenario, seed: int, dt: float = 0.01) -> World:
    nominal = build_track(scenario, dt)
    t = nominal.t
    rng = np.random.default_rng([seed, 0xD21F7])
    drift = np.zeros_like(t)
    jitter = np.zeros_like(nominal.xy)
    stages = list(scenario.stages)
    if stages and scenario.stage_blend == "glide":
        drift, jitter = _glided(rng, t, stages)
    elif stages:
        drift, jitter = _crossfaded(rng, t, stages)
    return World(scenario, nominal, t, drifted_track(nominal, drift) + jitter, drift)
