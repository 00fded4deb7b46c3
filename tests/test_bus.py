"""The bus over real zenoh sessions, hermetic: an in-process router on a free loopback port, client
sessions connecting to it explicitly, multicast scouting off everywhere. Waits are deadlines on
the condition itself, never fixed sleeps."""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from runtime.bus import BusError, Node, loopback_config, open_router, open_session, run_router
from runtime.bus.node import RateLimitedLog
from runtime.bus.session import check_config, load_config
from runtime.demo import free_port
from runtime.errors import ConfigError
from runtime.messages import Detection, VehiclePose, encode, example, health_key, key_for
from tests.waiting import wait_for

REPO = Path(__file__).resolve().parents[1]
VID = "t1"
DEADLINE_S = 5.0


@pytest.fixture(scope="module")
def endpoint() -> Iterator[str]:
    ep = f"tcp/127.0.0.1:{free_port()}"
    with open_router(ep):
        yield ep


@pytest.fixture
def client(endpoint: str) -> Callable[[], zenoh.Session]:
    sessions: list[zenoh.Session] = []

    def make() -> zenoh.Session:
        s = open_session(loopback_config("client", connect=[endpoint]))
        sessions.append(s)
        return s

    yield make
    for s in sessions:
        s.close()


def kind(sample: zenoh.Sample) -> str:
    # zenoh's SampleKind is a Rust enum exposed to Python: no `.name`, compare with the members.
    return "PUT" if sample.kind == zenoh.SampleKind.PUT else "DELETE"


def make_pose(stamp: float) -> VehiclePose:
    return VehiclePose(stamp=stamp, x=1.0, y=2.0, heading=0.5, speed=1.0, steering=0.0)


# -- delivery ---------------------------------------------------------------------------------------


def test_put_applies_updates_in_the_copy_that_sets_the_seq(client):
    received: list[Detection] = []
    with Node("pub", VID, client()) as a, Node("sub", VID, client()) as b:
        b.subscribe("perception/detection", received.append)
        pub = a.publisher("perception/detection")
        assert pub.wait_matched(DEADLINE_S)
        now = time.time()
        det = Detection.hit(now - 0.01, 1.0, 2.0)
        sent = pub.put(det, sent=now)
        assert (sent.seq, sent.sent, det.seq, det.sent) == (0, now, 0, None)  # the caller's is untouched
        assert wait_for(lambda: len(received) == 1)
        assert received[0] == sent


def test_a_payload_built_with_the_next_seq_is_sent_uncopied(client):
    """The hot path's producers build their payloads with `next_seq` (no copy at the put); a
    payload with any other seq, or with updates, is copied with the right one."""
    received: list[VehiclePose] = []
    with Node("pub", VID, client()) as a, Node("sub", VID, client()) as b:
        b.subscribe("vehicle/pose", received.append)
        pub = a.publisher("vehicle/pose")
        assert pub.wait_matched(DEADLINE_S)
        now = time.time()
        first = make_pose(now).model_copy(update={"seq": pub.next_seq})
        assert pub.put(first) is first and pub.next_seq == 1
        stale = make_pose(now + 0.01)  # seq 0: not the publisher's next
        sent = pub.put(stale)
        assert sent is not stale and (sent.seq, stale.seq) == (1, 0)
        third = make_pose(now + 0.02).model_copy(update={"seq": pub.next_seq})
        sent = pub.put(third, stamp=now + 0.03)  # updates: always the copy
        assert sent is not third and (sent.seq, sent.stamp) == (2, now + 0.03)
        assert wait_for(lambda: len(received) == 3)
        assert [p.seq for p in received] == [0, 1, 2] and received[0] == first


