"""`ugv demo`: the virtual bench end to end as separate processes, with a summary.

It writes a copy of the sim deployment and launch files with free loopback ports into the output
directory, runs them under the launcher (router, simulated CAN bus, ECU, world, drone emulator,
MAVLink bridge, perception, tracker, controller, CAN driver), records every key under
ugv/<id>/** from its own Zenoh session, and at the end prints and writes DIR/summary.json:
tracking and estimation errors against the MAVLink truth, CAN counters, per-key counts and rates,
and the pipeline latency (perception bridge publication -> first CAN command frame computed from
that detection, minus the deliberate wait for the control tick) and the detection age.

summary.json is strict JSON: a figure without a value (a percentile of no samples, the `wait`
stage's share) is null, never NaN, which JSON has not (Python's json wrote it, and jq, JavaScript
and Go refused the file). The recording goes to DIR/recording.mcap, written by the ground
station's writer (runtime/groundstation/mcapfile.py: the format of `ugv record`, which `ugv
report` and `ugv replay` read), and to DIR/recording.jsonl (one JSON line per sample: t, key,
payload), which scripts and tests read; clouds (sensor/points) are counted, not kept, in both.

Before it starts anything, the world's deployment is checked against the lidar its scenario
simulates, as the world node checks it (runtime/nodes/sim_calibration.py): a difference is refused
(a ConfigError) unless `sim.allow_calibration_mismatch` opts into the experiment; then each
difference is in the summary's `calibration_mismatch`.
"""

from __future__ import annotations

import json
import logging
import math
import re
import socket
import threading
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from runtime.groundstation.mcapfile import McapRecorder
from runtime.groundstation.state import covered_truth
from runtime.latency import rehearsal_report, stage_rows, stage_table, tick_report
from runtime.launch.spec import LaunchSpec, load_launch
from runtime.launch.supervisor import Supervisor

log = logging.getLogger(__name__)
DEPLOY = Path(__file__).resolve().parents[1] / "deploy"
SIM_LAUNCH = DEPLOY / "launch" / "sim.toml"
SIM_DEPLOYMENT = DEPLOY / "config" / "sim.toml"


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class Ports:
    router: int
    simbus: int
    mavlink: int

    @classmethod
    def pick(cls) -> Ports:
        return cls(free_port(), free_port(), free_port(socket.SOCK_DGRAM))


@dataclass(frozen=True)
class Overrides:
    """Settings of the sim deployment that a bench changes; None keeps the file's."""

    tick_schedule: str | None = None  # control.tick_schedule: the controller's tick rule
    rehearse: tuple[str, ...] | None = None  # control.rehearse: the nodes that rehearse
    cpu_latency_hold: bool | None = None  # cpu_latency.hold: the bridge holds the CPU latency request

    def apply(self, text: str) -> str:
        """The deployment file's text with these settings (the file leaves them commented out)."""
        if self.tick_schedule is not None:
            text = _set(text, "control", "tick_schedule", f'"{self.tick_schedule}"')
        if self.rehearse is not None:
            text = _set(text, "control", "rehearse", "[" + ", ".join(f'"{n}"' for n in self.rehearse) + "]")
        if self.cpu_latency_hold is not None:
            text = _set(text, "cpu_latency", "hold", "true" if self.cpu_latency_hold else "false")
        return text


def _set(text: str, section: str, key: str, value: str) -> str:
    """`key = value` first in `[section]` (its header may carry a comment), or in a new section."""
    header = re.compile(rf"^\[{re.escape(section)}\][ \t]*(#[^\n]*)?\n", re.MULTILINE)
    line = f"{key} = {value}\n"
    if header.search(text) is None:
        return f"{text.rstrip()}\n\n[{section}]\n{line}"
    return header.sub(lambda m: m.group(0) + line, text, count=1)


def replaced(text: str, old: str, new: str, source: Path, count: int = -1) -> str:
    """`text` with `old` replaced, or a RuntimeError naming `source` when `old` is not there: the
    demo rewrites the shipped sim deployment by its text, and an edit of that file that moved a
    value (the simulated CAN bus's port, the MAVLink port) would leave the demo's free port unused
    and two runs colliding on the shipped one."""
    if old not in text:
        raise RuntimeError(
            f"{source}: no longer contains {old!r}, which the demo rewrites: update runtime/demo.py"
        )
    return text.replace(old, new, count)


