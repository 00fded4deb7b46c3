"""CAN: codec (DBC, counter, checksum, rejections), driver contract on three backends, the simulated
inter-process bus with python-can's own CLI tools, and the simulated ECU's safety behaviour.

Backends: python-can's in-process `virtual`; the simulated bus (our socketcand-protocol server in
its own process, clients in other processes); SocketCAN vcan0 where it exists (skipped here: these
machines have no AF_CAN). Every process a test starts is ended by its own pid, also on failure.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import pty
import queue
import re
import select
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from runtime.drivers.can import (
    BusConfig,
    CanCodec,
    CanDriver,
    CommandFrame,
    EcuCanDriver,
    Fault,
    Frame,
    FrameReceiver,
    FrameRejectedError,
    Mode,
    Received,
    Rejected,
    RejectReason,
    StatusFrame,
    open_bus,
    sim_bus_config,
)
from runtime.drivers.can.codec import APPLIED_MODES, crc8_sae_j1850, frame_checksum
from runtime.drivers.can.simbus import SimBusThread, format_frame, parse_send
from runtime.errors import ConfigError, DriverError
from runtime.sim.ecu import Ecu, EcuParams

REPO = Path(__file__).resolve().parents[1]
CODEC = CanCodec()
CMD, STS = CODEC.command_id, CODEC.status_id
SPEED_LSB, STEER_LSB = 0.001, 0.0001


def _frame(fid: int, data: bytes) -> Frame:
    return Frame(fid, bytes(data))


def _with_crc(fid: int, data: bytes | bytearray) -> bytes:
    data = bytearray(data)
    data[7] = frame_checksum(fid, bytes(data), 7)
    return bytes(data)


# ---------------------------------------------------------------------------------------------
# DBC and codec


def test_dbc_frames_are_classic_11_bit():
    for name, fid in (("UGV_Command", 0x100), ("UGV_Status", 0x110)):
        msg = CODEC.message(name)
        assert msg.frame_id == fid and msg.length == 8
        assert not msg.is_extended_frame and fid <= 0x7FF
    assert CMD < STS, "commands win arbitration over status"


def test_crc8_sae_j1850_check_value():
    assert crc8_sae_j1850(b"123456789") == 0x4B  # the catalogue's check value for CRC-8/SAE-J1850
    assert crc8_sae_j1850(b"") == 0x00


speeds = st.floats(-3.0, 3.0, allow_nan=False)
steers = st.floats(-0.6, 0.6, allow_nan=False)
counters = st.integers(0, 15)


@settings(max_examples=300, deadline=None)
@given(speed=speeds, steer=steers, mode=st.sampled_from(Mode), counter=counters)
def test_command_round_trip(speed: float, steer: float, mode: Mode, counter: int):
    enc = CODEC.encode_command(speed, steer, mode, counter)
    assert enc.clamped == ()
    out = CODEC.decode(enc.frame)
    assert isinstance(out, CommandFrame)
    assert abs(out.speed - speed) <= SPEED_LSB / 2 + 1e-12
    assert abs(out.steer_front - steer) <= STEER_LSB / 2 + 1e-12
    assert out.steer_rear == -out.steer_front  # counter phase, exactly
    assert out.mode is mode and out.counter == counter


@settings(max_examples=500, deadline=None)
@given(
    speed=st.floats(-3.5, 3.5, allow_nan=False),
    steer=st.floats(-0.7, 0.7, allow_nan=False),
    mode=st.sampled_from(Mode),
    counter=counters,
)
def test_command_packer_gives_cantools_bytes(speed: float, steer: float, mode: Mode, counter: int):
    # The hot path packs UGV_Command itself (codec._IntelPacker); cantools' strict encode is the
    # reference for every byte, including the clamped edges and the CRC.
    enc = CODEC.encode_command(speed, steer, mode, counter)
    msg = CODEC.message("UGV_Command")
    front = max(-0.6, min(0.6, steer))
    values = {
        "SpeedSetpoint": max(-3.0, min(3.0, speed)),
        "SteerFront": front,
        "SteerRear": -front,
        "Mode": int(mode),
        "Counter": counter,
        "Checksum": 0,
    }
    ref = bytearray(msg.encode(values, scaling=True, padding=False, strict=True))
    ref[7] = frame_checksum(CMD, bytes(ref), 7)
    assert enc.frame.data == bytes(ref)


def test_command_packer_refuses_what_cantools_refuses():
    packer = CODEC._packers["UGV_Command"]
    good = {"SpeedSetpoint": 0.0, "SteerFront": 0.0, "SteerRear": 0.0, "Mode": 1, "Counter": 0, "Checksum": 0}
    # Mode 3 is EstopRelease (ugv-can 1.1): 4 is the first mode the frame does not define
    for name, bad in (("SpeedSetpoint", 3.2), ("SteerRear", -0.61), ("Mode", 4), ("Counter", 16)):
        with pytest.raises(ValueError, match=name):
            packer.pack({**good, name: bad})


@settings(max_examples=300, deadline=None)
@given(
    speed=st.floats(-4.0, 4.0, allow_nan=False),
    steer=st.floats(-0.7, 0.7, allow_nan=False),
    mode=st.sampled_from(APPLIED_MODES),
    faults=st.integers(0, 15),
    counter=counters,
)
def test_status_round_trip(speed: float, steer: float, mode: Mode, faults: int, counter: int):
    out = CODEC.decode(CODEC.encode_status(speed, steer, mode, faults, counter).frame)
    assert isinstance(out, StatusFrame)
    assert abs(out.speed - speed) <= SPEED_LSB / 2 + 1e-12
    assert abs(out.steer - steer) <= STEER_LSB / 2 + 1e-12
    assert out.mode is mode and out.faults == Fault(faults) and out.counter == counter


def test_encode_clamps_to_the_dbc_range_and_says_so():
    enc = CODEC.encode_command(10.0, -2.0, Mode.AUTO, 0)
    assert set(enc.clamped) == {"SpeedSetpoint", "SteerFront"}
    out = CODEC.decode(enc.frame)
    assert isinstance(out, CommandFrame)
    assert out.speed == pytest.approx(3.0) and out.steer_front == pytest.approx(-0.6)
    assert out.steer_rear == pytest.approx(0.6)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_encode_refuses_non_finite(bad: float):
    with pytest.raises(ValueError, match="finite"):
        CODEC.encode_command(bad, 0.0, Mode.AUTO, 0)
    with pytest.raises(ValueError, match="finite"):
        CODEC.encode_command(0.0, bad, Mode.AUTO, 0)
    with pytest.raises(ValueError, match="finite"):
        CODEC.encode_status(bad, 0.0, Mode.AUTO, Fault.NONE, 0)


def test_a_status_frame_never_carries_a_release():
    assert CODEC.range("UGV_Command", "Mode").maximum == Mode.RELEASE
    assert CODEC.range("UGV_Status", "Mode").maximum == Mode.ESTOP  # an applied mode only
    with pytest.raises(ValueError, match="applied mode"):
        CODEC.encode_status(0.0, 0.0, Mode.RELEASE, Fault.NONE, 0)
    data = bytearray(CODEC.encode_status(0.0, 0.0, Mode.ESTOP, Fault.NONE, 0).frame.data)
    data[6] = (data[6] & 0xF0) | int(Mode.RELEASE)  # a sender that put one there anyway
    out = CODEC.decode(_frame(STS, _with_crc(STS, data)))
    assert isinstance(out, Rejected) and out.reason is RejectReason.OUT_OF_RANGE


def test_a_dbc_whose_mode_range_outgrows_the_enum_is_refused(tmp_path: Path):
    text = CODEC.dbc_path.read_text().replace(
        'SG_ Mode : 48|4@1+ (1,0) [0|3] "" UGV_ECU', 'SG_ Mode : 48|4@1+ (1,0) [0|5] "" UGV_ECU'
    )
    bad = tmp_path / "bad.dbc"
    bad.write_text(text)
    with pytest.raises(ConfigError, match=r"UGV_Command.Mode range"):
        CanCodec(bad)


def test_encode_refuses_bad_mode_and_counter():
    with pytest.raises(ValueError):
        CODEC.encode_command(0.0, 0.0, 7, 0)
    with pytest.raises(ValueError, match="bits"):
        CODEC.encode_status(0.0, 0.0, Mode.AUTO, 16, 0)
    for counter in (-1, 16, 1.0):
        with pytest.raises(ValueError, match="counter"):
            CODEC.encode_command(0.0, 0.0, Mode.AUTO, counter)  # type: ignore[arg-type]


def _reason(frame: Frame) -> RejectReason:
    out = CODEC.decode(frame)
    assert isinstance(out, Rejected), out
    return out.reason


def test_decode_rejections_are_typed():
    good = CODEC.encode_command(1.0, 0.1, Mode.AUTO, 5).frame
    assert _reason(_frame(0x123, good.data)) is RejectReason.UNKNOWN_ID
    assert _reason(_frame(CMD, good.data[:7])) is RejectReason.WRONG_LENGTH
    assert _reason(_frame(CMD, good.data + b"\x00")) is RejectReason.WRONG_LENGTH
    assert _reason(_frame(CMD, b"")) is RejectReason.WRONG_LENGTH
    for flag in ("is_extended_id", "is_remote_frame", "is_error_frame", "is_fd"):
        assert _reason(Frame(CMD, good.data, **{flag: True})) is RejectReason.WRONG_FORMAT
    # A checksum-valid payload moved to another id fails: the id is covered by the CRC.
    status = CODEC.encode_status(1.0, 0.1, Mode.AUTO, Fault.NONE, 5).frame
    assert _reason(_frame(CMD, status.data)) is RejectReason.BAD_CHECKSUM
    # Raw speed 32.767 m/s with a valid CRC: outside the DBC range.
    assert _reason(_frame(CMD, _with_crc(CMD, b"\xff\x7f" + good.data[2:]))) is RejectReason.OUT_OF_RANGE
    # Modes 4..15 are undefined (3 is EstopRelease since ugv-can 1.1).
    for mode in (4, 15):
        data = bytearray(good.data)
        data[6] = (data[6] & 0xF0) | mode
        assert _reason(_frame(CMD, _with_crc(CMD, data))) is RejectReason.OUT_OF_RANGE
    # Rear angle not the negative of the front one.
    data = bytearray(good.data)
    data[4:6] = (1000).to_bytes(2, "little", signed=True)
    assert _reason(_frame(CMD, _with_crc(CMD, data))) is RejectReason.INCONSISTENT
    # One LSB off (a sender rounding each axle on its own) is within the DBC's rule; two are not.
    front = int.from_bytes(good.data[2:4], "little", signed=True)  # 0.1 rad: 1000 LSB
    for off, ok in ((1, True), (-1, True), (2, False), (-2, False)):
        data = bytearray(good.data)
        data[4:6] = (-front + off).to_bytes(2, "little", signed=True)
        got = CODEC.decode(_frame(CMD, _with_crc(CMD, data)))
        assert isinstance(got, Rejected) is not ok, (off, got)
        if ok:
            assert got.steer_rear == pytest.approx(-0.1 + off * 1e-4)


@settings(max_examples=200, deadline=None)
@given(byte=st.integers(0, 7), bit=st.integers(0, 7))
def test_every_single_bit_error_is_caught(byte: int, bit: int):
    data = bytearray(CODEC.encode_command(-1.234, 0.321, Mode.AUTO, 9).frame.data)
    data[byte] ^= 1 << bit
    assert _reason(_frame(CMD, data)) is RejectReason.BAD_CHECKSUM


@settings(max_examples=300, deadline=None)
@given(
    fid=st.one_of(st.sampled_from([CMD, STS]), st.integers(0, 0x7FF)),
    data=st.binary(min_size=0, max_size=12),
    ext=st.booleans(),
)
def test_receiver_never_raises_on_garbage(fid: int, data: bytes, ext: bool):
    rx = FrameReceiver(CODEC, [CMD, STS])
    out = rx.receive(Frame(fid, data, is_extended_id=ext))
    assert isinstance(out, Received | Rejected)
    assert rx.stats.accepted + rx.stats.rejected_total == 1


def _status(counter: int) -> Frame:
    return CODEC.encode_status(0.5, 0.0, Mode.AUTO, Fault.NONE, counter).frame


def test_counter_rules():
    rx = FrameReceiver(CODEC, [STS], max_counter_delta=2)
    outcomes = [rx.receive(_status(c % 16)) for c in range(40)]  # wraps 15 -> 0 twice
    assert all(isinstance(o, Received) for o in outcomes) and rx.stats.frames_lost == 0
    repeat = rx.receive(_status(39 % 16))  # the last counter again
    assert isinstance(repeat, Rejected) and repeat.reason is RejectReason.COUNTER_REPEAT


def test_counter_repeat_jump_and_resync():
    rx = FrameReceiver(CODEC, [STS], max_counter_delta=2)
    seq = [(0, None), (1, None), (1, "counter_repeat"), (2, None), (4, None), (8, "counter_jump"), (9, None)]
    seq += [(15, "counter_jump"), (0, None), (0, "counter_repeat"), (1, None)]
    for counter, expected in seq:
        out = rx.receive(_status(counter))
        got = out.reason.value if isinstance(out, Rejected) else None
        assert got == expected, (counter, out)
    assert rx.stats.frames_lost == 1  # 2 -> 4 lost one frame, tolerated
    assert rx.stats.rejected == {"counter_repeat": 2, "counter_jump": 2}
    strict = FrameReceiver(CODEC, [STS], max_counter_delta=1)
    strict.receive(_status(0))
    assert isinstance(strict.receive(_status(2)), Rejected)  # delta 2 > 1


def test_counter_frames_with_bad_crc_do_not_move_the_reference():
    rx = FrameReceiver(CODEC, [STS])
    assert isinstance(rx.receive(_status(3)), Received)
    forged = bytearray(_status(4).data)
    forged[7] ^= 0xFF
    assert rx.receive(Frame(STS, bytes(forged))).reason is RejectReason.BAD_CHECKSUM  # type: ignore[union-attr]
    assert isinstance(rx.receive(_status(4)), Received)


def test_strict_receiver_raises_typed_error():
    rx = FrameReceiver(CODEC, [STS], strict=True)
    with pytest.raises(FrameRejectedError) as info:
        rx.receive(Frame(0x321, bytes(8)))
    assert info.value.rejected.reason is RejectReason.UNKNOWN_ID
    assert rx.stats.rejected == {"unknown_id": 1}


def test_a_node_rejects_dbc_frames_it_does_not_consume():
    rx = FrameReceiver(CODEC, [STS])
    out = rx.receive(CODEC.encode_command(0.0, 0.0, Mode.AUTO, 0).frame)
    assert isinstance(out, Rejected) and out.reason is RejectReason.UNKNOWN_ID


def test_bad_dbc_is_a_config_error(tmp_path: Path):
    bad = tmp_path / "bad.dbc"
    bad.write_text('VERSION ""\n\nBU_: A\n\nBO_ 256 Other: 8 A\n SG_ X : 0|8@1+ (1,0) [0|1] "" A\n')
    with pytest.raises(ConfigError, match="UGV_Command"):
        CanCodec(bad)
    with pytest.raises(ConfigError, match="no such"):
        CanCodec(tmp_path / "missing.dbc")


# ---------------------------------------------------------------------------------------------
# Bus config


def test_bus_config_validation():
    assert sim_bus_config(1234).bus_kwargs()["port"] == 1234
    with pytest.raises(ValueError, match="unknown CAN interface"):
        BusConfig(interface="nosuchcan", channel="x")
    with pytest.raises(ValueError, match="host"):
        BusConfig(interface="socketcand", channel="vcan0")
    with pytest.raises(ValueError):
        BusConfig(interface="virtual", channel="x", surprise=1)  # unknown keys are errors


def test_open_bus_without_server_is_a_fast_driver_error():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # bound but not listening: connections are refused
        cfg = BusConfig(
            interface="socketcand",
            channel="vcan0",
            options={"host": "127.0.0.1", "port": port},
            connect_timeout_s=0.3,
        )
        t0 = time.monotonic()
        with pytest.raises(DriverError, match="no CAN server"):
            open_bus(cfg)
        assert time.monotonic() - t0 < 3.0


# ---------------------------------------------------------------------------------------------
# The driver contract, run on every backend


def _contract(ctrl_bus: can.BusABC, ecu_bus: can.BusABC, n: int = 100) -> None:
    """n commands reach the ECU side intact and in order; n status frames come back. Exact counts."""
    drv, ecu = CanDriver(ctrl_bus), EcuCanDriver(ecu_bus)
    batch = 10  # interleave so no backend's queue needs to hold more than a batch
    for start in range(0, n, batch):
        idx = range(start, min(start + batch, n))
        for i in idx:
            drv.send_command(0.02 * i - 1.0, 0.005 * (i % 50) - 0.12, Mode.AUTO)
        for i in idx:
            got = ecu.poll_command(2.0)
            assert isinstance(got, Received), got
            assert got.frame.counter == i % 16
            assert got.frame.speed == pytest.approx(0.02 * i - 1.0, abs=SPEED_LSB)
            assert got.frame.steer_front == pytest.approx(0.005 * (i % 50) - 0.12, abs=STEER_LSB)
            ecu.send_status(got.frame.speed, got.frame.steer_front, Mode.AUTO, Fault.NONE)
        for i in idx:
            status = drv.poll_status(2.0)
            assert isinstance(status, Received), status
            assert status.frame.counter == i % 16
    assert drv.poll_status(0.05) is None
    assert drv.commands_sent == n and drv.status_received == n and drv.rejected == {}
    assert ecu.stats()["commands_received"] == n and ecu.stats()["rejected"] == 0


def _virtual(channel: str) -> can.BusABC:
    return open_bus(BusConfig(interface="virtual", channel=channel))


def test_driver_contract_on_virtual():
    channel = f"ugv-{uuid.uuid4().hex}"
    with _virtual(channel) as a, _virtual(channel) as b:
        _contract(a, b)


def test_a_rehearsed_command_is_the_next_frame_and_nothing_is_sent():
    channel = f"ugv-{uuid.uuid4().hex}"
    with _virtual(channel) as bus, _virtual(channel) as listener:
        drv = CanDriver(bus)
        drv.send_command(0.5, 0.1, Mode.AUTO)
        assert listener.recv(1.0) is not None
        before = drv.stats()
        rehearsed = drv.rehearse_command(1.2, -0.05, Mode.AUTO)
        assert listener.recv(0.1) is None  # nothing on the bus
        assert drv.stats() == before  # no counter, no statistic moved
        drv.send_command(1.2, -0.05, Mode.AUTO)
        sent = listener.recv(1.0)
        assert sent is not None
        assert (rehearsed.arbitration_id, bytes(rehearsed.data)) == (sent.arbitration_id, bytes(sent.data))
        with pytest.raises(ValueError):
            drv.rehearse_command(math.nan, 0.0, Mode.AUTO)


def test_driver_counts_rejections_and_never_raises():
    channel = f"ugv-{uuid.uuid4().hex}"
    with _virtual(channel) as bus, _virtual(channel) as injector:
        drv = CanDriver(bus)
        good = CODEC.encode_status(0.3, 0.0, Mode.AUTO, Fault.NONE, 0).frame
        bad_crc = bytearray(good.data)
        bad_crc[0] ^= 1
        for msg in (
            can.Message(arbitration_id=0x321, data=bytes(8), is_extended_id=False),  # unknown id
            can.Message(arbitration_id=STS, data=good.data[:5], is_extended_id=False),  # wrong length
            can.Message(arbitration_id=STS, data=bytes(bad_crc), is_extended_id=False),  # bad checksum
            can.Message(arbitration_id=STS, data=good.data, is_extended_id=True),  # wrong format
            can.Message(arbitration_id=STS, data=good.data, is_extended_id=False),  # accepted
            can.Message(arbitration_id=STS, data=good.data, is_extended_id=False),  # counter repeat
        ):
            injector.send(msg)
        outcomes = [drv.poll_status(1.0) for _ in range(6)]
        assert [o.reason.value if isinstance(o, Rejected) else "ok" for o in outcomes] == [  # type: ignore[union-attr]
            "unknown_id",
            "wrong_length",
            "bad_checksum",
            "wrong_format",
            "ok",
            "counter_repeat",
        ]
        assert drv.status_received == 1 and drv.stats()["rejected"] == 5
        assert drv.last_status is not None and drv.last_status.frame.speed == pytest.approx(0.3)
        # NaN never reaches the bus and does not consume a counter.
        with pytest.raises(ValueError):
            drv.send_command(math.nan, 0.0, Mode.AUTO)
        assert drv.commands_sent == 0
        assert drv.send_command(0.0, 0.0, Mode.STANDBY) == 0
        frame = injector.recv(1.0)
        assert frame is not None and frame.arbitration_id == CMD


def test_driver_contract_on_vcan0():
    try:
        a = open_bus(BusConfig(interface="socketcan", channel="vcan0"))
    except DriverError as exc:
        pytest.skip(f"no SocketCAN vcan0 here ({exc.__cause__ or exc}); see docs/can.md to bring it up")
    with a, open_bus(BusConfig(interface="socketcan", channel="vcan0")) as b:
        _contract(a, b)


# ---------------------------------------------------------------------------------------------
# The simulated bus between processes


class _Proc:
    """A child process whose stdout lines are collected by a thread (reads never block the test)."""

    def __init__(self, args: list[str], *, cwd: Path = REPO, sigint_default: bool = False) -> None:
        # Children of a shell's background job inherit SIGINT ignored; python-can's CLI tools stop
        # on KeyboardInterrupt, so give them the default disposition back.
        pre = (lambda: signal.signal(signal.SIGINT, signal.SIG_DFL)) if sigint_default else None
        self.popen = subprocess.Popen(
            args, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=pre
        )
        self.lines: queue.Queue[str] = queue.Queue()
        self.stderr: list[str] = []
        threading.Thread(target=self._pump, args=(self.popen.stdout, self.lines.put), daemon=True).start()
        threading.Thread(target=self._pump, args=(self.popen.stderr, self.stderr.append), daemon=True).start()

    @staticmethod
    def _pump(stream, sink) -> None:  # type: ignore[no-untyped-def]
        for line in stream:
            sink(line.rstrip("\n"))

    def expect(self, pattern: str, timeout: float = 10.0) -> re.Match[str]:
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError(f"no line matching {pattern!r}; stderr: {self.stderr[-10:]}")
            try:
                line = self.lines.get(timeout=left)
            except queue.Empty:
                continue
            if m := re.search(pattern, line):
                return m

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 5.0) -> int:
        """Signal our child by its pid and wait; SIGKILL if it does not go."""
        if self.popen.poll() is None:
            self.popen.send_signal(sig)
            try:
                self.popen.wait(timeout)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait(timeout)
        return self.popen.returncode


@contextlib.contextmanager
def _spawn(args: list[str], **kw) -> Iterator[_Proc]:  # type: ignore[no-untyped-def]
    proc = _Proc(args, **kw)
    try:
        yield proc
    finally:
        proc.stop()


@contextlib.contextmanager
def _simbus_process() -> Iterator[tuple[_Proc, int]]:
    with _spawn([sys.executable, "-m", "runtime.drivers.can.simbus", "--port", "0"]) as proc:
        port = int(proc.expect(r"socketcand server on 127\.0\.0\.1:(\d+) ").group(1))
        yield proc, port


@pytest.fixture(scope="module")
def simbus_port() -> Iterator[int]:
    with _simbus_process() as (_, port):
        yield port


ECHO_ECU = r"""
import json, sys, time
from runtime.drivers.can import EcuCanDriver, Received, open_bus, sim_bus_config