def test_rehearsals_encode_and_decode_without_sending_or_counting(client):
    """The rehearsal seams (runtime/nodes/rehearsal.py): a publisher's rehearse() encodes exactly what
    put() would, consumes no seq and sends nothing; a subscription's decodes its last payload again
    without a callback or a count; a cue fires on any sample, malformed ones included, unread."""
    received: list[Detection] = []
    cues: list[int] = []
    with Node("pub", VID, client()) as a, Node("sub", VID, client()) as b:
        sub = b.subscribe("perception/detection", received.append)
        b.cue("perception/detection", lambda: cues.append(1))
        pub = a.publisher("perception/detection")
        assert pub.wait_matched(DEADLINE_S)
        assert sub.rehearse() is None  # nothing delivered yet
        now = time.time()
        det = Detection.hit(now - 0.01, 1.0, 2.0)
        rehearsed = pub.rehearse(det, sent=now)
        assert pub.next_seq == 0
        assert not wait_for(lambda: received or cues, timeout=0.2)  # nothing went out
        sent = pub.put(det, sent=now)
        assert rehearsed == encode(sent)  # byte for byte what the put sent
        assert wait_for(lambda: len(received) == 1 and len(cues) == 1)
        assert sub.rehearse() == received[0] == sent
        assert b.delivered_counts() == {"perception/detection": 1}  # the rehearsal counted nothing
        raw = a.session.declare_publisher(key_for(VID, "perception/detection"))
        raw.put(b"{not json")
        assert wait_for(lambda: len(cues) == 2)  # the cue does not read the payload
        assert wait_for(lambda: b.drop_counts() == {"perception/detection": {"not_json": 1}})
        assert sub.rehearse() == sent  # the last *delivered* payload
        assert len(received) == 1
        raw.undeclare()
        with pytest.raises(TypeError, match="Detection"):
            pub.rehearse(make_pose(now))


def test_exact_counts_in_order(client):
    received: list[VehiclePose] = []
    with Node("pub", VID, client()) as a, Node("sub", VID, client()) as b:
        b.subscribe("vehicle/pose", received.append)
        pub = a.publisher("vehicle/pose")
        assert pub.wait_matched(DEADLINE_S)
        n = 300
        t0 = time.time() - 1.0  # stamps in the recent past: the node drops future ones
        sent = [pub.put(make_pose(t0 + 1e-3 * k)) for k in range(n)]
        assert wait_for(lambda: len(received) >= n)
        assert not wait_for(lambda: len(received) > n, timeout=0.1)  # nothing extra turns up
        assert [m.seq for m in received] == list(range(n))
        assert received == sent
        assert b.delivered_counts() == {"vehicle/pose": n}
        assert b.drop_counts() == {}
        assert pub.next_seq == n


def test_publisher_checks_the_model(client):
    with Node("pub", VID, client()) as a:
        pub = a.publisher("vehicle/pose")
        with pytest.raises(TypeError, match="VehiclePose"):
            pub.put(Detection.miss(1.0))
        with pytest.raises(ValueError, match="unknown key"):
            a.publisher("vehicle/nope")


def test_malformed_payloads_are_counted_and_never_delivered(client):
    received: list[Detection] = []
    raw = client()
    key = key_for(VID, "perception/detection")
    t0 = time.time()
    good = example("perception/detection", stamp=t0)
    bad: list[tuple[bytes, str]] = [
        (b"", "empty"),
        (b"not json", "not_json"),
        (b"x" * 100_000, "too_large"),
        (json.dumps({**json.loads(encode(good)), "x": float("nan")}).encode(), "non_finite"),
        (json.dumps({**json.loads(encode(good)), "x": "1.0"}).encode(), "wrong_type"),
        (json.dumps({**json.loads(encode(good)), "extra": 1}).encode(), "extra_field"),
        (json.dumps({**json.loads(encode(good)), "schema_version": 99}).encode(), "version"),
        (json.dumps({**json.loads(encode(good)), "detected": False}).encode(), "inconsistent"),
        (encode(example("perception/detection", stamp=t0 + 3600)), "future"),
    ]
    with Node("sub", VID, client()) as node:
        node.subscribe("perception/detection", received.append, max_age_s=10.0)
        # BLOCK, not zenoh's default DROP: the 100 kB payload's fragments fill the link's queue, and
        # under DROP zenoh may discard it or what follows on a loaded machine (CI saw it), which
        # would test zenoh's congestion policy rather than our guard.
        pub = raw.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
        assert wait_for(lambda: pub.matching_status.matching)
        pub.put(encode(good))  # accepted first: it sets the guard's last stamp
        for data, reason in bad:
            pub.put(data)
            # One at a time: each is through the guard before the next is sent.
            assert wait_for(lambda r=reason: r in node.drop_counts().get("perception/detection", {})), (
                reason,
                node.drop_counts(),
            )
        pub.put(encode(good))  # the same message again: a replay
        pub.put(encode(example("perception/detection", stamp=t0 - 1)))  # older than the last
        pub.put(encode(example("perception/detection", stamp=t0 - 60)))  # too old for max_age_s
        pub.delete()
        later = Detection.miss(t0 + 0.01)
        pub.put(encode(later))
        expected = Counter(reason for _, reason in bad)
        expected.update(["duplicate", "out_of_order", "stale", "delete"])
        total = sum(expected.values())

        def dropped() -> int:
            return sum(sum(r.values()) for r in node.drop_counts().values())

        assert wait_for(lambda: dropped() >= total and len(received) >= 2), (node.drop_counts(), received)
        assert node.drop_counts() == {"perception/detection": dict(expected)}
        assert received == [good, later]
        assert node.delivered_counts() == {"perception/detection": 2}


