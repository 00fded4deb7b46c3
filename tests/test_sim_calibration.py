"""In simulation the vehicle's calibration (the deployment's [perception]) must be the lidar the
world simulates (the scenario's): runtime/nodes/sim_calibration.py, the world node's start and
`ugv demo`'s. With perception.mount_x 0.50 against the scenario's 0.30 the demo ran, estimation
error 0.208 m (0.019 m matched), and nothing said why."""

from __future__ import annotations

import logging
import threading
from pathlib import Path

import pytest

from runtime.demo import Ports, write_deployment
from runtime.errors import ConfigError
from runtime.nodes.settings import load_deployment
from runtime.scenario.model import load_scenario

DEPLOY = Path(__file__).resolve().parents[1] / "deploy"
SHIPPED = DEPLOY / "config" / "sim.toml"

# One changed line of the shipped sim deployment each, and the field the difference names.
MISCALIBRATED = [
    ("mount_x = 0.30", "mount_x = 0.50", "perception.mount_x = 0.5", "lidar.mount.x = 0.3"),
    ("mount_y = 0.0", "mount_y = -0.02", "perception.mount_y = -0.02", "lidar.mount.y = 0"),
    ("mount_yaw_deg = 0.0", "mount_yaw_deg = 2.0", "perception.mount_yaw_deg = 2", "lidar.mount.yaw_deg = 0"),
    (
        "ground_z_m = -0.8",
        "ground_z_m = -0.3",
        "perception.detector.ground_z_m = -0.3",
        "sensor_height_m = 0.8",
    ),
    (
        "[perception.detector]",
        "[perception.extrinsic]\nz = 0.1\n\n[perception.detector]",
        "perception.extrinsic.z = 0.1",
        "turntable's axis",
    ),
    ("mount_yaw_deg = 0.0", "mount_yaw_deg = 0.0\nmin_score = 0.95", "perception.min_score = 0.95", "0.9"),
]


def miscalibrated(tmp_path: Path, old: str, new: str) -> Path:
    """The demo's sim deployment (free ports, absolute paths) with `old` replaced by `new`."""
    path = write_deployment(tmp_path, Ports.pick())
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new, 1))
    return path


def mismatches_of(path: Path) -> list:
    from runtime.nodes.sim_calibration import sim_mismatches

    dep = load_deployment(path)
    return sim_mismatches(dep.perception, load_scenario(dep.resolve(dep.sim.scenario)), dep.sim.sensor)


def test_the_shipped_sim_deployment_is_its_scenarios_lidar():
    dep = load_deployment(SHIPPED)
    assert mismatches_of(SHIPPED) == []
    assert dep.sim.allow_calibration_mismatch is False  # the opt-in is off unless a file sets it


@pytest.mark.parametrize(("old", "new", "ours", "theirs"), MISCALIBRATED)
def test_each_pair_that_differs_is_named_with_both_sides(tmp_path, old, new, ours, theirs):
    (found,) = mismatches_of(miscalibrated(tmp_path, old, new))
    line = found.describe("DEP", "SCN")
    assert ours in line and theirs in line and "DEP" in line


def test_differences_within_the_tolerances_are_none(tmp_path):
    """A mount written to the millimetre, a ground within the roughness of the simulated one."""
    path = miscalibrated(tmp_path, "mount_x = 0.30", "mount_x = 0.3004")
    path.write_text(path.read_text().replace("ground_z_m = -0.8", "ground_z_m = -0.78", 1))
    assert mismatches_of(path) == []
    yaw = miscalibrated(tmp_path, "mount_yaw_deg = 0.0", "mount_yaw_deg = 360.0")  # the same direction
    assert mismatches_of(yaw) == []


def test_min_score_matters_only_for_the_worlds_detections(tmp_path):
    path = miscalibrated(tmp_path, "mount_yaw_deg = 0.0", "mount_yaw_deg = 0.0\nmin_score = 0.95")
    path.write_text(path.read_text().replace('sensor = "detections"', 'sensor = "points"', 1))
    assert mismatches_of(path) == []  # clouds carry no score


def world_context(path: Path, endpoint: str):
    from runtime.nodes.settings import NodeContext

    stop = threading.Event()
    stop.set()  # the world returns as soon as it is up: only its start is under test
    return NodeContext("world", load_deployment(path), "ugv1", [endpoint], stop)


def test_the_world_node_refuses_a_calibration_that_is_not_its_lidars(tmp_path):
    """Before it opens a session: the ConfigError names both files and fields (`ugv node` exits 2
    with it, in world.log). On the old code the world ran."""
    from runtime.nodes import world

    path = miscalibrated(tmp_path, "mount_x = 0.30", "mount_x = 0.50")
    with pytest.raises(ConfigError) as refused:
        world.run(world_context(path, f"tcp/127.0.0.1:{Ports.pick().router}"))
    message = str(refused.value)
    assert "perception.mount_x = 0.5" in message and "lidar.mount.x = 0.3" in message
    assert str(DEPLOY / "scenarios" / "paper.toml") in message and str(tmp_path) in message
    assert "sim.allow_calibration_mismatch = true" in message


def test_the_opt_in_runs_the_experiment_and_says_so_at_the_start(tmp_path, caplog):
    from runtime.bus.router import open_router
    from runtime.nodes import world

    path = miscalibrated(tmp_path, "mount_x = 0.30", "mount_x = 0.50")
    path.write_text(path.read_text().replace("[sim]\n", "[sim]\nallow_calibration_mismatch = true\n", 1))
    endpoint = f"tcp/127.0.0.1:{Ports.pick().router}"
    with caplog.at_level(logging.WARNING, logger="runtime.nodes.world"), open_router(endpoint):
        assert world.run(world_context(path, endpoint)) == 0
    warned = [r.getMessage() for r in caplog.records if "calibration-error experiment" in r.getMessage()]
    assert len(warned) == 1 and "perception.mount_x = 0.5" in warned[0]


def test_the_demo_refuses_it_before_it_starts_anything(tmp_path, monkeypatch):
    """`ugv demo` runs the same launch: it refuses at once (`ugv demo` exits 2 with the message),
    where the old code started the bench and ran it miscalibrated."""
    import runtime.demo as demo

    edited = tmp_path / "sim.toml"
    edited.write_text(SHIPPED.read_text().replace("mount_x = 0.30", "mount_x = 0.50", 1))
    monkeypatch.setattr(demo, "SIM_DEPLOYMENT", edited)

    def no_launch(*args, **kwargs):
        raise AssertionError("the demo started its launch")

    monkeypatch.setattr(demo, "Supervisor", no_launch)
    with pytest.raises(ConfigError, match=r"perception\.mount_x = 0\.5 .* lidar\.mount\.x = 0\.3"):
        demo.run_demo(1.0, tmp_path / "out")


def test_a_negative_seed_fails_at_load_naming_the_field(tmp_path):
    """It failed only in the world node at run time ("expected non-negative integer" in world.log,
    `ugv demo --seed -1` "did not start" after 20 s)."""
    path = write_deployment(tmp_path, Ports.pick(), seed=-1)
    with pytest.raises(ConfigError, match=r"sim\.seed: Input should be greater than or equal to 0"):
        load_deployment(path)
