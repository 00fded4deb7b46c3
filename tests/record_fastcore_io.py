"""Record the tracker cores' results before the fast-core work, for tests/test_fastcore_equality.py.

The old IMM/Kalman/motion/observation and ATP/common modules (runtime/ at commit 4b8bfb0) were kept
verbatim under tests/legacy_fastcore until this recording replaced them. It was made at commit
638f78b, the last with that copy, by

    .venv/bin/python -m tests.record_fastcore_io tests/data/fastcore_io.npz

(to record again: `git checkout 638f78b -- tests/legacy_fastcore` first, and delete it after).
Since then deploy/tracker.toml has parameters the old code lacks (the IMM's gate_on), so `main`
can no longer record; a deliberate change of an estimator's results, made in the cores and in the
legacy copy alike, re-records that estimator's cases on the recording's own inputs with
`--replay PATH ESTIMATOR...` (`replay_estimates`). Done once, session 14, for the IMM's mode
transition over dt (the two-mode chain's exp(G dt), stay = (1 + exp(-2 dt / sojourn)) / 2, where
it had been exp(-dt / sojourn)): the legacy imm.py's `stay` changed likewise, then

    python -m tests.record_fastcore_io --replay tests/data/fastcore_io.npz imm

(estimates moved by up to 0.11 mm, velocities 0.7 mm/s, mu_manoeuvre 0.005; statuses unchanged).
The cases are the side-by-side test's: the IMM (4 parameter sets x 2 mounts) and the three gated
EKFs on simulated tracker frames that visit every branch, ATP (5 parameter sets) on 151 histories
(tests/fastcore_inputs.py; the test regenerates these inputs from their seeds), and two lockstep
runs of paper.toml as the "mpc" pipeline, whose inputs are recorded: every frame and odometry the
estimator got, every history and query the predictor got. Each case's parameters, mount and sensor
noise are recorded too (`cases`, JSON), so retuning deploy/tracker.toml does not void the recording.
As in the side-by-side test, the current cores run first (in the lockstep runs they drive the loop)
and the old ones get the same inputs; the two are asserted equal to 1e-12 here as well.

Layout: `cases` and `about`, then per case name (imm_m{mount}_v{variant}, ekf_{name}, atp_v{variant},
lockstep_s{seed}) `<case>_est_*` estimates, `<case>_fc_*` forecasts, `<case>_in_*` recorded inputs.
A field that can be None has a boolean `*_none` beside it (its float row is NaN there). Not stored,
because the recording asserts them equal to an input: an estimate's time (its frame's), a forecast's
times (its query times), a lockstep query (the newest history time + `<case>_in_offsets`).
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from runtime.estimator import make_estimator
from runtime.estimator.base import Estimate, LidarFrame, Odometry
from runtime.geometry import TurntableMount
from runtime.predictor import History, make_predictor
from runtime.predictor.base import Forecast
from runtime.tracker_config import load_tracker
from tests.fastcore_inputs import atp_calls, tracker_frames

REPO = Path(__file__).resolve().parents[1]
TOL = 1e-12

# The IMM as the "mpc" pipeline runs it ({}), with its other transition models and noise.
IMM_VARIANTS: tuple[dict, ...] = (
    {},
    {"frame": "global_turn"},
    {"frame": "relative"},
    {"quiet_accel_psd": 0.003, "sojourn_s": 3.0},
)
IMM_MOUNTS = (TurntableMount(), TurntableMount(0.2, 0.05, 0.03))
IMM_FRAMES = {"n": 700, "seed": 3}
# The single-model gated EKFs: the shared Kalman and motion code changed under these too.
EKF_NAMES = ("cv_ekf", "ekf_cv", "singer_ekf")
EKF_MOUNT = TurntableMount(0.2, 0.05, 0.03)
EKF_FRAMES = {"n": 400, "seed": 5}
ATP_VARIANTS: tuple[dict, ...] = (
    {},  # the shipped [predictor.atp]
    {"n_l": 20, "order": 2, "omega_max": 1.5},
    {"fit": "y_of_x"},
    {"cv_velocity": "latest", "origin": "fit", "final_order": 5},
    {"clip_j": False, "h": 40.0},
)
LOCKSTEP_SEEDS = (1, 4)  # seed 4: the 0.8 s dropout of deploy/tracker.toml's notes


def _rows(values: list, shape: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Stack arrays of one shape; None becomes a NaN row and a True in the mask."""
    none = np.array([v is None for v in values], dtype=bool)
    out = np.full((len(values), *shape), np.nan)
    for i, v in enumerate(values):
        if v is not None:
            a = np.asarray(v, dtype=float)
            assert a.shape == shape, (a.shape, shape)
            out[i] = a
    return out, none