def test_a_failing_callback_is_counted_and_the_subscription_survives(client, caplog):
    seen: list[float] = []

    def callback(msg: VehiclePose) -> None:
        seen.append(msg.stamp)
        if len(seen) == 1:
            raise RuntimeError("consumer bug")

    with Node("pub", VID, client()) as a, Node("sub", VID, client()) as b:
        b.subscribe("vehicle/pose", callback)
        pub = a.publisher("vehicle/pose")
        assert pub.wait_matched(DEADLINE_S)
        with caplog.at_level(logging.WARNING, logger="runtime.bus.node"):
            for k in range(3):
                pub.put(make_pose(1.0 + k))
            assert wait_for(lambda: len(seen) == 3)
        assert b.drop_counts() == {"vehicle/pose": {"callback_error": 1}}
        assert b.delivered_counts() == {"vehicle/pose": 2}
        assert any("consumer bug" in r.getMessage() and r.exc_info for r in caplog.records)


def test_drop_logging_is_rate_limited(client, caplog):
    raw = client()
    with Node("sub", VID, client(), log_interval_s=60.0) as node:
        node.subscribe("vehicle/pose", lambda m: None)
        node.subscribe("target/truth", lambda m: None)
        pubs = [raw.declare_publisher(key_for(VID, k)) for k in ("vehicle/pose", "target/truth")]
        assert wait_for(lambda: all(p.matching_status.matching for p in pubs))
        with caplog.at_level(logging.WARNING, logger="runtime.bus.node"):
            for _ in range(50):
                for p in pubs:
                    p.put(b"{bad")
            assert wait_for(lambda: sum(sum(r.values()) for r in node.drop_counts().values()) == 100)
        records = [r for r in caplog.records if "dropped" in r.getMessage()]
        assert len(records) == 2  # one per key within the interval
        assert node.drop_counts() == {"vehicle/pose": {"not_json": 50}, "target/truth": {"not_json": 50}}


def test_both_drop_counter_consumers_see_the_same_counts(client):
    """diag/<node>/drops on its two transports: `ugv chaos`'s query and the ground station's 1 Hz
    puts carry the same document (Node.drop_report), and the ground station keeps the last one
    when the node goes, where the query has nobody left to answer."""
    from runtime.chaos.bench import read_counters
    from runtime.groundstation.monitor import watching
    from runtime.groundstation.state import GroundState
    from runtime.nodes.diag import start_drop_reporter

    raw, ground, state, lock = client(), client(), GroundState(VID), threading.Lock()
    stop = threading.Event()
    good = example("perception/detection", stamp=time.time())
    expected = {"perception/detection": {"not_json": 3, "empty": 2}}

    def monitor_sees() -> dict[str, Any]:
        with lock:
            return state.snapshot(time.time())["nodes"].get("counted", {})

    with watching(ground, state, lock):
        with Node("counted", VID, client()) as node:
            node.subscribe("perception/detection", lambda m: None)
            pub = raw.declare_publisher(
                key_for(VID, "perception/detection"), congestion_control=zenoh.CongestionControl.BLOCK
            )
            assert wait_for(lambda: pub.matching_status.matching)
            for data in (b"{", b"", b"x", encode(good), b"", b"y"):
                pub.put(data)
            report = {"dropped": expected, "delivered": {"perception/detection": 1}}
            assert wait_for(lambda: node.drop_report() == report), node.drop_report()
            reporter = start_drop_reporter(stop, period_s=0.05)
            try:
                assert wait_for(lambda: monitor_sees().get("dropped") == expected), monitor_sees()
                assert read_counters(ground, VID)["counted"] == report
            finally:
                stop.set()
                reporter.join(timeout=DEADLINE_S)
            assert monitor_sees()["dropped_total"] == 5
        assert wait_for(lambda: monitor_sees().get("alive") is False)
        assert monitor_sees()["dropped"] == expected  # the node is gone; its last counts stay shown
        assert "counted" not in read_counters(ground, VID, timeout_s=0.5)


