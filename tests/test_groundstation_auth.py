"""The vehicle router's access control, user/password auth and TLS, on loopback.

The router is the shipped deploy/zenoh/vehicle-router.json5 (its access-control block as shipped)
with secrets generated for the test (runtime.groundstation.pki) and free ports; the ground
station connects with the shipped deploy/zenoh/groundstation.json5 over TLS.
"""

from __future__ import annotations

import json
import threading
import time

import pytest

from runtime.bus.auth import apply_auth, read_credentials, read_dictionary
from runtime.bus.router import open_router
from runtime.bus.session import BusError, load_config, open_loaded
from runtime.demo import DEPLOY, free_port
from runtime.errors import ConfigError
from runtime.groundstation.connect import GroundLink
from runtime.groundstation.pki import make_secrets, write_secured_router


@pytest.fixture(scope="module")
def secured(tmp_path_factory):
    out = tmp_path_factory.mktemp("pki")
    secrets = make_secrets(out / "secrets")
    tcp, tls = f"tcp/127.0.0.1:{free_port()}", f"tls/127.0.0.1:{free_port()}"
    shipped = DEPLOY / "zenoh" / "vehicle-router.json5"
    cfg = write_secured_router(shipped, secrets, [tcp, tls], out / "router.json5")
    with open_router([tcp, tls], config=cfg):
        yield secrets, tcp, tls


def _vehicle_session(tcp: str, credentials):
    cfg = load_config(DEPLOY / "zenoh" / "node.json5", connect=[tcp])
    return open_loaded(apply_auth(cfg, credentials=credentials))


def _wait(cond, timeout_s: float = 5.0) -> bool:
    end = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > end:
            return False
        time.sleep(0.01)
    return True


def test_ground_station_reads_but_cannot_put_on_control(secured):
    secrets, tcp, tls = secured
    link = GroundLink(connect=(tls,), credentials=secrets.groundstation, tls_ca=secrets.ca)
    at_vehicle: list[tuple[str, bytes]] = []
    at_ground: list[tuple[str, bytes]] = []
    tokens: list[str] = []
    lock = threading.Lock()

    def keep(into):
        def cb(sample):
            with lock:
                into.append((str(sample.key_expr), sample.payload.to_bytes()))

        return cb

    with (
        _vehicle_session(tcp, secrets.vehicle) as controller,
        _vehicle_session(tcp, secrets.vehicle) as can_driver,
        link.open() as ground,
    ):
        can_driver.declare_subscriber("ugv/ugv1/**", keep(at_vehicle))
        ground.declare_subscriber("ugv/**", keep(at_ground))
        ground.liveliness().declare_subscriber(
            "ugv/*/health/*", lambda s: tokens.append(str(s.key_expr)), history=True
        )
        token = controller.liveliness().declare_token("ugv/ugv1/health/controller")
        pub = controller.declare_publisher("ugv/ugv1/control/command")
        # The vehicle's own traffic reaches both the vehicle and the ground station.
        assert _wait(lambda: (pub.put(b'{"n": 1}'), bool(pub.matching_status.matching))[1])

        def at_the_ground() -> bool:
            # Matching may be the vehicle's direct link alone while the ground's subscription still
            # travels the router: keep the traffic coming until it arrives (a full run missed it)
            pub.put(b'{"n": 1}')
            with lock:
                return any(k == "ugv/ugv1/control/command" for k, _ in at_ground)

        assert _wait(at_the_ground)
        assert _wait(lambda: "ugv/ugv1/health/controller" in tokens)
        # The ground station's puts go nowhere: on the control key, and on any other.
        ground.put("ugv/ugv1/control/command", b'{"from": "ground"}')
        ground.put("ugv/ugv1/vehicle/pose", b'{"from": "ground"}')
        # A marker sent by the vehicle after the ground's puts: once it is in, the refused puts
        # would have been in too (plus a margin: they travel another link).
        controller.put("ugv/ugv1/control/command", b'{"marker": true}')
        assert _wait(lambda: any(d == b'{"marker": true}' for _, d in at_vehicle))
        time.sleep(0.3)
        with lock:
            assert not [d for _, d in at_vehicle if b"ground" in d]
        token.undeclare()


def _quick(cfg):
    """A refused node or client gives up after 1 s instead of the shipped 3 s (keeps the test short)."""
    cfg.insert_json5("connect/timeout_ms", '{"router": -1, "peer": 1000, "client": 1000}')
    return cfg


def _wrong_credentials(tmp_path):
    """The vehicle's user with a wrong password, in a file apply_auth accepts (mode 600)."""
    wrong = tmp_path / "wrong.credentials"
    wrong.write_text("vehicle:not-the-password\n")
    wrong.chmod(0o600)
    return wrong


