"""The whole virtual bench with its wall clock stepped: every node at once, and the vehicle's
computer against its sensors.

Every process of the bench runs under libfaketime (LD_PRELOAD; the `libfaketime` package ships
the library), reading its clock offset from a file; the monotonic clock is left alone, as NTP or
chrony leave it. Two files: one for the simulated world (CAN bus, ECU, world, drone: the vehicle's
hardware and its sensors' clocks), one for the vehicle's computer (MAVLink, perception, tracker,
controller, CAN driver). libfaketime re-reads the file at the first clock read after each whole
second (FAKETIME_CACHE_DURATION=0), so a step written late in a second lands at the next one in
every process within a tick. The test's own process keeps the real clock: its tape of the bus is
the judge. docs/reliability.md "Wall clock steps" has the phases and what they found.

The per-core tests step `now` in one core; this one finds what only the processes together show
(session 17: the controller drove for ~0.5 s on a prediction a step old, which read as fresh again
once the stepped-back clock re-reached its stamp).
"""

from __future__ import annotations

import itertools
import json
import math
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

HARDWARE = ("simbus", "ecu", "world", "drone")  # the simulated world: its clock is the sensors'
COMPUTER = ("mavlink", "perception", "tracker", "controller", "can_driver")
STEP_S = 3.0
SMALL_STEP_S = 0.4
# An auto command must follow the prediction it was computed from within the controller's timeout
# (0.5 s, deploy/config/sim.toml) plus the delivery of both to this process: judged on this
# process's tape, a stall of its delivery counts too (commands computed over 0.25 s arrived
# together 0.86 s after their prediction once, here), so 1 s of slack. What this guards against
# has the step's signature: a prediction taken as fresh once the clock re-reached its stamp is a
# step old (2.75-3.3 s with 3 s steps, on the code before the controller's monotonic timeouts).
MAX_COMMAND_AFTER_PREDICTION_S = 0.5 + 1.0
MAX_UNSEEN_COMMANDS = 4  # two predictions' commands (an arrival and a follow-up tick each)
# How long after a step of the whole machine's clock the vehicle is watched for a stop, a new track
# or a pause in the forecasts (the next step comes after it).
CARRIED_S = 2.0


def _library() -> Path | None:
    try:
        import libfaketime
    except ImportError:
        return None
    so = Path(libfaketime.__file__).parent / "vendor" / "libfaketime" / "src" / "libfaketime.so.1"
    return so if so.is_file() else None


def _env(so: Path, offset_file: Path) -> dict[str, str]:
    return {
        "LD_PRELOAD": str(so),
        "FAKETIME_TIMESTAMP_FILE": str(offset_file),
        "FAKETIME_CACHE_DURATION": "0",
        "FAKETIME_DONT_FAKE_MONOTONIC": "1",
    }


def _fakes_the_clock(so: Path, tmp: Path) -> bool:
    """The library loads here and moves time.time() by the file's offset, and only it."""
    f = tmp / "probe"
    f.write_text("-100\n")
    code = "import time; print(time.time(), time.monotonic())"
    try:
        out = subprocess.run(
            [sys.executable, "-c", code],
            env={**os.environ, **_env(so, f)},
            capture_output=True,
            text=True,
            timeout=30,
            check=True,
        ).stdout.split()
    except (subprocess.SubprocessError, OSError):
        return False
    wall, mono = float(out[0]), float(out[1])
    return abs(time.time() - 100.0 - wall) < 5.0 and abs(time.monotonic() - mono) < 5.0


def _step(files: dict[str, Path], offsets: dict[str, float]) -> float:
    """Write the offsets late in a second; the real time at which they land (the next second).
    Late: each process reads the file at its first clock read of a second (every process here
    reads the clock within 0.1 s), so a write early in the second reached the ones that read
    late at once and the rest a second later."""
    while not 0.85 <= time.time() % 1.0 < 0.93:
        time.sleep(0.005)
    lands = math.floor(time.time()) + 1.0
    for name, offset in offsets.items():
        files[name].write_text(f"{offset:+.3f}\n")
    return lands