def encode_estimates(ests: list[Estimate], frame_t: list[float]) -> dict[str, np.ndarray]:
    assert [e.t for e in ests] == frame_t, "an estimate's time is not its frame's"
    out = {"status": np.array([e.status for e in ests])}
    for name, shape in (("position", (2,)), ("covariance", (2, 2)), ("velocity", (2,))):
        out[name], out[name + "_none"] = _rows([getattr(e, name) for e in ests], shape)
    # A waiting estimate has fewer extras: each row says which it has.
    names = sorted({k for e in ests for k in e.extras})
    assert all(v is not None for e in ests for v in e.extras.values())
    out["extras"] = np.array([[e.extras.get(k, np.nan) for k in names] for e in ests], dtype=float)
    out["extras_present"] = np.array([[k in e.extras for k in names] for e in ests], dtype=bool)
    out["extras_names"] = np.array(names)
    return out


def encode_forecasts(fcs: list[Forecast], queries: list[np.ndarray]) -> dict[str, np.ndarray]:
    assert all(np.array_equal(f.t, q) for f, q in zip(fcs, queries, strict=True)), "not at the query"
    out = {"ok": np.array([f.ok for f in fcs], dtype=bool), "reason": np.array([f.reason for f in fcs])}
    out["xy"], xy_none = _rows([f.xy for f in fcs], (len(queries[0]), 2))
    assert not xy_none.any()
    out["j_score"], out["j_score_none"] = _rows([f.j_score for f in fcs], ())
    out["weights"], out["weights_none"] = _rows([f.weights for f in fcs], (2,))
    return out


def _same(a, b) -> bool:
    if a is None or b is None:
        return a is None and b is None
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return a.shape == b.shape and bool(np.allclose(a, b, rtol=TOL, atol=TOL, equal_nan=True))


class RecordingEstimator:
    """Steps the current estimator and the old one on the same inputs, checks they agree, keeps
    the inputs and the old one's estimates, and returns the current one's."""

    def __init__(self, new, old) -> None:
        self.new, self.old = new, old
        self.frames: list[LidarFrame] = []
        self.odoms: list[Odometry] = []
        self.out: list[Estimate] = []

    def reset(self) -> None:
        # The replay starts from a fresh estimator: a reset after the first frame would be lost.
        assert not self.frames, "reset mid-run"
        self.new.reset()
        self.old.reset()

    def step(self, frame: LidarFrame, odom: Odometry) -> Estimate:
        est, old = self.new.step(frame, odom), self.old.step(frame, odom)
        assert (est.t, est.status) == (old.t, old.status) and est.extras.keys() == old.extras.keys()
        for name in ("position", "covariance", "velocity"):
            assert _same(getattr(est, name), getattr(old, name)), name
        assert all(_same(est.extras[k], old.extras[k]) for k in est.extras)
        self.frames.append(frame)
        self.odoms.append(odom)
        self.out.append(old)
        return est

    def encode(self) -> dict[str, np.ndarray]:
        return {f"est_{k}": v for k, v in encode_estimates(self.out, [f.t for f in self.frames]).items()}

    def inputs(self) -> dict[str, np.ndarray]:
        z, z_none = _rows([f.position for f in self.frames], (2,))
        odom = np.array([[o.pose.x, o.pose.y, o.pose.heading, o.speed, o.yaw_rate] for o in self.odoms])
        t = np.array([f.t for f in self.frames])
        return {"in_frame_t": t, "in_frame_z": z, "in_frame_z_none": z_none, "in_odom": odom}


class RecordingPredictor:
    """As RecordingEstimator, for ATP (the old one gets a copy of the history, after the current one
    ran, as in the side-by-side test). The lockstep loop's histories are windows of one stream of
    estimates, one point longer each call: the stream is kept once, with each call's window end and
    length."""

    def __init__(self, new, old) -> None:
        self.new, self.old = new, old
        self.stream_t: list[float] = []
        self.stream_xy: list[np.ndarray] = []
        self.end: list[int] = []
        self.length: list[int] = []
        self.queries: list[np.ndarray] = []
        self.out: list[Forecast] = []

    def predict(self, history: History, query_t: np.ndarray) -> Forecast:
        fc = self.new.predict(history, query_t)
        old = self.old.predict(History(history.t.copy(), history.xy.copy()), query_t)
        assert (fc.ok, fc.reason) == (old.ok, old.reason)
        for name in ("t", "xy", "j_score", "weights"):
            assert _same(getattr(fc, name), getattr(old, name)), name
        self.stream_t.append(float(history.t[-1]))
        self.stream_xy.append(np.array(history.xy[-1], dtype=float))
        self.end.append(len(self.stream_t))
        self.length.append(len(history))
        self.queries.append(np.array(query_t, dtype=float))
        self.out.append(old)
        return fc

    def encode(self) -> dict[str, np.ndarray]:
        return {f"fc_{k}": v for k, v in encode_forecasts(self.out, self.queries).items()}

    def inputs(self, offsets: np.ndarray) -> dict[str, np.ndarray]:
        """The loop's inputs: valid after a lockstep run, whose WindowCheckingPredictor checked them."""
        return {
            "in_hist_t": np.array(self.stream_t),
            "in_hist_xy": np.array(self.stream_xy),
            "in_hist_end": np.array(self.end),
            "in_hist_len": np.array(self.length),
            "in_offsets": offsets,
        }


