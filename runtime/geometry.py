"""Planar frames of the paper (Sec. II-A): global Sigma_G, body Sigma_B, turntable Sigma_T.

Conventions (DESIGN.md, "Frames and units"): SI units, radians, angles wrapped to (-pi, pi],
heading counter-clockwise from the global x axis, body x forward and y left (REP 103).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def wrap_angle(angle: float | np.ndarray) -> float | np.ndarray:
    """Wrap an angle (or array of angles) into (-pi, pi]."""
    wrapped = np.pi - np.mod(np.pi - np.asarray(angle, dtype=float), 2.0 * np.pi)
    return float(wrapped) if np.ndim(wrapped) == 0 else wrapped


def rotation(theta: float) -> np.ndarray:
    """2x2 rotation matrix R(theta), Eq. (1): maps a vector of the rotated frame into the parent."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


@dataclass(frozen=True)
class Pose2D:
    """A planar pose of the vehicle in Sigma_G."""

    x: float
    y: float
    heading: float

    @property
    def position(self) -> np.ndarray:
        return np.array([self.x, self.y])


@dataclass(frozen=True)
class TurntableMount:
    """Where the turntable sits on the body: ^B P_T and ^B theta_T (the paper fixes it to 0)."""

    x: float = 0.0
    y: float = 0.0
    yaw: float = 0.0

    @property
    def offset(self) -> np.ndarray:
        return np.array([self.x, self.y])


def turntable_to_global(p_t: np.ndarray, pose: Pose2D, mount: TurntableMount) -> np.ndarray:
    """Eq. (4): ^T P_D -> P_D. Accepts one point (2,) or many (N, 2)."""
    p_b = np.asarray(p_t, dtype=float) @ rotation(mount.yaw).T + mount.offset
    return p_b @ rotation(pose.heading).T + pose.position


def global_to_turntable(p_g: np.ndarray, pose: Pose2D, mount: TurntableMount) -> np.ndarray:
    """Eq. (6) without noise: P_D -> ^T P_D. Accepts one point (2,) or many (N, 2)."""
    p_b = (np.asarray(p_g, dtype=float) - pose.position) @ rotation(pose.heading)
    return (p_b - mount.offset) @ rotation(mount.yaw)


def lateral_component(error: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """Signed component of error vectors (N, 2) to the left of directions given by heading (N,)."""
    return -np.sin(heading) * error[..., 0] + np.cos(heading) * error[..., 1]