def _wait_speed(bench, below: float, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v = bench.speed()
        if v is not None and abs(v) < below:
            return True
        time.sleep(0.05)
    return False


def _dropped_detections(bench, reason: str) -> int:
    """Perception's count of sensor/detections dropped for `reason`, from its drops report."""
    counters = bench.counters().get("perception", {})
    return int(counters.get("dropped", {}).get("sensor/detections", {}).get(reason, 0))


def _late_auto_commands(samples) -> tuple[list[tuple[float, float]], list[float]]:
    """(time, seconds since its prediction arrived) of every auto command sent too long after the
    prediction it was computed from (the command names its detection, as the prediction does),
    and the times of those whose prediction is not on this process's tape at all.
    Matched by detection, not by order: this process's callbacks for two keys can run in either
    order, so the first command after a blackout can reach the tape before its prediction."""
    arrived: dict[int, float] = {}
    for s in samples:
        if s.short == "target/prediction" and not s.chaos:
            seq = json.loads(s.data).get("detection_seq")
            if seq is not None:
                arrived.setdefault(seq, s.t)
    late, unseen = [], []
    for s in samples:
        if s.short != "control/command" or s.chaos:
            continue
        cmd = json.loads(s.data)
        if cmd["mode"] != "auto":
            continue
        t_pred = arrived.get(cmd.get("detection_seq"))
        if t_pred is None:
            unseen.append(s.t)
        elif s.t - t_pred > MAX_COMMAND_AFTER_PREDICTION_S:
            late.append((s.t, s.t - t_pred))
    return late, unseen


KEEP = frozenset(
    {"target/estimate", "target/prediction", "control/command", "target/truth", "sim/vehicle_truth"}
)


def _carried_through(samples, lands: float) -> None:
    """Through a step of the whole machine's clock the tracker keeps its track (the step told from
    a gap, runtime/nodes/stamp_step.py) and the controller its inputs (restamped onto its new
    clock): no new track, forecasts flowing within the controller's timeout, no stop on a prediction
    held across the step, the vehicle never stopped (it stood ~1 s at each such step before)."""
    window = [s for s in samples if lands - 0.5 <= s.t < lands + CARRIED_S and not s.chaos]
    inits = [
        s.t - lands for s in window if s.short == "target/estimate" and json.loads(s.data)["status"] == "init"
    ]
    assert not inits, f"the step started a new track ({inits} s after it)"
    preds = [s.t for s in window if s.short == "target/prediction"]
    gaps = [b - a for a, b in itertools.pairwise(preds)]
    assert preds and max(gaps) < 0.5, f"forecasts paused {max(gaps, default=math.inf):.2f} s at the step"
    # A stop on a prediction held across the step (received before it landed: each process steps
    # at its first clock read after the second, within ~20 ms of it) is the fault the controller's
    # restamping removed. One on a prediction received after is this bench's, not a vehicle's:
    # its processes step a few ms apart, and a prediction stamped by a tracker that has stepped
    # reads 3 s old to a controller that has not yet (on one computer they step at once).
    received = {}
    for s in window:
        if s.short == "target/prediction":
            received.setdefault(json.loads(s.data).get("detection_seq"), s.t)
    held = [
        (round(s.t - lands, 3), round(received[d["detection_seq"]] - lands, 3))
        for s in window
        if s.short == "control/command" and s.t >= lands
        for d in [json.loads(s.data)]
        if d["mode"] != "auto" and received.get(d.get("detection_seq"), math.inf) < lands
    ]
    assert not held, (
        f"stops (at, prediction received at) s after the step, on a prediction held across it: {held}"
    )
    speeds = [json.loads(s.data)["speed"] for s in window if s.short == "sim/vehicle_truth" and s.t >= lands]
    assert speeds and min(speeds) > 0.2, (
        f"the vehicle slowed to {min(speeds, default=0.0):.2f} m/s at the step"
    )


def _clocks(
    tmp_path: Path, computer_offset_s: float = 0.0
) -> tuple[dict[str, Path], dict[str, dict[str, str]]]:
    """The two offset files and every process's environment; skips where libfaketime cannot run."""
    so = _library()
    if so is None or not _fakes_the_clock(so, tmp_path):
        pytest.skip("libfaketime is not installed or does not fake the clock on this machine")
    files = {"hardware": tmp_path / "clock_hardware", "computer": tmp_path / "clock_computer"}
    files["hardware"].write_text("+0\n")
    files["computer"].write_text(f"{computer_offset_s:+.0f}\n")
    env = {name: _env(so, files["hardware"]) for name in HARDWARE}
    env.update({name: _env(so, files["computer"]) for name in COMPUTER})
    return files, env


def _verdict(bench, tmp_path: Path, phases: dict[str, float]) -> None:
    """What holds after any run: no restart, no late auto command, truth flowing, no traceback."""
    starts = {name: bench.starts(name) for name in HARDWARE + COMPUTER}
    with bench.tape.lock:
        samples = list(bench.tape.samples)
    assert starts == dict.fromkeys(HARDWARE + COMPUTER, 1), f"a process restarted: {starts}"
    late, unseen = _late_auto_commands(samples)
    assert not late, (
        f"auto commands long after the prediction they were computed from (phases {phases}): {late[:5]}"
    )
    # A prediction this process never saw: a put drops its sample under congestion (zenoh's
    # default for puts), the likeliest reading of the one command of a full suite run whose
    # prediction was not on the tape. The fault looked for has its prediction on the tape.
    assert len(unseen) <= MAX_UNSEEN_COMMANDS, f"auto commands on predictions not on the tape: {unseen[:8]}"
    end = max(s.t for s in samples)
    truth = [s.t for s in samples if s.short == "target/truth" and s.t > end - 2.0]
    assert len(truth) >= 10, "the MAVLink truth stopped after the clock steps"
    for log in sorted((tmp_path / "bench" / "logs").glob("*.log")):
        assert "Traceback" not in log.read_text(errors="replace"), f"{log.name} has a traceback"


@pytest.mark.skipif(platform.system() != "Linux", reason="libfaketime preloads on Linux only")
def test_clock_steps_stop_the_vehicle_on_what_they_make_stale_and_it_tracks_again(tmp_path):
    from runtime.chaos.bench import Bench

    files, env = _clocks(tmp_path)
    phases: dict[str, float] = {}
    with Bench(tmp_path / "bench", process_env=env, standby=False, keep=KEEP) as bench:
        assert bench.wait_moving(60.0), "the vehicle never moved"
        time.sleep(2.0)

        # 1. The whole machine's clock steps back (NTP on the vehicle's one computer): the lidar's
        # frames keep coming, their stamps 3 s back with every reader's clock; the stamp guards
        # drop their memory of the future, the tracker moves its track's times by the step, and
        # the vehicle follows on without stopping (checked on the tape at the end: `_carried_through`).
        phases["all_back"] = _step(files, {"hardware": -STEP_S, "computer": -STEP_S})
        time.sleep(CARRIED_S)

        # 2. The whole machine's clock steps forward again: every stamp 3 s on with every reader's
        # clock; the vehicle follows on as through the step back.
        phases["all_forward"] = _step(files, {"hardware": 0.0, "computer": 0.0})
        time.sleep(CARRIED_S)
        assert bench.wait_moving(15.0, min_speed=0.3), "no tracking after the whole clock stepped"

        # 2b. The same under a second, as ntpd steps from 128 ms and systemd-timesyncd from 0.4 s:
        # a jump of the stamps alone that small is not told from a delivery stall; with the
        # reader's own clock moving as much it is a step.
        phases["all_back_small"] = _step(files, {"hardware": -SMALL_STEP_S, "computer": -SMALL_STEP_S})
        time.sleep(CARRIED_S)
        phases["all_forward_small"] = _step(files, {"hardware": 0.0, "computer": 0.0})
        time.sleep(CARRIED_S)

        # 3. The computer's clock steps back against its sensors': every detection is stamped 3 s
        # ahead of it, refused as from the future; nothing fresh arrives, so the vehicle stops.
        phases["computer_back"] = _step(files, {"computer": -STEP_S})
        assert _wait_speed(bench, 0.05, 5.0), "the vehicle did not stop on sensors 3 s ahead of its clock"
        time.sleep(2.0 * STEP_S)  # beyond the step: the last data before it reads fresh again
        assert abs(bench.speed() or 0.0) < 0.05, (
            "the vehicle moved while its clock disagreed with its sensors"
        )

        # 4. The clocks agree again (the computer steps forward): it tracks again.
        phases["computer_forward"] = _step(files, {"computer": 0.0})
        assert bench.wait_moving(15.0, min_speed=0.3), "no tracking after the clocks agreed again"

        # 5. The computer's clock steps forward against its sensors': every frame arrives 3 s old,
        # beyond perception.sensor_max_age_s (2 s): dropped there as stale, and the vehicle stops.
        stale_before = _dropped_detections(bench, "stale")
        phases["computer_ahead"] = _step(files, {"computer": STEP_S})
        assert _wait_speed(bench, 0.05, 5.0), "the vehicle did not stop on sensors 3 s behind its clock"
        time.sleep(1.0)
        assert _dropped_detections(bench, "stale") - stale_before >= 10, (
            "perception did not count the stale frames"
        )

        # 6. The sensors' clock steps forward too (the clocks agree): it tracks again.
        phases["hardware_forward"] = _step(files, {"hardware": STEP_S})
        time.sleep(1.0)
        assert bench.wait_moving(15.0, min_speed=0.3), "no tracking after the sensors' clock stepped forward"
        time.sleep(2.0)

    _verdict(bench, tmp_path, phases)  # after the bench ended: its logs are complete
    with bench.tape.lock:
        samples = list(bench.tape.samples)
    for phase in ("all_back", "all_forward", "all_back_small", "all_forward_small"):
        _carried_through(samples, phases[phase])


@pytest.mark.skipif(platform.system() != "Linux", reason="libfaketime preloads on Linux only")
def test_a_computer_booted_years_behind_stays_stopped_until_its_clock_is_set_then_tracks(tmp_path):
    """A vehicle computer without a real-time clock boots at an old time (here 6.3 years behind
    its sensors, which keep theirs), and NTP or GPS sets it later by one step forward."""
    from runtime.chaos.bench import Bench

    files, env = _clocks(tmp_path, computer_offset_s=-2.0e8)
    with Bench(tmp_path / "bench", process_env=env, standby=False, keep=KEEP) as bench:
        time.sleep(6.0)  # every frame from 2026 is from the future for a computer in 2020
        assert abs(bench.speed() or 0.0) < 0.05, "the vehicle moved before its clock was set"
        assert _dropped_detections(bench, "future") >= 10, (
            "perception did not count the frames from the future"
        )
        phases = {"clock_set": _step(files, {"computer": 0.0})}
        assert bench.wait_moving(15.0, min_speed=0.3), "no tracking after the clock was set"
        time.sleep(2.0)
    _verdict(bench, tmp_path, phases)  # after the bench ended: its logs are complete
