"""`ugv launch FILE --check`: the preflight's checks on the shipped launch files and on broken ones.

What it reads of this computer (the clock, ports, the CAN interface, permissions) goes through
`Probes`: each test gives its own, so the results do not depend on the machine. Nothing starts.
"""

from __future__ import annotations

import dataclasses
import errno
import functools
import grp
import json
import os
import pwd
import shutil
import socket
import stat
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from runtime.bus.session import BusError, loopback_config, open_session
from runtime.cli import main
from runtime.demo import free_port
from runtime.drivers.can.netif import ARPHRD_CAN, NetInterface, read_net_interface
from runtime.groundstation.pki import Secrets, make_secrets, write_secured_router
from runtime.launch.preflight import Check, Probes, preflight, serial_access_fix
from runtime.launch.spec import load_launch

DEPLOY = Path(__file__).resolve().parents[1] / "deploy"
SIM, VEHICLE = DEPLOY / "launch" / "sim.toml", DEPLOY / "launch" / "vehicle.toml"

# A computer ready to launch: set and synchronised clock, free ports, can0 up (a CAN interface),
# real-time allowed, a serial device (where there is one) open to this user.
READY = Probes(
    now=time.time,
    ntp_synchronized=lambda: True,
    bind_error=lambda kind, host, port: None,
    unix_in_use=lambda path: False,
    net_interface=lambda channel: NetInterface("up", ARPHRD_CAN),
    has_af_can=lambda: True,
    realtime_allowed=lambda priority: True,
    writable=lambda path: True,
    creation_error=lambda path: None,
    device_read_write=lambda device: True,
)


def by_name(checks: list[Check], name: str) -> list[Check]:
    found = [c for c in checks if c.name == name]
    assert found, f"no check {name!r} among {[c.name for c in checks]}"
    return found


def test_the_virtual_bench_is_ready_on_a_ready_computer() -> None:
    checks = preflight(load_launch(SIM), READY)
    assert [c for c in checks if c.status != "ok"] == []
    for node in ("world", "ecu", "drone", "mavlink", "perception", "tracker", "controller", "can_driver"):
        assert by_name(checks, f"{node}: config")[0].status == "ok"
    assert "tracker.toml" in by_name(checks, "controller: config")[0].detail
    assert "scenario" in by_name(checks, "world: config")[0].detail
    assert "multicast scouting off" in by_name(checks, "nodes: zenoh")[0].detail
    assert by_name(checks, "can_driver: bus")[0].detail.startswith("socketcand")  # the simulated bus


@pytest.mark.parametrize(
    ("state", "status", "says"),
    [(None, "fail", "no such interface"), ("down", "fail", "ip link set can0 up"), ("up", "ok", "can0: up")],
)
def test_the_vehicles_can_interface_must_exist_and_be_up(state: str | None, status: str, says: str) -> None:
    interface = None if state is None else NetInterface(state, ARPHRD_CAN)
    probes = dataclasses.replace(READY, net_interface=lambda channel: interface)
    (bus,) = by_name(preflight(load_launch(VEHICLE), probes), "can_driver: bus")
    assert bus.status == status and says in bus.detail


def test_a_kernel_without_af_can_fails_the_socketcan_bus() -> None:
    probes = dataclasses.replace(READY, has_af_can=lambda: False)
    (bus,) = by_name(preflight(load_launch(VEHICLE), probes), "can_driver: bus")
    assert bus.status == "fail" and "AF_CAN" in bus.detail


@pytest.mark.parametrize(
    ("now", "synced", "status", "says"),
    [
        (0.0, True, "fail", "never set"),  # a computer without a real-time clock, booted at the epoch
        (time.time(), False, "warn", "not synchronised"),
        (time.time(), None, "warn", "unknown"),
        (time.time(), True, "ok", "synchronised"),
    ],
)
def test_the_clock_is_set_and_synchronised(now: float, synced: bool | None, status: str, says: str) -> None:
    probes = dataclasses.replace(READY, now=lambda: now, ntp_synchronized=lambda: synced)
    (clock,) = by_name(preflight(load_launch(SIM), probes), "clock")
    assert clock.status == status and says in clock.detail


def test_a_router_port_in_use_fails() -> None:
    probes = dataclasses.replace(
        READY, bind_error=lambda kind, host, port: "in use" if port == 7448 else None
    )
    listens = by_name(preflight(load_launch(VEHICLE), probes), "router: listen")
    assert [c.status for c in listens] == ["ok", "fail"] and "in use" in listens[1].detail


def test_missing_permissions_warn_or_fail() -> None:
    probes = dataclasses.replace(READY, realtime_allowed=lambda priority: False, writable=lambda path: False)
    checks = preflight(load_launch(VEHICLE), probes)
    assert by_name(checks, "realtime")[0].status == "warn"  # the nodes run, on the default scheduler
    assert by_name(checks, "perception: cpu latency")[0].status == "warn"
    assert by_name(checks, "logs")[0].status == "fail"


def test_files_the_router_and_the_nodes_name_must_exist() -> None:
    """The shipped vehicle launch names /etc/ugv/zenoh/... (TLS, passwords, credentials): where they
    are not installed, each is a failure naming the file, not a router that keeps restarting."""
    if Path("/etc/ugv/zenoh").exists():
        pytest.skip("this computer has /etc/ugv/zenoh installed")
    checks = preflight(load_launch(VEHICLE), READY)
    (router,) = by_name(checks, "router: zenoh")
    assert router.status == "fail" and "/etc/ugv/zenoh/router.pem" in router.detail
    (cred,) = by_name(checks, "nodes: credentials")  # once, though five nodes name it
    assert cred.status == "fail" and "vehicle.credentials" in cred.detail


def write_launch(tmp_path: Path, node: str, config: Path) -> Path:
    path = tmp_path / "launch.toml"
    path.write_text(f'[[process]]\nname = "{node}"\nnode = "{node}"\nconfig = "{config}"\n')
    return path


def launched(tmp_path: Path, node: str, config: Path) -> list[Check]:
    """The preflight of a launch of one node on `config`, on a ready computer."""
    return preflight(load_launch(write_launch(tmp_path, node, config)), READY)


def deployment(
    tmp_path: Path,
    extra: str = "",
    tracker: Path = DEPLOY / "tracker.toml",
    zenoh: Path = DEPLOY / "zenoh" / "node.json5",
    credentials: Path | None = None,
    scenario: Path = DEPLOY / "scenarios" / "paper.toml",
) -> Path:
    """A deployment file in tmp_path naming the shipped files (or these) absolutely, plus `extra`."""
    path = tmp_path / "deployment.toml"
    dbc = DEPLOY / "can" / "ugv.dbc"
    cred = f'credentials = "{credentials}"\n' if credentials else ""
    path.write_text(
        f'tracker = "{tracker}"\n[zenoh]\nconfig = "{zenoh}"\n{cred}[can]\ndbc = "{dbc}"\n'
        f'[sim]\nscenario = "{scenario}"\n{extra}'
    )
    return path


def test_a_bad_field_fails_naming_the_file_and_the_field(tmp_path: Path) -> None:
    config = deployment(tmp_path, "[control]\nprediction_timeout_s = 5.0\n")
    (check,) = by_name(
        preflight(load_launch(write_launch(tmp_path, "controller", config)), READY), "controller: config"
    )
    assert check.status == "fail"
    assert str(config) in check.detail and "prediction_timeout_s" in check.detail


def test_a_vehicle_the_dbc_cannot_carry_fails(tmp_path: Path) -> None:
    """Steering limits beyond the command frame's range: the controller node refuses them at its
    start (check_vehicle_fits_can); the preflight says so before."""
    vehicle = tmp_path / "vehicle.toml"
    vehicle.write_text(
        (DEPLOY / "vehicle" / "ugv.toml").read_text().replace("max_angle = 0.5", "max_angle = 0.65")
    )
    tracker = tmp_path / "tracker.toml"
    text = (DEPLOY / "tracker.toml").read_text()
    assert 'vehicle_file = "vehicle/ugv.toml"' in text
    tracker.write_text(text.replace('vehicle_file = "vehicle/ugv.toml"', f'vehicle_file = "{vehicle}"'))
    config = deployment(tmp_path, tracker=tracker)
    (check,) = by_name(launched(tmp_path, "controller", config), "controller: config")
    assert check.status == "fail" and "steering.max_angle" in check.detail and "SteerFront" in check.detail
    # The tracker node plans nothing on the CAN frame: the same files load for it.
    assert by_name(launched(tmp_path, "tracker", config), "tracker: config")[0].status == "ok"


def test_a_zenoh_config_with_multicast_scouting_on_fails(tmp_path: Path) -> None:
    node = (DEPLOY / "zenoh" / "node.json5").read_text()
    assert "multicast: { enabled: false }" in node
    bad = tmp_path / "node.json5"
    bad.write_text(node.replace("multicast: { enabled: false }", "multicast: { enabled: true }"))
    config = deployment(tmp_path, zenoh=bad)
    (check,) = by_name(
        preflight(load_launch(write_launch(tmp_path, "tracker", config)), READY), "nodes: zenoh"
    )
    assert check.status == "fail" and "multicast scouting is enabled" in check.detail


