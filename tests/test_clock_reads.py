"""Every node reads its two clocks with `read_clocks` (runtime/nodes/stamp_step.py): the wall clock
between two monotonic reads, read again when a thread was preempted between them.

Why: the poses held follow a step of the wall clock against the monotonic one from 10 ms
(pose_history.FOLLOW_STEP_S), and the tracker's belief with them; read back to back (as the
tracker and the perception node did), a read preempted between the two calls for more than that
is such a "step" and back at the next read. Preempted reads of 2-8 ms were measured on overloaded
cores (docs/reliability.md "Wall clock steps"); these tests preempt one read for 12 ms.

One machine's clocks, no step: real time r, monotonic MONO0 + r, wall T0 + r; a read preempted
lets r advance between its calls. The vehicle drives along x at 1 m/s, its poses at 50 Hz arrive
1 ms after their stamps, the lidar's frames at 10 Hz (0.1 k + 0.005 s) 4 ms after theirs.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from runtime.estimator.observation import h
from runtime.geometry import Pose2D
from runtime.messages import Detection, VehiclePose
from runtime.nodes.stamp_step import READ_SPAN_S, Arrival, read_clocks

T0 = 1_800_000_000.0
MONO0 = 1000.0
SPEED = 1.0
PREEMPT_S = 0.012  # beyond FOLLOW_STEP_S (10 ms); 2-8 ms measured
NOISE = np.random.default_rng(0).normal(0.0, 0.015, (80, 2))  # per frame, m


class Machine:
    """The clocks of one machine whose wall clock never steps, read by threads that may be
    preempted: `preempt_next(s)` lets s pass after the next read (between a pair's two reads)."""

    def __init__(self) -> None:
        self.r = 0.0
        self._preempt = 0.0

    def preempt_next(self, s: float) -> None:
        self._preempt = s

    def _read(self, value: float) -> float:
        self.r += self._preempt
        self._preempt = 0.0
        return value

    def mono(self) -> float:
        return self._read(MONO0 + self.r)

    def wall(self) -> float:
        return self._read(T0 + self.r)


def back_to_back(m: Machine, kind: str = "pose") -> Arrival:
    """The tracker's and the perception node's read before: the monotonic clock, then the wall;
    for the tracker's frames the wall clock first (its span's t_in), then the monotonic one."""
    if kind == "frame":
        wall = m.wall()
        return Arrival(m.mono(), wall)
    mono = m.mono()
    return Arrival(mono, m.wall())


def with_read_clocks(m: Machine, kind: str = "pose") -> Arrival:
    return read_clocks(m.mono, m.wall)


def _skew(a: Arrival) -> float:
    return (a.wall - a.mono) - (T0 - MONO0)


def test_a_pair_preempted_between_its_reads_is_read_again() -> None:
    m = Machine()
    m.r = 5.0
    m.preempt_next(PREEMPT_S)
    assert _skew(back_to_back(m)) == pytest.approx(PREEMPT_S, abs=1e-6)  # a 12 ms "step"
    m.preempt_next(PREEMPT_S)
    now = read_clocks(m.mono, m.wall)
    assert abs(_skew(now)) <= READ_SPAN_S / 2
    assert now.mono == pytest.approx(MONO0 + 5.0 + 2 * PREEMPT_S, abs=1e-9)  # the instant after it
    m.preempt_next(0.0004)  # within READ_SPAN_S: kept, the monotonic time the midpoint
    assert _skew(read_clocks(m.mono, m.wall)) == pytest.approx(0.0002, abs=1e-6)  # half of it


def _tracker_run(
    read: Callable[[Machine, str], Arrival], preempt: tuple[str, int] | None
) -> tuple[list, object]:
    """The tracker node's frame path (`frame_placer`, `place_frame`, `step_prediction_first`, as
    on_pose and on_detection call them) with the arrivals read by `read`; `preempt`: the pose or
    frame (kind, seq) whose read is preempted. Per frame from 1 s: (placement error m, estimate,
    forecast); and the core."""
    from runtime.demo import SIM_DEPLOYMENT
    from runtime.nodes.settings import load_deployment, mount_of
    from runtime.nodes.tracker import TrackerCore, frame_placer, place_frame
    from runtime.tracker_config import load_tracker

    dep = load_deployment(SIM_DEPLOYMENT)
    core = TrackerCore(dep, load_tracker(dep.resolve(dep.tracker)), mount_of(dep.perception))
    placer = frame_placer(0.3)
    m = Machine()
    events = [(0.02 * j + 0.001, 0.02 * j, j, "pose") for j in range(150)]
    events += [(0.1 * k + 0.009, 0.1 * k + 0.005, k, "frame") for k in range(30)]
    out = []
    for arrive, r, seq, kind in sorted(events):
        m.r = max(m.r, arrive)  # what arrives while a thread is preempted is read after it
        if (kind, seq) == preempt:
            m.preempt_next(PREEMPT_S)
        arrived = read(m, kind)
        if kind == "pose":
            placer.add(VehiclePose(stamp=T0 + r, seq=seq, x=SPEED * r, y=0.0, heading=0.0, speed=SPEED,
                                   steering=0.0), arrived)  # fmt: skip
            continue
        z = h(np.array([SPEED * r + 5.0, -3.0 + r]), Pose2D(SPEED * r, 0.0, 0.0), core.estimator.mount)
        det = Detection.hit(T0 + r, *(z + NOISE[seq]).tolist()).model_copy(update={"seq": seq})
        placed = place_frame(placer, core, det.stamp, arrived)
        assert placed is not None
        pred, finish = core.step_prediction_first(
            det, placed.state, seq, arrived, placed.small, placed.verdict
        )
        est = finish()
        if r > 1.0:
            fc = None if pred is None else np.column_stack([pred.x, pred.y])
            out.append((abs(placed.state.x - SPEED * r), None if est is None else (est.x, est.y), fc))
    return out, core


def _largest_moves(frames: list, base: list) -> tuple[float, float, float]:
    """The worst placement error, and the estimate's and the forecast's largest move from `base`, m."""
    err = max(f[0] for f in frames)
    d_est = max(math.dist(f[1], b[1]) for f, b in zip(frames, base, strict=True))
    d_fc = max(float(np.max(np.hypot(*(f[2] - b[2]).T))) for f, b in zip(frames, base, strict=True))
    return err, d_est, d_fc


# The pose at 2.0 s, read just before frame 20 (stamped 2.005 s) arrives; frame 20's own read.
PREEMPTED = [("pose", 100), ("frame", 20)]


@pytest.mark.parametrize("preempt", PREEMPTED)
def test_a_tracker_read_preempted_between_the_clocks_moves_nothing(preempt: tuple[str, int]) -> None:
    """Read back to back, the preempted read of the pose before a frame held that pose 12 ms early
    once the next read stepped the clock back again, and the frame was placed with it 12 mm off at
    1 m/s (the forecast 26 mm); the frame's own read (the wall clock first) made the belief follow
    a 12 ms step back and forward at the next frame (the estimate 15 mm off, the forecast 25 mm).
    With `read_clocks` every frame is placed at its instant and the track is as without it."""
    base, _ = _tracker_run(with_read_clocks, None)
    frames, core = _tracker_run(with_read_clocks, preempt)
    err, d_est, d_fc = _largest_moves(frames, base)
    assert err < 1e-6 and d_est < 1e-9 and d_fc < 1e-9, (err, d_est, d_fc)
    assert core.small_steps == 0  # no step followed


def test_read_back_to_back_a_preempted_tracker_read_moved_the_placement() -> None:
    """The control: the same preemptions with the reads back to back (the tracker's before)."""
    base, _ = _tracker_run(back_to_back, None)
    frames, _ = _tracker_run(back_to_back, ("pose", 100))
    assert _largest_moves(frames, base)[0] == pytest.approx(PREEMPT_S * SPEED, abs=1e-4)
    frames, core = _tracker_run(back_to_back, ("frame", 20))
    assert core.small_steps == 2  # 12 ms forward at frame 20, back at frame 21
    assert _largest_moves(frames, base)[1] > 0.005


def test_a_perception_read_preempted_between_the_clocks_moves_no_placement() -> None:
    """The perception node's adapter on the same machine, its pose callback's read preempted 12 ms
    just before a cloud arrives: read back to back (before), the pose was held 12 ms early and the
    cloud placed 12 mm off at 1 m/s (Sigma_G, the gate's centre); now at its instant."""
    from runtime.nodes.perception import BridgeAdapter
    from runtime.nodes.settings import PerceptionSection

    m = Machine()
    ad = BridgeAdapter(PerceptionSection(), clock=m.wall, mono=m.mono)
    events = [(0.02 * j + 0.001, 0.02 * j, j, "pose") for j in range(150)]
    events += [(0.1 * k + 0.007, 0.1 * k + 0.005, k, "cloud") for k in range(30)]
    worst = 0.0
    for arrive, r, seq, kind in sorted(events):
        m.r = max(m.r, arrive)
        if kind == "pose":
            if seq == 100:
                m.preempt_next(PREEMPT_S)
            ad.on_pose(VehiclePose(stamp=T0 + r, seq=seq, x=SPEED * r, y=0.0, heading=0.0, speed=SPEED,
                                   steering=0.0))  # fmt: skip
            continue
        with ad.lock:
            pose = ad.place(T0 + r)
        assert pose is not None
        worst = max(worst, abs(pose.x - SPEED * r))
    assert worst < 1e-6, f"a cloud placed {worst * 1e3:.1f} mm off"
    assert ad.clock_steps == 0
