"""The CAN driver core: commands out, status in, over any python-can bus.

:class:`CanDriver` is the controller's end (sends UGV_Command, receives UGV_Status);
:class:`EcuCanDriver` is the vehicle's end (receives UGV_Command, sends UGV_Status), used by the
simulated ECU node. Both own a rolling counter for what they send and a counted
:class:`~runtime.drivers.can.codec.FrameReceiver` for what they receive; neither owns the bus
(open it with :func:`~runtime.drivers.can.bus.open_bus` and close it yourself).

Errors by phase: a frame that fails validation is returned as a ``Rejected`` and counted (raised
only with ``strict=True``); a bus that fails to send or receive raises ``DriverError``, because the
node must know its link is gone (it stops and lets the launcher restart it). On the simulated bus
a vanished server shows up on the second send after it went (python-can's socketcand client does
not notice end-of-stream while receiving: its ``recv`` just returns None), so a node that sends
every tick learns it within two ticks. :class:`LinkWatch` decides when failed sends mean the link
is gone (the CAN driver node, runtime/nodes/can_driver.py, then exits non-zero).

Threads: sending and receiving may run in two different threads (one each); they share no
mutable state besides their own counters.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import can

from runtime.drivers.can.codec import (
    CanCodec,
    CommandFrame,
    Encoded,
    Fault,
    Frame,
    FrameReceiver,
    Mode,
    Received,
    Rejected,
    RollingCounter,
    StatusFrame,
)
from runtime.errors import DriverError


def frame_from_message(msg: can.Message) -> Frame:
    return Frame(
        arbitration_id=msg.arbitration_id,
        data=bytes(msg.data[: msg.dlc] if not msg.is_fd else msg.data),
        is_extended_id=msg.is_extended_id,
        is_remote_frame=msg.is_remote_frame,
        is_error_frame=msg.is_error_frame,
        is_fd=msg.is_fd,
    )


def message_from_frame(frame: Frame) -> can.Message:
    return can.Message(
        arbitration_id=frame.arbitration_id,
        data=frame.data,
        is_extended_id=frame.is_extended_id,
        is_remote_frame=frame.is_remote_frame,
        is_fd=frame.is_fd,
    )


@dataclass(frozen=True)
class SendStats:
    sent: int
    clamped: int
    errors: int


class LinkWatch:
    """When a run of failed sends means the link is gone (pure: explicit times, no I/O).

    The node that owns the bus reports every send: ``sent(now)`` after one that left,
    ``failed(now)`` after one that raised ``DriverError``. The link is lost once sends have failed
    ``max_failures`` times in a row *and* the run of failures has lasted ``timeout_s``: one failed
    send is not a lost link (a real bus under a burst fills its transmit queue, ENOBUFS, and a
    bus-off interface restarts within ``restart-ms``, docs/can.md), but a bus that refuses every
    frame for that long will not come back on its own; the node then exits and the launcher
    restarts it with a fresh bus. Lost stays lost: nothing on a dead socket succeeds again.
    """

    def __init__(self, max_failures: int = 3, timeout_s: float = 0.5) -> None:
        if max_failures < 1 or timeout_s < 0:
            raise ValueError(f"need max_failures >= 1 and timeout_s >= 0, got {max_failures}, {timeout_s}")
        self.max_failures = max_failures
        self.timeout_s = timeout_s
        self.failures = 0  # in a row
        self._since: float | None = None  # first failure of the current run
        self.lost = False

    def sent(self, now: float) -> None:
        if not self.lost:
            self.failures, self._since = 0, None

    def failed(self, now: float) -> bool:
        """Count one failed send; True once the link is lost."""
        self.failures += 1
        if self._since is None:
            self._since = now
        if self.failures >= self.max_failures and now - self._since >= self.timeout_s:
            self.lost = True
        return self.lost

    def failing_for(self, now: float) -> float:
        """Seconds since the first failure of the current run (0 while sends succeed)."""
        return 0.0 if self._since is None else now - self._since


class _Endpoint:
    """Shared plumbing: one bus, one codec, a counter for what we send, a receiver for the rest.

    Each end receives the other's message: `_receives` names the codec's id attribute of it.
    """

    _receives: str

    def __init__(
        self,
        bus: can.BusABC,
        codec: CanCodec | None = None,
        *,
        max_counter_delta: int = 2,
        strict: bool = False,
        send_timeout_s: float = 0.01,
    ) -> None:
        codec = codec or CanCodec()
        self.bus = bus
        self.codec = codec
        self.receiver = FrameReceiver(
            codec, [getattr(codec, self._receives)], max_counter_delta=max_counter_delta, strict=strict
        )
        self.send_timeout_s = send_timeout_s
        self._counter = RollingCounter()
        self._sent = 0
        self._clamped = 0
        self._send_errors = 0

    def _send(self, encoded: Encoded) -> int:
        try:
            self.bus.send(message_from_frame(encoded.frame), timeout=self.send_timeout_s)
        except (can.CanError, OSError) as exc:  # socketcand's client lets BrokenPipeError through
            self._send_errors += 1
            raise DriverError(f"CAN send failed on {self.bus.channel_info}: {exc}") from exc
        # Advance only after the frame left: the counter counts frames on the wire, so a failed
        # send does not look like a lost frame to the receiver.
        counter = self._counter.advance()
        self._sent += 1
        if encoded.clamped:
            self._clamped += 1
        return counter

    def _poll(self, timeout: float | None) -> Received | Rejected | None:
        try:
            msg = self.bus.recv(timeout)
        except (can.CanError, OSError) as exc:
            raise DriverError(f"CAN receive failed on {self.bus.channel_info}: {exc}") from exc
        if msg is None:
            return None
        return self.receiver.receive(frame_from_message(msg), msg.timestamp)

    @property
    def send_stats(self) -> SendStats:
        return SendStats(self._sent, self._clamped, self._send_errors)


class CanDriver(_Endpoint):
    """The controller's CAN driver.

    ``send_command(speed, steer, mode)`` encodes one UGV_Command (rear steering = -steer), stamps it
    with the rolling counter and sends it; ``poll_status(timeout)`` waits for one frame and returns
    its outcome: ``Received[StatusFrame]``, a counted ``Rejected``, or None on timeout.
    """

    _receives = "status_id"
    last_status: Received[StatusFrame] | None = None  # set by poll_status, per instance

    def send_command(self, speed: float, steer: float, mode: Mode | int = Mode.AUTO) -> int:
        """Send one command; returns the counter it carried. ValueError on NaN/inf or a bad mode
        (nothing is sent); out-of-range values are clamped to the DBC range and counted."""
        encoded = self.codec.encode_command(speed, steer, mode, self._counter.peek())
        return self._send(encoded)

    def rehearse_command(self, speed: float, steer: float, mode: Mode | int = Mode.AUTO) -> can.Message:
        """What `send_command` does before the bus write (the encoding, the frame), and nothing
        else: nothing sent, no counter or statistic changed (runtime/nodes/rehearsal.py)."""
        return message_from_frame(self.codec.encode_command(speed, steer, mode, self._counter.peek()).frame)

    def poll_status(self, timeout: float | None = 0.0) -> Received[StatusFrame] | Rejected | None:
        outcome = self._poll(timeout)
        if isinstance(outcome, Received):
            self.last_status = outcome
        return outcome

    @property
    def commands_sent(self) -> int:
        return self._sent

    @property
    def status_received(self) -> int:
        return self.receiver.stats.accepted

    @property
    def rejected(self) -> dict[str, int]:
        """Rejected frames by reason (only reasons seen so far)."""
        return dict(self.receiver.stats.rejected)

    def stats(self) -> dict[str, object]:
        """Counters for reports (summary.json's "can" block uses the first three keys)."""
        return {
            "commands_sent": self._sent,
            "status_received": self.receiver.stats.accepted,
            "rejected": self.receiver.stats.rejected_total,
            "rejected_by_reason": self.receiver.stats.as_dict()["rejected_by_reason"],
            "status_lost": self.receiver.stats.frames_lost,
            "commands_clamped": self._clamped,
            "send_errors": self._send_errors,
        }


class EcuCanDriver(_Endpoint):
    """The vehicle's end of the same protocol (the simulated ECU node uses it)."""

    _receives = "command_id"

    def poll_command(self, timeout: float | None = 0.0) -> Received[CommandFrame] | Rejected | None:
        return self._poll(timeout)

    def send_status(
        self, speed: float, steer: float, mode: Mode | int, faults: Fault | int = Fault.NONE
    ) -> int:
        """Send one status frame; returns its counter. NaN/inf -> ValueError (nothing sent)."""
        if not (math.isfinite(speed) and math.isfinite(steer)):
            raise ValueError(f"status values must be finite, got speed={speed!r} steer={steer!r}")
        return self._send(self.codec.encode_status(speed, steer, mode, faults, self._counter.peek()))

    def stats(self) -> dict[str, object]:
        return {
            "status_sent": self._sent,
            "commands_received": self.receiver.stats.accepted,
            "rejected": self.receiver.stats.rejected_total,
            "rejected_by_reason": self.receiver.stats.as_dict()["rejected_by_reason"],
            "commands_lost": self.receiver.stats.frames_lost,
            "send_errors": self._send_errors,
        }
