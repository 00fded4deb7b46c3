import math

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from runtime.geometry import Pose2D, TurntableMount, global_to_turntable, turntable_to_global, wrap_angle

finite = st.floats(-100, 100, allow_nan=False)
angle = st.floats(-10, 10, allow_nan=False)


@given(finite, finite, angle, finite, finite, angle, finite, finite)
def test_turntable_round_trip(x, y, th, mx, my, myaw, px, py):
    pose, mount = Pose2D(x, y, th), TurntableMount(mx, my, myaw)
    p = np.array([px, py])
    back = turntable_to_global(global_to_turntable(p, pose, mount), pose, mount)
    np.testing.assert_allclose(back, p, atol=1e-9)


def test_turntable_known_values():
    # Vehicle at (1, 2) facing +y, turntable 0.5 m ahead: a target 1 m ahead of the turntable
    # sits at (1, 3.5) in the global frame (Eq. 4 by hand).
    pose, mount = Pose2D(1.0, 2.0, math.pi / 2), TurntableMount(0.5, 0.0, 0.0)
    np.testing.assert_allclose(turntable_to_global(np.array([1.0, 0.0]), pose, mount), [1.0, 3.5], atol=1e-12)
    np.testing.assert_allclose(global_to_turntable(np.array([0.0, 2.5]), pose, mount), [0.0, 1.0], atol=1e-12)


def test_vectorised_transform_matches_single():
    pose, mount = Pose2D(0.3, -1.0, 0.7), TurntableMount(0.2, 0.1, 0.3)
    pts = np.random.default_rng(0).normal(size=(20, 2))
    many = global_to_turntable(pts, pose, mount)
    for p, q in zip(pts, many, strict=True):
        np.testing.assert_allclose(global_to_turntable(p, pose, mount), q)


@given(st.floats(-1e4, 1e4, allow_nan=False))
def test_wrap_angle_range(a):
    w = wrap_angle(a)
    assert -math.pi < w <= math.pi
    assert math.isclose(math.cos(w), math.cos(a), abs_tol=1e-6)