def test_clients_without_the_credentials_cannot_connect(secured, tmp_path):
    secrets, tcp, tls = secured
    node = DEPLOY / "zenoh" / "node.json5"
    with pytest.raises(BusError):
        open_loaded(_quick(load_config(node, connect=[tcp])))  # no credentials at all
    wrong = _wrong_credentials(tmp_path)
    with pytest.raises(BusError):
        open_loaded(_quick(apply_auth(load_config(node, connect=[tcp]), credentials=wrong)))
    # The ground station's own credentials over TLS, trusting another CA than the router's.
    other = make_secrets(tmp_path / "other")
    link = GroundLink(connect=(tls,), credentials=secrets.groundstation, tls_ca=other.ca)
    with pytest.raises(BusError):
        open_loaded(_quick(link.load()))
    # And the right ones do connect (the negative results above are not a dead router).
    with _vehicle_session(tcp, secrets.vehicle):
        pass


def test_nodes_link_to_each_other_only_with_the_vehicle_credentials(secured, tmp_path):
    """The nodes are peers linked directly (deploy/zenoh/node.json5); a node's own listener
    checks the vehicle's credentials too, so the router's auth cannot be bypassed through it."""
    secrets, tcp, _ = secured
    node_port = f"tcp/127.0.0.1:{free_port()}"
    cfg = load_config(DEPLOY / "zenoh" / "node.json5", connect=[tcp], listen=[node_port])
    with (
        open_loaded(apply_auth(cfg, credentials=secrets.vehicle)) as node,
        _vehicle_session(tcp, secrets.vehicle) as other,
    ):
        assert _wait(lambda: str(other.info.zid()) in {str(z) for z in node.info.peers_zid()})
        # Straight to the node's listener, not through the router: no credentials, then wrong ones.
        for creds in (None, _wrong_credentials(tmp_path)):
            direct = load_config(DEPLOY / "zenoh" / "client.json5", connect=[node_port])
            if creds is not None:
                apply_auth(direct, credentials=creds)
            with pytest.raises(BusError):
                open_loaded(_quick(direct))
        # The vehicle's credentials do link straight to it (the refusals above are not a dead port).
        direct = load_config(DEPLOY / "zenoh" / "client.json5", connect=[node_port])
        with open_loaded(_quick(apply_auth(direct, credentials=secrets.vehicle))) as s:
            linked = {str(z) for z in s.info.peers_zid()} | {str(z) for z in s.info.routers_zid()}
            assert str(node.info.zid()) in linked


