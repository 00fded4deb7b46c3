"""The simulated vehicle ECU: a pure core (no I/O, explicit float time) behind the CAN protocol.

What it does, in order of priority:

1. **Emergency stop.** A valid command with mode Estop starts a stop and, with ``estop_latch``
   (default), latches: later Auto and Standby commands do not release it (routine traffic: the
   controller sends Standby on every stale tick). Only a Release command (the DBC's EstopRelease)
   that arrives while the vehicle is at rest releases it, into Standby; a Release at any other
   time is a Standby (counted in ``releases_refused`` while latched), so it never makes the vehicle
   move. The CAN driver sends Release on an operator's release alone (docs/can.md, "The e-stop").
   Resuming motion straight from an e-stop is what a latch exists to prevent.
2. **Command timeout.** When no *valid* command has arrived for longer than
   ``command_timeout_s`` (and before the first one), the ECU stops and reports CMD_TIMEOUT. The
   stop starts at ``last valid arrival + command_timeout_s``, however often the core is called.
   The next valid Auto command resumes driving: a link that comes back is not a fault to latch.
   With ``timeout_stop_to_rest`` (off by default) a stop, once begun, runs to standstill first: a
   flapping link then cannot keep the vehicle lurching, but every command gap longer than the
   timeout (a loaded machine's scheduling jitter included) costs a full stop.
3. **Standby.** A valid Standby (or Release) command stops the vehicle (no fault).
4. **Auto.** The commanded speed and steering, clamped to the vehicle's limits (LIMITED fault bit).

A stop ramps the speed setpoint to 0 at ``stop_decel`` from the speed at its onset (the measured
speed when :meth:`Ecu.measure` has been fed, else the last setpoint), never faster and never
accelerating, and to 0 at once below ``hold_speed`` (brake-to-hold); steering holds its last value
so the path stays predictable while braking. This is the vehicle's safety brake:
:meth:`EcuParams.from_vehicle` takes both figures from the vehicle file (``drive.brake_decel``,
``drive.hold_speed``), and the simulated vehicle brakes by them when told a stop is on
(``VehicleSim.step(..., brake=Setpoint.stopping)``), so during a stop the setpoint is what the
vehicle does (to within a tick: it brakes from the first tick that sees the stop).

Rejected frames (:meth:`Ecu.reject`) never change the setpoint; they set CMD_INVALID for
``invalid_hold_s`` so the controller's side can see that its frames are being refused.

The node (runtime/sim/ecu_node.py) owns I/O. A sketch of its loop::

    with open_bus(config) as bus:
        link, ecu = EcuCanDriver(bus), Ecu(EcuParams.from_vehicle(vehicle))
        while running:
            got = link.poll_command(timeout=until_next_tick)
            if isinstance(got, Received):
                ecu.command(got.frame, got.stamp)
            elif isinstance(got, Rejected):
                ecu.reject(got.reason, got.stamp)
            if tick_due:
                now = time.time()
                sp = ecu.setpoint(now)                  # -> vehicle dynamics
                ecu.measure(v_measured, steer_measured)  # <- vehicle dynamics
                st = ecu.status(now)
                link.send_status(st.speed, st.steer, st.mode, st.faults)

Use the frame's bus stamp (``got.stamp``: the kernel's on socketcan, the server's on the
simulated bus; both wall-clock) as its arrival time, not the time the node read it: a node that
resumes after a pause reads a backlog of old commands, and with their own stamps they count as
old, so the ECU stays stopped instead of obeying stale setpoints.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pydantic import Field

from runtime.config import Frozen
from runtime.drivers.can.codec import CommandFrame, Fault, Mode, RejectReason
from runtime.vehicle.params import Drive, VehicleParams

# The stop ramp's defaults are the default vehicle's brake (one figure, not two).
_BRAKE = Drive()


class EcuParams(Frozen):
    """Safety behaviour and limits of the simulated ECU."""

    command_timeout_s: float = Field(
        0.2, gt=0, le=5.0, description="stop when no valid command for this long, s"
    )
    stop_decel: float = Field(
        _BRAKE.brake_decel,
        gt=0,
        description="deceleration of a safety stop, m/s^2: the vehicle's drive.brake_decel (harder than "
        "the comfort ramp: from 1 m/s the vehicle is at rest 0.2 + 0.16 s after the last command)",
    )
    hold_speed: float = Field(
        _BRAKE.hold_speed,
        ge=0,
        description="a stop's setpoint is 0 below this speed (brake-to-hold), m/s: the vehicle's "
        "drive.hold_speed",
    )
    max_speed: float = Field(2.5, gt=0, description="|speed| limit applied to commands, m/s")
    max_steer: float = Field(0.5, gt=0, lt=math.pi / 2, description="|front steering| limit, rad")
    estop_latch: bool = Field(
        True, description="an e-stop holds until a Release command at rest (False: any non-Estop frame)"
    )
    invalid_hold_s: float = Field(
        1.0, ge=0, description="CMD_INVALID stays set this long after a rejected frame, s"
    )
    timeout_stop_to_rest: bool = Field(
        False, description="a command-timeout stop, once begun, runs to standstill before Auto resumes"
    )
    rest_speed: float = Field(0.01, gt=0, description="|measured speed| below this is standstill, m/s")

    @classmethod
    def from_vehicle(cls, vehicle: VehicleParams, **overrides: object) -> EcuParams:
        """Limits and the safety brake from a vehicle file (deploy/vehicle/*.toml), the rest from
        defaults or overrides. The brake's figures are not overridable here: the vehicle brakes by
        its own, and a stop ramp other than that would report a stop the vehicle does not make."""
        brake = {"stop_decel": vehicle.drive.brake_decel, "hold_speed": vehicle.drive.hold_speed}
        if clash := sorted(brake.keys() & overrides.keys()):
            raise ValueError(
                f"{', '.join(clash)}: the ECU's stop ramp is the vehicle's brake "
                "(drive.brake_decel, drive.hold_speed in the vehicle file); change it there"
            )
        values: dict[str, object] = {
            "max_speed": vehicle.drive.max_speed,
            "max_steer": vehicle.steering.max_angle,
            **brake,
        }
        values.update(overrides)
        return cls.model_validate(values)


@dataclass(frozen=True, slots=True)
class Setpoint:
    """What the ECU asks of the vehicle's actuators now."""

    speed: float  # m/s
    steer_front: float  # rad; the rear axle gets -steer_front
    mode: Mode  # the mode being applied
    faults: Fault
    stopping: bool  # a stop (timeout, e-stop or standby) is in progress or complete

    @property
    def steer_rear(self) -> float:
        return -self.steer_front


@dataclass(frozen=True, slots=True)
class EcuStatus:
    """The content of one UGV_Status frame (the counter is added by the sender)."""

    speed: float
    steer: float
    mode: Mode
    faults: Fault


@dataclass(frozen=True, slots=True)
class _Stop:
    onset: float  # s
    v0: float  # signed speed at the onset, m/s
    steer: float  # front steering held during the stop, rad
    timeout: bool = False  # begun by the command timeout


class Ecu:
    """See the module docstring. Times are float seconds on one clock: the frames' bus stamps and
    ``time.time()`` in a node, simulated time in lockstep."""

    def __init__(self, params: EcuParams | None = None) -> None:
        self.params = params or EcuParams()
        self._last_valid_t: float | None = None
        self._mode = Mode.STANDBY  # mode of the last valid command
        self._mode_t = -math.inf  # arrival of the first frame of that mode
        self._speed = 0.0  # last commanded values, clamped
        self._steer = 0.0
        self._limited = False
        self._estop_t: float | None = None  # when the active e-stop began
        self._last_reject_t: float | None = None
        self._stop: _Stop | None = None
        self._out_speed = 0.0  # last speed setpoint handed out
        self._measured: tuple[float, float] | None = None
        self.commands_accepted = 0
        self.commands_rejected = 0
        self.estop_releases = 0  # latched e-stops a Release at rest released
        self.releases_refused = 0  # Release commands while latched and not at rest

    # -- inputs --------------------------------------------------------------------------------

    def command(self, frame: CommandFrame, t: float) -> None:
        """A valid (decoded, checked) command that arrived at time t."""
        _check_time(t)
        p = self.params
        self.commands_accepted += 1
        self._last_valid_t = t if self._last_valid_t is None else max(self._last_valid_t, t)
        mode = Mode.STANDBY if frame.mode is Mode.RELEASE else frame.mode  # a Release applies as Standby
        if mode is not self._mode:
            self._mode, self._mode_t = mode, t
        if frame.mode is Mode.ESTOP:
            if self._estop_t is None:
                self._estop_t = t
            return  # an e-stop frame's setpoints mean nothing
        if not p.estop_latch:
            self._estop_t = None  # without a latch any non-estop frame resets it
        elif frame.mode is Mode.RELEASE and self._estop_t is not None:
            # Only at rest: a release while the brakes still work would hand a moving vehicle back
            if self._at_rest():
                self._estop_t = None
                self.estop_releases += 1
            else:
                self.releases_refused += 1
        if self._estop_t is not None or frame.mode is not Mode.AUTO:
            return  # setpoints of Standby and Release frames, or sent while latched, are not applied
        speed = min(max(frame.speed, -p.max_speed), p.max_speed)
        steer = min(max(frame.steer_front, -p.max_steer), p.max_steer)
        self._limited = speed != frame.speed or steer != frame.steer_front
        self._speed, self._steer = speed, steer

    def reject(self, reason: RejectReason, t: float) -> None:
        """A command frame that failed validation arrived at time t: it changes nothing but a flag."""
        _check_time(t)
        self.commands_rejected += 1
        self._last_reject_t = t

    def measure(self, speed: float, steer: float) -> None:
        """The vehicle's measured speed and front steering (from the dynamics, or sensors)."""
        if math.isfinite(speed) and math.isfinite(steer):
            self._measured = (float(speed), float(steer))

    # -- outputs -------------------------------------------------------------------------------

    def _timed_out(self, t: float) -> bool:
        return self._last_valid_t is None or t - self._last_valid_t > self.params.command_timeout_s

    def _faults(self, t: float) -> Fault:
        faults = Fault.NONE
        if self._timed_out(t):
            faults |= Fault.CMD_TIMEOUT
        if self._estop_t is not None:
            faults |= Fault.ESTOP
        if self._last_reject_t is not None and t - self._last_reject_t <= self.params.invalid_hold_s:
            faults |= Fault.CMD_INVALID
        if self._limited and self._applied_mode(t) is Mode.AUTO:
            faults |= Fault.LIMITED
        return faults

    def _applied_mode(self, t: float) -> Mode:
        if self._estop_t is not None:
            return Mode.ESTOP
        if self._timed_out(t):
            return Mode.STANDBY
        return self._mode

    def _at_rest(self) -> bool:
        """The stop's setpoint is 0 and the vehicle, where measured, stands."""
        return self._out_speed == 0.0 and (
            self._measured is None or abs(self._measured[0]) < self.params.rest_speed
        )

    def _finishing(self) -> bool:
        """A command-timeout stop still under way (with timeout_stop_to_rest): Auto waits for it."""
        stop = self._stop
        if stop is None or not stop.timeout or not self.params.timeout_stop_to_rest:
            return False
        return not self._at_rest()

    def setpoint(self, t: float) -> Setpoint:
        """The actuator setpoint at time t (advances the stop ramp; call once per tick)."""
        _check_time(t)
        mode = self._applied_mode(t)
        if mode is Mode.AUTO and self._finishing():
            mode = Mode.STANDBY
        if mode is Mode.AUTO:
            self._stop = None
            self._out_speed = self._speed
            return Setpoint(self._speed, self._steer, mode, self._faults(t), stopping=False)
        if self._stop is None:
            self._stop = _Stop(
                self._stop_onset(t), self._onset_speed(), self._steer, timeout=self._timed_out(t)
            )
        elapsed = max(0.0, t - self._stop.onset)
        magnitude = abs(self._stop.v0) - self.params.stop_decel * elapsed
        if magnitude <= self.params.hold_speed:
            magnitude = 0.0  # the brakes clamp the wheels (VehicleSim's brake-to-hold)
        self._out_speed = math.copysign(magnitude, self._stop.v0)
        return Setpoint(self._out_speed, self._stop.steer, mode, self._faults(t), stopping=True)

    def _stop_onset(self, t: float) -> float:
        if self._estop_t is not None:
            return min(self._estop_t, t)
        if self._last_valid_t is not None and self._timed_out(t):
            return self._last_valid_t + self.params.command_timeout_s
        if self._last_valid_t is not None and self._mode is Mode.STANDBY:
            return min(self._mode_t, t)  # since the first Standby frame
        return t  # never commanded: standing still already

    def _onset_speed(self) -> float:
        # Ramp from what the vehicle really does when known: ramping down from a higher setpoint
        # than the actual speed would let the speed loop accelerate during a stop.
        if self._measured is not None:
            return self._measured[0]
        return self._out_speed

    def status(self, t: float) -> EcuStatus:
        """What UGV_Status carries at time t: measured values (the setpoint if nothing is measured)."""
        _check_time(t)
        mode = self._applied_mode(t)
        if mode is Mode.AUTO and self._finishing():
            mode = Mode.STANDBY
        if self._measured is not None:
            speed, steer = self._measured
        else:
            speed, steer = self._out_speed, (self._stop.steer if self._stop is not None else self._steer)
        return EcuStatus(speed, steer, mode, self._faults(t))

    @property
    def last_command_time(self) -> float | None:
        """Arrival time of the last valid command (None before the first)."""
        return self._last_valid_t


def _check_time(t: float) -> None:
    if not math.isfinite(t):
        raise ValueError(f"time must be finite, got {t!r}")
