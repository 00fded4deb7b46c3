"""`ugv launch FILE --check`: the preflight's checks on the shipped launch files and on broken ones.

What it reads of this computer (the clock, ports, the CAN interface, permissions) goes through
`Probes`: each test gives its own, so the results do not depend on the machine. Nothing starts.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import pytest

from runtime.cli import main
from runtime.launch.preflight import Check, Probes, preflight
from runtime.launch.spec import load_launch

DEPLOY = Path(__file__).resolve().parents[1] / "deploy"
SIM, VEHICLE = DEPLOY / "launch" / "sim.toml", DEPLOY / "launch" / "vehicle.toml"

# A computer ready to launch: set and synchronised clock, free ports, can0 up, real-time allowed.
READY = Probes(
    now=time.time,
    ntp_synchronized=lambda: True,
    port_free=lambda host, port: True,
    can_interface=lambda channel: "up",
    has_af_can=lambda: True,
    realtime_allowed=lambda: True,
    writable=lambda path: True,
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
    probes = dataclasses.replace(READY, can_interface=lambda channel: state)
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
    probes = dataclasses.replace(READY, port_free=lambda host, port: port != 7448)
    listens = by_name(preflight(load_launch(VEHICLE), probes), "router: listen")
    assert [c.status for c in listens] == ["ok", "fail"] and "in use" in listens[1].detail


def test_missing_permissions_warn_or_fail() -> None:
    probes = dataclasses.replace(READY, realtime_allowed=lambda: False, writable=lambda path: False)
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
) -> Path:
    """A deployment file in tmp_path naming the shipped files (or these) absolutely, plus `extra`."""
    path = tmp_path / "deployment.toml"
    dbc = DEPLOY / "can" / "ugv.dbc"
    path.write_text(f'tracker = "{tracker}"\n[zenoh]\nconfig = "{zenoh}"\n[can]\ndbc = "{dbc}"\n{extra}')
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