def _open_together(tcp: str, credentials, n: int) -> list:
    """n vehicle sessions opened at the same moment, one thread each."""
    sessions: list = [None] * n

    def open_node(i: int) -> None:
        sessions[i] = _vehicle_session(tcp, credentials)

    threads = [threading.Thread(target=open_node, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return sessions


def _meshed(sessions: list) -> bool:
    zids = {str(s.info.zid()) for s in sessions}
    return all(zids - {str(s.info.zid())} <= {str(z) for z in s.info.peers_zid()} for s in sessions)


def test_nodes_started_together_with_credentials_form_a_full_mesh(secured):
    """Seven nodes opening their sessions at once, with auth on: every pair linked. With both ends
    of a pair dialling each other (gossip's "always"), 2 of 8 such rounds left a pair unlinked."""
    secrets, tcp, _ = secured
    for _ in range(4):
        sessions = _open_together(tcp, secrets.vehicle, 7)
        try:
            assert _wait(lambda s=sessions: _meshed(s), 5.0)
        finally:
            for s in sessions:
                s.close()


def test_a_node_authenticates_with_its_deployment_credentials(secured):
    from runtime.nodes.settings import Deployment, NodeContext

    secrets, tcp, _ = secured
    dep = Deployment.model_validate(
        {"zenoh": {"config": str(DEPLOY / "zenoh" / "node.json5"), "credentials": str(secrets.vehicle)}}
    )
    ctx = NodeContext("tracker", dep, "ugv1", [tcp], threading.Event())
    with ctx.open_session() as session:
        assert list(session.info.routers_zid())


def test_credentials_files_are_checked(tmp_path):
    f = tmp_path / "c"
    f.write_text("user:pw\n")
    f.chmod(0o644)
    cfg = load_config(DEPLOY / "zenoh" / "node.json5")
    with pytest.raises(ConfigError, match="chmod 600"):
        apply_auth(cfg, credentials=f)
    f.chmod(0o600)
    assert read_credentials(f) == ("user", "pw")
    f.write_text("no colon\n")
    with pytest.raises(ConfigError, match="user:password"):
        read_credentials(f)
    f.write_bytes(b"\xff\xfe:\x00\n")  # a UnicodeDecodeError traceback, also out of `ugv monitor`
    with pytest.raises(ConfigError, match="is not UTF-8 text"):
        read_credentials(f)


# -- the dictionary format: one reader, as zenoh reads it ----------------------------------------


def _zenoh_reads(dictionary) -> bool:
    """Whether zenoh opens a session with `dictionary` as its usrpwd dictionary (a router on a
    loopback port of the OS's pick, multicast off)."""
    import zenoh

    from runtime.bus.session import loopback_config

    cfg = loopback_config("router", listen=["tcp/127.0.0.1:0"])
    cfg["transport"]["auth"] = {"usrpwd": {"dictionary_file": str(dictionary)}}
    try:
        zenoh.open(zenoh.Config.from_json5(json.dumps(cfg))).close()
    except zenoh.ZError:
        return False
    return True


# Lines zenoh 1.x takes or refuses: its trim is Rust's (Unicode White_Space: U+0085 and U+00A0 in,
# U+001C out, which Python's str.strip() also strips), its lines split at '\n' only (a lone '\r'
# stays inside a password, where read_text's universal newlines split the line)
DICTIONARY_TEXTS = [
    "vehicle:secret\n",
    " vehicle : secret \n",
    " vehicle : secret \n\nother:x",
    "vehicle:secret\r\n",
    "vehicle:se:cret\n",
    "vehicle:se\rcret\n",
    "\x1c:x\nvehicle:secret\n",
    "\x85:x\nvehicle:secret\n",
    "\xa0vehicle\xa0:\xa0secret\n",
    "# users\nvehicle:secret\n",
    "vehicle:secret\n# end\n",
    "vehicle\n",
    "vehicle:\n",
    ":x\n",
]


@pytest.mark.parametrize("text", DICTIONARY_TEXTS)
def test_the_dictionary_reads_as_zenoh_reads_it(tmp_path, text: str) -> None:
    """read_dictionary refuses exactly what zenoh refuses. (Moved from test_preflight with its
    reader; the \\x1c and the lone \\r lines are new: the preflight's reader refused them.)"""
    dictionary = tmp_path / "users.txt"
    dictionary.write_bytes(text.encode())
    try:
        users = read_dictionary(dictionary)
    except ConfigError:
        users = None
    assert (users is not None) is _zenoh_reads(dictionary)
    if users is not None:
        assert users["vehicle"] in ("secret", "se:cret", "se\rcret")


@pytest.mark.parametrize("text", DICTIONARY_TEXTS)
def test_a_credentials_file_is_read_as_zenoh_reads_it_as_a_dictionary(tmp_path, text: str) -> None:
    """A peer's credentials file is its own dictionary (apply_auth): read_credentials accepted a `#`
    comment line, which zenoh refuses there (the node's session did not open), and kept the spaces
    around user and password, which zenoh trims in the dictionary (two nodes then never linked:
    test_nodes_with_a_padded_credentials_line_link). It accepts a file zenoh reads, of one line,
    and gives what zenoh's dictionary holds."""
    cred = tmp_path / "vehicle.credentials"
    cred.write_bytes(text.encode())
    try:
        got = read_credentials(cred)
    except ConfigError as exc:
        got = None
        assert str(cred) in str(exc)
        if text.startswith("#") or "\n#" in text:
            line = text.count("\n", 0, text.index("#")) + 1
            assert f"line {line} is not `user:password` (a # comment is no such line" in str(exc)
    if not _zenoh_reads(cred):
        assert got is None
    elif got is not None:
        assert read_dictionary(cred) == dict([got])
    else:  # zenoh reads it: refused only for more than one user
        assert len(read_dictionary(cred)) > 1


def test_nodes_with_a_padded_credentials_line_link(tmp_path) -> None:
    """` vehicle : secret `: zenoh's dictionary holds vehicle/secret, and the node presented
    'vehicle '/' secret': two such peers never linked (none of 30 samples put in 3 s arrived)."""
    cred = tmp_path / "vehicle.credentials"
    cred.write_text(" vehicle : secret \n")
    cred.chmod(0o600)
    from runtime.bus.session import loopback_config

    at = f"tcp/127.0.0.1:{free_port()}"
    listener = apply_auth(load_config(loopback_config("peer", listen=[at])), credentials=cred)
    dialer = apply_auth(load_config(loopback_config("peer", connect=[at])), credentials=cred)
    got: list[bytes] = []
    with open_loaded(listener) as a, open_loaded(dialer) as b:
        a.declare_subscriber("loose/auth", lambda s: got.append(s.payload.to_bytes()))

        def delivered() -> bool:
            b.put("loose/auth", b"x")
            time.sleep(0.05)
            return bool(got)

        assert _wait(delivered, 3.0), "the two nodes never linked"


def test_ugv_secrets_writes_files_zenoh_reads(tmp_path) -> None:
    """`ugv secrets`' dictionary and credentials files, read as zenoh reads them: every user's
    login in the dictionary (passwords of token_urlsafe's alphabet: no ':' nor whitespace)."""
    secrets = make_secrets(tmp_path)
    users = read_dictionary(secrets.users)
    assert sorted(users) == ["groundstation", "operator", "vehicle"] and _zenoh_reads(secrets.users)
    for cred in (secrets.vehicle, secrets.groundstation, secrets.operator):
        user, password = read_credentials(cred)
        assert users[user] == password and _zenoh_reads(cred)