def test_rate_limited_log_reports_suppressed(caplog):
    now = [0.0]
    rl = RateLimitedLog(logging.getLogger("test.rl"), interval_s=1.0, clock=lambda: now[0])
    with caplog.at_level(logging.WARNING, logger="test.rl"):
        assert rl.warning("k", "first")
        assert not rl.warning("k", "second")
        assert not rl.warning("k", "third")
        assert rl.warning("other", "other key")
        now[0] = 1.5
        assert rl.warning("k", "fourth")
    messages = [r.getMessage() for r in caplog.records]
    assert messages == ["first", "other key", "fourth (2 more suppressed in the last 1 s)"]


# -- liveliness ---------------------------------------------------------------------------------------


def test_liveliness_token_lives_exactly_as_long_as_the_with_block(client):
    events: list[tuple[str, str]] = []
    observer = client()
    watch = observer.liveliness().declare_subscriber(
        f"ugv/{VID}/health/**", lambda s: events.append((kind(s), str(s.key_expr))), history=True
    )
    try:
        node = Node("estimator", VID, client())
        assert not wait_for(lambda: bool(events), timeout=0.1)  # constructed, not yet alive
        with node:
            assert node.running
            assert wait_for(lambda: len(events) >= 1)
            assert events == [("PUT", health_key(VID, "estimator"))]
        assert not node.running
        assert wait_for(lambda: len(events) >= 2)
        assert events[1] == ("DELETE", health_key(VID, "estimator"))
        with pytest.raises(RuntimeError, match="not running"):
            node.publisher("vehicle/pose")
    finally:
        watch.undeclare()


def test_an_unannounced_node_subscribes_without_a_token_until_it_announces(client):
    """A warm spare in the shadow (runtime/nodes/tracker.py): it takes the inputs, unseen."""
    events: list[tuple[str, str]] = []
    got: list[VehiclePose] = []
    observer = client()
    watch = observer.liveliness().declare_subscriber(
        f"ugv/{VID}/health/**", lambda s: events.append((kind(s), str(s.key_expr))), history=True
    )
    try:
        with Node("pub", VID, client()) as a, Node("spare", VID, client(), announce=False) as spare:
            spare.subscribe("vehicle/pose", got.append)
            pub = a.publisher("vehicle/pose")
            assert pub.wait_matched(DEADLINE_S)
            pub.put(make_pose(time.time() - 0.1))
            assert wait_for(lambda: len(got) == 1)  # subscribed and delivered
            assert not spare.running
            assert not wait_for(lambda: ("PUT", health_key(VID, "spare")) in events, timeout=0.3)
            spare.announce()
            spare.announce()  # idempotent
            assert spare.running
            assert wait_for(lambda: ("PUT", health_key(VID, "spare")) in events)
        assert wait_for(lambda: ("DELETE", health_key(VID, "spare")) in events)
        with pytest.raises(RuntimeError, match="not running"):
            Node("outside", VID, client(), announce=False).announce()
    finally:
        watch.undeclare()


