"""A drone's MAVLink telemetry, emulated from the simulated truth (the virtual bench's drone).

`DroneEmulator` sends what a flight controller streams and the MAVLink bridge reads: HEARTBEAT at
1 Hz (armed, auto mode), and GLOBAL_POSITION_INT plus LOCAL_POSITION_NED at `rate_hz`, both from
`position_fn(t)`: the truth in the global frame Sigma_G (x east, y north, z up, m) at t seconds
since the emulator started. The same t, in ms, is the messages' time_boot_ms, so a receiver can
evaluate the truth at exactly the instant a fix describes. LOCAL_POSITION_NED's origin (the
"EKF origin" of a real autopilot) is the geodetic origin itself: in sim both messages agree.

Command line (the distributed bench starts it as its own process):

    python -m runtime.sim.drone_emulator --connect udpout:127.0.0.1:P \
        --scenario deploy/scenarios/paper.toml --seed 1 --rate 10 [--duration S]

It runs until --duration has passed, or until SIGTERM / SIGINT, then closes its socket and exits 0.
"""

from __future__ import annotations

import argparse
import logging
import math
import signal
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from types import FrameType
from typing import Any

from runtime.drivers.mavlink.decode import HDG_UNKNOWN, MAV_MODE_FLAG_SAFETY_ARMED, SIM_ORIGIN, GeodeticOrigin
from runtime.drivers.mavlink.link import open_connection
from runtime.errors import ConfigError, DriverError

log = logging.getLogger(__name__)

PositionFn = Callable[[float], Sequence[float]]

_MAV_TYPE_QUADROTOR = 2
#: MAV_AUTOPILOT_GENERIC: honest for an emulator (it is neither ArduPilot nor PX4) and still a
#: flight controller, so receivers treat its heartbeat as the vehicle's.
_MAV_AUTOPILOT_GENERIC = 0
_MAV_MODE_FLAG_AUTO_ENABLED = 4  # it flies a scripted track
_MAV_STATE_STANDBY, _MAV_STATE_ACTIVE = 3, 4
#: Half-width of the central difference that gives the velocity fields (s). The world is sampled
#: every 10 ms and interpolated linearly; 20 ms spans a few samples without smoothing the
#: 1-2 Hz jitter away.
_VELOCITY_H_S = 0.02
#: Below this ground speed the heading is reported unknown: the direction of a hover is noise.
_HEADING_MIN_SPEED_MPS = 0.05
_INT16_MAX = 32767
#: Default flight altitude above the origin (m) for the command line. The tracker is planar (the
#: lidar detection is projected to the ground), so only plausibility matters: a few metres up.
DEFAULT_ALTITUDE_M = 3.0


def _int16(v: float) -> int:
    return max(-_INT16_MAX, min(_INT16_MAX, round(v)))


