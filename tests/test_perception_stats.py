"""diag/perception/stats: the perception node's frame counters, live for the ground station.

The document from an adapter fed frames (no zenoh), the periodic put it shares with the MAVLink
bridge (a fake session and clock), and the node's run() in a thread on a real zenoh bus watched by
the ground station's own adapter. Network: 127.0.0.1 only, an in-process router on a free loopback
TCP port, client sessions connecting to it explicitly, multicast scouting off. Waits are deadlines
on the condition itself, never fixed sleeps.
"""

from __future__ import annotations

import io
import json
import math
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from runtime.bus import loopback_config, open_router, open_session
from runtime.demo import free_port
from runtime.groundstation.monitor import render, watching
from runtime.groundstation.state import GroundState
from runtime.messages import Detection3D, SensorDetections, VehiclePose, diag_key, encode, key_for
from runtime.nodes import diag, perception
from runtime.nodes.perception import BridgeAdapter, LatestMailbox, stats_doc
from runtime.nodes.pose_history import PoseHistory
from runtime.nodes.settings import Deployment, NodeContext, PerceptionSection
from tests.waiting import wait_for

VID = "t1"
DEADLINE_S = 10.0
DRONE = Detection3D(x=0.3, y=0.1, z=2.0)
DECOY = Detection3D(x=1.6, y=0.0, z=2.5)  # beyond acquire_range_m (1.5 m): never the one taken


def _text(renderable: Any) -> str:
    from rich.console import Console

    out = io.StringIO()
    Console(file=out, width=200).print(renderable)
    return out.getvalue()


def _frame(ad: BridgeAdapter, stamp: float, *objects: Detection3D) -> None:
    ad.on_objects(SensorDetections(stamp=stamp, objects=objects))


# -- the document ---------------------------------------------------------------------------------


def test_the_stats_document_counts_what_the_adapter_saw():
    ad = BridgeAdapter(PerceptionSection(), clock=lambda: 100.0, mono=lambda: 0.0)
    mailbox = LatestMailbox()
    _frame(ad, 90.0, DRONE, DECOY)  # before any pose: no_pose
    ad.on_pose(VehiclePose(stamp=90.05, x=0.0, y=0.0, heading=0.0, speed=0.0, steering=0.0))
    _frame(ad, 90.1, DRONE, DECOY)
    _frame(ad, 90.2, DRONE, DECOY)
    for k in range(12):  # the drone gone: lost at the 10th miss (lost_after_frames); from 90.4 s on
        _frame(ad, 90.3 + 0.1 * k)  # the only pose is more than 0.3 s old: past_newest_pose
    _frame(ad, 91.5, DRONE)
    for cloud in ("a", "b", "c"):  # two clouds replaced before the detector took them
        mailbox.put(cloud)
    doc = stats_doc(ad, mailbox)
    assert doc == {
        "frames": 16,
        "outcomes": {"acquired": 1, "tracked": 2, "no_candidate": 12, "sole_object": 1},
        "losses": 1,
        "unplaced": {"no_pose": 1, "past_newest_pose": 12},
        "overruns": 2,
    }
    assert json.loads(json.dumps(doc)) == doc  # JSON as it stands
    # Copies: the document taken does not move with the frames after it (it is serialised
    # outside the adapter's lock).
    _frame(ad, 91.6)
    assert doc["frames"] == 16 and doc["outcomes"]["no_candidate"] == 12
    assert doc["unplaced"]["past_newest_pose"] == 12
    assert stats_doc(ad, mailbox)["frames"] == 17


def test_a_frame_no_pose_places_is_told_why_without_a_second_query_of_the_poses():
    """Every reason of `unplaced`, from the span of the poses held (`PoseHistory.span`): one
    query of the poses per frame (before, a second one per frame no pose placed)."""
    ad = BridgeAdapter(PerceptionSection(), clock=lambda: 100.0, mono=lambda: 0.0)
    for t in (90.0, 91.0):
        ad.on_pose(VehiclePose(stamp=t, x=0.0, y=0.0, heading=0.0, speed=0.0, steering=0.0))
    poses, queries = ad.placer.poses, []
    at = poses.at
    poses.at = lambda t, max_age: queries.append(t) or at(t, max_age)  # type: ignore[method-assign]
    for stamp in (89.0, 90.5, 91.5, 90.1):  # before the oldest, between two far off, past, placed
        _frame(ad, stamp, DRONE)
    assert ad.counts()["unplaced"] == {"older_than_poses": 1, "pose_gap": 1, "past_newest_pose": 1}
    assert queries == [89.0, 90.5, 91.5, 90.1]