def test_the_command_exits_1_on_a_failure_and_starts_nothing(tmp_path: Path, capsys) -> None:
    config = deployment(tmp_path, "[control]\nprediction_timeout_s = 5.0\n")
    assert main(["launch", str(write_launch(tmp_path, "controller", config)), "--check"]) == 1
    out = capsys.readouterr().out
    assert "preflight" in out and "not ready to launch" in out


# -- the launch as the launcher starts it -------------------------------------------------------


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


ROUTER_JSON5 = DEPLOY / "zenoh" / "router.json5"
PEM = "-----BEGIN PRIVATE KEY-----\nAAAA\n-----END PRIVATE KEY-----\n"  # the shape zenoh reads, no key


@pytest.mark.parametrize(
    "router",
    [
        'listen = "tcp/0.0.0.0:7447"\n',  # no config: the launcher's loopback router on these endpoints
        f'config = "{ROUTER_JSON5}"\nextra_listen = ["tcp/0.0.0.0:7448"]\n',  # --listen replaces the file's
    ],
)
def test_a_router_listening_on_every_interface_fails(tmp_path: Path, router: str) -> None:
    """The router refuses endpoints on every interface (check_config) in the list the launcher
    passes as --listen; the preflight checked the file's own list, or nothing without a file."""
    spec = load_launch(write(tmp_path / "launch.toml", f"[router]\n{router}"))
    (zenoh,) = by_name(preflight(spec, READY), "router: zenoh")
    assert zenoh.status == "fail" and "every interface" in zenoh.detail


def test_a_router_config_without_listen_endpoints_takes_the_launchs(tmp_path: Path) -> None:
    """The launcher always passes --listen, which replaces the file's list: a router file without
    one is a working router (router.json5 without its listen section)."""
    text = ROUTER_JSON5.read_text()
    start = text.index("  listen: {")
    end = text.index("},", start) + 2
    config = write(tmp_path / "router.json5", text[:start] + text[end:])
    spec = load_launch(write(tmp_path / "launch.toml", f'[router]\nconfig = "{config}"\n'))
    (zenoh,) = by_name(preflight(spec, READY), "router: zenoh")
    assert zenoh.status == "ok", zenoh.detail


def test_the_router_endpoint_and_log_dir_given_are_the_ones_checked(tmp_path: Path) -> None:
    """`ugv launch FILE --router EP --log-dir DIR` runs the router on EP and logs to DIR, not the
    file's: those are what the preflight checks."""
    probed: list[tuple[str, int]] = []

    def bind_error(kind: str, host: str, port: int) -> str | None:
        probed.append((host, port))
        return None

    probes = dataclasses.replace(READY, bind_error=bind_error, writable=lambda path: path != tmp_path)
    checks = preflight(
        load_launch(SIM), probes, router_endpoint="tcp/127.0.0.1:7450", log_dir=tmp_path / "logs"
    )
    # The router's port given, not the file's 7447; then the simulated CAN bus's and the telemetry's
    assert probed == [("127.0.0.1", 7450), ("127.0.0.1", 29536), ("127.0.0.1", 14550)]
    assert by_name(checks, "router: listen")[0].detail == "tcp/127.0.0.1:7450"
    (logs,) = by_name(checks, "logs")
    assert logs.status == "fail" and str(tmp_path / "logs") in logs.detail


@pytest.mark.parametrize(
    ("text", "mode", "status", "says"),
    [
        ("vehicle:secret\n", 0o600, "ok", "private"),
        ("vehicle:secret\n", 0o644, "fail", "readable by group/others"),  # `ugv node` refuses it
        ("vehicle secret\n", 0o600, "fail", "user:password"),  # not a user:password line
    ],
)
def test_a_credentials_file_the_nodes_refuse_fails(
    tmp_path: Path, text: str, mode: int, status: str, says: str
) -> None:
    cred = write(tmp_path / "vehicle.credentials", text)
    cred.chmod(mode)
    (row,) = by_name(
        launched(tmp_path, "tracker", deployment(tmp_path, credentials=cred)), "nodes: credentials"
    )
    assert row.status == status and says in row.detail, row.detail


def test_a_raw_command_whose_program_is_missing_fails(tmp_path: Path) -> None:
    """The launcher retries a process it cannot start, then ends the launch if it is required:
    the preflight said nothing of raw commands."""
    spec = load_launch(
        write(
            tmp_path / "launch.toml",
            '[[process]]\nname = "bus"\ncommand = ["{python}", "-m", "runtime.drivers.can.simbus"]\n'
            f'[[process]]\nname = "gone"\ncommand = ["{tmp_path}/no-such-program"]\n'
            '[[process]]\nname = "extra"\ncommand = ["no-such-program-on-path"]\nrequired = false\n',
        )
    )
    checks = preflight(spec, READY)
    assert by_name(checks, "bus: command")[0].status == "ok"
    (gone,) = by_name(checks, "gone: command")
    assert gone.status == "fail" and "no-such-program" in gone.detail
    (extra,) = by_name(checks, "extra: command")  # the launch runs on without it
    assert extra.status == "warn" and "required = false" in extra.detail


def test_a_node_process_without_config_fails(tmp_path: Path) -> None:
    """`ugv node` requires --config: such a process exits at once, every restart."""
    config = deployment(tmp_path)
    spec = load_launch(
        write(
            tmp_path / "launch.toml",
            '[[process]]\nname = "tracker"\nnode = "tracker"\n'
            f'[[process]]\nname = "given"\nnode = "tracker"\nargs = ["--config", "{config}"]\n',
        )
    )
    checks = preflight(spec, READY)
    (row,) = by_name(checks, "tracker: config")
    assert row.status == "fail" and "--config" in row.detail
    assert by_name(checks, "given: config")[0].status == "ok"  # its own --config: the node runs


@pytest.mark.parametrize("missing", ["scenario", "vehicle"])
def test_the_ecu_loads_its_vehicle_and_scenario(tmp_path: Path, missing: str) -> None:
    """The simulated ECU loads the vehicle file (through the tracker file) and the scenario at its
    start (runtime/nodes/ecu.py): the preflight checked only its DBC."""
    tracker, scenario = DEPLOY / "tracker.toml", DEPLOY / "scenarios" / "paper.toml"
    if missing == "vehicle":
        text = tracker.read_text().replace('vehicle_file = "vehicle/ugv.toml"', 'vehicle_file = "none.toml"')
        tracker = write(tmp_path / "tracker.toml", text)
    else:
        scenario = tmp_path / "none.toml"
    (row,) = by_name(
        launched(tmp_path, "ecu", deployment(tmp_path, tracker=tracker, scenario=scenario)), "ecu: config"
    )
    assert row.status == "fail" and "none.toml: no such file" in row.detail


def test_the_can_driver_loads_the_vehicle_file_it_clamps_commands_into(tmp_path: Path) -> None:
    """The CAN driver loads the vehicle file (through the tracker file) at its start since session
    21 (its limits, runtime/drivers/can/limits.py): the preflight called its config ok without it."""
    text = (DEPLOY / "tracker.toml").read_text()
    tracker = write(
        tmp_path / "tracker.toml",
        text.replace('vehicle_file = "vehicle/ugv.toml"', 'vehicle_file = "none.toml"'),
    )
    (row,) = by_name(
        launched(tmp_path, "can_driver", deployment(tmp_path, tracker=tracker)), "can_driver: config"
    )
    assert row.status == "fail" and "none.toml: no such file" in row.detail
    (tmp_path / "good").mkdir()
    (good,) = by_name(
        launched(tmp_path / "good", "can_driver", deployment(tmp_path / "good")), "can_driver: config"
    )
    assert good.status == "ok" and "vehicle" in good.detail and "ugv.toml" in good.detail


def test_a_recorded_track_the_world_cannot_read_fails(tmp_path: Path) -> None:
    """A scenario replaying a CSV track loads without reading it; the world reads it when it builds
    the world at its start, and exits."""
    text = (DEPLOY / "scenarios" / "paper.toml").read_text()
    track = text.index("[track]")
    end = text.index("\n[", track + 1)
    scenario = write(
        tmp_path / "scenario.toml", text[:track] + '[track]\nkind = "csv"\npath = "gone.csv"\n' + text[end:]
    )
    checks = launched(tmp_path, "world", deployment(tmp_path, scenario=scenario))
    (row,) = by_name(checks, "world: config")
    assert row.status == "fail" and "gone.csv" in row.detail


def test_listen_endpoints_are_checked_by_their_protocol(tmp_path: Path) -> None:
    """udp binds a UDP port, unixsock-stream a path, an endpoint may carry zenoh's #config: the
    preflight bound TCP for every one and refused the rest as malformed."""
    probed: list[tuple[str, str, int]] = []

    def bind_error(kind: str, host: str, port: int) -> str | None:
        probed.append((kind, host, port))
        return None

    free, taken = tmp_path / "free.sock", tmp_path / "taken.sock"
    extra = [
        "udp/127.0.0.1:7449",
        f"unixsock-stream/{free}",
        f"unixsock-stream/{taken}",
        "tcp/[::1]:7450#iface=lo",
    ]
    spec = load_launch(
        write(tmp_path / "launch.toml", f"[router]\nextra_listen = {extra!r}\n".replace("'", '"'))
    )
    probes = dataclasses.replace(READY, bind_error=bind_error, unix_in_use=Probes().unix_in_use)
    with socket.socket(socket.AF_UNIX) as listener:
        listener.bind(str(taken))
        listener.listen()
        rows = by_name(preflight(spec, probes), "router: listen")
    assert probed == [("tcp", "127.0.0.1", 7447), ("udp", "127.0.0.1", 7449), ("tcp", "::1", 7450)]
    assert [r.status for r in rows] == ["ok", "ok", "ok", "fail", "ok"], rows
    assert "in use" in rows[3].detail


