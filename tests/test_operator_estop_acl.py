"""The operator's e-stop through the vehicle's router: user `operator` may put on
ugv/*/operator/estop and read ugv/*/vehicle/status, nothing else; `groundstation` still puts nothing.

The router is `python -m runtime.bus.router` in its own process, ended by its pid whatever the
test did, with the shipped deploy/zenoh/vehicle-router.json5 (its access control as shipped),
`ugv secrets`' files (make_secrets) and free loopback ports; every session's config is a shipped
one (multicast scouting off). The ground's sessions are deploy/zenoh/groundstation.json5 over TLS.

Why a second router, "declarations open": once the router has answered its interest, a stock
zenoh client puts only toward the subscribers the router told it of, and the shipped config tells
the operator of none but the e-stop key's. So on it whether the operator's put on control/command
even leaves its session is a matter of timing (a publisher's puts before the answer do), not of
the router's put rules: with the operator allowed to put on ugv/**, 0 of 20 publisher puts made
0.3 s after declaring it arrived, one made at once did. The second router is the shipped one plus
a rule that admits and passes on every subscription of the ground's users (declare_subscriber,
both flows, ugv/**), a client that puts whatever it knows: there only the shipped put and
delivery rules stand between the ground's users and the vehicle's data.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh

from runtime.bus.auth import apply_auth
from runtime.bus.node import TypedPublisher
from runtime.bus.session import BusError, load_config, open_loaded
from runtime.cli import main
from runtime.demo import DEPLOY, free_port
from runtime.groundstation.connect import GroundLink
from runtime.groundstation.estop import REPEAT_S
from runtime.groundstation.pki import Secrets, make_secrets, write_secured_router
from runtime.messages import EstopRequest, VehicleStatus, decode, key_for
from tests.waiting import wait_for

VID = "ugv1"
ESTOP = key_for(VID, "operator/estop")
STATUS = key_for(VID, "vehicle/status")
# Keys an operator must not put on: the controller's, the ECU's status (a forged confirmation),
# the vehicle's own pose
FORBIDDEN = [key_for(VID, short) for short in ("control/command", "vehicle/status", "vehicle/pose")]


@dataclass(frozen=True)
class Router:
    secrets: Secrets
    tcp: str  # the nodes' listener
    tls: str  # the ground station's


def _vehicle_session(router: Router) -> zenoh.Session:
    cfg = load_config(DEPLOY / "zenoh" / "node.json5", connect=[router.tcp])
    return open_loaded(apply_auth(cfg, credentials=router.secrets.vehicle))


def _ground_session(router: Router, user: str) -> zenoh.Session:
    """A session of the shipped groundstation.json5 over TLS as `user` (groundstation, operator)."""
    credentials = getattr(router.secrets, user)
    return GroundLink(connect=(router.tls,), credentials=credentials, tls_ca=router.secrets.ca).open()


@contextmanager
def _router_process(config: Path, tcp: str, tls: str, log: Path) -> Iterator[subprocess.Popen]:
    """The router in its own process, serving once a vehicle session opens; SIGTERM to its pid on
    the way out (SIGKILL after 10 s), also when it never came up."""
    with log.open("wb") as out:
        argv = [sys.executable, "-m", "runtime.bus.router", "--config", str(config)]
        proc = subprocess.Popen(
            [*argv, "--listen", tcp, "--listen", tls],
            cwd=DEPLOY.parent, stdout=out, stderr=subprocess.STDOUT, start_new_session=True,
        )  # fmt: skip
    try:
        yield proc
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGTERM)
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.kill(proc.pid, signal.SIGKILL)
                proc.wait()


def _serving(proc: subprocess.Popen, router: Router, log: Path) -> None:
    def opens() -> bool:
        if proc.poll() is not None:
            raise AssertionError(f"the router exited ({proc.returncode}): {log.read_text()[-2000:]}")
        try:
            _vehicle_session(router).close()
        except BusError:
            return False
        return True

    assert wait_for(opens, 30.0, 0.2), f"the router never served: {log.read_text()[-2000:]}"


def _with_declarations_open(path: Path, out: Path) -> Path:
    """`path`'s config with one more rule: the ground's users may declare subscribers on ugv/**
    and are told of every subscriber there (see the module's docstring)."""
    cfg = load_config(path)
    acl = {
        key: json.loads(cfg.get_json(f"access_control/{key}")) for key in ("rules", "subjects", "policies")
    }
    acl["rules"].append(
        {"id": "declarations_open", "permission": "allow", "flows": ["ingress", "egress"],
         "messages": ["declare_subscriber"], "key_exprs": ["ugv/**"]}
    )  # fmt: skip
    acl["subjects"].append({"id": "declarations_open", "usernames": ["groundstation", "operator"]})
    acl["policies"].append({"rules": ["declarations_open"], "subjects": ["declarations_open"]})
    for key, value in acl.items():
        cfg.insert_json5(f"access_control/{key}", json.dumps(value))
    out.write_text(str(cfg))
    load_config(out)  # zenoh reads it back
    return out


@contextmanager
def _started(tmp: Path, declarations_open: bool) -> Iterator[Router]:
    secrets = make_secrets(tmp / "secrets")
    tcp, tls = f"tcp/127.0.0.1:{free_port()}", f"tls/127.0.0.1:{free_port()}"
    config = write_secured_router(
        DEPLOY / "zenoh" / "vehicle-router.json5", secrets, [tcp, tls], tmp / "router.json5"
    )
    if declarations_open:
        config = _with_declarations_open(config, tmp / "router-declarations-open.json5")
    router = Router(secrets, tcp, tls)
    with _router_process(config, tcp, tls, tmp / "router.log") as proc:
        _serving(proc, router, tmp / "router.log")
        yield router


@pytest.fixture(scope="module")
def shipped(tmp_path_factory) -> Iterator[Router]:
    with _started(tmp_path_factory.mktemp("shipped"), declarations_open=False) as router:
        yield router


@pytest.fixture(scope="module")
def declarations_open(tmp_path_factory) -> Iterator[Router]:
    with _started(tmp_path_factory.mktemp("open"), declarations_open=True) as router:
        yield router


BOTH = pytest.mark.parametrize("router_name", ["shipped", "declarations_open"])


class Inbox:
    """Samples a session's subscribers received, as (key, kind, payload)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._got: list[tuple[str, str, bytes]] = []

    def __call__(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self._got.append((str(sample.key_expr), str(sample.kind), sample.payload.to_bytes()))

    def got(self) -> list[tuple[str, str, bytes]]:
        with self._lock:
            return list(self._got)

    def has(self, payload: bytes) -> bool:
        return any(data == payload for _, _, data in self.got())


def _request(operator: str) -> EstopRequest:
    return EstopRequest(stamp=time.time(), action="engage", operator=operator)


def _estop_arrives(operator: zenoh.Session, inbox: Inbox, marker: bytes) -> bool:
    """Put `marker` on the e-stop key every 50 ms until it is in `inbox` (the route may still be
    coming up)."""

    def arrived() -> bool:
        operator.put(ESTOP, marker)
        return inbox.has(marker)

    return wait_for(arrived, 10.0, 0.05)


def test_the_operators_estop_reaches_the_vehicle(shipped: Router) -> None:
    """The CAN driver's subscription (ugv/<id>/operator/estop) receives the operator's requests.
    The old config: none of them arrived in 10 s (no policy named user operator)."""
    got: list[EstopRequest] = []

    def on_estop(sample: zenoh.Sample) -> None:
        msg = decode("operator/estop", sample.payload.to_bytes())
        assert isinstance(msg, EstopRequest)
        got.append(msg)

    with _vehicle_session(shipped) as vehicle, _ground_session(shipped, "operator") as operator:
        vehicle.declare_subscriber(ESTOP, on_estop)
        pub = TypedPublisher(operator, ESTOP, "operator/estop", EstopRequest)

        def arrived() -> bool:
            pub.put(_request("op_test"))
            return bool(got)

        assert wait_for(arrived, 10.0, 0.05), "no e-stop request of the operator arrived in 10 s"
        assert got[0].action == "engage" and got[0].operator == "op_test"
        # And every one after it, at `ugv estop`'s pace: a release repeats until the vehicle stands
        # (without the router telling the operator of the CAN driver's subscription, none did)
        before = len(got)
        for _ in range(5):
            time.sleep(REPEAT_S)
            pub.put(_request("op_test"))
        assert wait_for(lambda: len(got) == before + 5, 5.0), f"{len(got) - before} of 5 arrived"


def test_ugv_estop_is_confirmed_with_the_operators_credentials(
    shipped: Router, capsys: pytest.CaptureFixture[str]
) -> None:
    """`ugv estop` from the ground station (groundstation.json5, TLS) as user operator: its request
    reaches the vehicle and the ECU's status comes back to it. A stand-in for the CAN driver and
    the ECU reports the estop fault once a request came. The old config: exit 1, no status."""
    requested = threading.Event()
    stop = threading.Event()
    with _vehicle_session(shipped) as vehicle:
        vehicle.declare_subscriber(ESTOP, lambda sample: requested.set())
        status = TypedPublisher(vehicle, STATUS, "vehicle/status", VehicleStatus)

        def ecu() -> None:
            counter = 0
            while not stop.wait(0.05):
                faults = ("estop",) if requested.is_set() else ()
                mode = "estop" if faults else "standby"
                status.put(VehicleStatus(stamp=time.time(), speed=0.0, steer=0.0, mode=mode, faults=faults,
                                         counter=counter))  # fmt: skip
                counter = (counter + 1) % 256

        thread = threading.Thread(target=ecu, daemon=True)
        thread.start()
        try:
            s = shipped.secrets
            argv = ["estop", "--vehicle", VID, "--connect", shipped.tls, "--credentials", str(s.operator),
                    "--tls-ca", str(s.ca), "--operator", "op_test", "--timeout", "10"]  # fmt: skip
            code = main(argv)
        finally:
            stop.set()
            thread.join(5)
    out = capsys.readouterr()
    assert code == 0, out.err
    assert out.out.startswith(f"{VID}: e-stop engaged: the ECU latched it (status mode estop, faults estop;")


@BOTH
def test_the_operator_puts_on_nothing_but_the_estop_key(
    router_name: str, request: pytest.FixtureRequest
) -> None:
    """The operator's puts on control/command, vehicle/status and vehicle/pose, and a delete of the
    e-stop key, reach none of the vehicle's subscribers; its e-stop put after them, on the same link,
    does (so the others would have arrived before it). The old config: not even the e-stop put."""
    router: Router = request.getfixturevalue(router_name)
    inbox = Inbox()
    with _vehicle_session(router) as vehicle, _ground_session(router, "operator") as operator:
        for key in (ESTOP, *FORBIDDEN):
            vehicle.declare_subscriber(key, inbox)
        assert _estop_arrives(operator, inbox, b'{"route": "up"}'), "the operator's e-stop never arrived"
        for key in FORBIDDEN:
            operator.put(key, b'{"from": "operator"}')
            pub = operator.declare_publisher(key)
            pub.put(b'{"from": "operator", "publisher": true}')
            pub.undeclare()
        operator.delete(ESTOP)
        operator.put(ESTOP, b'{"marker": true}')
        assert wait_for(lambda: inbox.has(b'{"marker": true}'), 10.0), "the marker never arrived"
        time.sleep(0.2)  # a margin: the marker came after them on the same link
    got = inbox.got()
    assert not [g for g in got if g[0] != ESTOP], got
    assert not [g for g in got if g[1] != "SampleKind.PUT"], got  # the delete


@BOTH
def test_the_ground_station_still_cannot_put_on_the_estop_key(
    router_name: str, request: pytest.FixtureRequest
) -> None:
    """The ground station's puts on operator/estop (and control/command) reach nothing. Ordering:
    its liveliness query, answered by the router, follows its puts on its link, so once the answer
    is back the router has handled them; the operator's marker after that, forwarded on the same
    link to the vehicle, then arrives after anything the router let through. The old config: the
    operator's marker never arrived."""
    router: Router = request.getfixturevalue(router_name)
    inbox = Inbox()
    with (
        _vehicle_session(router) as vehicle,
        _ground_session(router, "groundstation") as ground,
        _ground_session(router, "operator") as operator,
    ):
        for key in (ESTOP, key_for(VID, "control/command")):
            vehicle.declare_subscriber(key, inbox)
        assert _estop_arrives(operator, inbox, b'{"route": "up"}'), "the operator's e-stop never arrived"
        for key in (ESTOP, key_for(VID, "control/command")):
            ground.put(key, json.dumps({"action": "engage", "from": "groundstation"}).encode())
        list(ground.liveliness().get(f"ugv/{VID}/health/*", timeout=5.0))  # the router's answer
        operator.put(ESTOP, b'{"marker": true}')
        assert wait_for(lambda: inbox.has(b'{"marker": true}'), 10.0), "the marker never arrived"
        time.sleep(0.2)
    assert not [g for g in inbox.got() if b"groundstation" in g[2]], inbox.got()


@BOTH
def test_the_operator_reads_nothing_but_the_vehicles_status(
    router_name: str, request: pytest.FixtureRequest
) -> None:
    """Subscribed to control/command, vehicle/pose and ugv/**, the operator receives none of the
    vehicle's puts there; only its vehicle/status subscription does, status put after them (same
    links: vehicle to router, router to operator). The old config: no status either."""
    router: Router = request.getfixturevalue(router_name)
    status_inbox, other_inbox = Inbox(), Inbox()
    with _vehicle_session(router) as vehicle, _ground_session(router, "operator") as operator:
        operator.declare_subscriber(STATUS, status_inbox)
        for key in (key_for(VID, "control/command"), key_for(VID, "vehicle/pose"), "ugv/**"):
            operator.declare_subscriber(key, other_inbox)

        def status_after_the_others(n: int) -> Callable[[], bool]:
            def sent() -> bool:
                vehicle.put(key_for(VID, "control/command"), b'{"from": "vehicle"}')
                vehicle.put(key_for(VID, "vehicle/pose"), b'{"from": "vehicle"}')
                vehicle.put(STATUS, b'{"status": %d}' % n)
                return status_inbox.has(b'{"status": %d}' % n)

            return sent

        assert wait_for(status_after_the_others(1), 10.0, 0.05), "no vehicle/status reached the operator"
        assert wait_for(status_after_the_others(2), 10.0, 0.05)
        time.sleep(0.2)
    assert not [g for g in other_inbox.got() if g[0] != STATUS], other_inbox.got()


def test_ugv_secrets_issues_the_operators_credentials(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """`ugv secrets` writes operator.credentials (mode 600, its line in the router's dictionary)
    beside groundstation.credentials and names it with the CA. The old one: no such file."""
    from runtime.bus.auth import read_credentials, read_dictionary

    assert main(["secrets", str(tmp_path), "--host", "127.0.0.1"]) == 0
    operator = tmp_path / "operator.credentials"
    assert operator.stat().st_mode & 0o777 == 0o600
    user, password = read_credentials(operator)
    assert user == "operator" and read_dictionary(tmp_path / "users.txt")["operator"] == password
    out = capsys.readouterr().out
    assert f"operator's e-stop (ugv estop): {tmp_path / 'ca.pem'}, {operator}" in out