def _why_by_query(poses: PoseHistory, stamp: float) -> str:
    """The reason as the adapter told it before: a second query of the poses, without the bound."""
    if not len(poses):
        return "no_pose"
    around = poses.at(stamp, math.inf)
    if around is None:
        return "older_than_poses"
    return "past_newest_pose" if len(around) == 1 else "pose_gap"


@settings(max_examples=200, deadline=None)
@given(
    stamps=st.lists(st.floats(0.0, 10.0), max_size=8),
    asked=st.lists(
        st.one_of(st.floats(-1.0, 11.0), st.sampled_from([math.nan, math.inf, -math.inf])), max_size=8
    ),
)
def test_the_reasons_from_the_span_are_the_querys(stamps: list[float], asked: list[float]) -> None:
    ad = BridgeAdapter(PerceptionSection(), clock=lambda: 100.0, mono=lambda: 0.0)
    for t in stamps:
        ad.placer.poses.add(VehiclePose(stamp=t, x=0.0, y=0.0, heading=0.0, speed=0.0, steering=0.0))
    for stamp in asked + stamps:
        assert ad._why_unplaced(stamp) == _why_by_query(ad.placer.poses, stamp), stamp


def test_the_ground_station_takes_the_nodes_own_document():
    # The producer's shape and the ground station's check agree: a document stats_doc() made is
    # shown, in the snapshot and in the live view.
    ad = BridgeAdapter(PerceptionSection(), clock=lambda: 100.0, mono=lambda: 0.0)
    for k in range(3):
        _frame(ad, 90.0 + 0.1 * k, DRONE, DECOY)
    doc = stats_doc(ad, LatestMailbox())
    state = GroundState("ugv1")
    state.on_sample("ugv/ugv1/diag/perception/stats", json.dumps(doc).encode(), 1.0)
    snap = json.loads(json.dumps(state.snapshot(1.5)))
    assert snap["vehicles"]["ugv1"]["perception"] == doc
    assert snap["keys"]["ugv/ugv1/diag/perception/stats"]["invalid"] == 0
    assert "frames 3 (tracked 2, acquired 1)  losses 0  overruns 0  unplaced 3 (no_pose 3)" in _text(
        render(snap)
    )


# -- the periodic put the MAVLink bridge shares ---------------------------------------------------


class _Session:
    def __init__(self) -> None:
        self.puts: list[tuple[str, dict[str, Any]]] = []

    def put(self, key: str, data: str) -> None:
        self.puts.append((key, json.loads(data)))


def test_periodic_doc_puts_at_once_then_every_period_and_when_asked():
    session, now, n = _Session(), [5.0], [0]

    def make() -> dict[str, Any]:
        n[0] += 1
        return {"n": n[0]}

    doc = diag.PeriodicDoc(session, VID, "perception", "stats", make, period_s=1.0, clock=lambda: now[0])
    assert doc.tick()  # the first at once
    now[0] = 5.9
    assert not doc.tick()
    now[0] = 6.0
    assert doc.tick()
    assert doc.put() == {"n": 3}  # on the way out, whatever the period
    assert session.puts == [(diag_key(VID, "perception", "stats"), {"n": k}) for k in (1, 2, 3)]


def test_periodic_doc_until_puts_at_once_then_every_period_until_stopped():
    session, stop = _Session(), threading.Event()
    doc = diag.PeriodicDoc(session, VID, "perception", "stats", lambda: {"frames": 0}, period_s=0.01)
    th = threading.Thread(target=doc.until, args=(stop,), daemon=True)
    th.start()
    assert wait_for(lambda: len(session.puts) >= 3, DEADLINE_S)
    stop.set()
    th.join(DEADLINE_S)
    assert not th.is_alive()  # ended by the stop, not by a put


# -- the node on a bus ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def endpoint() -> Iterator[str]:
    ep = f"tcp/127.0.0.1:{free_port()}"
    with open_router(ep):
        yield ep