class WindowCheckingPredictor(RecordingPredictor):
    """In the loop: each history must be the stream's newest window, each query its newest time
    plus the loop's offsets, so that both can be rebuilt from the stream."""

    def __init__(self, new, old, offsets: np.ndarray) -> None:
        super().__init__(new, old)
        self.offsets = offsets

    def predict(self, history: History, query_t: np.ndarray) -> Forecast:
        fc = super().predict(history, query_t)
        end, n = self.end[-1], self.length[-1]
        assert np.array_equal(np.array(self.stream_t[end - n : end]), history.t), "not a window"
        assert np.array_equal(np.array(self.stream_xy[end - n : end]), history.xy), "not a window"
        assert np.array_equal(self.stream_t[-1] + self.offsets, query_t), "not the newest time + offsets"
        return fc


def _noise(tracker) -> dict:
    return dataclasses.asdict(tracker.sensor.noise())


def _legacy_estimator(name: str, params: dict, mount: TurntableMount, noise: dict):
    from tests.legacy_fastcore import imm, kalman, observation

    classes = {"imm": imm.Imm, "cv_ekf": kalman.CvEkf, "ekf_cv": kalman.EkfCv, "singer_ekf": kalman.SingerEkf}
    cls = classes[name]
    return cls(cls.Params(**params), mount, observation.SensorNoise(**noise))


def _legacy_atp(params: dict):
    from tests.legacy_fastcore import atp

    return atp.ATP(atp.ATPParams(**params))


def _estimator_pair(name: str, params: dict, mount: TurntableMount, noise: dict) -> RecordingEstimator:
    from runtime.estimator.observation import SensorNoise

    new = make_estimator(name, params, mount, SensorNoise(**noise))
    return RecordingEstimator(new, _legacy_estimator(name, params, mount, noise))


def record_units(tracker, cases: dict[str, dict]) -> dict[str, np.ndarray]:
    data: dict[str, np.ndarray] = {}
    noise = _noise(tracker)
    units = [
        (f"imm_m{m}_v{v}", "imm", {**tracker.pipeline_estimator_params("mpc"), **over}, mount, IMM_FRAMES)
        for m, mount in enumerate(IMM_MOUNTS)
        for v, over in enumerate(IMM_VARIANTS)
    ] + [(f"ekf_{name}", name, tracker.estimator.get(name, {}), EKF_MOUNT, EKF_FRAMES) for name in EKF_NAMES]
    for case, name, params, mount, spec in units:
        pair = _estimator_pair(name, params, mount, noise)
        for frame, odom in tracker_frames(spec["n"], seed=spec["seed"], mount=mount):
            pair.step(frame, odom)
        cases[case] = {
            "family": "imm" if name == "imm" else "ekf",
            "estimator": name,
            "params": params,
            "mount": dataclasses.astuple(mount),
            "noise": noise,
            "frames": spec,
        }
        data.update({f"{case}_{k}": v for k, v in pair.encode().items()})
    for v, over in enumerate(ATP_VARIANTS):
        params = {**tracker.predictor["atp"], **over}
        pred = RecordingPredictor(make_predictor("atp", params), _legacy_atp(params))
        for history, query in atp_calls():
            pred.predict(history, query)
        cases[f"atp_v{v}"] = {"family": "atp", "params": params}
        data.update({f"atp_v{v}_{k}": a for k, a in pred.encode().items()})
    return data


def record_lockstep(tracker, seed: int, cases: dict[str, dict]) -> dict[str, np.ndarray]:
    from runtime.scenario.model import load_scenario
    from runtime.sim.closed_loop import run_tracking
    from runtime.sim.lidar import mount_of
    from runtime.tracker_config import vehicle_path
    from runtime.vehicle.params import load_vehicle

    scenario = load_scenario(REPO / "deploy" / "scenarios" / "paper.toml")
    pipe = tracker.tracking.pipelines["mpc"]
    mount, noise = mount_of(scenario.lidar), _noise(tracker)
    params, atp_params = tracker.pipeline_estimator_params("mpc"), tracker.predictor["atp"]
    # run_tracking's query offsets, computed as it does.
    offsets = np.arange(0.0, tracker.tracking.forecast_horizon_s + 1e-9, tracker.tracking.forecast_step_s)
    est = _estimator_pair("imm", params, mount, noise)
    pred = WindowCheckingPredictor(make_predictor("atp", atp_params), _legacy_atp(atp_params), offsets)
    run_tracking(
        scenario,
        seed,
        est,
        pred,
        pipe.controller,
        tracker.controller.get(pipe.controller, {}),
        load_vehicle(vehicle_path(tracker)),
        forecast_horizon_s=tracker.tracking.forecast_horizon_s,
        forecast_step_s=tracker.tracking.forecast_step_s,
        history_len=tracker.prediction.history_len,
    )
    case = f"lockstep_s{seed}"
    cases[case] = {
        "family": "lockstep",
        "estimator": "imm",
        "params": params,
        "mount": dataclasses.astuple(mount),
        "noise": noise,
        "atp_params": atp_params,
    }
    arrays = {**est.inputs(), **pred.inputs(offsets), **est.encode(), **pred.encode()}
    return {f"{case}_{k}": v for k, v in arrays.items()}


