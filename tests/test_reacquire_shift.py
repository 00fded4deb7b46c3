"""The scenario's re-acquisition shift (lidar.reacquire_shift_m / reacquire_shift_probability): the
first detection after a dropped frame moves, from its own generator, and nothing else does."""

import numpy as np
import pytest

from runtime.errors import ConfigError
from runtime.scenario.model import load_scenario
from runtime.sim.lidar import make_schedule

SEEDS = range(1, 6)


def _reacquired(detected: np.ndarray) -> np.ndarray:
    """Mask of the detected frames whose previous frame was dropped."""
    mask = np.zeros(detected.size, dtype=bool)
    mask[1:] = detected[1:] & ~detected[:-1]
    return mask


@pytest.mark.parametrize("seed", SEEDS)
def test_off_by_default_the_schedule_is_the_one_with_an_explicit_zero_shift(seed: int) -> None:
    default = load_scenario()
    explicit = load_scenario(None, {"lidar.reacquire_shift_m": 0.0, "lidar.reacquire_shift_probability": 0.5})
    assert default.lidar.reacquire_shift_m == 0.0
    a, b = make_schedule(default, seed), make_schedule(explicit, seed)
    for name in ("t", "detected", "noise", "pose_noise", "odom_noise"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


@pytest.mark.parametrize("seed", SEEDS)
def test_every_reacquisition_moves_by_the_shift_when_its_probability_is_one(seed: int) -> None:
    base = make_schedule(load_scenario(), seed)
    on = make_schedule(
        load_scenario(None, {"lidar.reacquire_shift_m": 0.15, "lidar.reacquire_shift_probability": 1.0}), seed
    )
    for name in ("t", "detected", "pose_noise", "odom_noise"):
        np.testing.assert_array_equal(getattr(base, name), getattr(on, name), err_msg=name)
    reacquired = _reacquired(base.detected)
    assert reacquired.sum() >= 5  # the paper scenario drops frames: there is something to move
    moved = np.linalg.norm(on.noise - base.noise, axis=1)
    np.testing.assert_allclose(moved[reacquired], 0.15, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(on.noise[~reacquired], base.noise[~reacquired])


def test_a_probability_below_one_moves_about_that_share_and_only_reacquisitions() -> None:
    scenario = load_scenario(
        None, {"lidar.reacquire_shift_m": 0.15, "lidar.reacquire_shift_probability": 0.3}
    )
    paper = load_scenario()
    moved = candidates = 0
    directions = []
    for seed in range(1, 41):
        base, on = make_schedule(paper, seed), make_schedule(scenario, seed)
        reacquired = _reacquired(base.detected)
        delta = on.noise - base.noise
        np.testing.assert_array_equal(delta[~reacquired], 0.0)
        size = np.linalg.norm(delta[reacquired], axis=1)
        taken = size > 0
        np.testing.assert_allclose(size[taken], 0.15, rtol=0, atol=1e-12)
        moved += int(taken.sum())
        candidates += int(reacquired.sum())
        directions.extend(np.arctan2(delta[reacquired][taken, 1], delta[reacquired][taken, 0]))
    assert candidates > 300
    share = moved / candidates
    assert abs(share - 0.3) < 4 * np.sqrt(0.3 * 0.7 / candidates), share
    # Uniform directions: every quadrant gets its share.
    quadrants = np.histogram(np.mod(directions, 2 * np.pi), bins=4, range=(0, 2 * np.pi))[0]
    assert quadrants.min() > 0.15 * len(directions), quadrants


def test_the_shift_draws_from_its_own_generator_so_the_other_draws_do_not_change() -> None:
    # A different probability changes which re-acquisitions move, never the rest of the schedule.
    a = make_schedule(
        load_scenario(None, {"lidar.reacquire_shift_m": 0.2, "lidar.reacquire_shift_probability": 0.2}), 3
    )
    b = make_schedule(load_scenario(), 3)
    keep = ~_reacquired(b.detected)
    np.testing.assert_array_equal(a.noise[keep], b.noise[keep])
    np.testing.assert_array_equal(a.pose_noise, b.pose_noise)


@pytest.mark.parametrize(
    ("field", "value", "says"),
    [
        ("reacquire_shift_m", -0.1, "greater than or equal to 0"),
        ("reacquire_shift_m", float("nan"), "a finite number"),
        ("reacquire_shift_probability", 1.5, "less than or equal to 1"),
        ("reacquire_shift_probability", -0.01, "greater than or equal to 0"),
    ],
)
def test_a_bad_value_is_a_config_error_naming_the_field(field: str, value: float, says: str) -> None:
    with pytest.raises(ConfigError, match=rf"lidar\.{field}: Input should be {says}"):
        load_scenario(None, {f"lidar.{field}": value})