def write_deployment(
    out: Path,
    ports: Ports,
    *,
    seed: int | None = None,
    sensor: str | None = None,
    overrides: Overrides | None = None,
) -> Path:
    """The sim deployment with these ports and absolute paths, as out/deployment.toml.

    sensor: "points" makes the world publish clouds and the perception node detect in them;
    overrides: the settings a bench changes (`Overrides`).
    """
    src = SIM_DEPLOYMENT
    text = src.read_text()
    text = replaced(text, '"../', f'"{DEPLOY}/', src)
    text = replaced(text, "port = 29536", f"port = {ports.simbus}", src)  # [can.bus] options.port
    text = replaced(text, "udpin:127.0.0.1:14550", f"udpin:127.0.0.1:{ports.mavlink}", src)
    if seed is not None:
        text = replaced(text, "seed = 1\n", f"seed = {seed}\n", src, 1)
    if sensor is not None:  # "points": the world publishes clouds, the perception node detects
        text = replaced(text, 'sensor = "detections"', f'sensor = "{sensor}"', src, 1)
    if overrides is not None:
        text = overrides.apply(text)
    path = out / "deployment.toml"
    path.write_text(text)
    return path


def sim_launch(deployment: Path, ports: Ports, log_dir: Path | None = None) -> tuple[LaunchSpec, str]:
    base = load_launch(SIM_LAUNCH)
    procs = []
    for p in base.process:
        if p.name == "simbus":
            p = p.model_copy(
                update={"command": [c if c != "29536" else str(ports.simbus) for c in p.command or []]}
            )
        elif p.config:
            p = p.model_copy(update={"config": str(deployment)})
        procs.append(p)
    endpoint = f"tcp/127.0.0.1:{ports.router}"
    spec = base.model_copy(update={"process": procs, "log_dir": str(log_dir) if log_dir else None})
    return spec, endpoint


@dataclass
class Recorder:
    """Every sample under ugv/<id>/**: arrival time, key, bytes."""

    vehicle_id: str
    samples: list[tuple[float, str, bytes]] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def on_sample(self, sample: Any) -> None:
        t = time.time()
        with self.lock:
            key = str(sample.key_expr)
            # Clouds (640 KB a frame) are counted, not kept: 36 s of them would be 230 MB.
            data = b"" if key.endswith("/sensor/points") else bytes(sample.payload.to_bytes())
            self.samples.append((t, key, data))

    def by_key(self) -> dict[str, list[tuple[float, bytes]]]:
        out: dict[str, list[tuple[float, bytes]]] = defaultdict(list)
        with self.lock:
            for t, key, data in self.samples:
                out[key].append((t, data))
        return out


def write_mcap(path: Path, rec: Recorder) -> dict[str, int]:
    """The recorded samples as MCAP (runtime/groundstation/mcapfile.py), log time their arrival at
    the demo's session; the counts: written, and skipped (a cloud's emptied payload, no JSON)."""
    import runtime

    meta = {"recorder": f"ugv demo (ugv-runtime {runtime.__version__})", "keys": f"ugv/{rec.vehicle_id}/**"}
    with rec.lock:
        samples = list(rec.samples)
    with McapRecorder(path, meta) as mcap:
        for t, key, data in samples:
            mcap.write(key, data, t)
    return {"written": mcap.written, "skipped": mcap.skipped}


