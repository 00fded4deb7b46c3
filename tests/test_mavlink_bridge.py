"""The MAVLink bridge node: its run() in a thread on a real zenoh bus, fed hand-built datagrams.

Network: 127.0.0.1 only. An in-process zenoh router on a free loopback TCP port, client sessions
connecting to it explicitly, multicast scouting off; the bridge listens on a free loopback UDP
port. Waits are deadlines on the condition itself, never fixed sleeps.
"""

from __future__ import annotations

import json
import socket
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pymap3d
import pytest

from runtime.bus import loopback_config, open_router, open_session
from runtime.demo import free_port
from runtime.drivers.mavlink import SIM_ORIGIN, FixSource, TruthFix
from runtime.messages import PayloadRejected, TargetTruth, decode, diag_key, key_for
from runtime.nodes import mavlink_bridge
from runtime.nodes.settings import Deployment, NodeContext
from tests.waiting import wait_for

VID = "t1"
DEADLINE_S = 5.0


@pytest.fixture(scope="module")
def endpoint() -> Iterator[str]:
    ep = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    with open_router(ep):
        yield ep


@pytest.fixture(scope="module")
def mav2() -> Any:
    from pymavlink.dialects.v20 import all as dialect

    return dialect


def gpi_bytes(mav2: Any, t_ms: int, x: float, y: float, z: float, system: int = 1) -> bytes:
    o = SIM_ORIGIN
    lat, lon, alt = pymap3d.enu2geodetic(x, y, z, o.lat, o.lon, o.alt)
    enc = mav2.MAVLink(None, srcSystem=system, srcComponent=1)
    msg = mav2.MAVLink_global_position_int_message(
        t_ms, round(lat * 1e7), round(lon * 1e7), round(alt * 1e3), round(z * 1e3), 0, 0, 0, 65535
    )
    return bytes(msg.pack(enc))


class Bridge:
    """The bridge's run() in a thread, what it puts on the bus, and a socket to feed it."""

    def __init__(self, endpoint: str, tmp_path: Path) -> None:
        cfg = tmp_path / "node.json5"
        cfg.write_text(json.dumps(loopback_config("client", connect=[endpoint])))
        self.port = free_port(socket.SOCK_DGRAM)
        dep = Deployment.model_validate(
            {"zenoh": {"config": str(cfg)}, "mavlink": {"connection": f"udpin:127.0.0.1:{self.port}"}}
        )
        self.stop = threading.Event()
        self.ctx = NodeContext("mavlink", dep, VID, [endpoint], self.stop)
        self.stats: list[dict[str, Any]] = []
        self.truths: list[TargetTruth] = []
        self.session = open_session(loopback_config("client", connect=[endpoint]))
        self.session.declare_subscriber(
            diag_key(VID, "mavlink", "stats"), lambda s: self.stats.append(json.loads(s.payload.to_bytes()))
        )
        self.session.declare_subscriber(
            key_for(VID, "target/truth"),
            lambda s: self.truths.append(decode("target/truth", s.payload.to_bytes())),
        )
        self.error: BaseException | None = None
        self.rc: int | None = None
        self.thread = threading.Thread(target=self._run, name="bridge", daemon=True)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def _run(self) -> None:
        try:
            self.rc = mavlink_bridge.run(self.ctx)
        except BaseException as exc:  # reported by the test, not lost in the thread
            self.error = exc

    def send(self, data: bytes) -> None:
        self.sock.sendto(data, ("127.0.0.1", self.port))

    def drops(self) -> dict[str, Any]:
        """The node's drops document, asked of the node itself (exact at the moment asked)."""
        for reply in self.session.get(diag_key(VID, "mavlink", "drops"), timeout=2.0):
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_bytes())
        return {}

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5.0)
        self.sock.close()
        self.session.close()


@pytest.fixture
def bridge(endpoint: str, tmp_path: Path) -> Iterator[Bridge]:
    b = Bridge(endpoint, tmp_path)
    b.thread.start()
    try:
        yield b
    finally:
        b.close()


def up(b: Bridge) -> None:
    """Wait until the node is on the bus (its first stats document is out)."""
    assert wait_for(lambda: b.stats or b.error, DEADLINE_S), "no stats from the bridge"
    assert b.error is None, b.error


