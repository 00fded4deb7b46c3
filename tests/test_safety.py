"""Safety cores and degradation: governor, divergence detector, safety brake, dropouts, watchdogs."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from runtime.controller.base import Command, VehicleState
from runtime.errors import ConfigError
from runtime.messages import Detection, TargetPrediction, VehiclePose
from runtime.safety import DivergenceDetector, DivergenceParams, GovernorParams, SpeedGovernor
from runtime.sim.ecu import Ecu, EcuParams
from runtime.vehicle.models import VehicleSim
from runtime.vehicle.params import load_vehicle

# -- speed governor -------------------------------------------------------------------------------


def _run(gov: SpeedGovernor, times, last_update, cov=0.001, speed=1.0, measured=1.0):
    return [gov.step(t, last_update(t), cov, speed, measured) for t in times]


def test_governor_full_speed_while_the_target_is_seen():
    gov = SpeedGovernor()
    out = _run(gov, np.arange(0, 5, 0.05), lambda t: t - 0.05)
    assert all(o.speed == 1.0 and o.reason == "ok" for o in out)


def test_governor_slows_through_a_one_second_dropout_and_does_not_stop():
    p = GovernorParams()
    gov = SpeedGovernor(p)
    times = np.arange(0.0, 1.0 + 1e-9, 0.05)
    out = _run(gov, times, lambda t: 0.0)
    speeds = [o.speed for o in out]
    assert speeds[0] == 1.0
    assert all(b <= a + 1e-12 for a, b in itertools.pairwise(speeds))  # monotone down
    expected = 1.0 - (1.0 - p.min_factor) * (1.0 - p.coast_s) / (p.stop_after_s - p.coast_s)
    assert speeds[-1] == pytest.approx(expected)
    assert 0.0 < speeds[-1] < 1.0 and not any(o.standby for o in out)


def test_governor_stops_after_a_long_loss_then_resumes_smoothly():
    p = GovernorParams()
    gov = SpeedGovernor(p)
    dt, t, measured = 0.05, 0.0, 1.0
    states = []
    while t < 5.0:  # lost from t = 0; the "vehicle" follows the cap exactly
        st = gov.step(t, 0.0 if t < 0.01 else -0.01, 0.001, 1.0, measured)
        measured = abs(st.speed)
        states.append(st)
        t += dt
    assert states[-1].standby and states[-1].speed == 0.0 and states[-1].reason == "lost"
    onset = next(i for i, s in enumerate(states) if s.reason in ("stopping", "lost"))
    ramp = [s.speed for s in states[onset:]]
    assert all(b <= a + 1e-12 for a, b in itertools.pairwise(ramp))
    # the controlled stop ramps at stop_decel (never a step to zero)
    assert max(a - b for a, b in itertools.pairwise(ramp)) <= p.stop_decel * dt + 1e-9
    assert gov.stops == 1
    # reacquired at t = 5: the cap rises at resume_accel, not in one step
    back = [gov.step(5.0 + k * dt, 5.0 + k * dt, 0.001, 1.0, 0.0) for k in range(1, 30)]
    assert back[0].speed <= p.resume_accel * dt + 1e-9 and not back[0].standby
    assert back[-1].speed == pytest.approx(1.0)


def test_governor_after_a_pause_in_auto_rises_from_the_measured_speed():
    """Ticks that commanded standby (stale inputs) are not governed, but they tell the governor:
    its cap follows the braking vehicle down, so the first governed tick after a 3 s pause is one
    resume step above standstill, not the cap plus resume_accel times the pause."""
    from runtime.messages import ControlCommand
    from runtime.safety.hooks import govern_command

    p = GovernorParams()
    gov = SpeedGovernor(p)

    def cmd(t: float, mode: str, speed: float) -> ControlCommand:
        return ControlCommand(stamp=t, speed=speed, steer=0.0, mode=mode, qp_status="none", solve_ms=0.0)

    for k in range(40):
        out = govern_command(gov, cmd(0.05 * k, "auto", 2.0), 0.05 * k, 0.001, 2.0)
    assert out.speed == 2.0
    for k in range(40, 100):  # 3 s of standby while the vehicle brakes to rest
        govern_command(gov, cmd(0.05 * k, "standby", 0.0), 0.05 * k, 0.001, max(0.0, 2.0 - 0.1 * (k - 40)))
    out = govern_command(gov, cmd(5.0, "auto", 2.0), 5.0, 0.001, 0.0)
    assert out.mode == "auto" and out.speed <= p.resume_accel * 0.05 + 1e-9


@pytest.mark.parametrize("step_back_s", [1.4, 7.0])
def test_governor_a_wall_clock_stepped_back_does_not_end_a_stop(step_back_s):
    """Lost since t = 0 and stopped at 3 s; then `now` steps back. `now - last_update` fell to 0
    (or the stop's ramp ran backwards) and the stopped vehicle resumed at full speed (7 s back)
    or crept at 0.35 m/s (1.4 s back) with the target still unseen."""
    gov = SpeedGovernor()
    measured = 1.0
    for k in range(61):
        st = gov.step(0.05 * k, 0.0, 0.001, 1.0, measured)
        measured = abs(st.speed)
    assert st.standby and st.speed == 0.0
    back = [gov.step(3.0 - step_back_s + 0.05 * k, 0.0, 0.001, 1.0, 0.0) for k in range(1, 61)]
    assert all(b.speed == 0.0 and b.standby for b in back), back[-1]
    assert back[-1].lost_s == pytest.approx(3.0 + 59 * 0.05)  # the loss went on (the step's tick: 0)
    now = 3.0 - step_back_s + 0.05 * 61
    resumed = gov.step(now, now - 0.05, 0.001, 1.0, 0.0)  # a detection at last: rejoined smoothly
    assert resumed.reason == "ok" and 0.0 < resumed.speed <= 0.05 + 1e-9


def test_governor_on_the_monotonic_clock_a_loss_spans_a_stop_and_a_step_back():
    """Coasting at full speed (0.2 s since the last detection), then the controller stops on its
    own for 2 s (stale inputs: `disengaged`) while the wall clock steps back 3 s. With no new
    detection the loss is 2.25 s of monotonic time: beyond stop_after_s, so the next auto tick
    stops. The loss used to grow only at governed ticks: it read 0.25 s (the wall clock's
    `now - last_update` 3 s short) and the vehicle drove on. Without a monotonic clock the stop's
    ticks still count, on the wall clock: all but the step's tick."""
    p = GovernorParams()
    for mono in (True, False):
        gov = SpeedGovernor(p)
        for k in range(5):  # t 0..0.2, the last detection at 0
            st = gov.step(0.05 * k, 0.0, 0.001, 1.0, 1.0, mono=0.05 * k if mono else None)
        assert st.reason == "ok"
        for k in range(1, 41):  # 2 s stopped by the controller; the wall clock 3 s back from 0.5 s
            wall = 0.2 + 0.05 * k - (3.0 if k >= 6 else 0.0)
            gov.disengaged(wall, 1.0, mono=0.2 + 0.05 * k if mono else None)
        wall, m = 0.2 + 0.05 * 41 - 3.0, 0.2 + 0.05 * 41
        st = gov.step(wall, 0.0, 0.001, 1.0, 1.0, mono=m if mono else None)
        assert st.lost_s == pytest.approx(2.25 if mono else 2.2) and st.reason == "stopping"


def test_governor_a_non_finite_last_update_is_a_lost_target():
    gov = SpeedGovernor()
    assert gov.step(0.0, math.nan, 0.001, 1.0, 1.0).lost_s == math.inf  # it read as "seen now"


def test_governor_slows_on_a_wide_covariance_and_refuses_nonsense():
    p = GovernorParams()
    gov = SpeedGovernor(p)
    assert gov.step(0.0, 0.0, 4 * p.cov_ok_m2, 1.0, 1.0).speed == pytest.approx(0.25)
    assert gov.step(0.05, 0.05, math.inf, 1.0, 1.0).speed == 0.0
    with pytest.raises(ValueError):
        gov.step(math.nan, 0.0, 0.0, 1.0, 1.0)
    with pytest.raises(ValueError):
        GovernorParams(coast_s=2.0, stop_after_s=1.0)
    assert gov.step(0.1, 0.1, 0.001, -1.0, -1.0).speed <= 0.0  # sign of the wanted speed kept


@pytest.mark.parametrize("max_accel", [1.0, 0.3])
def test_governor_ramps_within_the_vehicle_files_drive_limits(max_accel: float):
    """resume_accel = 50 let the governed commands rise at the cascade's 5 m/s^2 over a drive that
    ramps at 1 (the audit's hops.py); a stop_decel above the vehicle's max_decel asked a braking ramp
    it does not have. Both are capped by the vehicle file, as the controllers' limits are."""
    vehicle = load_vehicle()
    vehicle = vehicle.model_copy(update={"drive": vehicle.drive.model_copy(update={"max_accel": max_accel})})
    gov = SpeedGovernor(GovernorParams(resume_accel=50.0, stop_decel=5.0), vehicle)
    assert (gov.resume_accel, gov.stop_decel) == (max_accel, vehicle.drive.max_decel)
    assert SpeedGovernor(GovernorParams(resume_accel=0.2), vehicle).resume_accel == 0.2  # lowering stands
    dt, measured, speeds = 0.05, 2.0, []
    for k in range(80):  # lost from t = 0 (a stop from 2 m/s), the vehicle following the cap
        st = gov.step(k * dt, 0.0 if k == 0 else -0.01, 0.001, 2.0, measured)
        measured = abs(st.speed)
        speeds.append(st.speed)
    assert st.standby
    stop = [a - b for a, b in itertools.pairwise(speeds)]
    assert max(stop) == pytest.approx(vehicle.drive.max_decel * dt)
    back = [gov.step(4.0 + k * dt, 4.0 + k * dt, 0.001, 2.0, 0.0).speed for k in range(10)]  # seen again
    assert max(b - a for a, b in itertools.pairwise([0.0, *back])) == pytest.approx(max_accel * dt)


@pytest.mark.parametrize(
    ("fields", "named"),
    [
        ("coast_s = 3599.0\nstop_after_s = 3600.0\nmin_factor = 1.0\n", "stop_after_s"),
        ("stop_after_s = 2.5\n", "stop_after_s"),
        ("cov_ok_m2 = 1000000.0\n", "cov_ok_m2"),
        ("stop_decel = 0.001\n", "stop_decel"),
    ],
)
def test_the_lost_target_stop_cannot_be_configured_away(tmp_path, fields: str, named: str):
    """Accepted until session 21: the first drove 34 m blind over 34 s at 1 m/s (with cov_ok_m2
    = 1e6), the last would have ramped a stop from 2.5 m/s over 42 min. The bounds (module doc of
    runtime/safety/governor.py) refuse them at load, naming the field; the bounds themselves pass."""
    from runtime.nodes.settings import load_deployment
    from runtime.safety.governor import MAX_COV_OK_M2, MAX_LOST_S, MIN_STOP_DECEL

    bad = tmp_path / "dep.toml"
    bad.write_text("[safety.governor]\n" + fields)
    with pytest.raises(ConfigError) as err:
        load_deployment(bad)
    assert "dep.toml" in str(err.value) and named in str(err.value)
    edge = GovernorParams(stop_after_s=MAX_LOST_S, cov_ok_m2=MAX_COV_OK_M2, stop_decel=MIN_STOP_DECEL)
    assert (edge.stop_after_s, edge.cov_ok_m2, edge.stop_decel) == (2.0, 1.0, 0.5)


def test_bad_safety_config_names_file_and_field(tmp_path):
    from runtime.nodes.settings import load_deployment

    bad = tmp_path / "dep.toml"
    bad.write_text("[safety.governor]\nstop_after_s = -1.0\n")
    with pytest.raises(ConfigError) as err:
        load_deployment(bad)
    assert "dep.toml" in str(err.value) and "stop_after_s" in str(err.value)


# -- divergence detector ----------------------------------------------------------------------------


def test_divergence_quiet_on_consistent_measurements():
    det = DivergenceDetector()
    rng = np.random.default_rng(0)
    cov = np.diag([4e-4, 4e-4])
    for _ in range(500):
        x = rng.normal(size=2)
        v = det.check(x, cov, x + rng.normal(scale=0.03, size=2))
        assert not v.diverged
    assert det.resets == 0


def test_divergence_after_consecutive_far_measurements_only():
    p = DivergenceParams()
    det = DivergenceDetector(p)
    cov = np.diag([1e-3, 1e-3])
    x = np.zeros(2)
    far = np.array([3.0, 0.0])
    for _ in range(p.consecutive - 1):
        assert not det.check(x, cov, far).diverged
    assert not det.check(x, cov, None).diverged  # a dropout neither trips nor clears the streak
    assert det.check(x, cov, far).diverged and det.resets == 1
    # a single far frame between good ones never trips
    det2 = DivergenceDetector(p)
    for k in range(50):
        assert not det2.check(x, cov, far if k % 3 == 0 else x).diverged


@pytest.mark.parametrize(
    "position, cov, reason",
    [
        (np.array([np.nan, 0.0]), np.eye(2), "non_finite"),
        (np.zeros(2), np.eye(2) * 1e3, "covariance"),
        (np.zeros(2), -np.eye(2), "covariance"),
        (np.zeros(3), np.eye(2), "inconsistent"),
    ],
)
def test_divergence_at_once_on_absurd_numbers(position, cov, reason):
    v = DivergenceDetector().check(position, cov, np.zeros(2))
    assert v.diverged and v.reason == reason


def _tracker_core():
    from runtime.demo import SIM_DEPLOYMENT
    from runtime.nodes.settings import load_deployment, mount_of
    from runtime.nodes.tracker import TrackerCore
    from runtime.tracker_config import load_tracker

    dep = load_deployment(SIM_DEPLOYMENT)
    return dep, TrackerCore(dep, load_tracker(dep.resolve(dep.tracker)), mount_of(dep.perception))


def test_estimator_coasts_through_a_one_second_dropout_with_growing_covariance():
    _dep, core = _tracker_core()
    pose = lambda t: VehiclePose(stamp=t, x=0.0, y=0.0, heading=0.0, speed=0.0, steering=0.0)  # noqa: E731
    traces, got = [], []
    for k in range(60):  # 6 s at 10 Hz, the target walks along x at 1 m/s, 3 m ahead
        t = 100.0 + 0.1 * k
        seen = not (30 <= k < 40)  # frames 30-39: a 1 s dropout
        det = Detection.hit(t, 2.7 + 0.1 * k, 0.0) if seen else Detection.miss(t)
        est, pred = core.step(det.model_copy(update={"seq": k}), pose(t))
        assert est is not None
        traces.append(est.covariance[0][0] + est.covariance[1][1])
        got.append(pred is not None)
        if not seen:
            assert est.status == "predicted"
    coast = traces[29:40]
    assert all(b > a for a, b in itertools.pairwise(coast)), coast  # grows while coasting
    assert traces[45] < traces[39]  # and shrinks once the target is back
    # A prediction for every frame once the predictor is warm (within the first second: the
    # blend's first backtest, ATP's N_L estimates), dropout or not.
    first = got.index(True)
    assert first <= 10 and all(got[first:]), got


def test_divergence_detector_resets_an_estimator_locked_out_of_its_target():
    """An estimator that rejects the real target forever (its gate locked on a wrong belief).

    The shipped EKF re-initialises itself after a few rejections; the detector is the backstop
    for one that does not: it trips after `consecutive` far frames and the tracker resets it.
    """
    from runtime.estimator.base import Estimate
    from runtime.safety.hooks import check_estimate

    class Locked:
        def __init__(self) -> None:
            self.frozen = True

        def step(self, frame, odom):
            if self.frozen:
                return Estimate(frame.t, np.array([3.3, 0.5]), np.eye(2) * 1e-3, status="rejected")
            p = turntable_to_global(frame.position, odom.pose, mount)
            return Estimate(frame.t, p, np.eye(2) * 1e-3, status="updated")

        def reset(self) -> None:
            self.frozen = False

    from runtime.geometry import turntable_to_global
    from runtime.nodes.settings import mount_of

    dep, core = _tracker_core()
    mount = mount_of(dep.perception)
    core.estimator = Locked()
    det = DivergenceDetector(dep.safety.divergence)
    pose = VehiclePose(stamp=0.0, x=0.0, y=0.0, heading=0.0, speed=0.0, steering=0.0)
    trips = []
    for k in range(20):
        t = 100.0 + 0.1 * k
        frame = Detection.hit(t, 9.0, 0.5).model_copy(update={"seq": k})
        p = pose.model_copy(update={"stamp": t})
        est, _ = core.step(frame, p)
        if check_estimate(det, frame, p, est, mount).diverged:
            trips.append(k)
            core.estimator.reset()
            core.history.clear()
    assert trips == [dep.safety.divergence.consecutive - 1]  # once, after `consecutive` far frames
    assert abs(est.x - 9.3) < 1e-9 and abs(est.y - 0.5) < 1e-9  # re-initialised on the target


# -- safety brake and watchdogs ---------------------------------------------------------------------


def _cruise(v0: float, sim: VehicleSim, ecu: Ecu, t: float, dt: float = 0.01):
    from runtime.drivers.can.codec import CommandFrame, Mode

    k = 0
    while sim.state.speed < v0 - 0.01:
        if k % 5 == 0:  # 20 Hz commands
            ecu.command(CommandFrame(v0, 0.0, 0.0, Mode.AUTO, k % 16), t)
        sp = ecu.setpoint(t)
        sim.step(Command(sp.speed, sp.steer_front), dt, brake=sp.stopping)
        ecu.measure(sim.state.speed, sim.state.steer)
        t, k = t + dt, k + 1
    return t


@pytest.mark.parametrize("v0", [1.0, 1.5])
def test_vehicle_at_rest_within_half_a_second_of_the_last_command(v0):
    """The kill of the controller or the CAN driver, in lockstep: commands stop at t_kill."""
    vp = load_vehicle()
    ecu = Ecu(EcuParams.from_vehicle(vp, command_timeout_s=0.2))
    sim = VehicleSim(vp, VehicleState(0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    t_kill = _cruise(v0, sim, ecu, 0.0)
    t, dt = t_kill, 0.01
    while sim.state.speed != 0.0 and t < t_kill + 3.0:
        sp = ecu.setpoint(t)
        sim.step(Command(sp.speed, sp.steer_front), dt, brake=sp.stopping)
        ecu.measure(sim.state.speed, sim.state.steer)
        t += dt
    budget = 0.2 + (v0 - vp.drive.hold_speed) / vp.drive.brake_decel  # timeout + braking
    assert sim.state.speed == 0.0  # held: exactly at rest
    assert t - t_kill <= budget + 0.03 and t - t_kill < 0.5


@pytest.mark.parametrize("v0", [0.5, 1.0, 2.0])
def test_the_ecu_stop_ramp_is_what_the_vehicle_does(v0):
    """During a stop the vehicle's wheels do the ECU's stop ramp (its setpoint: the same
    deceleration and hold), delayed by less than a tick: the ramp starts at the stop's exact
    onset, the vehicle brakes from the first tick that sees it. Both are at rest within a tick.
    (The body's speed follows the wheels through the tyres' slip, ~0.05 m/s per m/s at 5 m/s^2.)
    The ECU's own ramp was 4 m/s^2 down to 0 against the vehicle's brake, 5 m/s^2 and a hold below
    0.2 m/s: the wheels were up to 0.3 m/s below the setpoint."""
    vp = load_vehicle()
    ecu = Ecu(EcuParams.from_vehicle(vp, command_timeout_s=0.2))
    sim = VehicleSim(vp, VehicleState(0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    dt, eps = 0.01, 2e-3  # eps: the ramp starts from the body's speed, the wheels from theirs
    t = _cruise(v0, sim, ecu, 0.0, dt)
    ticks, previous, rest = 0, v0, {}
    while t < 10.0 and len(rest) < 2:
        sp = ecu.setpoint(t)
        if sp.stopping:
            ticks += 1
            assert sp.speed - eps <= sim.wheel_speed <= previous + eps, (t, sp.speed, sim.wheel_speed)
            previous = sp.speed
            for name, v in (("ecu", sp.speed), ("vehicle", sim.wheel_speed)):
                if v == 0.0:
                    rest.setdefault(name, ticks)
        sim.step(Command(sp.speed, sp.steer_front), dt, brake=sp.stopping)
        ecu.measure(sim.state.speed, sim.state.steer)
        t += dt
    assert ticks > 5 and rest["vehicle"] - rest["ecu"] in (0, 1) and sim.state.speed == 0.0


def test_brake_is_what_makes_the_stop_short():
    vp = load_vehicle()

    def stop_time(brake: bool) -> float:
        sim = VehicleSim(vp, VehicleState(0.0, 0.0, 0.0, 0.0, 1.0, 0.0))
        t = 0.0
        while abs(sim.state.speed) > 0.01 and t < 10:
            sim.step(Command(0.0, 0.0), 0.01, brake=brake)
            t += 0.01
        return t

    braked, loop = stop_time(True), stop_time(False)
    assert braked < 0.25 and loop > 3 * braked  # the speed loop's first-order tail is far longer


def test_controller_core_commands_a_stop_on_stale_inputs_and_on_errors():
    from runtime.nodes.controller import ControllerCore

    class Boom:
        def step(self, state, forecast):
            raise RuntimeError("solver exploded")

    core = ControllerCore(Boom(), prediction_timeout_s=0.5, pose_timeout_s=0.3)
    pose = VehiclePose(stamp=10.0, x=0, y=0, heading=0, speed=1.0, steering=0.1)
    pred = TargetPrediction(stamp=10.0, t=(10.1, 10.2), x=(1.0, 1.1), y=(0.0, 0.0), method="atp")
    stale = core.tick(10.6, pose, pred, 10.0)  # prediction 0.6 s old, pose 0.6 s old
    assert (stale.speed, stale.mode, stale.qp_status) == (0.0, "standby", "stale")
    err = core.tick(10.1, pose, pred, 10.0)
    assert (err.speed, err.mode, err.qp_status) == (0.0, "standby", "error")
    assert core.tick(10.1, None, pred, 10.0).mode == "standby"


def test_a_timeout_stop_runs_to_standstill_even_if_commands_come_back():
    """With timeout_stop_to_rest: a link back after 0.25 s; the begun stop ends at rest, then resumes."""
    from runtime.drivers.can.codec import CommandFrame, Mode

    vp = load_vehicle()
    ecu = Ecu(EcuParams.from_vehicle(vp, command_timeout_s=0.2, timeout_stop_to_rest=True))
    sim = VehicleSim(vp, VehicleState(0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    t_gap = _cruise(1.0, sim, ecu, 0.0)
    t, dt, k, speeds = t_gap, 0.01, 0, []
    while t < t_gap + 3.0:
        if t > t_gap + 0.25 and k % 5 == 0:  # the link is back 0.25 s after the last command
            ecu.command(CommandFrame(1.0, 0.0, 0.0, Mode.AUTO, k % 16), t)
        sp = ecu.setpoint(t)
        sim.step(Command(sp.speed, sp.steer_front), dt, brake=sp.stopping)
        ecu.measure(sim.state.speed, sim.state.steer)
        speeds.append((t - t_gap, sim.state.speed))
        t, k = t + dt, k + 1
    rest = [s for s, v in speeds if v == 0.0]
    assert rest and rest[0] < 0.5  # at standstill within 0.5 s despite the commands
    assert speeds[-1][1] > 0.5  # and driving again afterwards


def _closed_loop(loss: tuple[float, float], duration: float = 16.0):
    """The nodes' cores in lockstep: tracker -> controller (+ governor) -> ECU -> vehicle.

    The target walks along x at 1 m/s from 3 m ahead; the lidar sees nothing during `loss`.
    Returns rows (t, vehicle speed, gap to the target, governor reason, command mode).
    """
    from runtime.controller import make_controller
    from runtime.drivers.can.codec import CommandFrame, Mode
    from runtime.geometry import Pose2D, global_to_turntable
    from runtime.nodes.controller import ControllerCore
    from runtime.nodes.settings import mount_of
    from runtime.safety.hooks import govern_command
    from runtime.tracker_config import load_tracker, vehicle_path

    dep, core = _tracker_core()
    tracker = load_tracker(dep.resolve(dep.tracker))
    pipe = tracker.tracking.pipelines[dep.control.pipeline]
    vp = load_vehicle(vehicle_path(tracker))
    ctrl = ControllerCore(
        make_controller(pipe.controller, tracker.controller.get(pipe.controller, {}), vp), 0.5, 0.3
    )
    gov = SpeedGovernor(dep.safety.governor, vp)
    ecu = Ecu(EcuParams.from_vehicle(vp, command_timeout_s=0.2))
    sim = VehicleSim(vp, VehicleState(0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    mount = mount_of(dep.perception)
    dt, t, k = 0.01, 0.0, 0
    pred = last_update = None
    cov = 0.0
    rows = []
    mode_map = {"auto": Mode.AUTO, "standby": Mode.STANDBY, "estop": Mode.ESTOP}
    while t < duration:
        s = sim.state
        pose = VehiclePose(stamp=t, x=s.x, y=s.y, heading=math.remainder(s.heading, math.tau),
                           speed=s.speed, steering=s.steer, yaw_rate=s.yaw_rate)  # fmt: skip
        target = np.array([3.0 + max(0.0, t - 1.0), 0.0])
        if k % 10 == 0:  # lidar, 10 Hz
            seen = not (loss[0] <= t < loss[1])
            p_t = global_to_turntable(target, Pose2D(s.x, s.y, s.heading), mount)
            det = Detection.hit(t, *map(float, p_t)) if seen else Detection.miss(t)
            est, p = core.step(det.model_copy(update={"seq": k}), pose)
            if est is not None:
                last_update = est.stamp if est.status in ("updated", "init") else last_update
                cov = est.covariance[0][0] + est.covariance[1][1]
            pred = p or pred
        if k % 5 == 0:  # controller, 20 Hz, with the node's governor hook
            cmd = govern_command(gov, ctrl.tick(t, pose, pred, t), last_update, cov, pose.speed)
            ecu.command(CommandFrame(cmd.speed, cmd.steer, -cmd.steer, mode_map[cmd.mode], k % 16), t)
            reason = gov.last.reason if gov.last is not None else ""
            mode = cmd.mode
        sp = ecu.setpoint(t)
        st = sim.step(Command(sp.speed, sp.steer_front), dt, brake=sp.stopping)
        ecu.measure(st.speed, st.steer)
        rows.append((t, st.speed, float(np.hypot(*(target - [st.x, st.y]))), reason, mode))
        t, k = t + dt, k + 1
    return rows


def test_closed_loop_slows_through_a_one_second_dropout():
    rows = _closed_loop((6.0, 7.0), duration=10.0)
    during = [v for t, v, *_ in rows if 6.0 <= t < 7.3]
    assert 0.5 < min(during) < 0.97  # slower, not stopped
    assert all(m != "standby" for t, *_, m in rows if t > 3.0)
    # Kept up with the target through the dropout (the 3 m catch-up from rest ends by ~5.5 s: the
    # vehicle starts once the predictor is warm, at ~0.9 s).
    assert max(g for t, _, g, *_ in rows if t > 5.5) < 0.3
    assert any(r == "coasting" for *_, r, _ in rows)


def test_closed_loop_long_loss_ends_in_a_controlled_stop_then_reacquires():
    rows = _closed_loop((6.0, 10.0), duration=16.0)
    standby = [t for t, *_, m in rows if m == "standby" and t > 3.0]
    assert standby and 7.5 <= standby[0] < 10.0  # stopped after stop_after_s, within the loss
    at_rest = [v for t, v, *_ in rows if standby[0] <= t < 10.0]
    assert max(at_rest) < 0.01
    # the stop was a ramp (no safety-brake jump): speed never fell by more than 0.1 m/s per 10 ms
    speeds = [v for t, v, *_ in rows if 7.0 <= t < standby[0]]
    assert max(a - b for a, b in itertools.pairwise(speeds)) < 0.1
    # reacquired: moving again, and back on the target
    assert max(v for t, v, *_ in rows if t > 10.5) > 1.0
    assert rows[-1][2] < 0.5


@pytest.mark.parametrize("pipeline", ["mpc", "pp"])
def test_frames_lost_to_the_ecu_end_in_a_set_off_at_the_acceleration_limit(pipeline: str) -> None:
    """No command frame reaches the ECU from 5 to 7 s (a cold CAN-driver restart): the ECU times
    out and brakes the vehicle to rest, the controller knows nothing of it and chases the target
    (3 m ahead at the start, walking at 1 m/s). Its commands wound up to 2.5 m/s over the standing
    vehicle, and the first frame the ECU took at 7 s asked 2.5 m/s from standstill (the audit's
    outage_windup.py). Now every command stays within the cascade's envelope, a (speed_tau + dt) =
    0.4 m/s above the measured speed, and the vehicle is back on the target 4 s later."""
    from runtime.controller import make_controller
    from runtime.drivers.can.codec import CommandFrame, Mode
    from runtime.nodes.controller import ControllerCore
    from runtime.safety.hooks import govern_command
    from runtime.tracker_config import load_tracker, vehicle_path

    dep, _core = _tracker_core()
    tracker = load_tracker(dep.resolve(dep.tracker))
    vp = load_vehicle(vehicle_path(tracker))
    ctrl = ControllerCore(
        make_controller(pipeline, tracker.pipeline_controller_params(pipeline), vp), 0.5, 0.3
    )
    gov = SpeedGovernor(dep.safety.governor, vp)
    ecu = Ecu(EcuParams.from_vehicle(vp, command_timeout_s=0.2))
    sim = VehicleSim(vp, VehicleState(0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    envelope = vp.drive.max_accel * (vp.drive.speed_tau + 0.05)
    modes = {"auto": Mode.AUTO, "standby": Mode.STANDBY, "estop": Mode.ESTOP}
    dt, k, t, ahead, taken = 0.01, 0, 0.0, [], []
    while t < 11.0:
        s = sim.state
        pose = VehiclePose(stamp=t, x=s.x, y=s.y, heading=math.remainder(s.heading, math.tau),
                           speed=s.speed, steering=s.steer)  # fmt: skip
        x0 = 3.0 + t
        if k % 10 == 0:  # a forecast each lidar frame
            ts = t + 0.1 * np.arange(21)
            pred = TargetPrediction(stamp=t, t=tuple(map(float, ts)), x=tuple(map(float, x0 + (ts - t))),
                                    y=(0.0,) * 21, method="atp")  # fmt: skip
        if k % 5 == 0:  # controller, 20 Hz, with the node's governor hook; the target always seen
            cmd = govern_command(gov, ctrl.tick(t, pose, pred, t), t, 1e-3, pose.speed)
            ahead.append(cmd.speed - max(s.speed, 0.0))
            if not 500 <= k < 700:  # frames lost from 5 s to 7 s
                ecu.command(CommandFrame(cmd.speed, cmd.steer, -cmd.steer, modes[cmd.mode], k % 16), t)
                if k >= 700 and not taken:
                    taken.append((cmd.speed, s.speed))
        sp = ecu.setpoint(t)
        sim.step(Command(sp.speed, sp.steer_front), dt, brake=sp.stopping)
        ecu.measure(sim.state.speed, sim.state.steer)
        t, k = t + dt, k + 1
    (first, at), gap = taken[0], x0 - sim.state.x
    assert at < 0.01, at  # the case is a set-off from rest
    assert first <= envelope + 1e-9, first
    assert max(ahead) <= envelope + 1e-9, max(ahead)
    assert abs(gap) < 0.5, gap


def test_the_tracker_withholds_forecasts_its_predictor_calls_unfit() -> None:
    # A warm-up forecast that the predictor calls not ok (the blend's before its first backtest,
    # ATP's with fewer than N_L estimates) is not published, so the controller sees silence
    # (standby) instead of a two-point extrapolation; estimates still flow. Published exactly when
    # the predictor, fed the same estimates, says ok.
    from runtime.predictor import History, make_predictor
    from runtime.tracker_config import load_tracker

    dep, core = _tracker_core()
    tracker = load_tracker(dep.resolve(dep.tracker))
    name = tracker.tracking.pipelines[dep.control.pipeline].predictor
    shadow = make_predictor(name, tracker.pipeline_predictor_params(dep.control.pipeline))
    pose = VehiclePose(stamp=100.0, x=0.0, y=0.0, heading=0.0, speed=0.0, steering=0.0)
    got, fit, stamps, xy = [], [], [], []
    for k in range(15):
        t = 100.0 + 0.1 * k
        est, pred = core.step(Detection.hit(t, 3.0 + 0.1 * k, 0.0).model_copy(update={"seq": k}), pose)
        assert est is not None
        got.append(pred is not None)
        stamps.append(t)
        xy.append((est.x, est.y))
        fc = shadow.predict(History(np.array(stamps), np.array(xy)), t + np.array([0.5, 1.0]))
        fit.append(fc.ok)
    assert got == fit and not got[0] and got[-1], (got, fit)
    assert core.withheld == got.count(False) >= 1


def test_a_prediction_silent_for_minutes_stops_the_vehicle_without_failing_the_node() -> None:
    # The soak found it: after 10 s without predictions the stale command's wait (the prediction's
    # age) exceeded ControlCommand's bound and the node died. A stale command carries no wait.
    from runtime.controller import make_controller
    from runtime.messages import TargetPrediction
    from runtime.nodes.controller import ControllerCore, standby_command
    from runtime.tracker_config import load_tracker, vehicle_path

    dep, _core = _tracker_core()
    tracker = load_tracker(dep.resolve(dep.tracker))
    ctrl = make_controller("mpc", tracker.controller["mpc"], load_vehicle(vehicle_path(tracker)))
    core = ControllerCore(ctrl, 0.5, 0.3)
    pred = TargetPrediction(stamp=100.0, t=(100.0, 100.1), x=(1.0, 1.1), y=(0.0, 0.0), method="atp")
    for silence in (0.6, 11.0, 600.0):
        now = 100.0 + silence
        pose = VehiclePose(stamp=now, x=0.0, y=0.0, heading=0.0, speed=1.0, steering=0.1)
        cmd = core.tick(now, pose, pred, 100.001)
        assert (cmd.mode, cmd.speed, cmd.wait_ms) == ("standby", 0.0, None)
    assert standby_command(1.0, None).mode == "standby"