def strict_json(value: Any) -> Any:
    """`value` with every float that is not finite (NaN: no value) as None, for strict JSON."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: strict_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [strict_json(v) for v in value]
    return value


def write_summary(path: Path, summary: dict[str, Any]) -> None:
    """summary.json (and `ugv bench latency`'s latency.json): strict JSON, null where a figure has
    no value (the in-memory summary keeps NaN there, which the command's table prints as nan)."""
    path.write_text(json.dumps(strict_json(summary), indent=2, allow_nan=False) + "\n")


def _stats(values: list[float]) -> dict[str, float]:
    if not values:
        return {"p50": float("nan"), "p99": float("nan"), "max": float("nan"), "n": 0}
    a = np.asarray(values)
    return {
        "p50": float(np.percentile(a, 50)),
        "p99": float(np.percentile(a, 99)),
        "max": float(a.max()),
        "n": int(a.size),
    }


def summarize(rec: Recorder, warmup_s: float = 2.0) -> dict[str, Any]:
    vid = rec.vehicle_id
    keys = rec.by_key()
    root = f"ugv/{vid}/"

    def docs(short: str) -> list[dict[str, Any]]:
        return [json.loads(d) for _, d in keys.get(root + short, [])]

    def spans(short: str) -> list[dict[str, Any]]:  # batched span documents (runtime/nodes/spans.py)
        return [s for d in docs(short) for s in d.get("spans", ())]

    epochs = docs("sim/epoch")
    epoch = epochs[0]["epoch"] if epochs else 0.0
    truth = docs("target/truth")
    summary: dict[str, Any] = {}
    if truth:
        tt = np.array([d["stamp"] for d in truth])
        tx, ty = np.array([d["x"] for d in truth]), np.array([d["y"] for d in truth])

        def err(stamp: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
            # As `ugv report` (runtime/groundstation/metrics.py): never across a truth outage
            covered, g = covered_truth(stamp, tt, np.column_stack([tx, ty]))
            inside = covered & (stamp >= epoch + warmup_s)
            return np.hypot(x - g[:, 0], y - g[:, 1])[inside]

        poses = docs("vehicle/pose")
        if poses:
            e = err(
                np.array([p["stamp"] for p in poses]),
                np.array([p["x"] for p in poses]),
                np.array([p["y"] for p in poses]),
            )
            summary["tracking"] = (
                {"rms_error_m": float(np.sqrt(np.mean(e**2))), "max_error_m": float(e.max())}
                if e.size
                else {}
            )
        ests = docs("target/estimate")
        if ests:
            e = err(
                np.array([p["stamp"] for p in ests]),
                np.array([p["x"] for p in ests]),
                np.array([p["y"] for p in ests]),
            )
            summary["estimation"] = {"mean_error_m": float(e.mean())} if e.size else {}
    stats = docs("diag/can_driver/stats")
    last = stats[-1] if stats else {}
    summary["can"] = {
        "commands_sent": int(last.get("commands_sent", 0)),
        "status_received": int(last.get("status_received", 0)),
        "rejected": int(last.get("rejected", 0)),
    }
    summary["keys"] = {}
    for key, samples in sorted(keys.items()):
        if "/diag/" in key:
            continue
        times = [t for t, _ in samples]
        span = times[-1] - times[0] if len(times) > 1 else 0.0
        summary["keys"][key] = {"count": len(times), "rate_hz": (len(times) - 1) / span if span > 0 else 0.0}
    sent = {d["seq"]: d["sent"] for d in docs("perception/detection") if d.get("sent") is not None}
    # Ages count while the sensor runs: up to one frame interval after its last frame. The
    # recording outlasts the scenario (its last 0.5 s), when no frame can come and the ages of
    # the commands the controller keeps sending grow by construction (its watchdog's business).
    times = np.sort(np.fromiter(sent.values(), float)) if sent else np.zeros(0)
    sensor_end = times[-1] + float(np.median(np.diff(times))) if times.size > 1 else float("inf")
    pipeline, age, first_age, seen = [], [], [], set()
    for tx in docs("diag/can_driver/tx"):
        seq = tx.get("detection_seq")
        if seq is None or seq not in sent:
            continue
        wait = (tx.get("wait_ms") or 0.0) / 1e3
        if tx["t_send"] <= sensor_end:
            age.append((tx["t_send"] - sent[seq]) * 1e3)
        if seq not in seen:  # the first CAN frame computed from this detection
            seen.add(seq)
            pipeline.append((tx["t_send"] - sent[seq] - wait) * 1e3)
            first_age.append((tx["t_send"] - sent[seq]) * 1e3)
    summary["latency_ms"] = {
        "pipeline": _stats(pipeline),
        # Every command frame while the sensor runs (the controller's tick rule decides how old
        # the detection behind each is: docs/latency.md).
        "detection_age": _stats(age),
        # The first frame computed from each detection: its wait for the tick included.
        "detection_age_first_frame": _stats(first_age),
    }
    # Where the milliseconds go (the nodes' own spans) and how the controller ticked.
    ctl = spans("diag/controller/spans")
    rows = stage_rows(
        docs("perception/detection"), spans("diag/tracker/spans"), ctl, docs("diag/can_driver/tx")
    )
    summary["latency_ms"]["stages"] = stage_table(rows)
    summary["latency_ms"]["rehearsal"] = rehearsal_report(rows)
    summary["ticks"] = tick_report(d for d in ctl if d["t_in"] >= epoch + warmup_s)
    return summary


def run_demo(
    duration_s: float | None,
    out: Path,
    progress=None,
    seed: int | None = None,
    sensor: str | None = None,
    *,
    secure: bool = False,
    overrides: Overrides | None = None,
) -> dict[str, Any]:
    """The bench for `duration_s` (default: the scenario's). `secure`: the vehicle's router instead
    of the loopback one (TLS for the ground station, passwords for everyone: docs/groundstation.md);
    `sensor`, `overrides`: see `write_deployment`."""
    from runtime.bus.session import open_session
    from runtime.nodes.settings import load_deployment
    from runtime.nodes.sim_calibration import check_sim_calibration
    from runtime.scenario.model import load_scenario

    out = out.resolve()  # the launch file resolves relative paths against its own folder
    out.mkdir(parents=True, exist_ok=True)
    ports = Ports.pick()
    bench = None
    if secure:
        from runtime.groundstation.bench import secure_launch

        bench = secure_launch(
            out,
            ports,
            seed=seed,
            log_dir=out / "logs",
            sensor=sensor,
            overrides=overrides,
        )
        deployment_path, spec, endpoint = bench.deployment, bench.spec, bench.endpoint
        (out / "endpoint_tls.txt").write_text(bench.tls_endpoint + "\n")
    else:
        deployment_path = write_deployment(out, ports, seed=seed, sensor=sensor, overrides=overrides)
        spec, endpoint = sim_launch(deployment_path, ports, out / "logs")
    (out / "endpoint.txt").write_text(endpoint + "\n")  # for `ugv monitor --connect` (docs/groundstation.md)
    dep = load_deployment(deployment_path)
    scenario_path = dep.resolve(dep.sim.scenario)
    scenario = load_scenario(scenario_path)
    # The world refuses it at its start too, but the launcher would only restart it until it gave up.
    mismatches = check_sim_calibration(dep, scenario, str(deployment_path), str(scenario_path))
    for line in mismatches:
        log.warning("calibration-error experiment (sim.allow_calibration_mismatch): %s", line)
    duration = duration_s if duration_s is not None else scenario.duration_s
    log_lines: list[str] = []
    sup = Supervisor(spec, router_endpoint=endpoint, sink=log_lines.append)
    stop = threading.Event()
    result: list[int] = []
    th = threading.Thread(target=lambda: result.append(sup.run(stop)), name="launcher", daemon=True)
    th.start()
    rec = Recorder(dep.vehicle_id)
    try:
        # The launcher compiles the kernels before it spawns anything: seconds with a warm cache,
        # minutes after an update without `ugv compile`. Connect once the router is up.
        while not sup.started.wait(0.1):
            if sup.failed or not th.is_alive():
                raise RuntimeError("the virtual bench did not start: see " + str(out / "logs"))
        if bench is not None:
            opened = bench.vehicle_link().open()
        else:
            # A peer like the nodes (not a client of the router): the recording then has the
            # arrival order the nodes saw, which a replay into a live tracker reproduces.
            opened = open_session(DEPLOY / "zenoh" / "node.json5", connect=[endpoint])
        with opened as session:
            sub = session.declare_subscriber(f"ugv/{dep.vehicle_id}/**", rec.on_sample)
            # The run lasts from the world's epoch (its t = 0) for the scenario's duration.
            deadline = time.monotonic() + 30.0
            while not any(k.endswith("/sim/epoch") for _, k, _ in list(rec.samples)):
                if time.monotonic() > deadline or sup.failed:
                    raise RuntimeError("the virtual bench did not start: see " + str(out / "logs"))
                time.sleep(0.05)
            epoch = json.loads(next(d for _, k, d in rec.samples if k.endswith("/sim/epoch")))["epoch"]
            end = epoch + duration + 0.5
            while time.time() < end and not sup.failed:
                if progress:
                    progress(min(duration, max(0.0, time.time() - epoch)), duration)
                time.sleep(0.2)
            sub.undeclare()
    finally:
        stop.set()
        th.join(timeout=30)
    with (out / "recording.jsonl").open("w") as fh:  # everything seen, for later analysis
        for t, key, data in rec.samples:
            fh.write(json.dumps({"t": t, "key": key, "payload": data.decode(errors="replace")}) + "\n")
    summary = summarize(rec)
    summary["recording"] = write_mcap(out / "recording.mcap", rec)
    summary["duration_s"] = duration
    summary["launcher_exit"] = result[0] if result else None
    if mismatches:
        summary["calibration_mismatch"] = mismatches
    write_summary(out / "summary.json", summary)
    (out / "launch.log").write_text("\n".join(log_lines) + "\n")
    return summary
