"""CAN driver node: control/command out as UGV_Command frames, UGV_Status frames in as vehicle/status.

Same code on socketcan (a vehicle's can0, or vcan0) and on the simulated bus: only the [can.bus]
section of the deployment differs. A command is sent the moment it arrives (no extra wait). If
commands stop for longer than `control.command_timeout_s`, the driver itself sends Standby frames
with speed 0 (a second watchdog in front of the ECU's own timeout). When it is stopped, its last
frames are stop frames (speed 0), so the vehicle stops at once rather than at the ECU's timeout.

The last hop before the ECU: every Auto command is clamped into the vehicle file's speed range,
steering angle and steering rate (runtime/drivers/can/limits.py; counted, logged at the 1st, 10th,
100th and every 1000th time per limit). The e-stop: an operator's request on `operator/estop` (or the
controller's `estop` mode, or the ECU's latch seen in its status) makes every frame an Estop
until an operator's release, which goes out as Release frames (runtime/drivers/can/estop.py,
docs/can.md "The e-stop").

A bus that refuses every send for a while (`LinkWatch`: a dead simulated-bus server, a CAN adapter
gone) ends the node with exit code 1 for the launcher to restart it with a fresh bus: python-can's
socketcand client never notices a closed server while receiving, so the sends are what tell.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import Counter
from collections.abc import Callable

from runtime.drivers.can.bus import open_bus
from runtime.drivers.can.codec import CanCodec, Fault, Mode, StatusFrame
from runtime.drivers.can.driver import CanDriver, LinkWatch
from runtime.drivers.can.estop import EstopChange, EstopLatch, EstopState, RequestGate
from runtime.drivers.can.limits import CommandLimiter, CommandLimits
from runtime.errors import DriverError
from runtime.messages import ControlCommand, EstopRequest, VehicleStatus
from runtime.nodes import diag
from runtime.nodes.rehearsal import Rehearsal
from runtime.nodes.settings import Deployment, NodeContext
from runtime.nodes.spans import Spans
from runtime.tracker_config import load_tracker, vehicle_path
from runtime.vehicle.params import load_vehicle

log = logging.getLogger(__name__)
_MODES = {"standby": Mode.STANDBY, "auto": Mode.AUTO, "estop": Mode.ESTOP}
_FAULT_NAMES = {
    Fault.CMD_TIMEOUT: "cmd_timeout",
    Fault.ESTOP: "estop",
    Fault.CMD_INVALID: "cmd_invalid",
    Fault.LIMITED: "limited",
}
# The link is lost after this many failed sends in a row over at least this long (LinkWatch). Sends
# go out at 20 Hz at least (commands, else the watchdog's Standby frames), so that is ~10 sends: a
# burst of ENOBUFS or a bus-off restart (restart-ms 100, docs/can.md) is ridden out, a dead bus
# ends the node well within a second. The ECU has stopped the vehicle by then (its 0.2 s timeout).
LINK_LOST_FAILURES = 3
LINK_LOST_S = 0.5
STOP_FRAMES = 2  # the second one covers a first that the ECU rejected
# Status frames (50 Hz) that flowed and then stopped for this long: warn (status_lost counts only
# the frames missing between two received ones, so a silent ECU shows nowhere else in this node).
STATUS_SILENT_S = 1.0


def command_limits(dep: Deployment) -> CommandLimits:
    """The vehicle's limits the driver applies, from the vehicle file the deployment's tracker file
    names (the file the controller plans with: runtime/nodes/controller.py `checked_files`)."""
    return CommandLimits.from_vehicle(load_vehicle(vehicle_path(load_tracker(dep.resolve(dep.tracker)))))


_UNTIL = "every frame Estop until an operator's release"
_CHANGE_LOG = {
    EstopChange.ENGAGED: "E-stop engaged by {by}: " + _UNTIL,
    EstopChange.ADOPTED: "E-stop latched in the ECU (its status): " + _UNTIL,
    EstopChange.RELEASING: "E-stop release asked by {by}: Release frames until the ECU's status is clear",
    EstopChange.RELEASED: "E-stop released (the ECU's status): frames carry the controller's modes again",
    EstopChange.LAPSED: "E-stop release lapsed: the ECU still latched after {window:g} s (is the vehicle at"
    " rest?); Estop frames again",
}


def status_payload(frame: StatusFrame, stamp: float) -> VehicleStatus:
    faults = tuple(name for bit, name in _FAULT_NAMES.items() if frame.faults & bit)
    return VehicleStatus(
        stamp=stamp,
        speed=frame.speed,
        steer=frame.steer,
        mode=frame.mode.name.lower(),
        faults=faults,
        counter=frame.counter,
    )


class CommandSender:
    """The node's one way onto the bus: sends in order, watches the link, ends with stop frames.

    Sends from the command callback, the operator's requests and the watchdog thread are
    serialised (the counter must be in send order), and each outcome feeds a :class:`LinkWatch`:
    ``lost`` is set once the link is gone. Every frame's mode is decided under the same lock by the
    e-stop latch (:class:`EstopLatch`: Estop while engaged, Release while an operator's release is
    under way, else the mode asked for); Auto frames are clamped into the vehicle's `limits`
    (:class:`CommandLimiter`; None: the DBC's range only), and the other frames carry speed 0 and
    the steering the ECU holds. After :meth:`stop` nothing more is sent, so the stop frames are the
    last frames of the process even when a command callback is still running.
    """

    def __init__(
        self,
        driver: CanDriver,
        watch: LinkWatch | None = None,
        clock: Callable[[], float] = time.monotonic,
        limits: CommandLimits | None = None,
    ) -> None:
        self.driver = driver
        self.watch = watch or LinkWatch(LINK_LOST_FAILURES, LINK_LOST_S)
        self._clock = clock
        self._lock = threading.Lock()
        self.lost = threading.Event()
        self.latch = EstopLatch()
        self.limiter = CommandLimiter(limits) if limits is not None else None
        self.limited: Counter[str] = Counter()  # Auto commands clamped, by the limit they met
        self.measured_steer: float | None = None  # the ECU's, from its last status frame
        self.last_error: DriverError | None = None
        self.last_command_t = -math.inf  # the clock's time of the last command that left
        self._stopped = False

    @property
    def estop_state(self) -> EstopState:
        return self.latch.state

    def send(self, speed: float, steer: float, mode: Mode) -> int | None:
        """Send the controller's command and return its counter; None once stopped (nothing sent).
        An Estop engages the latch (only an operator's release lets it go). Raises as
        ``CanDriver.send_command`` does: ValueError (NaN in an Auto or Standby frame, a bad mode, a
        Release: the operator's alone), DriverError (counted here)."""
        mode = Mode(mode)
        if mode is Mode.RELEASE:
            raise ValueError("a Release is sent on an operator's request only (request_release)")
        with self._lock:
            if self._stopped:
                return None
            if mode is Mode.ESTOP:
                self._log_change(self.latch.engage("control/command"))
            counter = self._send_locked(speed, steer, mode)
            self.last_command_t = self._clock()
            return counter

    def engage(self, source: str) -> int | None:
        """An e-stop request: the latch engaged, and an Estop frame at once (not at the next
        command). Its counter; None once stopped. Raises DriverError as `send`."""
        with self._lock:
            if self._stopped:
                return None
            self._log_change(self.latch.engage(source))
            return self._send_locked(0.0, 0.0, Mode.ESTOP)

    def request_release(self, operator: str) -> int | None:
        """An operator's release (admitted by RequestGate): a Release frame at once, and every
        frame a Release until the ECU's status shows the latch gone or the release lapses. Its
        counter; None once stopped or when there is nothing to release (the latch clear: no
        frame, a Release would stop a driving vehicle for a frame). Raises DriverError as `send`."""
        with self._lock:
            if self._stopped:
                return None
            self._log_change(self.latch.request_release(self._clock()), by=operator)
            if self.latch.state is not EstopState.RELEASING:
                return None
            return self._send_locked(0.0, 0.0, Mode.STANDBY)

    def observe_status(self, frame: StatusFrame) -> None:
        """One accepted status frame: the ECU's steering (the limiter's start) and its latch."""
        with self._lock:
            self.measured_steer = frame.steer
            self._log_change(self.latch.observe(bool(frame.faults & Fault.ESTOP), self._clock()))

    def send_stop_if_silent(self, timeout: float) -> bool:
        """The watchdog's frame: speed 0 in `stop_mode`, if no command has left for `timeout` s
        (on this sender's monotonic clock). Decided and sent under the send lock: decided outside
        it, a watchdog that read the silence and the mode just before an Estop command went sent
        its Standby right after it. Raises as `send`."""
        with self._lock:
            if self._stopped or self._clock() - self.last_command_t <= timeout:
                return False
            self._send_locked(0.0, 0.0, Mode.STANDBY)
            return True

    def _send_locked(self, speed: float, steer: float, requested: Mode) -> int:
        now = self._clock()
        self._log_change(self.latch.tick(now))
        mode = self.latch.frame_mode(requested)
        if mode is Mode.AUTO:
            speed, steer = self._limit(speed, steer, now)
        else:  # the ECU applies no setpoint of these: it holds the steering it has
            speed = 0.0
            if self.limiter is not None and self.limiter.reference is not None:
                steer = self.limiter.reference
        try:
            counter = self.driver.send_command(speed, steer, mode)
        except DriverError as exc:
            self.last_error = exc
            if self.watch.failed(self._clock()):
                self.lost.set()
            raise
        self.watch.sent(self._clock())
        return counter

    def _limit(self, speed: float, steer: float, now: float) -> tuple[float, float]:
        if self.limiter is None:
            return speed, steer
        out = self.limiter.limit(speed, steer, now, self.measured_steer)
        for reason in out.exceeded:
            self.limited[reason] += 1
            # the 1st, 10th, 100th, every 1000th: a stream beyond a limit at 20 Hz would fill the log
            if diag.logged_at(n := self.limited[reason]):
                log.warning(
                    "command beyond the vehicle's limits (%s): speed %.3f m/s, steer %.4f rad sent as"
                    " %.3f, %.4f (%d so far; diag/can_driver/stats commands_limited)",
                    reason, speed, steer, out.speed, out.steer, n,
                )  # fmt: skip
        return out.speed, out.steer

    def _log_change(self, change: EstopChange | None, by: str | None = None) -> None:
        if change is None:
            return
        text = _CHANGE_LOG[change].format(by=by or self.latch.engaged_by, window=self.latch.release_window_s)
        (log.info if change is EstopChange.RELEASING else log.warning)(text)

    def stop_mode(self) -> Mode:
        """The mode of a frame that stops the vehicle now: Standby, Estop while the latch is
        engaged, Release while an operator's release is under way (the latch's, never the last
        frame's mode: after Estop, Auto and a silence, a Standby frame once released the ECU's
        latch and the next Auto drove)."""
        with self._lock:
            self._log_change(self.latch.tick(self._clock()))
            return self.latch.frame_mode(Mode.STANDBY)

    def stop(self, frames: int = STOP_FRAMES) -> int:
        """Send the stop frames, speed 0, and nothing after them; returns how many left (0 on a
        second call). Their mode is the latch's (`stop_mode`): a stopping node must not be what
        lets the vehicle drive again. A failed send ends it quietly: on a gone bus there is
        nothing more to do."""
        with self._lock:
            if self._stopped:
                return 0
            self._stopped = True
            for sent in range(frames):
                try:
                    self._send_locked(0.0, 0.0, Mode.STANDBY)
                except DriverError:
                    return sent
            return frames


def run(ctx: NodeContext) -> int:
    from runtime.bus.node import Node, RateLimitedLog

    dep = ctx.deployment
    codec = CanCodec(str(dep.resolve(dep.can.dbc)))
    limits = command_limits(dep)
    bus = open_bus(dep.can.bus)
    driver = CanDriver(bus, codec)
    sender = CommandSender(driver, limits=limits)
    gate = RequestGate()
    # A failing bus fails every send (20-40 a second): one line per kind per 5 s, with the count.
    rate_log = RateLimitedLog(log)
    receive_error: DriverError | None = None
    timeout = dep.control.command_timeout_s
    try:
        with ctx.open_session() as session, Node("can_driver", ctx.vehicle_id, session) as node:
            pub_status = node.publisher("vehicle/status")

            def on_command(cmd: ControlCommand) -> None:
                spans = Spans()
                rehearsal.served()
                try:
                    counter = sender.send(cmd.speed, cmd.steer, _MODES[cmd.mode])
                except ValueError as exc:  # NaN or a bad mode: nothing sent, the bus is fine
                    rate_log.warning("invalid", f"command not sent: {exc}")
                    return
                except DriverError as exc:  # the bus failed: counted by the sender's LinkWatch
                    rate_log.warning("send", f"command not sent: {exc}")
                    return
                if counter is None:  # stopping: the stop frames have gone, they stay the last
                    return
                spans.mark("send")
                t_send = spans.wall_now()
                diag.put(
                    session,
                    ctx.vehicle_id,
                    "can_driver",
                    "tx",
                    {
                        "t_send": t_send,
                        "counter": counter,
                        "detection_seq": cmd.detection_seq,
                        "detection_stamp": cmd.detection_stamp,
                        "wait_ms": cmd.wait_ms,
                        "command_stamp": cmd.stamp,
                        "command_seq": cmd.seq,
                        "t_in": spans.t_in,
                        "send_ms": spans.ms["send"],
                        **rehearsal.span_fields(spans.t_in),
                    },
                )

            def rehearse() -> bool:
                """The next command's decoding, encoding and frame, on the last command: nothing sent."""
                cmd = cmd_sub.rehearse()
                if cmd is None:
                    return False
                # Without the send lock: it reads the counter and sends nothing, and must never
                # make a real command wait.
                driver.rehearse_command(cmd.speed, cmd.steer, _MODES[cmd.mode])
                return True

            def on_estop(req: EstopRequest) -> None:
                # No stamp guard on the key (ordered=False): the gate's rules, an engage never refused
                reason = gate.admit(req.action, req.stamp, time.time())
                if reason is not None:
                    node.count_drop("operator/estop", reason, f"{req.action} from {req.operator}: {reason}")
                    return
                try:
                    if req.action == "engage":
                        sender.engage(f"operator {req.operator}")
                    else:
                        sender.request_release(req.operator)
                except DriverError as exc:  # the bus failed: the latch is set all the same
                    rate_log.warning("send", f"e-stop frame not sent: {exc}")

            node.subscribe("operator/estop", on_estop, ordered=False)

            act = rehearse if "can_driver" in dep.control.rehearse else None
            rehearsal = Rehearsal("can_driver", act, priority=dep.control.rehearsal_priority)
            cmd_sub = node.subscribe("control/command", on_command, max_age_s=timeout)
            # The controller's input: its command follows in ~0.5 ms.
            rehearsal.cue_on(node, ("target/prediction",))

            def watchdog() -> None:
                # The sender's clock is monotonic: a wall clock stepped back (NTP) would hold
                # `now - last` below the timeout for the length of the step, and no stop frame go.
                while not ctx.stop.wait(0.05) and not sender.lost.is_set():
                    try:  # in the latch's mode: Estop while engaged, Release while releasing
                        sender.send_stop_if_silent(timeout)
                    except Exception as exc:  # a bus error must not kill the watchdog
                        rate_log.warning("watchdog", f"watchdog stop frame not sent: {exc}")

            threading.Thread(target=watchdog, name="can-watchdog", daemon=True).start()
            last_status: float | None = None  # monotonic, of the last accepted status frame
            started = time.monotonic()

            def stats() -> dict[str, object]:
                age = time.monotonic() - (started if last_status is None else last_status)
                return {
                    **driver.stats(),
                    "status_age_s": round(age, 3),
                    "commands_limited": dict(sender.limited),
                    "estop": sender.estop_state.value,
                }

            next_diag = 0.0
            while not ctx.stop.is_set() and not sender.lost.is_set():
                try:
                    got = driver.poll_status(timeout=0.05)
                except DriverError as exc:
                    # The socket itself failed (a reset connection, an interface gone): no
                    # transient burst, so the link is lost at once, as after failed sends.
                    receive_error = exc
                    break
                if got is not None and hasattr(got, "frame"):
                    sender.observe_status(got.frame)
                    pub_status.put(status_payload(got.frame, time.time()))
                    last_status = time.monotonic()
                elif last_status is not None and time.monotonic() - last_status > STATUS_SILENT_S:
                    silent = time.monotonic() - last_status
                    rate_log.warning("status", f"no UGV_Status frame for {silent:.1f} s (ECU or bus gone?)")
                now = time.time()
                if now >= next_diag:
                    next_diag = now + 1.0
                    diag.put(session, ctx.vehicle_id, "can_driver", "stats", stats())
            # At once, before the session closes: commands still arriving are refused from here on.
            sender.stop()
            diag.put(session, ctx.vehicle_id, "can_driver", "stats", stats())
            rehearsal.close()
    finally:
        sender.stop()  # on an error path too (a no-op when sent above)
        bus.shutdown()
    if receive_error is not None:
        log.error("CAN link lost: %s; exiting for the launcher to restart the node", receive_error)
        return 1
    if sender.lost.is_set():
        failing = sender.watch.failing_for(time.monotonic())
        log.error(
            "CAN link lost: %d sends failed in a row over %.2f s (last: %s); exiting for the launcher "
            "to restart the node",
            sender.watch.failures,
            failing,
            sender.last_error,
        )
        return 1
    return 0
