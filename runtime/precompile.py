"""Compile (or load) the hot path's numba kernels before the nodes that run them start.

A kernel compiles once per version of its sources (runtime/jit.py) and then loads from the cache
in milliseconds. A node that finds no cache compiles at its construction: 8-40 s per core here.
That must never happen to a node on the vehicle's hot path: a restarted tracker or controller would
leave the vehicle stopped that long, and nodes starting together would compile concurrently. So
`ugv compile` fills the cache after an install, the launcher runs the same step before it starts
any process (a second when the cache is warm), and a warm spare of a kernel node runs it while it
waits, so that its promotion costs no compile.
"""

from __future__ import annotations

import time
from pathlib import Path

from runtime.launch.spec import LaunchSpec

# The nodes whose cores are compiled kernels (the perception bridge's clustering, the tracker's
# estimator and predictor, the controller).
KERNEL_NODES = frozenset({"perception", "tracker", "controller"})


def compile_pipelines(tracker_path: str | Path | None = None) -> tuple[int, float]:
    """Build every pipeline's cores of a tracker file once, and the detector's kernel (it does not
    depend on any file); (pipelines, seconds)."""
    from runtime.controller import make_controller
    from runtime.estimator import make_estimator
    from runtime.geometry import TurntableMount
    from runtime.perception.detector import warm_detector
    from runtime.predictor import make_predictor
    from runtime.tracker_config import load_tracker, vehicle_path
    from runtime.vehicle.params import load_vehicle

    t0 = time.perf_counter()
    warm_detector()
    tracker = load_tracker(tracker_path)
    vehicle = load_vehicle(vehicle_path(tracker))
    mount = TurntableMount(0.0, 0.0, 0.0)  # the kernels do not depend on the calibration's values
    for name, pipe in tracker.tracking.pipelines.items():
        make_estimator(pipe.estimator, tracker.pipeline_estimator_params(name), mount, tracker.sensor.noise())
        make_predictor(pipe.predictor, tracker.pipeline_predictor_params(name))
        make_controller(pipe.controller, tracker.pipeline_controller_params(name), vehicle)
    return len(tracker.tracking.pipelines), time.perf_counter() - t0


def tracker_files(spec: LaunchSpec) -> list[Path]:
    """The tracker files the launch's kernel nodes read (through their deployment files)."""
    from runtime.nodes.settings import load_deployment

    out: list[Path] = []
    for proc in spec.process:
        if proc.node in KERNEL_NODES and proc.config:
            dep = load_deployment(spec.resolve(proc.config))
            path = Path(dep.resolve(dep.tracker)).resolve()
            if path not in out:
                out.append(path)
    return out


def compile_for_launch(spec: LaunchSpec) -> float:
    """`compile_pipelines` for every tracker file of the launch; seconds (0 without kernel nodes)."""
    return sum(compile_pipelines(path)[1] for path in tracker_files(spec))
