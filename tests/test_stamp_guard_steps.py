"""StampGuard through steps of its own machine's wall clock: the stamps of a publisher on the
same clock step back with the reader's, and the guard follows the step on the monotonic clock
instead of refusing the stream as out of order until the clock re-reaches the last stamp.

The cores are driven on fake clocks (one machine: wall = real + offset, mono = real); the last
test runs a Node subscription over a loopback router, its wall clock a step away from time.time.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st

from runtime.bus import Node, loopback_config, open_router, open_session
from runtime.demo import free_port
from runtime.messages import STEP_SETTLE_S, STEP_SLACK_S, PayloadRejected, StampGuard, example
from tests.waiting import wait_for

MONO0 = 1000.0
WALL0 = 1_800_000_000.0


@dataclass
class Machine:
    """One machine's clocks at real time `real`: its wall clock steps by `offset`, its monotonic
    clock does not."""

    real: float = 0.0
    offset: float = 0.0
    steps: list[tuple[float, float]] = field(default_factory=list)  # (real time, step s), in order

    def at(self, real: float) -> Machine:
        self.real = real
        self.offset = sum(s for t, s in self.steps if real >= t)
        return self

    def wall(self) -> float:
        return WALL0 + self.real + self.offset

    def mono(self) -> float:
        return MONO0 + self.real


def reason(
    guard: StampGuard, stamp: float, seq: int | None, now: float | None, mono: float | None = None
) -> str | None:
    try:
        guard.check(stamp, seq, now, mono)
    except PayloadRejected as exc:
        return exc.reason
    return None


@dataclass
class Run:
    refused: list[str]
    longest_gap_s: float  # between two accepted messages, real time
    clock_steps: int


def stream(
    steps: list[tuple[float, float]],
    period_s: float,
    lag_s: float,
    max_future_s: float,
    until_s: float = 3.0,
    follow: bool = True,
    sender_steps: bool = True,
) -> Run:
    """A publisher stamping with its wall clock every `period_s`, each message delivered `lag_s`
    later through a guard that reads the reader's clocks (`monotonic=None`: as before the
    follow). `sender_steps=False`: the publisher is another machine whose clock does not step."""
    reader, sender = Machine(steps=steps), Machine(steps=steps if sender_steps else [])
    g = StampGuard(
        None, reader.wall, max_future_s=max_future_s, key="k", monotonic=reader.mono if follow else None
    )
    accepted, refused = [], []
    for k in range(int(until_s / period_s)):
        stamp = sender.at(period_s * k).wall()
        reader.at(period_s * k + lag_s)
        r = reason(g, stamp, k, reader.wall())
        if r is None:
            accepted.append(reader.real)
        else:
            refused.append(r)
    gap = max(b - a for a, b in itertools.pairwise(accepted))
    return Run(refused, gap, g.clock_steps)


PREDICTION = {"period_s": 0.1, "lag_s": 0.03, "max_future_s": 0.25}  # the lidar frame's stamp, 30 ms on
COMMAND = {"period_s": 0.05, "lag_s": 0.001, "max_future_s": 0.25}  # the CAN driver's control/command
POSE = {"period_s": 0.02, "lag_s": 0.001, "max_future_s": 0.05}  # stamped as published


def phases(steps: list[tuple[float, float]], n: int = 20) -> Iterator[list[tuple[float, float]]]:
    """The same steps at n instants across a lidar frame."""
    for j in range(n):
        yield [(t + 0.005 * j, s) for t, s in steps]


# -- the fault: a step back under the future bound refused the stream -----------------------------


@pytest.mark.parametrize(
    ("kind", "step_s", "period_s"),
    [(COMMAND, -0.09, 0.05), (PREDICTION, -0.2, 0.1), (PREDICTION, -0.24, 0.1), (POSE, -0.03, 0.02)],
)
def test_one_step_back_under_the_future_bound_refuses_nothing(kind, step_s, period_s):
    # Before: the last stamp, ahead of every genuine one by up to the step but not beyond the
    # future bound, refused them all until the clock re-reached it: one command at 20 Hz for
    # 0.09 s (0.1 s without one), two predictions for 0.24 s (0.3 s), one pose for 0.03 s.
    for steps in phases([(1.0, step_s)]):
        run = stream(steps, **kind)
        assert run.refused == [], steps
        assert run.longest_gap_s == pytest.approx(period_s)
        assert run.clock_steps == 1  # the acceptance across the step, counted
        assert "out_of_order" in stream(steps, **kind, follow=False).refused  # as before the follow


def test_six_steps_back_in_a_row():
    # Six 0.09 s steps back 45 ms apart, at 20 instants across a lidar frame. Before: up to 5
    # predictions refused (0.6 s without one: the controller's timeout is 0.5 s) and 10 commands
    # (0.55 s: the ECU stops after 0.2 s); poses were already followed (0.09 s is beyond their
    # 0.05 s bound: the memory dropped).
    six = [(1.0 + 0.045 * k, -0.09) for k in range(6)]
    worst = {"prediction": 0, "command": 0}
    for steps in phases(six):
        for name, kind in (("prediction", PREDICTION), ("command", COMMAND)):
            old = stream(steps, **kind, follow=False)
            worst[name] = max(worst[name], len(old.refused))
            run = stream(steps, **kind)
            assert run.refused == [], (name, steps)
            assert run.longest_gap_s == pytest.approx(kind["period_s"])
            assert run.clock_steps >= 1
    assert worst == {"prediction": 5, "command": 10}  # the old figures, as the follow-less guard


def test_a_stamp_made_before_the_step_and_arriving_after_it():
    # A prediction carries its lidar frame's stamp, made ~30 ms before it arrives: the frame
    # before the step reaches the controller after it, ahead of the next genuine stamp by the step
    # less a frame. Counted from that acceptance alone, the step was already spent (a step of
    # 0.15-0.24 s refused one or two predictions at 6 of 20 instants).
    m = Machine()
    g = StampGuard(None, max_future_s=0.25, monotonic=m.mono)
    assert reason(g, WALL0 + 0.9, 9, m.at(0.93).wall()) is None
    m.steps = [(0.99, -0.2)]
    assert reason(g, WALL0 + 1.0, 10, m.at(1.03).wall()) is None  # made before the step
    assert g.clock_steps == 0
    assert reason(g, WALL0 + 1.1 - 0.2, 11, m.at(1.13).wall()) is None  # the new clock's first
    assert g.clock_steps == 1
    # ordered on the new clock from there
    assert reason(g, WALL0 + 1.1 - 0.2 - 0.01, 12, m.at(1.14).wall()) == "out_of_order"
    assert reason(g, WALL0 + 1.2 - 0.2, 12, m.at(1.23).wall()) is None


def test_the_clock_before_a_step_is_kept_for_the_settle_time_only():
    m = Machine()
    g = StampGuard(None, max_future_s=0.25, monotonic=m.mono)
    assert reason(g, WALL0 + 0.9, 0, m.at(0.9).wall()) is None
    m.steps = [(0.95, -0.2)]
    assert reason(g, WALL0 + 0.94, 1, m.at(1.0).wall()) is None  # newer than the last: no telling
    later = 1.0 + STEP_SETTLE_S + 0.01
    assert reason(g, WALL0 + 0.95, 2, m.at(later).wall()) is None  # past the settle time: taken on now
    # a stamp older than that by less than the step is out of order now
    assert reason(g, WALL0 + 0.949, 3, m.at(later + 0.01).wall()) == "out_of_order"


# -- what stays refused --------------------------------------------------------------------------


def test_genuinely_out_of_order_duplicate_future_and_stale_stay_refused_across_a_step():
    m = Machine(steps=[(1.0, -0.09)])
    g = StampGuard(0.5, m.wall, max_future_s=0.25, key="k", monotonic=m.mono)
    last = m.at(0.99).wall()
    assert reason(g, last, 5, m.wall()) is None
    now = m.at(1.01).wall()  # 0.09 s back, 20 ms on
    assert reason(g, last - 0.09 - STEP_SLACK_S - 1e-4, 6, now) == "out_of_order"  # older than the step
    assert reason(g, last - 0.05, 4, now) == "out_of_order"  # an older payload replayed: its seq
    assert reason(g, last - 0.05, 5, now) == "out_of_order"
    assert reason(g, last, 5, now) == "duplicate"
    assert reason(g, now + 0.26, 6, now) == "future"
    assert reason(g, now - 0.6, 6, now) == "stale"
    assert g.last_stamp == last and g.clock_steps == 0  # none of them moved the guard
    assert reason(g, last - 0.09, 6, now) is None  # the whole step (a stamp made with the last)
    assert g.clock_steps == 1
    assert reason(g, last - 0.095, 7, m.at(1.02).wall()) == "out_of_order"  # ordered from there


def test_no_step_no_slack():
    m = Machine()
    g = StampGuard(None, max_future_s=0.25, monotonic=m.mono)
    assert reason(g, WALL0 + 1.0, 0, m.at(1.0).wall()) is None
    assert reason(g, WALL0 + 1.0 - 1e-4, 1, m.at(1.02).wall()) == "out_of_order"
    m.steps = [(1.03, -0.5 * STEP_SLACK_S)]  # within the slack: no step
    assert reason(g, WALL0 + 1.0 - 1e-4, 1, m.at(1.04).wall()) == "out_of_order"


def test_a_forward_step_gives_nothing_and_takes_back_a_step_back():
    m = Machine(steps=[(1.0, 0.09)])
    g = StampGuard(None, max_future_s=0.25, monotonic=m.mono)
    assert reason(g, m.at(0.99).wall(), 0, m.wall()) is None
    last = g.last_stamp
    assert reason(g, m.at(1.01).wall(), 1, m.wall()) is None  # forward: newer
    assert reason(g, last - 0.01, 2, m.at(1.02).wall()) == "out_of_order"
    # back 0.09 then forward 0.05 before the next message: 0.04 net
    m = Machine(steps=[(1.0, -0.09), (1.01, 0.05)])
    g = StampGuard(None, max_future_s=0.25, monotonic=m.mono)
    last = m.at(0.99).wall()
    assert reason(g, last, 0, m.wall()) is None
    now = m.at(1.02).wall()
    assert reason(g, last - 0.05, 1, now) == "out_of_order"
    assert reason(g, last - 0.04, 1, now) is None


def test_another_machines_publisher_is_judged_as_before():
    # The reader steps back, the publisher's clock does not: its stamps never go back, and every
    # decision is the follow-less guard's (the future refusals included).
    for steps in phases([(1.0 + 0.045 * k, -0.09) for k in range(6)]):
        for kind in (PREDICTION, COMMAND, POSE):
            assert stream(steps, **kind, sender_steps=False) == stream(
                steps, **kind, sender_steps=False, follow=False
            )
    # The publisher's clock steps back alone: the reader did not step, so it is refused as before.
    m = Machine()
    g = StampGuard(None, max_future_s=0.25, monotonic=m.mono)
    assert reason(g, WALL0 + 1.0, 0, m.at(1.0).wall()) is None
    assert reason(g, WALL0 + 1.02 - 0.09, 1, m.at(1.02).wall()) == "out_of_order"


def test_without_now_or_without_a_monotonic_clock_the_guard_orders_as_before():
    m = Machine(steps=[(1.0, -0.09)])
    ordering_only = StampGuard(None, max_future_s=0.25, monotonic=m.mono)
    no_monotonic = StampGuard(None, max_future_s=0.25, monotonic=None)
    for g, now in ((ordering_only, lambda: None), (no_monotonic, m.wall)):
        assert reason(g, m.at(0.99).wall(), 0, now()) is None
        last = g.last_stamp
        m.at(1.01)
        assert reason(g, last - 0.05, 1, now()) == "out_of_order"
        assert g.clock_steps == 0
    # a check without `now` between two with it: the clock of that acceptance is not known
    g = StampGuard(None, max_future_s=0.25, monotonic=m.mono)
    assert reason(g, m.at(0.98).wall(), 0, m.wall()) is None
    assert reason(g, m.at(0.99).wall(), 1, None) is None
    assert reason(g, m.at(1.01).wall() - 0.02, 2, m.wall()) == "out_of_order"


def test_the_monotonic_time_can_be_given_with_now():
    g = StampGuard(None, max_future_s=0.25, monotonic=None)  # nothing to read: pure
    assert reason(g, 100.0, 0, now=100.0, mono=5.0) is None
    assert reason(g, 99.95, 1, now=99.92, mono=5.02) is None  # the wall clock 0.1 s back
    assert g.clock_steps == 1 and g.last_stamp == 99.95


def test_admit_reads_both_clocks():
    m = Machine(steps=[(1.0, -0.09)])
    g = StampGuard(None, m.wall, key="target/prediction", monotonic=m.mono)
    m.at(0.99)
    g.admit(example("target/prediction", stamp=m.wall()).model_copy(update={"seq": 1}))
    m.at(1.01)
    g.admit(example("target/prediction", stamp=m.wall() - 0.005).model_copy(update={"seq": 2}))
    assert g.clock_steps == 1


@settings(max_examples=200, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.floats(-0.3, 0.3), st.integers(-2, 5), st.floats(0.0, 0.05), st.booleans()
        ),  # stamp offset from the reader's now, seq step, real time between, now given
        max_size=40,
    )
)
def test_property_without_a_step_the_decisions_are_the_follow_less_guards(events):
    real = [0.0]
    follow = StampGuard(0.2, max_future_s=0.1, monotonic=lambda: MONO0 + real[0])
    before = StampGuard(0.2, max_future_s=0.1, monotonic=None)
    seq = 0
    for ahead, dseq, dt, with_now in events:
        real[0] += dt
        seq = max(0, seq + dseq)
        now = WALL0 + real[0] if with_now else None
        stamp = WALL0 + real[0] + ahead
        assert reason(follow, stamp, seq, now) == reason(before, stamp, seq, now)
        assert (follow.last_stamp, follow.last_seq) == (before.last_stamp, before.last_seq)


# -- the whole path: a Node subscription ---------------------------------------------------------


@pytest.fixture
def client() -> Iterator[Callable[[], zenoh.Session]]:
    ep = f"tcp/127.0.0.1:{free_port()}"
    sessions: list[zenoh.Session] = []

    def make() -> zenoh.Session:
        s = open_session(loopback_config("client", connect=[ep]))
        sessions.append(s)
        return s

    with open_router(ep):
        yield make
        for s in sessions:
            s.close()


def test_a_node_subscription_follows_its_wall_clock_back(client):
    # The subscriber's wall clock (Node's `clock`) steps against the real monotonic clock its
    # guards read; the publisher stamps on that same wall clock. Three steps back of 0.2 s (within
    # the 0.25 s future bound), one between each two predictions: before, the first and the third
    # prediction after them were refused as out of order (the second found the memory 0.4 s ahead,
    # beyond the bound, and dropped it).
    offset = [0.0]

    def wall() -> float:
        return time.time() + offset[0]

    got: list[float] = []
    with Node("pub", "t1", client()) as a, Node("sub", "t1", client(), clock=wall) as b:
        sub = b.subscribe("target/prediction", lambda p: got.append(p.stamp))
        pub = a.publisher("target/prediction")
        assert pub.wait_matched(5.0)

        def send(k: int) -> None:
            pub.put(example("target/prediction", stamp=wall()))
            assert wait_for(
                lambda: len(got) + sum(b.drop_counts().get("target/prediction", {}).values()) == k
            )

        send(1)
        send(2)
        for k in range(3):
            offset[0] -= 0.2
            send(3 + k)
        assert b.drop_counts() == {}
        assert len(got) == 5 and sub.guard is not None and sub.guard.clock_steps == 3
