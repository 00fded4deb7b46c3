"""runtime/precompile.py: which tracker files a launch's kernel nodes read, and the compile step."""

from __future__ import annotations

from pathlib import Path

from runtime.launch.spec import LaunchSpec, load_launch
from runtime.precompile import compile_pipelines, tracker_files

DEPLOY = Path(__file__).resolve().parents[1] / "deploy"


def test_the_sim_launch_compiles_the_one_tracker_file_its_kernel_nodes_read():
    assert tracker_files(load_launch(DEPLOY / "launch" / "sim.toml")) == [(DEPLOY / "tracker.toml").resolve()]


def test_a_launch_without_kernel_nodes_compiles_nothing():
    spec = LaunchSpec(
        process=[{"name": "ecu", "node": "ecu", "config": "x.toml"}, {"name": "c", "command": ["true"]}]
    )
    assert tracker_files(spec) == []  # the ECU's deployment is not even read


def test_compile_pipelines_builds_every_pipeline():
    n, seconds = compile_pipelines()
    assert n >= 2 and seconds >= 0.0