def test_liveliness_history_and_closed_session(client):
    session = client()
    with Node("controller", VID, session):
        events: list[str] = []
        # A monitor that starts late still sees the node (history=True).
        observer = (
            client()
            .liveliness()
            .declare_subscriber(health_key(VID, "controller"), lambda s: events.append(kind(s)), history=True)
        )
        assert wait_for(lambda: events == ["PUT"])
        session.close()  # the process's session going away takes the token with it
        assert wait_for(lambda: events == ["PUT", "DELETE"])
    observer.undeclare()


def test_node_names_are_validated(client):
    with pytest.raises(ValueError):
        Node("bad/name", VID, client())
    with pytest.raises(ValueError):
        Node("ok", "*", client())


# -- configs ----------------------------------------------------------------------------------------


MCAST_OFF = "scouting: {multicast: {enabled: false}}"


def write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    ("body", "match"),
    [
        ('mode: "client", connect: {endpoints: [EP]}', "multicast scouting is not set"),
        ('mode: "client", connect: {endpoints: [EP]}, scouting: {multicast: {enabled: true}}', "is enabled"),
        ("connect: {endpoints: [EP]}, scouting: {multicast: {enabled: false}}", "mode not set"),
        ('mode: "client", scouting: {multicast: {enabled: false}}', "needs connect.endpoints"),
        ('mode: "router", scouting: {multicast: {enabled: false}}', "explicit listen.endpoints"),
        (
            'mode: "peer", listen: {endpoints: {peer: ["tcp/[::]:0"]}}, MCAST_OFF',
            "explicit listen.endpoints",
        ),
        # Not zenoh's default list, but every interface all the same.
        ('mode: "router", listen: {endpoints: ["tcp/[::]:7447", EP]}, MCAST_OFF', "every interface"),
        ('mode: "router", listen: {endpoints: ["tcp/0.0.0.0:7447"]}, MCAST_OFF', "every interface"),
        ('mode: "peer", listen: {endpoints: ["tcp/0.0.0.0:0"]}, MCAST_OFF', "every interface"),
        # Other spellings of the unspecified address, each bound every interface
        ('mode: "peer", listen: {endpoints: ["tcp/[::0]:0"]}, MCAST_OFF', "every interface"),
        ('mode: "peer", listen: {endpoints: ["tcp/[0:0:0:0:0:0:0:0]:0"]}, MCAST_OFF', "every interface"),
        ('mode: "peer", listen: {endpoints: ["tcp/0:0"]}, MCAST_OFF', "every interface"),
        ('mode: "router", bogus: 1', "not a valid zenoh config"),
        ("mode: ", "not a valid zenoh config"),
    ],
)
def test_unsafe_or_bad_configs_are_refused(tmp_path, body, match):
    text = "// a comment\n{" + body.replace("EP", '"tcp/127.0.0.1:1"').replace("MCAST_OFF", MCAST_OFF) + "}"
    path = write(tmp_path, "c.json5", text)
    with pytest.raises(ConfigError, match=match) as info:
        open_session(path)
    assert str(path) in str(info.value)


def test_refused_mappings_and_overrides():
    with pytest.raises(ConfigError, match="multicast"):
        open_session({"mode": "client", "connect": {"endpoints": ["tcp/127.0.0.1:1"]}})
    cfg = loopback_config("client", connect=["tcp/127.0.0.1:1"])
    cfg["scouting"]["multicast"]["enabled"] = True
    with pytest.raises(ConfigError, match="multicast scouting is enabled"):
        open_session(cfg)
    # Only an explicit decision in code lets a multicast config through.
    assert load_config(cfg, allow_multicast=True)
    ok = loopback_config("client", connect=["tcp/127.0.0.1:1"])
    with pytest.raises(ConfigError, match="endpoints must be a list"):
        open_session(ok, connect="tcp/127.0.0.1:2")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="mode override"):
        open_session(ok, mode="broker")  # type: ignore[arg-type]
    # An override cannot turn an explicit router into one on zenoh's all-interfaces default.
    with pytest.raises(ConfigError, match="explicit listen"):
        load_config(ok, mode="router")
    with pytest.raises(ConfigError, match="no such file"):
        open_session(Path("/nonexistent/zenoh.json5"))
    with pytest.raises(ValueError):
        loopback_config("broker")  # type: ignore[arg-type]


