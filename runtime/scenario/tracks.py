"""The drone's nominal ground track as a function of time.

Built-in shapes are drawn as dense polylines and walked at constant speed by arc length; recorded
tracks are interpolated in time. Either way the result is a `NominalTrack`: position and heading
at any time, cheap to evaluate on arrays.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from runtime.errors import ConfigError
from runtime.geometry import rotation
from runtime.scenario.model import Scenario, TrackSpec

_MAX_SAMPLES = 20_000_000  # a track's samples or polyline points: ~55 h at 1 m/s; 160 MB an array
_POLYLINE_STEP_M = 0.01  # chord sag on a 5 m radius at this step is 2.5e-6 m: far below any noise


@dataclass(frozen=True)
class NominalTrack:
    """Samples (t, xy) of the undisturbed track; positions between samples are interpolated."""

    t: np.ndarray
    xy: np.ndarray

    def position(self, t: np.ndarray | float) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        return np.stack([np.interp(t, self.t, self.xy[:, 0]), np.interp(t, self.t, self.xy[:, 1])], -1)

    def heading(self, t: np.ndarray | float) -> np.ndarray:
        """Direction of motion; held from the last moving sample while the track is at rest."""
        d = np.gradient(self.xy, self.t, axis=0)
        h = np.arctan2(d[:, 1], d[:, 0])
        moving = np.hypot(d[:, 0], d[:, 1]) > 1e-6
        if moving.any():
            # At rest the heading is the last moving sample's; before the first one (a hover at the
            # start) the first moving sample's, not atan2(0, 0) = 0 whatever the track's heading.
            first = int(np.argmax(moving))
            idx = np.maximum.accumulate(np.where(moving, np.arange(len(h)), first))
            h = h[idx]
        return np.interp(t, self.t, np.unwrap(h))

    def velocity(self, t: np.ndarray | float) -> np.ndarray:
        d = np.gradient(self.xy, self.t, axis=0)
        t = np.asarray(t, dtype=float)
        return np.stack([np.interp(t, self.t, d[:, 0]), np.interp(t, self.t, d[:, 1])], -1)


def _bounded(n: float, what: str, fields: str, scenario: str) -> int:
    """`n` samples as an int, or a ConfigError naming the scenario fields that set it: a file that
    validates can still ask for more samples than a machine holds (MemoryError, OverflowError)."""
    if not n <= _MAX_SAMPLES:
        raise ConfigError(
            f"scenario {scenario!r}: the track needs {n:.3g} {what} (at most {_MAX_SAMPLES:g}): see {fields}"
        )
    return int(n)


def _shape_polyline(spec: TrackSpec, length: float, scenario: str) -> np.ndarray:
    """A dense polyline of the shape in its own frame (start at the origin, heading +x)."""
    n = max(
        2,
        _bounded(math.ceil(length / _POLYLINE_STEP_M) + 1, "path points", _PATH_FIELDS[spec.kind], scenario),
    )
    s = np.linspace(0.0, length, n)
    if spec.kind == "straight":
        return np.stack([s, np.zeros_like(s)], -1)
    if spec.kind == "arc":
        sign = 1.0 if spec.turn == "left" else -1.0
        r = spec.radius_m
        phi = np.clip(s - spec.lead_in_m, 0.0, None) / r
        x = np.where(s < spec.lead_in_m, s, spec.lead_in_m + r * np.sin(phi))
        y = np.where(s < spec.lead_in_m, 0.0, sign * r * (1.0 - np.cos(phi)))
        return np.stack([x, y], -1)
    if spec.kind == "sine":
        # Drawn against x with enough margin: the path is longer than its x extent.
        x = np.linspace(0.0, length, n)
        y = spec.amplitude_m * np.sin(2.0 * np.pi * x / spec.wavelength_m)
        return np.stack([x, y], -1)
    if spec.kind == "figure_eight":
        # Lemniscate of Gerono, started at its crossing point heading +x.
        r = spec.radius_m
        laps = max(1, math.ceil(length / (6.1 * r)))
        phi = np.linspace(0.0, 2.0 * np.pi * laps, n * 2)
        return np.stack([r * np.sin(phi), r * np.sin(phi) * np.cos(phi)], -1)
    if spec.kind == "waypoints":
        pts = np.asarray(spec.points, dtype=float)
        return pts - pts[0]
    raise ConfigError(f"track kind {spec.kind!r} is not a built-in shape")


def _distance(t: np.ndarray, speed: float, hold: float, accel: float | None) -> np.ndarray:
    """Arc length travelled by time t: hover for `hold`, speed up at `accel`, then cruise."""
    tau = np.clip(t - hold, 0.0, None)
    if accel is None:
        return speed * tau
    ramp = speed / accel
    return np.where(tau < ramp, 0.5 * accel * tau**2, 0.5 * accel * ramp**2 + speed * (tau - ramp))


def _walk(polyline: np.ndarray, spec: TrackSpec, duration: float, dt: float) -> NominalTrack:
    seg = np.hypot(*np.diff(polyline, axis=0).T)
    keep = np.concatenate([[True], seg > 0])
    polyline = polyline[keep]
    s = np.concatenate([[0.0], np.cumsum(seg[seg > 0])])
    t = np.arange(0.0, duration + dt, dt)
    # At the polyline's end the drone hovers there (waypoints run out before the duration).
    travelled = np.minimum(_distance(t, spec.speed_mps, spec.hold_s, spec.accel_mps2), s[-1])
    xy = np.stack([np.interp(travelled, s, polyline[:, 0]), np.interp(travelled, s, polyline[:, 1])], -1)
    return NominalTrack(t, xy)


def _place(xy: np.ndarray, spec: TrackSpec) -> np.ndarray:
    return xy @ rotation(math.radians(spec.heading_deg)).T + np.array([spec.start.x, spec.start.y])


_PATH_FIELDS = {
    "straight": "duration_s, track.speed_mps",
    "arc": "duration_s, track.speed_mps",
    "sine": "duration_s, track.speed_mps, track.amplitude_m / track.wavelength_m",
    "figure_eight": "duration_s, track.speed_mps",
    "waypoints": "duration_s, track.speed_mps",
}


def build_track(scenario: Scenario, dt: float = 0.01) -> NominalTrack:
    """The scenario's nominal track, sampled every dt seconds over its duration (plus a margin)."""
    spec = scenario.track
    duration = scenario.duration_s + 5.0  # predictions look ahead past the end
    _bounded(duration / dt, "time samples", "duration_s", scenario.name)
    if spec.kind in ("csv", "tlog"):
        from runtime.scenario import recorded

        path = scenario.resolve(spec.path or "")
        rec = (
            recorded.load_csv_track(path)
            if spec.kind == "csv"
            else recorded.load_tlog_track(path, segment=spec.segment)
        )
        t_rec = (rec.t - rec.t[0]) / spec.time_scale
        t = np.arange(0.0, duration + dt, dt)
        xy = np.stack([np.interp(t, t_rec, rec.xy[:, 0]), np.interp(t, t_rec, rec.xy[:, 1])], -1)
        return NominalTrack(t, _place(xy - rec.xy[0], spec))
    length = spec.speed_mps * duration * 1.05 + 1.0
    if spec.kind == "sine":
        length *= 1.0 + (2.0 * np.pi * spec.amplitude_m / spec.wavelength_m) ** 2
    track = _walk(_shape_polyline(spec, length, scenario.name), spec, duration, dt)
    return NominalTrack(track.t, _place(track.xy, spec))