port, n = int(sys.argv[1]), int(sys.argv[2])
with open_bus(sim_bus_config(port)) as bus:
    ecu = EcuCanDriver(bus)
    print("ready", flush=True)
    deadline = time.monotonic() + 20.0
    while ecu.receiver.stats.accepted + ecu.receiver.stats.rejected_total < n and time.monotonic() < deadline:
        got = ecu.poll_command(0.5)
        if isinstance(got, Received):
            ecu.send_status(got.frame.speed, got.frame.steer_front, got.frame.mode)
    print(json.dumps(ecu.stats()), flush=True)
"""


def test_sim_bus_between_processes_exact_counts(simbus_port: int):
    """Server, ECU echo and driver in three processes: 100 of 100 commands, 100 of 100 replies."""
    n = 100
    with _spawn([sys.executable, "-c", ECHO_ECU, str(simbus_port), str(n)]) as ecu_proc:
        ecu_proc.expect("^ready$")
        with open_bus(sim_bus_config(simbus_port)) as bus:
            drv = CanDriver(bus)
            for i in range(n):
                drv.send_command(0.01 * i, 0.0, Mode.AUTO)
            replies, deadline = 0, time.monotonic() + 10.0
            while replies < n and time.monotonic() < deadline:
                got = drv.poll_status(0.5)
                assert not isinstance(got, Rejected), got
                replies += got is not None
        summary = json.loads(ecu_proc.expect(r"^\{.*\}$").group(0))
        assert ecu_proc.popen.wait(5) == 0
    assert drv.commands_sent == n and replies == n and drv.rejected == {}
    assert summary["commands_received"] == n and summary["rejected"] == 0 and summary["status_sent"] == n


def _cli_bus_args(port: int) -> list[str]:
    return ["-i", "socketcand", "-c", "vcan0", "--bus-kwargs", "host=127.0.0.1", f"port={port}"]


def _commands_on_disk(path: Path) -> int:
    return path.read_text().count(f" {CMD:03X}#") if path.exists() else 0


def test_can_logger_records_the_sim_bus(simbus_port: int, tmp_path: Path):
    log_file = tmp_path / "bus.log"
    n = 100
    with _spawn(
        [sys.executable, "-u", "-m", "can.logger", "-f", str(log_file), *_cli_bus_args(simbus_port)],
        sigint_default=True,
    ) as logger:
        logger.expect("Connected to SocketCanDaemonBus")
        with open_bus(sim_bus_config(simbus_port)) as bus:
            drv = CanDriver(bus)
            for i in range(n):
                drv.send_command(0.01 * i, -0.002 * i, Mode.AUTO)
            # The logger writes through a file buffer that is flushed only when full or at exit. Push
            # filler frames (an id outside the DBC) until all n commands are on disk, so the stop
            # below cannot cut off frames still in flight. No fixed sleep.
            filler = can.Message(arbitration_id=0x7FF, data=bytes(8), is_extended_id=False)
            deadline = time.monotonic() + 10.0
            while _commands_on_disk(log_file) < n:
                assert time.monotonic() < deadline, "can.logger did not record the frames"
                for _ in range(50):
                    bus.send(filler)
                time.sleep(0.01)
        assert logger.stop(signal.SIGINT) == 0
    frames = [m for m in can.LogReader(log_file) if m.arbitration_id == CMD]
    assert len(frames) == n
    decoded = [CODEC.decode(Frame(m.arbitration_id, bytes(m.data))) for m in frames]
    assert all(isinstance(d, CommandFrame) for d in decoded)
    assert [d.counter for d in decoded] == [i % 16 for i in range(n)]  # type: ignore[union-attr]
    assert decoded[-1].speed == pytest.approx(0.99)  # type: ignore[union-attr]


def test_can_player_replays_onto_the_sim_bus(simbus_port: int, tmp_path: Path):
    n = 30
    log_file = tmp_path / "replay.log"
    with can.Logger(log_file) as writer:
        for i in range(n):
            frame = CODEC.encode_command(0.1, 0.01 * i, Mode.AUTO, i % 16).frame
            writer(
                can.Message(
                    timestamp=1.0 + 0.001 * i, arbitration_id=CMD, data=frame.data, is_extended_id=False
                )
            )
    with open_bus(sim_bus_config(simbus_port)) as bus:
        ecu = EcuCanDriver(bus)
        player = subprocess.run(
            [
                sys.executable,
                "-m",
                "can.player",
                "--ignore-timestamps",
                *_cli_bus_args(simbus_port),
                "--",
                str(log_file),
            ],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=20,
        )
        assert player.returncode == 0, player.stderr
        got = [ecu.poll_command(2.0) for _ in range(n)]
    assert all(isinstance(g, Received) for g in got)
    assert [g.frame.steer_front for g in got] == pytest.approx([0.01 * i for i in range(n)])  # type: ignore[union-attr]


def test_simbus_stops_cleanly_on_sigterm():
    with _simbus_process() as (proc, port), open_bus(sim_bus_config(port)):
        assert proc.stop(signal.SIGTERM) == 0
    assert any("stopped:" in line for line in proc.stderr)


def test_simbus_parser_is_the_servers_command_line():
    """simbus.parser() is what main parses (the launch preflight reads a launch's simbus command
    with it): its defaults, and the options the server takes."""
    from runtime.drivers.can import simbus

    args = simbus.parser().parse_args([])
    assert (args.host, args.port, args.channels) == (simbus.DEFAULT_HOST, simbus.DEFAULT_PORT, None)
    args = simbus.parser().parse_args(["--port", "0", "--channel", "vcan0", "--channel", "vcan1"])
    assert args.port == 0 and args.channels == ["vcan0", "vcan1"]
    with pytest.raises(SystemExit):
        simbus.main(["--port", "x"])
    # Out of range: a usage error (exit 2) naming the port, not the bind's OverflowError traceback.
    with pytest.raises(SystemExit) as exit_:
        simbus.main(["--port", "70000"])
    assert exit_.value.code == 2


def test_an_old_deployment_setting_can_sim_port_is_refused(tmp_path: Path):
    """[can] sim_port was read by nothing (the simulated bus takes --port; its clients [can.bus]
    options.port): `sim_port = 1` loaded and changed nothing. Gone: an old file that sets it is
    refused naming the file and the field (the config models forbid unknown keys)."""
    from runtime.nodes.settings import CanSection, load_deployment

    assert "sim_port" not in CanSection.model_fields
    shipped = (REPO / "deploy" / "config" / "sim.toml").read_text().replace('"../', f'"{REPO}/deploy/')
    assert "sim_port" not in shipped
    path = tmp_path / "old.toml"
    path.write_text(shipped.replace("[can]\n", "[can]\nsim_port = 1\n", 1))
    with pytest.raises(ConfigError, match=r"old\.toml: 1 invalid field.*\n  can\.sim_port: Extra inputs"):
        load_deployment(path)
    path.write_text(shipped)
    assert load_deployment(path).can.bus.options["port"] == 29536


def test_a_stalled_client_never_blocks_the_bus():
    """A client that stops reading (SIGSTOP in the chaos tests) loses frames; the others lose none."""
    # No handshake hold here: the flood starts only after both clients finished opening, and at this
    # rate the 50 ms hold alone would fill the small buffer under test.
    with SimBusThread(max_client_buffer=16 * 1024, socket_sndbuf=16 * 1024, raw_grace_s=0.0) as hub:
        stalled = socket.socket()
        stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # before connect: a small window
        stalled.connect(("127.0.0.1", hub.port))
        stalled.sendall(b"< open vcan0 >< rawmode >")  # and never read again
        with stalled, open_bus(sim_bus_config(hub.port)) as a, open_bus(sim_bus_config(hub.port)) as b:
            drv, ecu = CanDriver(a), EcuCanDriver(b)
            done = threading.Event()

            def healthy_reader() -> None:
                while not done.is_set():
                    ecu.poll_command(0.1)

            reader = threading.Thread(target=healthy_reader, daemon=True)
            reader.start()
            try:
                deadline = time.monotonic() + 15.0
                # Paced like a busy CAN bus (~10 000 frames/s), so that only the client that never
                # reads falls behind; an unpaced flood would overrun any reader, as on real CAN.
                while hub.server.stats.frames_dropped == 0:
                    assert time.monotonic() < deadline, "the stalled client's buffer never filled"
                    for _ in range(20):
                        drv.send_command(0.5, 0.0, Mode.AUTO)
                    time.sleep(0.002)
                for _ in range(20):  # and the bus still flows after the drops began
                    drv.send_command(0.5, 0.0, Mode.AUTO)
                while ecu.receiver.stats.accepted < drv.commands_sent:
                    assert time.monotonic() < deadline, (ecu.stats(), drv.commands_sent)
                    time.sleep(0.01)
            finally:
                done.set()
                reader.join(2.0)
            assert ecu.stats()["commands_received"] == drv.commands_sent and ecu.stats()["rejected"] == 0
            dropped = hub.server.stats.frames_dropped
            print(f"{drv.commands_sent} frames sent, {dropped} dropped for the stalled client")


def test_driver_raises_driver_error_when_the_bus_server_goes():
    hub = SimBusThread().start()
    try:
        bus = open_bus(sim_bus_config(hub.port))
    finally:
        hub.stop()
    with bus:
        drv = CanDriver(bus)
        with pytest.raises(DriverError, match="send failed"):
            for _ in range(5):  # the first write after the close may still be accepted by the kernel
                drv.send_command(0.0, 0.0, Mode.STANDBY)
        assert drv.stats()["send_errors"] == 1


def test_can_viewer_shows_the_sim_bus(simbus_port: int):
    """can.viewer is a curses program: run it on a pseudo-terminal and look for our id on screen."""
    master, slave = pty.openpty()
    env = {**os.environ, "TERM": "xterm", "COLUMNS": "120", "LINES": "30"}
    viewer = subprocess.Popen(
        [sys.executable, "-m", "can.viewer", *_cli_bus_args(simbus_port)],
        stdin=slave,
        stdout=slave,
        stderr=slave,
        env=env,
        cwd=REPO,
        start_new_session=True,  # its own session, so the pty becomes its controlling terminal
    )
    os.close(slave)
    screen = b""
    try:
        with open_bus(sim_bus_config(simbus_port)) as bus:
            drv = CanDriver(bus)
            deadline = time.monotonic() + 10.0
            while b"0x100" not in screen:
                assert viewer.poll() is None, screen[-500:]
                assert time.monotonic() < deadline, screen[-500:]
                drv.send_command(0.5, 0.1, Mode.AUTO)
                if select.select([master], [], [], 0.05)[0]:
                    screen += os.read(master, 65536)
    finally:
        if viewer.poll() is None:
            viewer.terminate()
            try:
                viewer.wait(5)
            except subprocess.TimeoutExpired:
                viewer.kill()
                viewer.wait(5)
        os.close(master)


def test_docs_frame_tables_match_the_dbc(repo: Path):
    doc = (repo / "docs" / "can.md").read_text()
    for name in ("UGV_Command", "UGV_Status"):
        msg = CODEC.message(name)
        assert f"### {name}, 0x{msg.frame_id:03X}, {msg.length} bytes, every {msg.cycle_time} ms" in doc
        for sig in msg.signals:
            kind = "signed" if sig.is_signed else "unsigned"
            row = (
                f"| `{sig.name}` | {sig.start} | {sig.length} | {kind} | {sig.scale:g} | "
                f"{sig.minimum:g} .. {sig.maximum:g} | {sig.unit or ''}"
            )
            assert row in doc, row


def test_socketcand_wire_format():
    assert format_frame(0x100, False, b"\x01\xab", 12.5).strip() == b"< frame 100 12.500000 01AB >"
    assert len(format_frame(0x100, False, bytes(8), 1.7e9)) == 64
    assert format_frame(0x1ABCDE, True, b"", 1.0).strip() == b"< frame 001ABCDE 1.000000  >"
    assert parse_send("send 100 2 1 ab") == (0x100, False, b"\x01\xab")
    assert parse_send("send 00000100 0") == (0x100, True, b"")
    for bad in (
        "send 800 0",
        "send 100 3 1 2",
        "send 100 9 1 2 3 4 5 6 7 8 9",
        "send xyz 0",
        "send 100 1 100",
    ):
        assert parse_send(bad) is None, bad


# ---------------------------------------------------------------------------------------------
# The simulated ECU core


def _cmd(speed: float, steer: float = 0.1, mode: Mode = Mode.AUTO) -> CommandFrame:
    return CommandFrame(speed, steer, -steer, mode, 0)


def _drive(ecu: Ecu, until: float, speed: float = 1.0, period: float = 0.05, t0: float = 0.0) -> float:
    t = t0
    while t <= until + 1e-9:
        ecu.command(_cmd(speed), t)
        ecu.setpoint(t)
        t += period
    return t - period  # time of the last command


def test_ecu_is_stopped_before_the_first_command():
    sp = Ecu().setpoint(0.0)
    assert sp.speed == 0.0 and sp.stopping and sp.mode is Mode.STANDBY and Fault.CMD_TIMEOUT in sp.faults


def test_ecu_applies_commands_within_limits():
    ecu = Ecu(EcuParams(max_speed=2.0, max_steer=0.4))
    ecu.command(_cmd(1.5, 0.2), 0.0)
    sp = ecu.setpoint(0.01)
    assert (sp.speed, sp.steer_front, sp.steer_rear, sp.mode, sp.faults) == (
        1.5,
        0.2,
        -0.2,
        Mode.AUTO,
        Fault.NONE,
    )
    ecu.command(_cmd(2.9, -0.6), 0.05)
    sp = ecu.setpoint(0.06)
    assert (sp.speed, sp.steer_front) == (2.0, -0.4) and sp.faults == Fault.LIMITED


def test_ecu_stops_after_its_command_timeout_and_resumes():
    p = EcuParams(command_timeout_s=0.2, stop_decel=4.0)
    ecu = Ecu(p)
    last = _drive(ecu, 1.0, speed=1.0)
    assert ecu.setpoint(last + 0.2).speed == 1.0  # exactly at the timeout: still valid
    onset = last + p.command_timeout_s
    speeds = []
    for k in range(1, 60):
        t = onset + 0.005 * k
        sp = ecu.setpoint(t)
        assert sp.stopping and Fault.CMD_TIMEOUT in sp.faults and sp.mode is Mode.STANDBY
        assert sp.steer_front == 0.1  # steering held while braking
        ramp = 1.0 - 4.0 * (t - onset)
        assert sp.speed == (pytest.approx(ramp) if ramp > p.hold_speed else 0.0)  # then brake-to-hold
        speeds.append(sp.speed)
    assert speeds == sorted(speeds, reverse=True) and speeds[-1] == 0.0
    assert ecu.status(onset + 0.3).faults & Fault.CMD_TIMEOUT
    # A valid command resumes driving.
    ecu.command(_cmd(0.7), 2.0)
    sp = ecu.setpoint(2.0)
    assert not sp.stopping and sp.speed == 0.7 and sp.faults == Fault.NONE and sp.mode is Mode.AUTO


def test_ecu_stop_does_not_depend_on_the_call_rate():
    fast, slow = Ecu(), Ecu()
    for ecu in (fast, slow):
        ecu.command(_cmd(1.0), 0.0)
        ecu.setpoint(0.0)
    for k in range(1, 301):
        fast.setpoint(0.001 * k)
    assert fast.setpoint(0.3).speed == pytest.approx(slow.setpoint(0.3).speed)
    assert slow.setpoint(0.3).speed == pytest.approx(1.0 - slow.params.stop_decel * 0.1)


def test_ecu_ramps_from_the_measured_speed():
    ecu = Ecu()
    ecu.command(_cmd(2.0), 0.0)
    ecu.setpoint(0.0)
    ecu.measure(0.8, 0.1)  # the vehicle has not reached its setpoint yet
    assert ecu.setpoint(0.25).speed == pytest.approx(0.8 - ecu.params.stop_decel * 0.05)
    assert ecu.status(0.25).speed == 0.8  # the status carries what is measured


def test_ecu_estop_latches_until_a_release_at_rest():
    """Neither Auto nor Standby frames release the latch (the controller sends Standby on every
    stale tick: until ugv-can 1.1 that released it within a tick); only a Release frame at rest."""
    ecu = Ecu()
    _drive(ecu, 0.5, speed=1.0)
    ecu.command(_cmd(0.0, mode=Mode.ESTOP), 0.55)
    ecu.setpoint(0.55)
    ecu.command(_cmd(0.0, mode=Mode.RELEASE), 0.6)  # while braking: refused, latch held
    assert ecu.releases_refused == 1 and ecu.setpoint(0.6).mode is Mode.ESTOP
    for t, mode in (
        (0.65, Mode.AUTO),
        (0.7, Mode.STANDBY),
        (0.8, Mode.AUTO),
        (0.9, Mode.STANDBY),
        (1.0, Mode.AUTO),
    ):
        ecu.command(_cmd(1.0, mode=mode), t)  # fresh Auto and Standby frames: ignored while latched
        sp = ecu.setpoint(t)
        assert sp.stopping and sp.mode is Mode.ESTOP and Fault.ESTOP in sp.faults, (t, mode)
        assert Fault.CMD_TIMEOUT not in sp.faults
    assert ecu.setpoint(1.0).speed == 0.0  # 1 m/s at 5 m/s^2, held below 0.2: at rest after 0.16 s
    ecu.command(_cmd(0.0, mode=Mode.RELEASE), 1.05)
    sp = ecu.setpoint(1.05)
    assert sp.stopping and sp.mode is Mode.STANDBY and sp.faults == Fault.NONE  # released into Standby
    assert ecu.estop_releases == 1 and ecu.status(1.05).mode is Mode.STANDBY
    ecu.command(_cmd(0.6), 1.1)
    sp = ecu.setpoint(1.1)
    assert not sp.stopping and sp.speed == 0.6 and sp.mode is Mode.AUTO


def test_ecu_release_at_rest_waits_for_the_measured_speed():
    ecu = Ecu()
    _drive(ecu, 0.5, speed=1.0)
    ecu.command(_cmd(0.0, mode=Mode.ESTOP), 0.55)
    ecu.measure(0.3, 0.1)  # the setpoint ramps to 0 faster than this vehicle brakes
    ecu.setpoint(1.0)
    ecu.command(_cmd(0.0, mode=Mode.RELEASE), 1.0)
    assert ecu.setpoint(1.0).mode is Mode.ESTOP and ecu.releases_refused == 1
    ecu.measure(0.0, 0.1)
    ecu.command(_cmd(0.0, mode=Mode.RELEASE), 1.05)
    assert ecu.setpoint(1.05).mode is Mode.STANDBY


def test_ecu_release_without_a_latch_is_a_standby():
    ecu = Ecu()
    _drive(ecu, 0.5, speed=1.0)
    ecu.command(_cmd(1.0, mode=Mode.RELEASE), 0.55)  # its setpoints are not applied
    sp = ecu.setpoint(0.6)
    assert sp.stopping and sp.mode is Mode.STANDBY and sp.faults == Fault.NONE
    assert sp.speed == pytest.approx(1.0 - ecu.params.stop_decel * 0.05)
    assert ecu.estop_releases == ecu.releases_refused == 0


def test_ecu_rejected_frames_do_not_keep_it_alive():
    ecu = Ecu(EcuParams(invalid_hold_s=0.5))
    ecu.command(_cmd(1.0), 0.0)
    for k in range(1, 20):
        ecu.reject(RejectReason.BAD_CHECKSUM, 0.05 * k)
    sp = ecu.setpoint(0.95)
    assert sp.stopping and Fault.CMD_TIMEOUT in sp.faults and Fault.CMD_INVALID in sp.faults
    assert Fault.CMD_INVALID not in ecu.setpoint(1.5).faults
    assert ecu.commands_rejected == 19


def test_ecu_status_survives_the_wire():
    ecu = Ecu()
    ecu.command(_cmd(0.0, mode=Mode.ESTOP), 0.0)
    ecu.setpoint(0.1)
    st_ = ecu.status(0.1)
    out = CODEC.decode(CODEC.encode_status(st_.speed, st_.steer, st_.mode, st_.faults, 0).frame)
    assert isinstance(out, StatusFrame) and out.mode is Mode.ESTOP and out.faults == st_.faults


def test_ecu_params_from_the_vehicle_file():
    from runtime.vehicle.params import load_vehicle

    vehicle = load_vehicle()
    p = EcuParams.from_vehicle(vehicle, command_timeout_s=0.15)
    assert p.max_speed == vehicle.drive.max_speed and p.max_steer == vehicle.steering.max_angle
    assert p.command_timeout_s == 0.15
    # The stop ramp is the vehicle's brake, and only the vehicle file changes it.
    assert (p.stop_decel, p.hold_speed) == (vehicle.drive.brake_decel, vehicle.drive.hold_speed)
    assert (EcuParams().stop_decel, EcuParams().hold_speed) == (p.stop_decel, p.hold_speed)
    with pytest.raises(ValueError, match=r"stop_decel.*drive\.brake_decel"):
        EcuParams.from_vehicle(vehicle, stop_decel=4.0)


def test_ecu_standby_ramps_from_its_first_frame():
    ecu = Ecu()
    _drive(ecu, 0.45, speed=1.0)
    ecu.command(_cmd(1.0, mode=Mode.STANDBY), 0.5)  # its setpoints are not applied
    ecu.command(_cmd(1.0, mode=Mode.STANDBY), 0.55)
    sp = ecu.setpoint(0.6)
    assert sp.stopping and sp.mode is Mode.STANDBY and sp.faults == Fault.NONE
    assert sp.speed == pytest.approx(1.0 - ecu.params.stop_decel * 0.1)


def test_ecu_estop_without_latch_resumes_on_auto():
    ecu = Ecu(EcuParams(estop_latch=False))
    ecu.command(_cmd(1.0), 0.0)
    ecu.command(_cmd(0.0, mode=Mode.ESTOP), 0.05)
    assert ecu.setpoint(0.06).mode is Mode.ESTOP
    ecu.command(_cmd(0.4), 0.1)
    sp = ecu.setpoint(0.1)
    assert not sp.stopping and sp.speed == 0.4