def test_the_routers_own_listen_must_be_one_the_launcher_can_wait_for(tmp_path: Path) -> None:
    """The launcher waits for its router with a TCP connect to [router].listen: on udp it waits
    10 s and fails the launch."""
    spec = load_launch(write(tmp_path / "launch.toml", '[router]\nlisten = "udp/127.0.0.1:7447"\n'))
    (row,) = by_name(preflight(spec, READY), "router: listen")
    assert row.status == "fail" and "TCP" in row.detail


def router_config(tmp_path: Path, tls: str, listen: str) -> Path:
    """router.json5 with a TLS section and these listen endpoints."""
    text = ROUTER_JSON5.read_text()
    text = text.replace('endpoints: ["tcp/127.0.0.1:7447"]', f"endpoints: {listen}")
    text = text.replace("link: {", f"link: {{\n      tls: {{ {tls} }},", 1)
    assert "tls: {" in text
    return write(tmp_path / "router.json5", text)


def test_tls_files_are_checked_for_tls_links_and_must_be_pem(tmp_path: Path) -> None:
    """zenoh opens the TLS certificate and key when it creates a tls listener (a file that is no
    PEM fails the router's open, and the launch with it), and not at all without one."""
    key = write(tmp_path / "router.key", PEM)
    garbage = write(tmp_path / "router.pem", "not a certificate\n")
    tls = f'listen_certificate: "{garbage}", listen_private_key: "{key}"'

    def zenoh_row(config: Path, extra: str = "") -> Check:
        spec = load_launch(write(tmp_path / "launch.toml", f'[router]\nconfig = "{config}"\n{extra}'))
        return by_name(preflight(spec, READY), "router: zenoh")[0]

    with_tls = zenoh_row(router_config(tmp_path, tls, "[]"), 'extra_listen = ["tls/127.0.0.1:7448"]\n')
    assert (
        with_tls.status == "fail" and "not PEM" in with_tls.detail and "listen_certificate" in with_tls.detail
    )
    missing = f'listen_certificate: "{tmp_path}/gone.pem", listen_private_key: "{tmp_path}/gone.key"'
    tcp_only = zenoh_row(router_config(tmp_path, missing, '["tcp/127.0.0.1:7447"]'))
    assert tcp_only.status == "ok", tcp_only.detail  # no tls listener: zenoh never opens them
    spec = load_launch(write(tmp_path / "launch.toml", '[router]\nextra_listen = ["tls/127.0.0.1:7448"]\n'))
    (bare,) = by_name(preflight(spec, READY), "router: zenoh")  # the loopback router has no certificate
    assert bare.status == "fail" and "listen_certificate not set" in bare.detail


def test_a_file_many_nodes_share_fails_in_full_once(tmp_path: Path) -> None:
    """The sim launch's eight nodes read one deployment file: a bad field there is written out once
    and the other rows point at it, each still failing."""
    config = deployment(tmp_path, "[control]\npose_timeout_s = 9.0\n")
    text = SIM.read_text().replace("../config/sim.toml", str(config))
    checks = preflight(load_launch(write(tmp_path / "sim.toml", text)), READY)
    rows = [c for c in checks if c.name.endswith(": config")]
    assert len(rows) == 8 and all(c.status == "fail" for c in rows)
    assert "pose_timeout_s" in rows[0].detail
    assert all("pose_timeout_s" not in c.detail and "as for ecu: config" in c.detail for c in rows[1:])
    assert all(str(config) in c.detail for c in rows)


@pytest.mark.parametrize("case", ["symlink loop", "router symlink loop", "nul in a channel"])
def test_a_path_the_os_refuses_is_a_failure_row_not_a_traceback(tmp_path: Path, capsys, case: str) -> None:
    """pathlib raises RuntimeError on a symlink loop and ValueError on a NUL byte (TOML can spell
    "\\u0000"): the preflight died with a traceback instead of its table."""
    loop = tmp_path / "loop"
    loop.symlink_to(tmp_path / "loop2")
    (tmp_path / "loop2").symlink_to(loop)
    if case == "symlink loop":
        launch = write_launch(tmp_path, "tracker", loop)
    elif case == "router symlink loop":
        launch = write(tmp_path / "launch.toml", f'[router]\nconfig = "{loop}"\n')
    else:
        bus = '[can.bus]\ninterface = "socketcan"\nchannel = "can\\u00000"\n'
        launch = write_launch(tmp_path, "can_driver", deployment(tmp_path, bus))
    assert main(["launch", str(launch), "--check"]) == 1
    assert "not ready to launch" in capsys.readouterr().out


def test_realtime_needs_a_limit_of_the_priority_asked(monkeypatch: pytest.MonkeyPatch) -> None:
    """Without CAP_SYS_NICE the kernel allows SCHED_FIFO up to RLIMIT_RTPRIO: a limit of 5
    refuses the launch files' 10, and the nodes warn and run on the default scheduler."""
    from runtime.launch import preflight as module

    monkeypatch.setattr(module, "_has_cap_sys_nice", lambda: False)
    monkeypatch.setattr(module, "_rtprio_limit", lambda: 5.0)
    assert module._realtime_allowed(5) and not module._realtime_allowed(10)
    monkeypatch.setattr(module, "_has_cap_sys_nice", lambda: True)
    assert module._realtime_allowed(99)


def test_the_address_not_on_this_computer_is_not_called_in_use() -> None:
    """A port held by another listener is in use; an address this computer does not have (the
    vehicle network's, set on another computer) is not: the row named the wrong fix."""
    bind_error = Probes().bind_error
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        port = held.getsockname()[1]
        assert "in use" in (bind_error("tcp", "127.0.0.1", port) or "")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as held:
        held.bind(("127.0.0.1", 0))
        assert "in use" in (bind_error("udp", "127.0.0.1", held.getsockname()[1]) or "")
    nonlocal_bind = Path("/proc/sys/net/ipv4/ip_nonlocal_bind")
    if nonlocal_bind.exists() and nonlocal_bind.read_text().strip() != "0":
        return  # this kernel binds any address
    error = bind_error("tcp", "192.0.2.1", port)  # TEST-NET-1: on no computer
    assert error is not None and "in use" not in error


def test_details_are_printed_as_written(tmp_path: Path, capsys, monkeypatch: pytest.MonkeyPatch) -> None:
    """Details carry paths, endpoints and error messages: rich read their brackets as markup,
    dropping "[cfg]" from a path (and raising on a "[/...]")."""
    monkeypatch.setenv("COLUMNS", "250")
    folder = tmp_path / "[cfg]"
    folder.mkdir()
    assert main(["launch", str(write_launch(tmp_path, "tracker", folder / "gone.toml")), "--check"]) == 1
    assert f"{folder}/gone.toml: no such file" in capsys.readouterr().out


def test_the_preflight_opens_no_session_and_compiles_nothing(monkeypatch: pytest.MonkeyPatch) -> None:
    """Loading the tracker file imports the kernels' modules; nothing may compile them, nor open
    a zenoh session or start a process (timedatectl's query aside)."""
    import zenoh
    from numba.core.registry import CPUDispatcher

    def refuse(*args: object, **kwargs: object) -> None:
        raise AssertionError("the preflight started something")

    def compiled() -> dict[str, int]:
        """Each of our kernels and how many signatures it has compiled (or loaded) in this process:
        earlier tests of the suite may have loaded some already."""
        return {
            f"{name}.{attr}": len(value.signatures)
            for name, module in list(sys.modules.items())
            if name.startswith("runtime.")
            for attr, value in list(vars(module).items())
            if isinstance(value, CPUDispatcher)
        }

    monkeypatch.setattr(zenoh, "open", refuse)
    monkeypatch.setattr(subprocess, "Popen", refuse)
    before = compiled()
    for launch in (SIM, VEHICLE):
        preflight(load_launch(launch), dataclasses.replace(Probes(), ntp_synchronized=lambda: None))
    after = compiled()
    assert {k: n for k, n in after.items() if n > before.get(k, 0)} == {}