class PerceptionNode:
    """The perception node's run() in a thread, its stats documents as they arrive, and the ground
    station's adapter (`watching`) on the same bus."""

    def __init__(self, endpoint: str, tmp_path: Path) -> None:
        cfg = tmp_path / "node.json5"
        cfg.write_text(json.dumps(loopback_config("client", connect=[endpoint])))
        # The CPU latency request off: the device is root's, and a test has no use for it.
        dep = Deployment.model_validate({"zenoh": {"config": str(cfg)}, "cpu_latency": {"hold": False}})
        self.stop = threading.Event()
        self.ctx = NodeContext("perception", dep, VID, [endpoint], self.stop)
        self.stats: list[tuple[float, dict[str, Any]]] = []  # (arrival, document)
        self.detections = 0
        self.session = open_session(loopback_config("client", connect=[endpoint]))
        self.session.declare_subscriber(
            diag_key(VID, "perception", "stats"),
            lambda s: self.stats.append((time.monotonic(), json.loads(s.payload.to_bytes()))),
        )
        self.session.declare_subscriber(key_for(VID, "perception/detection"), self._on_detection)
        self.ground = GroundState(VID)
        self.ground_lock = threading.Lock()
        self.error: BaseException | None = None
        self.rc: int | None = None
        self.thread = threading.Thread(target=self._run, name="perception", daemon=True)

    def _on_detection(self, sample: Any) -> None:
        self.detections += 1

    def _run(self) -> None:
        try:
            self.rc = perception.run(self.ctx)
        except BaseException as exc:  # reported by the test, not lost in the thread
            self.error = exc

    def up(self) -> None:
        """Wait until the node's first stats document is out (its subscriptions are declared)."""
        assert wait_for(lambda: self.stats or self.error, DEADLINE_S), "no stats from the node"
        assert self.error is None, self.error

    def send(self, seq: int, *objects: Detection3D) -> None:
        msg = SensorDetections(stamp=time.time(), seq=seq, objects=objects)
        self.session.put(key_for(VID, "sensor/detections"), encode(msg))

    def close(self) -> None:
        self.stop.set()
        if self.thread.ident is not None:  # started
            self.thread.join(10.0)
        self.session.close()


@pytest.fixture
def node(endpoint: str, tmp_path: Path) -> Iterator[PerceptionNode]:
    n = PerceptionNode(endpoint, tmp_path)
    try:
        yield n
    finally:
        n.close()


def test_the_node_publishes_its_counts_at_start_and_on_the_way_out(node, monkeypatch):
    # A period longer than the test: the documents seen are the first (at start) and the last (on
    # the way out), nothing between; the last carries every frame of the run.
    monkeypatch.setattr(perception, "STATS_PERIOD_S", 60.0)
    with watching(node.session, node.ground, node.ground_lock):
        node.thread.start()
        node.up()
        assert node.stats[0][1] == {"frames": 0, "outcomes": {}, "losses": 0, "unplaced": {}, "overruns": 0}
        for seq in range(1, 6):
            node.send(seq, DRONE, DECOY)
        assert wait_for(lambda: node.detections == 5, DEADLINE_S), node.detections
        assert len(node.stats) == 1
        stopped = time.monotonic()
        node.stop.set()
        node.thread.join(10.0)
        assert node.rc == 0 and node.error is None
        assert wait_for(lambda: len(node.stats) == 2, DEADLINE_S), node.stats

        def ground_snapshot() -> dict:
            with node.ground_lock:
                return node.ground.snapshot(time.time())

        # The ground station's adapter is a second subscriber on the bus: its callback for the last
        # document may run after this test's own (a fresh clone's CI run saw the first one still)
        shown = node.stats[1][1]
        wait_for(lambda: ground_snapshot()["vehicles"].get(VID, {}).get("perception") == shown, DEADLINE_S)
        snap = ground_snapshot()
    arrived, last = node.stats[1]
    assert arrived > stopped
    assert last == {
        "frames": 5,
        "outcomes": {"acquired": 1, "tracked": 4},
        "losses": 0,
        "unplaced": {"no_pose": 5},
        "overruns": 0,
    }
    # The ground station's adapter on the same bus shows the last one.
    assert snap["vehicles"][VID]["perception"] == last
    assert snap["keys"][f"ugv/{VID}/diag/perception/stats"]["count"] == 2


def test_the_node_publishes_every_period_whether_frames_come_or_not(node, monkeypatch):
    monkeypatch.setattr(perception, "STATS_PERIOD_S", 0.05)
    node.thread.start()
    node.up()
    assert wait_for(lambda: len(node.stats) >= 4, DEADLINE_S), node.stats
    assert all(doc["frames"] == 0 for _, doc in node.stats)