def _commit() -> str:
    def git(*args: str) -> str:
        return subprocess.run(["git", *args], cwd=REPO, capture_output=True, text=True, check=True).stdout

    head = git("rev-parse", "--short", "HEAD").strip()
    return head + ("+uncommitted" if git("status", "--porcelain", "runtime", "tests").strip() else "")


def replay_estimates(path: str, estimators: list[str]) -> None:
    """Record the estimates of the cases of `estimators` (lockstep runs are "imm") again, in place,
    on the recording's own cases: each
    case's recorded parameters, mount and noise, its frames (regenerated from their seeds, or a
    lockstep run's recorded inputs), through the current estimator and the legacy one (asserted
    equal to 1e-12, as `main` does). Everything else is kept: the ATP cases, and the lockstep runs'
    inputs and forecasts, which are ATP's (its recorded histories replay on their own). For a
    deliberate change of an estimator's results made in both the cores and tests/legacy_fastcore;
    `main` can no longer make the recording: deploy/tracker.toml has parameters the old code lacks.
    The other estimators' cases stay as recorded (numpy's last bits have moved since: replayed, they
    agree with their recording to ~0.7 of the 1e-12 tolerance, not bit for bit)."""
    from runtime.estimator.observation import SensorNoise
    from runtime.geometry import Pose2D

    with np.load(path) as npz:
        data = dict(npz)
    cases = json.loads(str(data["cases"]))
    for case, spec in sorted(cases.items()):
        if spec["family"] not in ("imm", "ekf", "lockstep") or spec["estimator"] not in estimators:
            continue
        mount = TurntableMount(*spec["mount"])
        pair = RecordingEstimator(
            make_estimator(spec["estimator"], spec["params"], mount, SensorNoise(**spec["noise"])),
            _legacy_estimator(spec["estimator"], spec["params"], mount, spec["noise"]),
        )
        if spec["family"] == "lockstep":
            pair.reset()  # as run_tracking does
            p = f"{case}_in_"
            z_none, z, odom = data[p + "frame_z_none"], data[p + "frame_z"], data[p + "odom"]
            for i, t in enumerate(data[p + "frame_t"]):
                x, y, heading, speed, yaw_rate = (float(v) for v in odom[i])
                frame = LidarFrame(float(t), None if z_none[i] else z[i].copy())
                pair.step(frame, Odometry(Pose2D(x, y, heading), speed, yaw_rate))
        else:
            for frame, odom in tracker_frames(**spec["frames"], mount=mount):
                pair.step(frame, odom)
        new = pair.encode()
        assert {k for k in data if k.startswith(f"{case}_est_")} == {f"{case}_{k}" for k in new}, case
        data.update({f"{case}_{k}": v for k, v in new.items()})
    data["about"] = np.array(f"{data['about']}; {' '.join(estimators)} re-recorded (--replay) at {_commit()}")
    np.savez_compressed(path, **data)
    print(f"rewrote the estimates of {path}: {data['about']}")


def main(path: str) -> None:
    tracker = load_tracker(REPO / "deploy" / "tracker.toml")
    cases: dict[str, dict] = {}
    data = record_units(tracker, cases)
    for seed in LOCKSTEP_SEEDS:
        data.update(record_lockstep(tracker, seed, cases))
    data["cases"] = np.array(json.dumps(cases, sort_keys=True))
    data["about"] = np.array(
        f"tests/legacy_fastcore (runtime/ at 4b8bfb0), recorded by tests/record_fastcore_io.py at {_commit()}"
    )
    assert all(v.dtype != object for v in data.values())
    np.savez_compressed(path, **data)
    n = sum(v.size for v in data.values() if v.dtype == np.float64)
    print(f"wrote {path}: {len(cases)} cases, {n} float64 values, {Path(path).stat().st_size} bytes")


if __name__ == "__main__":
    replay_estimates(sys.argv[2], sys.argv[3:]) if sys.argv[1] == "--replay" else main(sys.argv[1])