def run_as_nobody(code: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        ["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups", sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=60,
        cwd="/",
        env={**os.environ, "PYTHONPATH": str(DEPLOY.parent)},
        check=False,
    )


@pytest.mark.skipif(
    os.geteuid() != 0 or shutil.which("setpriv") is None,
    reason="runs the check as another user: root, setpriv",
)
def test_files_the_launching_user_cannot_read_fail() -> None:
    """Root reads everything; the `ugv` user does not. A TLS key or password file it cannot read
    stops the router (the preflight called it ok: it asked only whether the file exists), and a
    log_dir under a directory it cannot search raised PermissionError out of the preflight."""
    if run_as_nobody("import runtime.launch.preflight").returncode != 0:
        # e.g. a checkout under a directory only root may enter (a fresh clone in mktemp -d's)
        pytest.skip("nobody cannot run this interpreter on this checkout")
    work = Path(tempfile.mkdtemp(dir="/tmp"))
    try:
        work.chmod(0o755)
        users, key = write(work / "users.txt", "vehicle:secret\n"), write(work / "router.key", PEM)
        cert = write(work / "router.pem", PEM)
        for secret in (users, key):
            secret.chmod(0o600)  # root's: the other user cannot read them
        cert.chmod(0o644)
        config = router_config(work, f'listen_certificate: "{cert}", listen_private_key: "{key}"', "[]")
        auth = f'transport: {{\n    auth: {{ usrpwd: {{ dictionary_file: "{users}" }} }},'
        config.write_text(config.read_text().replace("transport: {", auth, 1))
        config.chmod(0o644)
        locked = work / "locked"
        locked.mkdir(mode=0o700)
        launch = write(
            work / "launch.toml",
            f'log_dir = "{locked}/logs"\n[router]\nconfig = "{config}"\n'
            'extra_listen = ["tls/127.0.0.1:7448"]\n',
        )
        launch.chmod(0o644)
        code = (
            "import json; from runtime.launch.preflight import preflight; from runtime.launch.spec import"
            f" load_launch; print(json.dumps([c.__dict__ for c in preflight(load_launch({str(launch)!r}))]))"
        )
        out = run_as_nobody(code)
        assert out.returncode == 0, out.stderr[-2000:]
        rows = {c["name"]: c for c in json.loads(out.stdout)}
        zenoh = rows["router: zenoh"]
        assert zenoh["status"] == "fail", zenoh
        assert f"{users}: cannot be read" in zenoh["detail"] and f"{key}: cannot be read" in zenoh["detail"]
        assert str(cert) not in zenoh["detail"]  # readable by all
        assert rows["logs"]["status"] == "fail"
    finally:
        shutil.rmtree(work)


def test_a_fifo_in_place_of_a_file_fails_without_blocking(tmp_path: Path) -> None:
    """The checks read the files zenoh and the nodes read: a FIFO there would block the preflight."""
    fifo = tmp_path / "users.txt"
    os.mkfifo(fifo, 0o600)
    text = ROUTER_JSON5.read_text().replace(
        "transport: {", f'transport: {{\n    auth: {{ usrpwd: {{ dictionary_file: "{fifo}" }} }},', 1
    )
    config = write(tmp_path / "router.json5", text)
    spec = load_launch(write(tmp_path / "launch.toml", f'[router]\nconfig = "{config}"\n'))
    (zenoh,) = by_name(preflight(spec, READY), "router: zenoh")
    assert zenoh.status == "fail" and "not a regular file" in zenoh.detail
    (cred,) = by_name(
        launched(tmp_path, "tracker", deployment(tmp_path, credentials=fifo)), "nodes: credentials"
    )
    assert cred.status == "fail" and "not a regular file" in cred.detail


# -- what the processes need of each other: ports, the simulated CAN bus, logins ----------------

REAL_PORTS = dataclasses.replace(READY, bind_error=Probes().bind_error)  # binds on 127.0.0.1, released


def sim_launch(tmp_path: Path, config_edit=lambda text: text, launch_edit=lambda text: text) -> Path:
    """The shipped sim launch and deployment in tmp_path (absolute paths), each edited."""
    config = (DEPLOY / "config" / "sim.toml").read_text().replace('"../', f'"{DEPLOY}/')
    write(tmp_path / "sim.toml", config_edit(config))
    text = SIM.read_text().replace('"../zenoh/', f'"{DEPLOY}/zenoh/')
    return write(
        tmp_path / "launch.toml", launch_edit(text.replace("../config/sim.toml", str(tmp_path / "sim.toml")))
    )


def mavlink_at(connection: str):
    return lambda text: text.replace('connection = "udpin:127.0.0.1:14550"', f'connection = "{connection}"')


@pytest.mark.parametrize("host", ["127.0.0.1", "0.0.0.0"])
def test_a_telemetry_port_another_process_holds_fails(tmp_path: Path, host: str) -> None:
    """The bridge binds its udpin port with SO_REUSEADDR (pymavlink), so beside another such socket
    (a MAVProxy, another bench's bridge) it starts and the two split the drone's datagrams: the
    preflight, binding without it on 127.0.0.1, finds the holder (for 0.0.0.0 too)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as held:
        held.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        held.bind(("127.0.0.1", 0))
        port = held.getsockname()[1]
        launch = sim_launch(tmp_path, mavlink_at(f"udpin:{host}:{port}"))
        (row,) = by_name(preflight(load_launch(launch), REAL_PORTS), "mavlink: telemetry")
    assert row.status == "fail", row.detail
    assert f"{tmp_path / 'sim.toml'}: [mavlink].connection 'udpin:{host}:{port}'" in row.detail
    assert "in use" in row.detail and "move [mavlink].connection" in row.detail
    (free,) = by_name(preflight(load_launch(launch), REAL_PORTS), "mavlink: telemetry")  # released
    assert free.status == "ok" and f"UDP port {port} free" in free.detail


@pytest.mark.parametrize(
    ("connection", "status", "says"),
    [
        ("udpin:127.0.0.1:0", "fail", "port 0 lets the OS pick"),  # the drone emulator cannot know it
        ("udpout:127.0.0.1:0", "fail", "no destination"),
        ("/dev/ugv-no-such-radio", "fail", "plugged in"),
        ("udpout:127.0.0.1:14550", "ok", "dials 127.0.0.1:14550"),
        ("tcp:127.0.0.1:5760", "ok", "dials"),
        ("tcpin:127.0.0.1:5760", "ok", "TCP port 5760 free"),
    ],
)
def test_the_telemetry_channel_must_be_one_the_bridge_can_use(
    tmp_path: Path, connection: str, status: str, says: str
) -> None:
    """Each of these loads (check_connection_string accepts it); the bridge then exits at its start,
    or listens where nothing can reach it."""
    config = deployment(tmp_path, f'[mavlink]\nconnection = "{connection}"\n')
    (row,) = by_name(launched(tmp_path, "mavlink", config), "mavlink: telemetry")
    assert row.status == status and says in row.detail, row.detail
    if status == "fail":
        assert f"{config}: [mavlink].connection" in row.detail


def standing_in(radio: Path, device: str = "/dev/ttyUSB0", read_write=None) -> Probes:
    """Probes on which the regular file `radio` is the serial device `device` (nothing else is
    there); `read_write`: whether this user may open it (default: os.access on the file)."""

    def device_stat(path: str) -> os.stat_result:
        if path != device:
            raise FileNotFoundError(errno.ENOENT, "No such file or directory", path)
        return os.stat(radio)

    return dataclasses.replace(
        READY,
        device_stat=device_stat,
        is_serial=lambda st: stat.S_ISREG(st.st_mode),
        device_read_write=read_write or (lambda path: os.access(radio, os.R_OK | os.W_OK)),
    )


def test_a_serial_device_the_user_cannot_open_fails(tmp_path: Path) -> None:
    """A telemetry radio's /dev/ttyUSB0 is root:dialout, crw-rw----: a `ugv` user not in dialout
    cannot open it (pymavlink: EACCES, the bridge exits at its start), and the row called it ok,
    asking only whether it is a character device."""
    radio = write(tmp_path / "ttyUSB0", "")
    radio.chmod(0o660)
    config = deployment(tmp_path, '[mavlink]\nconnection = "/dev/ttyUSB0,57600"\n')
    launch = load_launch(write_launch(tmp_path, "mavlink", config))
    (row,) = by_name(
        preflight(launch, standing_in(radio, read_write=lambda path: False)), "mavlink: telemetry"
    )
    st = radio.stat()
    owner, group = pwd.getpwuid(st.st_uid).pw_name, grp.getgrgid(st.st_gid).gr_name
    assert row.status == "fail", row.detail
    assert row.detail.startswith(f"{config}: [mavlink].connection '/dev/ttyUSB0,57600': ")
    assert (
        f"cannot open /dev/ttyUSB0 read-write (owner {owner}, group {group}, mode -rw-rw----)" in row.detail
    )
    assert "EACCES" in row.detail
    (row,) = by_name(
        preflight(launch, standing_in(radio, read_write=lambda path: True)), "mavlink: telemetry"
    )
    assert (
        row.status == "ok"
        and "/dev/ttyUSB0: a character device" in row.detail
        and "read-write by" in row.detail
    )


# /proc/tty/drivers of a vehicle's computer: this kernel's own lines, a USB serial adapter, a USB
# modem (CDC ACM), and a UART whose driver took its major dynamically (a Jetson's ttyTHS)
TTY_DRIVERS = """\
/dev/tty             /dev/tty        5       0 system:/dev/tty
/dev/console         /dev/console    5       1 system:console
/dev/ptmx            /dev/ptmx       5       2 system
/dev/vc/0            /dev/vc/0       4       0 system:vtmaster
tegra_hsuart         /dev/ttyTHS   238 0-3 serial
acm                  /dev/ttyACM   166 0-255 serial
usbserial            /dev/ttyUSB   188 0-511 serial
serial               /dev/ttyS       4      64 serial
pty_slave            /dev/pts      136 0-1048575 pty:slave
pty_master           /dev/ptm      128 0-1048575 pty:master
unknown              /dev/tty        4 1-63 console
"""


def device_number(major: int, minor: int, kind: int = stat.S_IFCHR) -> os.stat_result:
    """What os.stat says of a device node major:minor (crw-rw----, root's)."""
    return os.stat_result((kind | 0o660, 0, 0, 1, 0, 0, 0, 0, 0, 0), {"st_rdev": os.makedev(major, minor)})


@pytest.mark.parametrize(
    ("device", "st", "status", "says"),
    [
        ("/dev/ttyUSB0", device_number(188, 0), "ok", "/dev/ttyUSB0: a character device of a tty"),
        ("/dev/ttyTHS1", device_number(238, 1), "ok", "/dev/ttyTHS1: a character device of a tty"),
        ("/dev/pts/3", device_number(136, 3), "ok", "/dev/pts/3: a character device of a tty"),  # socat's
        ("/dev/ttyS0", device_number(4, 64), "ok", "/dev/ttyS0: a character device of a tty"),
        (
            "/dev/null",
            device_number(1, 3),
            "fail",
            "/dev/null is not a serial port (a tty): character device 1:3, which no tty driver serves",
        ),
        ("/dev/ttyTHS9", device_number(238, 9), "fail", "character device 238:9, which no tty driver serves"),
        (
            "/dev/sda",
            device_number(8, 0, stat.S_IFBLK),
            "fail",
            "/dev/sda is not a serial port (a tty): not a",
        ),
    ],
)
def test_a_serial_device_must_be_a_tty(
    tmp_path: Path, device: str, st: os.stat_result, status: str, says: str
) -> None:
    """Any character device passed (/dev/null, /dev/zero, a block device failed): the bridge then
    met a port that is none. Read from a fake /proc/tty/drivers, with dynamic majors and ptys."""
    from runtime.launch.preflight import is_tty

    drivers = write(tmp_path / "drivers", TTY_DRIVERS)
    config = deployment(tmp_path, f'[mavlink]\nconnection = "{device},57600"\n')
    probes = dataclasses.replace(
        READY,
        device_stat=lambda path: st if path == device else os.stat(path),
        is_serial=functools.partial(is_tty, drivers=drivers),
    )
    (row,) = by_name(
        preflight(load_launch(write_launch(tmp_path, "mavlink", config)), probes), "mavlink: telemetry"
    )
    assert row.status == status and says in row.detail, row.detail


def test_a_serial_device_warns_where_the_kernels_list_of_tty_drivers_is_unreadable(tmp_path: Path) -> None:
    """No /proc/tty/drivers (procfs not mounted): whether it is a tty is unknown, and said so."""
    from runtime.launch.preflight import is_tty

    config = deployment(tmp_path, '[mavlink]\nconnection = "/dev/ttyUSB0"\n')
    probes = dataclasses.replace(
        READY,
        device_stat=lambda path: device_number(188, 0),
        is_serial=functools.partial(is_tty, drivers=tmp_path / "proc" / "tty" / "drivers"),
    )
    (row,) = by_name(
        preflight(load_launch(write_launch(tmp_path, "mavlink", config)), probes), "mavlink: telemetry"
    )
    assert row.status == "warn" and "whether a tty (a serial port) is unknown" in row.detail, row.detail


@pytest.mark.skipif(
    not Path("/proc/tty/drivers").exists() or not Path("/dev/null").exists(), reason="no procfs"
)
def test_this_computers_dev_null_is_no_serial_port(tmp_path: Path) -> None:
    """The real probes: /dev/null is a character device (1:3, the mem driver's), no tty; a pty this
    test opens is one."""
    is_serial = Probes().is_serial
    assert is_serial(os.stat("/dev/null")) is False
    leader, follower = os.openpty()
    try:
        assert is_serial(os.fstat(follower)) is True
    finally:
        os.close(leader)
        os.close(follower)


@pytest.mark.parametrize(
    ("facts", "says"),
    [
        (  # the `ugv` user of docs/deploy.md, never added to the radio's group
            {"owner": False, "group_rw": True, "in_group": False, "listed": False},
            ["add ugv to group dialout (sudo usermod -aG dialout ugv", 'KERNEL=="ttyUSB0", GROUP="dialout"'],
        ),
        (  # added to it since it logged in: its session has not got the group yet
            {"owner": False, "group_rw": True, "in_group": False, "listed": True},
            ["ugv is in group dialout since this login began: log in again"],
        ),
        (  # a mode that shuts the group out (crw-------): a group is no help without a rule
            {"owner": False, "group_rw": False, "in_group": True, "listed": True},
            ['a udev rule in /etc/udev/rules.d/ (SUBSYSTEM=="tty", KERNEL=="ttyUSB0"', 'MODE="0660"'],
        ),
        (  # the mode lets the group in, the user is in it, and is refused
            {"owner": False, "group_rw": True, "in_group": True, "listed": True},
            ["ugv is in group dialout, yet refused: an ACL (getfacl)"],
        ),
    ],
)
def test_the_serial_fix_follows_the_cause(facts: dict[str, bool], says: list[str]) -> None:
    fix = serial_access_fix("ttyUSB0", "ugv", "dialout", **facts)
    assert all(s in fix for s in says), fix


@pytest.mark.skipif(
    os.geteuid() != 0 or shutil.which("setpriv") is None,
    reason="runs the check as another user: root, setpriv",
)
def test_a_serial_device_of_a_group_the_user_lacks_fails_for_that_user() -> None:
    """Root opens every device; the launch's user only those of its groups: the real os.access as
    nobody (not in dialout) on a root:dialout rw-rw---- stand-in for /dev/ttyUSB0."""
    if run_as_nobody("import runtime.launch.preflight").returncode != 0:
        pytest.skip("nobody cannot run this interpreter on this checkout")
    dialout = grp.getgrnam("dialout").gr_gid if "dialout" in {g.gr_name for g in grp.getgrall()} else 20
    work = Path(tempfile.mkdtemp(dir="/tmp"))
    try:
        work.chmod(0o755)
        radio = write(work / "ttyUSB0", "")
        os.chown(radio, 0, dialout)
        radio.chmod(0o660)
        config = deployment(work, '[mavlink]\nconnection = "/dev/ttyUSB0"\n')
        launch = write_launch(work, "mavlink", config)
        for path in (config, launch):
            path.chmod(0o644)
        code = (
            "import json; from pathlib import Path; from runtime.launch.preflight import preflight;"
            " from runtime.launch.spec import load_launch; from tests.test_preflight import standing_in;"
            f" print(json.dumps([c.__dict__ for c in preflight(load_launch({str(launch)!r}),"
            f" standing_in(Path({str(radio)!r})))]))"
        )
        out = run_as_nobody(code)
        assert out.returncode == 0, out.stderr[-2000:]
        (row,) = [c for c in json.loads(out.stdout) if c["name"] == "mavlink: telemetry"]
        assert row["status"] == "fail", row
        assert "nobody cannot open /dev/ttyUSB0 read-write (owner root, group" in row["detail"]
        assert "mode -rw-rw----" in row["detail"] and "sudo usermod -aG" in row["detail"]
    finally:
        shutil.rmtree(work)


def test_an_ipv6_telemetry_host_fails_as_the_bridge_loads_its_config(tmp_path: Path) -> None:
    """pymavlink refuses an IPv6 HOST at open ("UDP ports must be specified as host:port"): the
    loader's check_connection_string refuses it now, so the config row fails (the telemetry row,
    which refused it before, is never reached)."""
    config = deployment(tmp_path, '[mavlink]\nconnection = "udpin:::1:14550"\n')
    checks = launched(tmp_path, "mavlink", config)
    (row,) = by_name(checks, "mavlink: config")
    assert row.status == "fail" and "HOST '::1' is not an IPv4 address" in row.detail, row.detail
    assert str(config) in row.detail and "mavlink.connection" in row.detail
    assert "mavlink: telemetry" not in [c.name for c in checks]


def test_the_vehicles_telemetry_on_the_routers_udp_port_warns_as_it_is_not_required(tmp_path: Path) -> None:
    """vehicle.toml's bridge listens on udpin:0.0.0.0:14550: a router udp listener on 14550 of any
    address takes it first. The bridge has required = false: the launch runs on without it."""
    text = VEHICLE.read_text().replace(
        'extra_listen = ["tls/127.0.0.1:7448"]', 'extra_listen = ["udp/127.0.0.1:14550"]'
    )
    text = text.replace('"../', f'"{DEPLOY}/')
    (row,) = by_name(preflight(load_launch(write(tmp_path / "vehicle.toml", text)), READY), "ports")
    assert row.status == "warn" and "required = false" in row.detail
    assert "UDP port 14550: router ([router].extra_listen udp/127.0.0.1:14550)" in row.detail
    assert "mavlink" in row.detail and "[mavlink].connection" in row.detail


@pytest.mark.parametrize(
    ("config_edit", "launch_edit", "says"),
    [
        (  # the bridge's udpin port is the router's udp listener's
            lambda t: t,
            lambda t: t.replace("config = ", 'extra_listen = ["udp/127.0.0.1:14550"]\nconfig = ', 1),
            "UDP port 14550: router",
        ),
        (  # the simulated CAN bus on the router's port
            lambda t: t.replace("port = 29536, tcp_tune", "port = 7447, tcp_tune"),
            lambda t: t.replace('"29536"', '"7447"'),
            "TCP port 7447: router ([router].listen tcp/127.0.0.1:7447) and simbus",
        ),
        (  # the bridge's tcpin on the simulated CAN bus's port
            mavlink_at("tcpin:127.0.0.1:29536"),
            lambda t: t,
            "TCP port 29536: simbus (its command's --host 127.0.0.1 --port 29536) and mavlink",
        ),
    ],
)
def test_two_processes_of_the_launch_on_one_port_fail(
    tmp_path: Path, config_edit, launch_edit, says: str
) -> None:
    """Before the launch each port is free, so the probes pass: the processes take them one after
    the other, and the later one fails at its start."""
    checks = preflight(load_launch(sim_launch(tmp_path, config_edit, launch_edit)), READY)
    (row,) = by_name(checks, "ports")
    assert row.status == "fail" and says in row.detail and "give one of them another port" in row.detail, (
        row.detail
    )


def test_one_port_number_on_tcp_and_udp_is_no_collision(tmp_path: Path) -> None:
    checks = preflight(load_launch(sim_launch(tmp_path, mavlink_at("udpin:127.0.0.1:7447"))), READY)
    (row,) = by_name(checks, "ports")
    assert (
        row.status == "ok"
        and "tcp 127.0.0.1:7447 router" in row.detail
        and "udp 127.0.0.1:7447 mavlink" in row.detail
    )


def test_a_fixed_zenoh_listen_port_is_taken_by_every_node_that_loads_it(tmp_path: Path) -> None:
    """node.json5 listens on port 0 (the OS's pick): every node of the sim launch loads it. A fixed
    port there is bound by the first node to start; the others' sessions fail."""
    node = (DEPLOY / "zenoh" / "node.json5").read_text()
    assert 'endpoints: ["tcp/127.0.0.1:0"]' in node
    fixed = write(
        tmp_path / "node.json5",
        node.replace('endpoints: ["tcp/127.0.0.1:0"]', 'endpoints: ["tcp/127.0.0.1:7460"]'),
    )
    launch = sim_launch(tmp_path, lambda t: t.replace(f'"{DEPLOY}/zenoh/node.json5"', f'"{fixed}"'))
    rows = by_name(preflight(load_launch(launch), READY), "ports")
    assert all(r.status == "fail" for r in rows) and "TCP port 7460: ecu" in rows[0].detail
    assert f"{fixed}: listen/endpoints tcp/127.0.0.1:7460" in rows[0].detail


def test_zenoh_refuses_a_second_listener_on_one_port() -> None:
    """What the spare check below rests on (eclipse-zenoh 1.10.2): no SO_REUSEPORT sharing of a
    listen port between two sessions, the second one's open fails."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    listener = loopback_config("peer", listen=[endpoint])
    with open_session(listener), pytest.raises(BusError, match="Address already in use"):
        open_session(listener).close()


@pytest.mark.parametrize(("node", "status"), [("tracker", "fail"), ("controller", "ok")])
def test_the_trackers_warm_spare_listens_beside_it(tmp_path: Path, node: str, status: str) -> None:
    """The tracker's warm spare runs in the active tracker's shadow, its session open: on a fixed
    zenoh listen port it exits at its start, every backoff_max_s, and is never ready (a launch of
    it: 4 spares started and refused "Address already in use" in 25 s). The other nodes' spares
    open their session once promoted, the active process gone: no second listener."""
    node_json5 = (DEPLOY / "zenoh" / "node.json5").read_text()
    fixed = write(
        tmp_path / "node.json5",
        node_json5.replace('endpoints: ["tcp/127.0.0.1:0"]', 'endpoints: ["tcp/127.0.0.1:7460"]'),
    )

    def launch(zenoh: Path) -> Path:
        config = deployment(tmp_path, zenoh=zenoh)
        return write(
            tmp_path / "launch.toml",
            f'[router]\n[[process]]\nname = "{node}"\nnode = "{node}"\nconfig = "{config}"\nstandby = true\n',
        )

    (row,) = by_name(preflight(load_launch(launch(fixed)), READY), "ports")
    assert row.status == status, row.detail
    if status == "fail":
        assert row.detail.startswith("TCP port 7460: tracker's warm spare runs in the shadow of tracker")
        assert f"({fixed}: listen/endpoints tcp/127.0.0.1:7460)" in row.detail
        assert "listen on port 0" in row.detail
    # node.json5's port 0, the OS's pick for each session: the shipped vehicle launch's spares
    (row,) = by_name(preflight(load_launch(launch(DEPLOY / "zenoh" / "node.json5")), READY), "ports")
    assert row.status == "ok", row.detail


def test_the_simulated_can_bus_port_another_process_holds_fails(tmp_path: Path) -> None:
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        port = held.getsockname()[1]
        launch = sim_launch(
            tmp_path,
            lambda t: t.replace("port = 29536", f"port = {port}"),
            lambda t: t.replace('"29536"', f'"{port}"'),
        )
        checks = preflight(load_launch(launch), REAL_PORTS)
    (row,) = by_name(checks, "simbus: port")
    assert row.status == "fail" and f"--port {port}" in row.detail and "in use" in row.detail, row.detail
    assert "[can.bus] options.port" in row.detail  # what to change with it
    assert by_name(checks, "can_driver: bus")[0].status == "ok"  # they agree on the port


@pytest.mark.parametrize(
    ("config_edit", "launch_edit", "row", "says"),
    [
        (  # the nodes on another port than the bus's
            lambda t: t.replace("port = 29536, tcp_tune", "port = 29537, tcp_tune"),
            lambda t: t,
            "can_driver: bus",
            "options host/port 127.0.0.1:29537: no simulated CAN bus of this launch there"
            " (simbus serves 127.0.0.1:29536",
        ),
        (  # a channel the bus does not serve: its `open` is refused
            lambda t: t.replace('channel = "vcan0"', 'channel = "vcan1"'),
            lambda t: t,
            "ecu: bus",
            "channel 'vcan1': simbus serves vcan0",
        ),
        (  # port 0: the OS's pick, which no client can name
            lambda t: t,
            lambda t: t.replace('"29536"', '"0"'),
            "simbus: port",
            "--port 0 lets the OS pick",
        ),
        (lambda t: t, lambda t: t.replace('"29536"', '"x"'), "simbus: port", "invalid port_number value"),
    ],
)
def test_the_can_nodes_must_reach_the_launchs_simulated_bus(
    tmp_path: Path, config_edit, launch_edit, row: str, says: str
) -> None:
    """The bus's address is set twice: the simbus command's --host/--port (the server) and the CAN
    nodes' [can.bus] options (its clients); each node otherwise waits 5 s for a server and exits."""
    checks = preflight(load_launch(sim_launch(tmp_path, config_edit, launch_edit)), READY)
    (found,) = by_name(checks, row)
    assert found.status == "fail" and says in found.detail, found.detail
    if row.endswith(": bus"):
        assert f"{tmp_path / 'sim.toml'}: [can.bus]" in found.detail


@pytest.mark.parametrize(
    ("option", "says"),
    [
        ('"--bogus"', "unrecognized arguments: --bogus"),
        ('"--log-level", "LOUD"', "argument --log-level: invalid choice: 'LOUD'"),
        ('"--help"', "-h/--help prints the server's help"),
    ],
)
def test_simbus_options_are_read_by_the_servers_own_parser(
    tmp_path: Path, option: str, says: str, capsys
) -> None:
    """The preflight restated --host/--port/--channel and skipped every other option: a command the
    server refuses at its start (exit 2; --help: it prints and exits 0) passed its row. It reads them
    with simbus.parser now, and neither exits nor prints."""
    launch = sim_launch(
        tmp_path, launch_edit=lambda t: t.replace('"--port", "29536"', f'"--port", "29536", {option}')
    )
    checks = preflight(load_launch(launch), READY)
    (row,) = by_name(checks, "simbus: port")
    assert row.status == "fail" and says in row.detail, row.detail
    assert "the simulated CAN bus would exit at its start" in row.detail
    assert capsys.readouterr().out == ""


def test_the_af_can_probe_asks_the_kernel() -> None:
    """Python defines socket.AF_CAN on a kernel without SocketCAN (this bench's machines): the probe
    said yes there, and the row blamed a missing can0 instead of the kernel."""
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
        kernel = True
    except OSError as exc:
        if exc.errno != errno.EAFNOSUPPORT:
            pytest.skip(f"AF_CAN refused otherwise: {exc}")
        kernel = False
    assert Probes().has_af_can() is kernel
    if not kernel:
        probes = dataclasses.replace(READY, has_af_can=Probes().has_af_can)
        (bus,) = by_name(preflight(load_launch(VEHICLE), probes), "can_driver: bus")
        assert bus.status == "fail" and "no SocketCAN (AF_CAN)" in bus.detail and "vehicle.toml" in bus.detail


def can_interfaces() -> list[str]:
    """This computer's CAN interfaces (ARPHRD_CAN, 280): a vehicle's can0, a vcan."""
    return [p.parent.name for p in Path("/sys/class/net").glob("*/type") if p.read_text().strip() == "280"]


@pytest.mark.skipif(
    not Probes().has_af_can() or not can_interfaces(), reason="no AF_CAN, or no CAN interface"
)
def test_a_real_can_interface_is_found(tmp_path: Path) -> None:
    """On a computer with SocketCAN and a CAN interface (a vehicle's can0; ip link add vcan0 type
    vcan): its row with the real probes finds it."""
    channel = can_interfaces()[0]
    config = deployment(tmp_path, f'[can.bus]\ninterface = "socketcan"\nchannel = "{channel}"\n')
    probes = dataclasses.replace(READY, has_af_can=Probes().has_af_can, net_interface=Probes().net_interface)
    launch = load_launch(write_launch(tmp_path, "can_driver", config))
    (bus,) = by_name(preflight(launch, probes), "can_driver: bus")
    assert channel in bus.detail and "no such interface" not in bus.detail and "AF_CAN" not in bus.detail


def fake_sysfs(root: Path) -> Path:
    """A /sys/class/net of a vehicle's computer: loopback, Ethernet, and CAN interfaces."""
    interfaces = {"lo": (772, "unknown"), "eth0": (1, "up"), "can0": (280, "up"), "can1": (280, "down")}
    interfaces["vcan0"] = (280, "unknown")  # a vcan once up
    for name, (kind, state) in interfaces.items():
        (root / name).mkdir(parents=True)
        write(root / name / "type", f"{kind}\n")
        write(root / name / "operstate", f"{state}\n")
    return root


@pytest.mark.parametrize(
    ("channel", "status", "says"),
    [
        ("lo", "fail", "'lo': not a CAN interface (its link type 772, loopback; a CAN interface's is 280)"),
        ("eth0", "fail", "'eth0': not a CAN interface (its link type 1, Ethernet"),
        ("can9", "fail", "'can9': no such interface"),
        ("can1", "fail", "can1: down (ip link set can1 up)"),
        ("can0", "ok", "socketcan can0: up"),
        ("vcan0", "ok", "socketcan vcan0: unknown"),
    ],
)
def test_a_socketcan_channel_must_be_a_can_interface(
    tmp_path: Path, channel: str, status: str, says: str
) -> None:
    """`lo` reads 'unknown' and `eth0` 'up' in their operstate, as a vcan and a CAN controller do:
    both passed, and the CAN driver's socket then cannot bind (the kernel's raw_bind: ENODEV for a
    link type other than ARPHRD_CAN). Read from a fake /sys/class/net, not this computer's."""
    sysfs = fake_sysfs(tmp_path / "sys" / "class" / "net")
    probes = dataclasses.replace(READY, net_interface=functools.partial(read_net_interface, root=sysfs))
    config = deployment(tmp_path, f'[can.bus]\ninterface = "socketcan"\nchannel = "{channel}"\n')
    (bus,) = by_name(
        preflight(load_launch(write_launch(tmp_path, "can_driver", config)), probes), "can_driver: bus"
    )
    assert bus.status == status and says in bus.detail, bus.detail
    if status == "fail":
        assert f"{config}: [can.bus] socketcan" in bus.detail


def test_the_interface_reader_stays_under_its_root(tmp_path: Path) -> None:
    sysfs = fake_sysfs(tmp_path / "net")
    write(tmp_path / "operstate", "up\n")  # beside the root: no interface
    assert read_net_interface("can0", root=sysfs) == NetInterface("up", ARPHRD_CAN)
    assert [read_net_interface(name, root=sysfs) for name in ("..", ".", "", "../net/can0")] == [None] * 4
    (sysfs / "can0" / "type").unlink()  # a type sysfs does not give: the state alone
    assert read_net_interface("can0", root=sysfs) == NetInterface("up", None)


def test_without_sysfs_the_can_row_says_so(tmp_path: Path) -> None:
    """No /sys/class/net (sysfs not mounted: a container or a chroot without /sys): the row said
    "no such interface (ip link): bring it up" of an interface it could not see."""
    missing = tmp_path / "sys" / "class" / "net"
    probes = dataclasses.replace(READY, net_interface=functools.partial(read_net_interface, root=missing))
    config = deployment(tmp_path, '[can.bus]\ninterface = "socketcan"\nchannel = "can0"\n')
    (bus,) = by_name(
        preflight(load_launch(write_launch(tmp_path, "can_driver", config)), probes), "can_driver: bus"
    )
    assert bus.status == "warn", bus.detail
    assert (
        f"{config}: [can.bus] socketcan 'can0': cannot check the interface: {missing} is missing"
        in bus.detail
    )
    assert "sysfs not mounted" in bus.detail and "no such interface" not in bus.detail


def kernel_sysfs(root: Path) -> Path:
    """A /sys/class/net as the kernel writes it: each interface's link type, flags and operstate."""
    interfaces = {
        "lo": (772, 0x9, "unknown"),  # IFF_UP | IFF_LOOPBACK
        "eth0": (1, 0x1003, "up"),  # IFF_UP | IFF_BROADCAST | IFF_MULTICAST
        "can0": (280, 0x81, "up"),  # IFF_UP | IFF_NOARP
        "can1": (280, 0x80, "down"),  # `ip link set can1 down`
        "can2": (280, 0x81, "down"),  # up, no carrier: bus-off
        "vcan0": (280, 0x81, "unknown"),
    }
    for name, (kind, flags, state) in interfaces.items():
        (root / name).mkdir(parents=True)
        write(root / name / "type", f"{kind}\n")
        write(root / name / "flags", f"0x{flags:x}\n")
        write(root / name / "operstate", f"{state}\n")
    return root


@pytest.mark.parametrize("channel", ["lo", "eth0", "can0", "can1", "can2", "vcan0", "can9"])
def test_the_preflight_and_the_driver_read_an_interface_alike(tmp_path: Path, channel: str) -> None:
    """One reader (runtime/drivers/can/netif.py): the row is ok exactly where the CAN driver's start
    finds no problem, and a failing row names the driver's problem. The driver read only the flags
    (`lo`, `eth0` were fine to it, and a bus-off can2), the preflight only operstate and type."""
    from runtime.drivers.can.bus import interface_problem

    sysfs = kernel_sysfs(tmp_path / "sys" / "class" / "net")
    probes = dataclasses.replace(READY, net_interface=functools.partial(read_net_interface, root=sysfs))
    config = deployment(tmp_path, f'[can.bus]\ninterface = "socketcan"\nchannel = "{channel}"\n')
    (bus,) = by_name(
        preflight(load_launch(write_launch(tmp_path, "can_driver", config)), probes), "can_driver: bus"
    )
    problem = interface_problem(channel, sysfs)
    assert (bus.status == "ok") == (problem is None), (bus.detail, problem)
    if problem is not None:
        assert bus.status == "fail" and problem in bus.detail, (bus.detail, problem)


def secured_vehicle(tmp_path: Path) -> tuple[Path, Secrets]:
    """The shipped vehicle launch with its secrets installed as docs/deploy.md says (`ugv secrets`'
    files), in tmp_path in place of /etc/ugv/zenoh."""
    secrets = make_secrets(tmp_path / "secrets")
    listen = ["tcp/127.0.0.1:7447", "tls/127.0.0.1:7448"]
    router = write_secured_router(
        DEPLOY / "zenoh" / "vehicle-router.json5", secrets, listen, tmp_path / "router.json5"
    )
    config = (DEPLOY / "config" / "vehicle.toml").read_text().replace('"../', f'"{DEPLOY}/')
    assert "/etc/ugv/zenoh/vehicle.credentials" in config
    write(
        tmp_path / "vehicle.toml", config.replace("/etc/ugv/zenoh/vehicle.credentials", str(secrets.vehicle))
    )
    text = VEHICLE.read_text().replace("../config/vehicle.toml", str(tmp_path / "vehicle.toml"))
    return write(
        tmp_path / "launch.toml", text.replace("../zenoh/vehicle-router.json5", str(router))
    ), secrets


VEHICLE_NODES = ("perception", "tracker", "controller", "can_driver", "mavlink")


def test_the_vehicle_with_its_secrets_installed_logs_in(tmp_path: Path) -> None:
    launch, _ = secured_vehicle(tmp_path)
    checks = preflight(load_launch(launch), READY)
    (dictionary,) = by_name(checks, "router: dictionary")
    assert dictionary.status == "ok"
    assert "private, users groundstation, operator, vehicle" in dictionary.detail
    for node in VEHICLE_NODES:
        (login,) = by_name(checks, f"{node}: login")
        assert login.status == "ok" and "user vehicle" in login.detail and "the router" in login.detail


def test_the_sim_without_auth_has_no_login_rows() -> None:
    checks = preflight(load_launch(SIM), READY)
    assert [c.name for c in checks if c.name.endswith((": login", ": dictionary"))] == []


@pytest.mark.parametrize(
    ("users", "says"),
    [
        ("vehicle:another-password\n", "the password of user 'vehicle' is not the one in"),
        ("groundstation:gs\n", "user 'vehicle' is not in"),
    ],
)
def test_a_login_the_routers_dictionary_lacks_fails(tmp_path: Path, users: str, says: str) -> None:
    """zenoh refuses such a node's link (the node times out at its start, the router logs it): the
    preflight said nothing, every file being well-formed."""
    launch, secrets = secured_vehicle(tmp_path)
    secrets.users.write_text(users)
    checks = preflight(load_launch(launch), READY)
    rows = [by_name(checks, f"{node}: login")[0] for node in VEHICLE_NODES]
    assert [r.status for r in rows] == ["fail"] * 4 + ["warn"]  # mavlink: required = false
    assert (
        says in rows[0].detail
        and str(secrets.vehicle) in rows[0].detail
        and str(secrets.users) in rows[0].detail
    )
    assert "another-password" not in rows[0].detail  # no password in a row


def test_the_routers_dictionary_must_be_private(tmp_path: Path) -> None:
    """Every password of the vehicle is in it: the nodes' own rule for their credentials file
    (auth.check_private), which zenoh does not apply."""
    launch, secrets = secured_vehicle(tmp_path)
    secrets.users.chmod(0o644)
    (row,) = by_name(preflight(load_launch(launch), READY), "router: dictionary")
    assert row.status == "fail" and "readable by group/others (mode 0o644); chmod 600 it" in row.detail
    assert str(secrets.users) in row.detail and "transport/auth/usrpwd/dictionary_file" in row.detail


def test_a_comment_in_a_dictionary_stops_its_session(tmp_path: Path) -> None:
    """zenoh refuses a dictionary with a line not `user:password`, a # comment too. `ugv node`'s
    reader skipped comments in the credentials file, which is the node's own dictionary: its row
    passed, and only the login rows said the sessions would not open. It refuses them now, as
    `ugv node` does (auth.read_credentials)."""
    launch, secrets = secured_vehicle(tmp_path)
    secrets.users.write_text("# the vehicle's users\n" + secrets.users.read_text())
    checks = preflight(load_launch(launch), READY)
    (row,) = by_name(checks, "router: dictionary")
    assert row.status == "fail" and "line 1 is not `user:password` (a # comment" in row.detail
    secrets.users.write_text(secrets.users.read_text().split("\n", 1)[1])
    secrets.vehicle.write_text("# the nodes' login\n" + secrets.vehicle.read_text())
    checks = preflight(load_launch(launch), READY)
    (row,) = by_name(checks, "nodes: credentials")
    assert (
        row.status == "fail"
        and f"{secrets.vehicle}: line 1 is not `user:password` (a # comment" in row.detail
    )
    assert "zenoh would refuse it" in row.detail
    assert "tracker: login" not in [c.name for c in checks]  # judged in the credentials row


def test_credentials_without_auth_at_the_router_and_the_reverse_fail(tmp_path: Path) -> None:
    """Checked with zenoh 1.10.2: a node with a user/password cannot link to a router without auth,
    nor one without to a router with it."""
    cred = write(tmp_path / "vehicle.credentials", "vehicle:secret\n")
    cred.chmod(0o600)
    launch = sim_launch(tmp_path, lambda t: t.replace("[zenoh]\n", f'[zenoh]\ncredentials = "{cred}"\n'))
    (row,) = by_name(preflight(load_launch(launch), READY), "tracker: login")
    assert (
        row.status == "fail"
        and "the router asks for none" in row.detail
        and "remove [zenoh] credentials" in row.detail
    )
    launch, _ = secured_vehicle(tmp_path / "vehicle")
    config = tmp_path / "vehicle" / "vehicle.toml"
    config.write_text(
        "\n".join(line for line in config.read_text().splitlines() if not line.startswith("credentials"))
    )
    (row,) = by_name(preflight(load_launch(launch), READY), "controller: login")
    assert row.status == "fail" and "no [zenoh] credentials, but the router asks" in row.detail


def test_nodes_with_different_logins_never_meet(tmp_path: Path) -> None:
    """Each node's own credentials file is its dictionary (auth.apply_auth): two users the router
    both knows still cannot link to each other, and their samples never meet (the router does not
    relay between peers; checked with zenoh 1.10.2: 0 of 5 samples)."""
    launch, secrets = secured_vehicle(tmp_path)
    other = write(tmp_path / "tracker.credentials", "tracker:t-secret\n")
    other.chmod(0o600)
    secrets.users.write_text(secrets.users.read_text() + "tracker:t-secret\n")
    config = (tmp_path / "vehicle.toml").read_text().replace(str(secrets.vehicle), str(other))
    tracker_config = write(tmp_path / "tracker.toml", config)
    text = launch.read_text()
    start = text.index('name = "tracker"')
    text = text[:start] + text[start:].replace(str(tmp_path / "vehicle.toml"), str(tracker_config), 1)
    checks = preflight(load_launch(write(launch, text)), READY)
    (tracker,) = by_name(checks, "tracker: login")
    assert tracker.status == "fail", tracker.detail
    # One message for the four nodes that share a deployment and a dictionary
    assert tracker.detail == (
        f"{other}: user 'tracker' is not in {secrets.vehicle}, the dictionary of nodes perception,"
        " controller, can_driver, mavlink: add its `tracker:<password>` line there"
    )
    (perception,) = by_name(checks, "perception: login")
    assert perception.status == "fail"
    assert f"user 'vehicle' is not in {other}, the dictionary of node tracker" in perception.detail
    assert "the router" not in perception.detail  # the router knows both users


# -- the sim's calibration against the simulated lidar (runtime/nodes/sim_calibration.py) -------


def sim_nodes(tmp_path: Path, world: Path, vehicle: Path | None = None) -> list[Check]:
    """The preflight of a world on `world` and a perception bridge and tracker on `vehicle`."""
    vehicle = vehicle or world
    text = "".join(
        f'[[process]]\nname = "{node}"\nnode = "{node}"\nconfig = "{config}"\n'
        for node, config in (("world", world), ("perception", vehicle), ("tracker", vehicle))
    )
    return preflight(load_launch(write(tmp_path / "launch.toml", text)), READY)


def test_a_calibration_that_is_not_the_simulated_lidars_fails_naming_both_files(tmp_path: Path) -> None:
    """mount_x 0.50 where the scenario's lidar sits at 0.30: "20 checks, 0 failed", and the run's
    estimation error 0.208 m (0.019 m matched). Likewise a ground_z_m of -0.3 against the
    scenario's sensor_height_m 0.8."""
    config = deployment(tmp_path, "[perception]\nmount_x = 0.5\n[perception.detector]\nground_z_m = -0.3\n")
    (row,) = by_name(sim_nodes(tmp_path, config), "world: calibration")
    assert row.status == "fail"
    scenario = str(DEPLOY / "scenarios" / "paper.toml")
    assert f"perception.mount_x = 0.5 ({config})" in row.detail
    assert f"the scenario's lidar.mount.x = 0.3 ({scenario})" in row.detail
    assert f"perception.detector.ground_z_m = -0.3 ({config})" in row.detail
    assert "lidar.points.sensor_height_m = 0.8" in row.detail
    assert row.detail.startswith("world, perception, tracker:")


def test_the_calibration_of_the_shipped_sim_matches_and_of_a_vehicle_is_not_checked() -> None:
    (row,) = by_name(preflight(load_launch(SIM), READY), "world: calibration")
    assert row.status == "ok" and "world, perception, tracker" in row.detail
    assert not [c for c in preflight(load_launch(VEHICLE), READY) if "calibration" in c.name]


def test_each_file_the_vehicles_nodes_read_is_compared_with_the_worlds_scenario(tmp_path: Path) -> None:
    """The world on the matching file, the perception bridge and tracker on another: that one fails."""
    (tmp_path / "w").mkdir()
    world = deployment(tmp_path / "w")
    vehicle = deployment(tmp_path, "[perception]\nmount_yaw_deg = 3.0\n")
    rows = by_name(sim_nodes(tmp_path, world, vehicle), "world: calibration")
    assert [(r.status, r.detail.split(" (")[0].split(":")[0]) for r in rows] == [
        ("ok", "world"),
        ("fail", "perception, tracker"),
    ]
    assert f"perception.mount_yaw_deg = 3 ({vehicle})" in rows[1].detail


def test_a_calibration_error_experiment_is_an_explicit_opt_in_and_warns(tmp_path: Path) -> None:
    config = deployment(tmp_path, "allow_calibration_mismatch = true\n[perception]\nmount_x = 0.5\n")
    (row,) = by_name(sim_nodes(tmp_path, config), "world: calibration")
    assert row.status == "warn" and "calibration-error experiment" in row.detail
    assert "perception.mount_x = 0.5" in row.detail


def test_a_negative_seed_fails_naming_the_field(tmp_path: Path) -> None:
    """Numpy's generator refused it in the world node at run time; the rows said only "expected
    non-negative integer", and the other nodes' rows were ok."""
    checks = sim_nodes(tmp_path, deployment(tmp_path, "seed = -1\n"))
    rows = [c for c in checks if c.name.endswith(": config")]
    assert len(rows) == 3 and all(c.status == "fail" for c in rows)
    assert "sim.seed: Input should be greater than or equal to 0" in rows[0].detail


@pytest.mark.skipif(not Path("/proc/self").exists(), reason="no procfs")
def test_a_log_dir_the_launcher_cannot_make_fails_where_os_access_says_yes() -> None:
    """As root os.access says /proc is writable, and the preflight called /proc/nope/logs ok; the
    launch then failed making it. The launcher's mkdir decides now (made and removed again)."""
    probes = dataclasses.replace(READY, creation_error=Probes().creation_error)  # os.access: yes, as root's
    (logs,) = by_name(preflight(load_launch(SIM), probes, log_dir="/proc/nope/logs"), "logs")
    assert logs.status == "fail" and "/proc/nope/logs: cannot be created" in logs.detail


def test_a_log_dir_the_launcher_can_make_is_ok_and_left_as_it_was(tmp_path: Path) -> None:
    probes = dataclasses.replace(READY, creation_error=Probes().creation_error)
    (logs,) = by_name(preflight(load_launch(SIM), probes, log_dir=tmp_path / "a" / "b" / "logs"), "logs")
    assert logs.status == "ok"
    assert list(tmp_path.iterdir()) == []  # what it made to try is gone
    (tmp_path / "a").write_text("")  # a file where a directory of the path should be
    (logs,) = by_name(preflight(load_launch(SIM), probes, log_dir=tmp_path / "a" / "logs"), "logs")
    assert logs.status == "fail" and (tmp_path / "a").read_text() == ""