def test_overrides_replace_endpoints_and_mode():
    cfg = load_config(REPO / "deploy" / "zenoh" / "node.json5", connect=["tcp/127.0.0.1:9"])
    assert json.loads(cfg.get_json("connect/endpoints")) == ["tcp/127.0.0.1:9"]
    cfg = load_config(REPO / "deploy" / "zenoh" / "node.json5", mode="peer", listen=["tcp/127.0.0.1:0"])
    assert json.loads(cfg.get_json("mode")) == "peer"


def test_a_client_without_a_router_fails_with_bus_error():
    cfg = loopback_config("client", connect=[f"tcp/127.0.0.1:{free_port()}"])
    cfg["connect"]["timeout_ms"] = 0  # fail at once (the shipped default waits 3 s for the router)
    with pytest.raises(BusError, match="could not open"):
        open_session(cfg)


@pytest.mark.parametrize("path", sorted((REPO / "deploy" / "zenoh").glob("*.json5")), ids=lambda p: p.name)
def test_shipped_configs_have_multicast_off(path):
    cfg = zenoh.Config.from_file(path)
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    check_config(cfg, str(path))  # and the rest of the policy: explicit mode and endpoints
    for key in ("listen/endpoints", "connect/endpoints"):
        value = json.loads(cfg.get_json(key))
        endpoints = [e for v in value.values() for e in v] if isinstance(value, dict) else value
        mode = json.loads(cfg.get_json("mode"))
        if (key == "listen/endpoints") == (mode != "client"):
            # Loopback only; tls too (the ground station's link in vehicle-router.json5).
            loopback = ("tcp/127.0.0.1:", "tls/127.0.0.1:")
            assert endpoints and all(e.startswith(loopback) for e in endpoints), (key, endpoints)


def test_shipped_node_config_talks_to_a_router(endpoint):
    node_cfg = REPO / "deploy" / "zenoh" / "node.json5"
    got: list[VehiclePose] = []
    with (
        open_session(node_cfg, connect=[endpoint]) as s1,
        open_session(node_cfg, connect=[endpoint]) as s2,
        Node("a", VID, s1) as a,
        Node("b", VID, s2) as b,
    ):
        b.subscribe("vehicle/pose", got.append)
        pub = a.publisher("vehicle/pose")
        assert pub.wait_matched(DEADLINE_S)
        pub.put(make_pose(time.time()))
        assert wait_for(lambda: len(got) == 1)


# -- the router ---------------------------------------------------------------------------------------


def test_run_router_in_a_thread_stops_on_its_event():
    ep = f"tcp/127.0.0.1:{free_port()}"
    stop, ready = threading.Event(), threading.Event()
    errors: list[BaseException] = []

    def target() -> None:
        try:
            run_router(ep, stop, ready=ready)
        except BaseException as exc:  # surfaced below
            errors.append(exc)

    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    try:
        assert ready.wait(DEADLINE_S), errors
        with open_session(loopback_config("client", connect=[ep])) as s:
            assert not s.is_closed()
    finally:
        stop.set()
        thread.join(DEADLINE_S)
    assert not thread.is_alive() and not errors