class DroneEmulator:
    """Sends one drone's telemetry from `position_fn` over a pymavlink connection.

    Parameters:
        connection: pymavlink connection string, e.g. "udpout:127.0.0.1:14550".
        system_id: the drone's MAVLink system id (1..255); component id 1 (autopilot).
        origin: geodetic origin of Sigma_G, to turn local positions into lat/lon/alt.
        position_fn: t (s since start) -> (x east, y north, z up) in m.
        rate_hz: GLOBAL_POSITION_INT and LOCAL_POSITION_NED rate.
        heartbeat_hz: HEARTBEAT rate (1 Hz, as autopilots do).
        armed: the armed flag in HEARTBEAT.base_mode.
        mavlink1: send MAVLink 1 frames instead of MAVLink 2 (receivers must read both).
        clock: monotonic time source for the schedule.
    """

    def __init__(
        self,
        connection: str,
        system_id: int,
        origin: GeodeticOrigin,
        position_fn: PositionFn,
        rate_hz: float = 10.0,
        *,
        heartbeat_hz: float = 1.0,
        armed: bool = True,
        mavlink1: bool = False,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not 1 <= system_id <= 255:
            raise ValueError(f"system_id must be 1..255, got {system_id}")
        for name, value in (("rate_hz", rate_hz), ("heartbeat_hz", heartbeat_hz)):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number, got {value}")
        self.connection = connection
        self.system_id = system_id
        self.origin = origin
        self.position_fn = position_fn
        self.rate_hz = rate_hz
        self.heartbeat_hz = heartbeat_hz
        self.armed = armed
        self.mavlink1 = mavlink1
        self._clock = clock
        self.heartbeats_sent = 0
        self.positions_sent = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        self._conn: Any = open_connection(connection, source_system=system_id, source_component=1)

    # -- one message at a time (no clock: the caller says when) ------------------------------

    def send_heartbeat(self) -> None:
        base_mode = _MAV_MODE_FLAG_AUTO_ENABLED | (MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
        status = _MAV_STATE_ACTIVE if self.armed else _MAV_STATE_STANDBY
        self._conn.mav.heartbeat_send(
            _MAV_TYPE_QUADROTOR, _MAV_AUTOPILOT_GENERIC, base_mode, 0, status, force_mavlink1=self.mavlink1
        )
        self.heartbeats_sent += 1

    def send_position(self, t: float) -> int:
        """Send GLOBAL_POSITION_INT and LOCAL_POSITION_NED for time t (s); returns time_boot_ms.

        t is first rounded to the millisecond and the truth evaluated there, so that the message's
        time_boot_ms names the exact instant of its position (no up-to-1 ms skew).
        """
        t_ms = max(0, round(t * 1000.0))
        tq = t_ms * 1e-3
        x, y, z = self._position(tq)
        xa, ya, za = self._position(tq - _VELOCITY_H_S)
        xb, yb, zb = self._position(tq + _VELOCITY_H_S)
        h2 = 2.0 * _VELOCITY_H_S
        ve, vn, vu = (xb - xa) / h2, (yb - ya) / h2, (zb - za) / h2
        lat, lon, alt = self.origin.to_geodetic(x, y, z)
        speed = math.hypot(ve, vn)
        # hdg: compass (clockwise from north) in cdeg, unlike our counter-clockwise-from-east.
        hdg = (
            round(math.degrees(math.atan2(ve, vn)) % 360.0 * 100.0) % 36000
            if speed >= _HEADING_MIN_SPEED_MPS
            else HDG_UNKNOWN
        )
        mav = self._conn.mav
        mav.global_position_int_send(
            t_ms,
            round(lat * 1e7),
            round(lon * 1e7),
            round(alt * 1e3),
            round(z * 1e3),
            _int16(vn * 100.0),
            _int16(ve * 100.0),
            _int16(-vu * 100.0),
            hdg,
            force_mavlink1=self.mavlink1,
        )
        # NED: x north, y east, z down.
        mav.local_position_ned_send(t_ms, y, x, -z, vn, ve, -vu, force_mavlink1=self.mavlink1)
        self.positions_sent += 1
        return t_ms

    def _position(self, t: float) -> tuple[float, float, float]:
        p = [float(v) for v in self.position_fn(t)]
        if len(p) != 3 or not all(math.isfinite(v) for v in p):
            raise ValueError(f"position_fn({t:.3f}) must give 3 finite numbers (x, y, z), got {p}")
        return p[0], p[1], p[2]

    # -- the schedule ------------------------------------------------------------------------

    def run(self, stop: threading.Event, duration: float | None = None) -> None:
        """Send on schedule until `stop` is set or `duration` s have passed; t = 0 is now.

        Deadlines are k / rate from the start (no drift from send time); a late loop sends once
        and skips the missed slots rather than bursting to catch up. Waiting is `stop.wait`, so a
        stop request ends the wait at once.
        """
        t0 = self._clock()
        pos_period, hb_period = 1.0 / self.rate_hz, 1.0 / self.heartbeat_hz
        next_pos = next_hb = 0.0
        end = math.inf if duration is None else float(duration)
        while not stop.is_set():
            t = self._clock() - t0
            if t >= end:
                break
            if t >= next_hb:
                self.send_heartbeat()
                next_hb += hb_period * (math.floor((t - next_hb) / hb_period) + 1)
            if t >= next_pos:
                self.send_position(t)
                next_pos += pos_period * (math.floor((t - next_pos) / pos_period) + 1)
            wait = min(next_hb, next_pos, end) - (self._clock() - t0)
            if wait > 0:
                stop.wait(wait)

    def start(self, duration: float | None = None) -> DroneEmulator:
        """Run in a background thread (for tests and in-process benches); `stop()` ends it."""
        if self._thread is not None:
            raise RuntimeError("emulator already started")
        self._stop.clear()

        def target() -> None:
            try:
                self.run(self._stop, duration)
            except BaseException as exc:  # kept for stop() to re-raise in the caller's thread
                self._error = exc

        self._thread = threading.Thread(target=target, name=f"drone-emulator-{self.system_id}", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 2.0) -> None:
        """Stop the background thread (if any) and re-raise what ended it abnormally."""
        self._stop.set()
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(timeout)
            if thread.is_alive():
                raise DriverError(f"drone emulator thread did not stop within {timeout} s")
        error, self._error = self._error, None
        if error is not None:
            raise error

    def close(self) -> None:
        """Stop and close the connection. Idempotent."""
        try:
            self.stop()
        finally:
            conn, self._conn = self._conn, None
            if conn is not None:
                conn.close()

    def __enter__(self) -> DroneEmulator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --------------------------------------------------------------------------------------------
# Command line


def _origin(text: str) -> GeodeticOrigin:
    try:
        lat, lon, alt = (float(v) for v in text.split(","))
        return GeodeticOrigin(lat, lon, alt)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"--origin wants LAT,LON,ALT (deg, deg, m): {exc}") from None


def main(argv: Sequence[str] | None = None) -> int:
    from runtime.scenario.model import DEFAULT_SCENARIO

    parser = argparse.ArgumentParser(
        prog="python -m runtime.sim.drone_emulator",
        description="Send a simulated drone's MAVLink telemetry (HEARTBEAT, GLOBAL_POSITION_INT, "
        "LOCAL_POSITION_NED) from a scenario's truth.",
    )
    parser.add_argument("--connect", required=True, help="pymavlink connection, e.g. udpout:127.0.0.1:14550")
    parser.add_argument("--scenario", type=Path, default=DEFAULT_SCENARIO, help="scenario TOML file")
    parser.add_argument("--seed", type=int, default=None, help="world seed (default: the scenario's)")
    parser.add_argument("--rate", type=float, default=10.0, help="position message rate, Hz")
    parser.add_argument(
        "--duration",
        type=float,
        default=None,
        help="stop after S seconds (default: run until SIGTERM/SIGINT)",
    )
    parser.add_argument("--system-id", type=int, default=1, help="the drone's MAVLink system id")
    parser.add_argument(
        "--origin",
        type=_origin,
        default=SIM_ORIGIN,
        help="geodetic origin LAT,LON,ALT of the global frame (default: the sim origin)",
    )
    parser.add_argument(
        "--altitude", type=float, default=DEFAULT_ALTITUDE_M, help="flight height above the origin, m"
    )
    parser.add_argument("--mavlink1", action="store_true", help="send MAVLink 1 frames")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s drone-emulator %(levelname)s %(message)s")

    from runtime.scenario.model import load_scenario
    from runtime.sim.world import make_world

    try:
        scenario = load_scenario(args.scenario)
        seed = scenario.seed if args.seed is None else args.seed
        world = make_world(scenario, seed)
        altitude = float(args.altitude)

        def position(t: float) -> tuple[float, float, float]:
            x, y = world.drone_position(t)
            return float(x), float(y), altitude

        emulator = DroneEmulator(
            args.connect, args.system_id, args.origin, position, args.rate, mavlink1=args.mavlink1
        )
    except (ConfigError, ValueError) as exc:
        log.error("%s", exc)
        return 2
    except DriverError as exc:
        log.error("%s", exc)
        return 1

    stop = threading.Event()

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        log.info("%s: stopping", signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    log.info(
        "system %d -> %s: scenario %s seed %d, %.3g Hz, %s",
        args.system_id,
        args.connect,
        scenario.name,
        seed,
        args.rate,
        "until signalled" if args.duration is None else f"{args.duration:g} s",
    )
    try:
        emulator.run(stop, args.duration)
    finally:
        emulator.close()
    log.info("sent %d heartbeats, %d position pairs", emulator.heartbeats_sent, emulator.positions_sent)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
