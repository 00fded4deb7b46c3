"""The simulated truth: the drone's ground position over time, with crosswind drift and jitter.

Disturbances follow the scenario's stages. Each stage owns a band-limited random drift across the
track, scaled so that its peak inside the stage equals the stage's `drift_amplitude_m` (the paper's
"maximum lateral drift of 0.33 m"), and a high-frequency jitter of a given standard deviation.
Stages are blended with smooth cross-fades so the truth stays continuous and differentiable.
Everything is a sum of seeded sinusoids, evaluated on a fine grid once and interpolated.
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


def make_world(scenario: Scenario, seed: int, dt: float = 0.01) -> World:
    nominal = build_track(scenario, dt)
    t = nominal.t
    heading = nominal.heading(t)
    normal = np.stack([-np.sin(heading), np.cos(heading)], -1)
    rng = np.random.default_rng([seed, 0xD21F7])
    drift = np.zeros_like(t)
    jitter = np.zeros_like(nominal.xy)
    if scenario.stages:
        weights = _stage_weights(list(scenario.stages), t)
        for w, stage in zip(weights, scenario.stages, strict=True):
            d = _tones(rng, t, stage.drift_bandwidth_hz / 8.0, stage.drift_bandwidth_hz)
            inside = (t >= stage.start_s) & (t < stage.end_s)
            peak = float(np.max(np.abs(d[inside]))) if inside.any() else 1.0
            drift += w * stage.drift_amplitude_m * d / max(peak, 1e-12)
            lo, hi = stage.noise_band_hz
            for axis in range(2):
                jitter[:, axis] += w * stage.noise_std_m * _tones(rng, t, lo, hi)
    xy = nominal.xy + drift[:, None] * normal + jitter
    return World(scenario, nominal, t, xy, drift)