def test_router_process_serves_and_exits_cleanly_on_sigterm():
    ep = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.Popen(
        [sys.executable, "-m", "runtime.bus.router", "--listen", ep],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        session: Any = None

        def connected() -> bool:
            nonlocal session
            try:
                session = open_session(
                    {
                        **loopback_config("client", connect=[ep]),
                        "connect": {"endpoints": [ep], "timeout_ms": 0},
                    }
                )
            except BusError:
                return proc.poll() is not None  # give up at once if the router died
            return True

        assert wait_for(connected, timeout=10.0) and session is not None, proc.stderr
        assert proc.poll() is None
        got: list[VehiclePose] = []
        with (
            open_session(loopback_config("client", connect=[ep])) as other,
            Node("a", VID, session) as a,
            Node("b", VID, other) as b,
        ):
            b.subscribe("vehicle/pose", got.append)
            pub = a.publisher("vehicle/pose")
            assert pub.wait_matched(DEADLINE_S)
            pub.put(make_pose(time.time()))
            assert wait_for(lambda: len(got) == 1)
        session.close()
        os.kill(proc.pid, signal.SIGTERM)
        assert proc.wait(timeout=DEADLINE_S) == 0
        err = proc.stderr.read() if proc.stderr else ""
        assert "signal SIGTERM: stopping" in err and "router stopped" in err, err
        assert "Traceback" not in err
    finally:
        if proc.poll() is None:
            proc.kill()  # by its own pid, whatever happened above
            proc.wait(timeout=DEADLINE_S)
        for stream in (proc.stdout, proc.stderr):
            if stream:
                stream.close()


def test_nodes_link_directly_and_keep_talking_without_the_router():
    """node.json5's topology: every node links to every other (gossip through the router), so a
    sample goes node -> node, and the mesh does not need the router once it is built."""
    node_cfg = REPO / "deploy" / "zenoh" / "node.json5"
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = open_router(ep)
    got: list[bytes] = []
    try:
        with (
            open_session(node_cfg, connect=[ep]) as a,
            open_session(node_cfg, connect=[ep]) as b,
            open_session(node_cfg, connect=[ep]) as c,
        ):
            zids = {s: str(s.info.zid()) for s in (a, b, c)}
            for s in (a, b, c):  # a full mesh: each node has a link to the two others
                others = {z for t, z in zids.items() if t is not s}
                assert wait_for(lambda s=s, o=others: o <= {str(z) for z in s.info.peers_zid()})
                assert [str(z) for z in s.info.routers_zid()]  # and to the router
            c.declare_subscriber("test/mesh", lambda smp: got.append(smp.payload.to_bytes()))
            pub = a.declare_publisher("test/mesh")
            assert wait_for(lambda: bool(pub.matching_status.matching))
            router.close()
            assert wait_for(lambda: not list(a.info.routers_zid()))
            pub.put(b"after the router")
            assert wait_for(lambda: b"after the router" in got)
    finally:
        router.close()


def test_router_refuses_an_unsafe_config(tmp_path):
    path = write(tmp_path, "r.json5", '{mode: "router", listen: {endpoints: ["tcp/127.0.0.1:0"]}}')
    with pytest.raises(ConfigError, match="multicast"):
        open_router("tcp/127.0.0.1:0", config=path)
    from runtime.bus.router import main

    assert main(["--listen", "tcp/127.0.0.1:0", "--config", str(path)]) == 2
    with pytest.raises(ConfigError, match="not a router config"):
        open_router("tcp/127.0.0.1:0", config=REPO / "deploy" / "zenoh" / "node.json5")


def test_router_from_the_shipped_config_on_another_port():
    ep = f"tcp/127.0.0.1:{free_port()}"
    with (
        open_router(ep, config=REPO / "deploy" / "zenoh" / "router.json5"),
        open_session(REPO / "deploy" / "zenoh" / "node.json5", connect=[ep]) as s,
    ):
        assert not s.is_closed()


# -- stop signals -------------------------------------------------------------------------------------


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_stop_signals_set_the_event_and_restore_handlers(sig):
    from runtime.bus import handle_stop_signals

    before = signal.getsignal(sig)
    stop = threading.Event()
    with handle_stop_signals(stop):
        assert signal.getsignal(sig) is not before
        os.kill(os.getpid(), sig)  # handlers are installed: this only sets `stop`
        assert stop.wait(DEADLINE_S)
    assert signal.getsignal(sig) is before


def test_run_until_stopped_returns_when_another_thread_stops():
    from runtime.bus import run_until_stopped

    stop = threading.Event()
    timer = threading.Timer(0.05, stop.set)
    timer.start()
    t0 = time.monotonic()
    run_until_stopped(stop)
    assert stop.is_set() and time.monotonic() - t0 < DEADLINE_S
    timer.join()


def test_stop_signals_need_the_main_thread():
    from runtime.bus import handle_stop_signals

    errors: list[BaseException] = []

    def target() -> None:
        try:
            with handle_stop_signals(threading.Event()):
                pass
        except RuntimeError as exc:
            errors.append(exc)

    thread = threading.Thread(target=target)
    thread.start()
    thread.join()
    assert errors and "main thread" in str(errors[0])