def test_stats_and_drops_go_out_when_every_message_is_refused(bridge: Bridge, mav2: Any) -> None:
    # The likeliest misconfiguration: the drone has another system id. Nothing is accepted, so
    # stats must not wait for accepted fixes (they used to go out every 10th one: never).
    up(bridge)
    for k in range(5):
        bridge.send(gpi_bytes(mav2, 100 * k, 1.0, 2.0, 3.0, system=7))
    bad = bytearray(gpi_bytes(mav2, 600, 1.0, 2.0, 3.0))
    bad[-1] ^= 0x5A  # a corrupted checksum
    bridge.send(bytes(bad))

    def seen() -> bool:
        last = bridge.stats[-1] if bridge.stats else {}
        return last.get("decoder", {}).get("wrong_system") == 5 and last.get("bad_crc") == 1

    assert wait_for(seen, DEADLINE_S), bridge.stats[-1:]
    assert bridge.stats[-1]["published"] == 0 and bridge.stats[-1]["decoder"]["fixes"] == 0
    assert bridge.drops()["dropped"] == {"mavlink": {"wrong_system": 5, "bad_crc": 1}}
    assert not bridge.truths and bridge.thread.is_alive()


def test_a_fix_target_truth_cannot_carry_does_not_end_the_bridge(bridge: Bridge, mav2: Any) -> None:
    # 15 km up: within max_range_m (20 km), beyond target/truth's |z| <= 10 km. It used to pass the
    # decoder and raise a ValidationError out of run(), ending the node.
    up(bridge)
    bridge.send(gpi_bytes(mav2, 100, 0.0, 0.0, 15_000.0))
    bridge.send(gpi_bytes(mav2, 200, 1.0, 2.0, 3.0))
    assert wait_for(lambda: bridge.truths, DEADLINE_S), bridge.stats[-1:]
    t = bridge.truths[0]
    assert (t.x, t.y, t.z) == pytest.approx((1.0, 2.0, 3.0), abs=0.01)
    # Loopback: the stamp is the sample instant mapped onto our clock, at most the receive time.
    assert t.received is not None and t.stamp <= t.received
    assert wait_for(lambda: bridge.stats[-1]["published"] == 1, DEADLINE_S)
    assert bridge.stats[-1]["decoder"]["out_of_range"] == 1
    assert bridge.drops()["dropped"] == {"mavlink": {"out_of_range": 1}}
    assert bridge.thread.is_alive() and bridge.error is None
    bridge.stop.set()
    bridge.thread.join(5.0)
    assert bridge.rc == 0 and bridge.error is None


def test_a_fix_the_payload_refuses_is_dropped_not_raised() -> None:
    # Behind the decoder's own bounds check: whatever TargetTruth refuses becomes None (counted as
    # `invalid` by the bridge), never an exception out of its loop.
    def fix(z: float) -> TruthFix:
        return TruthFix(1.0, 1.0, 2.0, z, FixSource.GLOBAL_POSITION_INT, 0.1, 1, 0.0, 0.0, 0.0, 1.4)

    assert mavlink_bridge.truth_payload(fix(15_000.0)) is None
    ok = mavlink_bridge.truth_payload(fix(3.0))
    assert ok is not None and (ok.x, ok.y, ok.z) == (1.0, 2.0, 3.0)


def test_the_truth_carries_its_sample_instant_and_its_receive_time() -> None:
    # The ground station matches truth to estimates by `stamp`: the sample instant on our clock,
    # not the receipt (which lagged by the link's jitter: up to 2.2 s on the example log).
    fix = TruthFix(100.25, 1.0, 2.0, 3.0, FixSource.GLOBAL_POSITION_INT, 12.5, 1, 0.0, 0.0, 0.0, 100.9)
    msg = mavlink_bridge.truth_payload(fix)
    assert msg is not None and (msg.stamp, msg.received) == (100.25, 100.9)
    assert decode("target/truth", msg.model_dump_json().encode()) == msg
    # A payload without `received` (a recording made before it) still validates: same version.
    old = b'{"schema_version": 1, "stamp": 5.0, "seq": 3, "x": 1.0, "y": 2.0, "source": "mavlink"}'
    assert decode("target/truth", old).received is None
    # One received before it was measured is nonsense, refused as such.
    with pytest.raises(PayloadRejected) as info:
        decode("target/truth", msg.model_copy(update={"received": 100.0}).model_dump_json().encode())
    assert info.value.reason == "inconsistent"
