"""The CAN driver's start on a vehicle: no interface, a down one, no SocketCAN at all, each one line
naming the channel and the fix; an interface that is not CAN (`lo`, `eth0`) refused at once; the
systemd unit ordered after the interface.

These machines have no AF_CAN, so the node's own start shows that branch; the others run on a
sysfs tree of the test's own (the node reads /sys/class/net/<channel>/flags, type and operstate:
runtime/drivers/can/netif.py), and the real bind where AF_CAN and a CAN interface are there.
"""

from __future__ import annotations

import configparser
import errno
import os
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from runtime.drivers.can import BusConfig, open_bus
from runtime.drivers.can.bus import has_af_can
from runtime.errors import DriverError

REPO = Path(__file__).resolve().parents[1]
UNITS = REPO / "deploy" / "systemd"


def test_the_node_without_its_interface_exits_with_one_line_naming_the_channel_and_the_fix():
    """`ugv node can_driver --config deploy/config/vehicle.toml` here (no can0, no AF_CAN) ended in a
    38-line traceback, at every restart of its systemd unit."""
    proc = subprocess.run(
        [sys.executable, "-m", "runtime.cli", "node", "can_driver", "--config", "deploy/config/vehicle.toml"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 1 and len(lines) == 1, proc.stderr
    assert lines[0].startswith("ugv node can_driver: cannot open CAN bus socketcan:can0: "), lines
    assert "modprobe can_raw" in lines[0] or "ip link set can0 up" in lines[0], lines


def _sysfs(root: Path, name: str, flags: int) -> None:
    (root / name).mkdir(parents=True, exist_ok=True)
    (root / name / "flags").write_text(f"0x{flags:x}\n")


def test_the_interface_is_waited_for_until_it_is_there_and_up(tmp_path: Path):
    from runtime.drivers.can.bus import interface_problem, wait_for_interface

    assert interface_problem("can0", tmp_path) == "no such interface"
    assert interface_problem("../etc", tmp_path) == "no interface name"
    _sysfs(tmp_path, "can0", 0x80)  # IFF_NOARP, not IFF_UP: `ip link` says DOWN
    assert interface_problem("can0", tmp_path) == "down"
    t0 = time.monotonic()
    assert wait_for_interface("can0", 0.3, tmp_path) == "down" and time.monotonic() - t0 >= 0.3
    threading.Timer(0.3, _sysfs, (tmp_path, "can0", 0x81)).start()  # systemd-networkd brings it up
    assert wait_for_interface("can0", 5.0, tmp_path) is None
    assert time.monotonic() - t0 < 3.0


def test_each_way_of_failing_is_one_line_with_its_fix(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    import can

    import runtime.drivers.can.bus as bus

    monkeypatch.setattr(bus, "has_af_can", lambda: True)  # a vehicle's kernel
    monkeypatch.setattr(bus, "SYS_CLASS_NET", tmp_path)
    cfg = BusConfig(interface="socketcan", channel="can0", connect_timeout_s=0.2)
    with pytest.raises(DriverError) as missing:
        open_bus(cfg)
    assert str(missing.value) == (
        "cannot open CAN bus socketcan:can0: no such interface after 0.2 s: bring it up (`ip link set can0 up"
        " type can bitrate 500000`, docs/can.md), or set [can.bus] channel to the vehicle's CAN interface"
        " (`ip -br link` lists them)"
    )
    _sysfs(tmp_path, "can0", 0x80)
    with pytest.raises(DriverError, match=r"socketcan:can0: down after 0\.2 s: bring it up"):
        open_bus(cfg)
    _sysfs(tmp_path, "can0", 0x81)
    for code, text in ((errno.ENODEV, "no such interface: bring it up"), (errno.EPERM, "permission denied")):

        def refuse(*args: object, code: int = code, **kwargs: object) -> None:
            raise OSError(code, os.strerror(code))

        monkeypatch.setattr(can, "Bus", refuse)
        with pytest.raises(DriverError, match=text) as err:
            open_bus(cfg)
        assert "\n" not in str(err.value) and "socketcan:can0" in str(err.value)


def _unit(path: Path) -> configparser.ConfigParser:
    parser = configparser.ConfigParser(strict=False, interpolation=None)
    parser.optionxform = str  # type: ignore[assignment,method-assign]
    parser.read(path)
    return parser


def test_the_can_driver_unit_starts_only_with_its_interface():
    """The unit started whether or not can0 existed, and failed at every restart (RestartSec 0.5 s)."""
    import tomllib

    channel = tomllib.loads((REPO / "deploy" / "config" / "vehicle.toml").read_text())["can"]["bus"][
        "channel"
    ]
    device = f"sys-subsystem-net-devices-{channel}.device"
    dropin = _unit(UNITS / "ugv-node@can_driver.service.d" / f"{channel}.conf")
    assert dropin["Unit"]["BindsTo"] == device and dropin["Unit"]["After"] == device
    assert dropin["Install"]["WantedBy"] == device  # started again when the interface comes back
    template = _unit(UNITS / "ugv-node@.service")
    assert "BindsTo" not in template["Unit"]  # the other nodes do not wait for can0


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="no systemd-analyze here")
def test_the_units_verify(tmp_path: Path):
    # The units name /opt/ugv-runtime and its venv; verify wants an ExecStart that exists: this
    # checkout's, and the interpreter's own venv (a checkout's .venv, or wherever the tests run from).
    bin_dir = Path(sys.executable).parent
    if not (bin_dir / "ugv").exists():
        pytest.skip(f"no ugv console script beside {sys.executable}")
    shutil.copytree(UNITS, tmp_path, dirs_exist_ok=True)
    for path in tmp_path.rglob("*"):
        if path.is_file():
            text = path.read_text().replace("/opt/ugv-runtime/.venv/bin", str(bin_dir))
            path.write_text(text.replace("/opt/ugv-runtime", str(REPO)))
    units = ["ugv-node@can_driver.service", "ugv-node@tracker.service", "ugv-router.service"]
    env = {**os.environ, "SYSTEMD_UNIT_PATH": f"{tmp_path}:"}
    proc = subprocess.run(
        ["systemd-analyze", "verify", *units],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0 and "can0.conf" not in proc.stderr, proc.stderr


def _netdev(root: Path, name: str, kind: int, flags: int, operstate: str | None = None) -> None:
    """An interface in a sysfs tree of the test's own: its link type, flags and (given) operstate."""
    _sysfs(root, name, flags)
    (root / name / "type").write_text(f"{kind}\n")
    if operstate is not None:
        (root / name / "operstate").write_text(f"{operstate}\n")


def _kernel_bind(binds: list[str]) -> Callable[..., object]:
    """can.Bus as the kernel's raw_bind answers a socket bound to a non-CAN interface: ENODEV."""

    def bind(**kwargs: object) -> object:
        binds.append(str(kwargs["channel"]))
        raise OSError(errno.ENODEV, os.strerror(errno.ENODEV))

    return bind


@pytest.mark.parametrize(
    ("channel", "kind", "flags", "link_type"),
    [("lo", 772, 0x9, "772, loopback"), ("eth0", 1, 0x1003, "1, Ethernet")],  # IFF_UP|IFF_LOOPBACK, ...
)
def test_an_interface_that_is_up_but_not_can_is_refused_at_once_in_one_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, channel: str, kind: int, flags: int, link_type: str
):
    """`lo` and `eth0` are there and up: the driver went on to the bind, which the kernel refuses
    (ENODEV), and said "no such interface: bring it up (`ip link set lo up type can bitrate
    500000`...)", a fix that cannot work. The preflight refused them already (its link type row)."""
    import can

    import runtime.drivers.can.bus as bus

    monkeypatch.setattr(bus, "has_af_can", lambda: True)
    monkeypatch.setattr(bus, "SYS_CLASS_NET", tmp_path)
    binds: list[str] = []
    monkeypatch.setattr(can, "Bus", _kernel_bind(binds))
    _netdev(tmp_path, channel, kind, flags, "unknown" if channel == "lo" else "up")
    t0 = time.monotonic()
    with pytest.raises(DriverError) as refused:
        open_bus(BusConfig(interface="socketcan", channel=channel, connect_timeout_s=3.0))
    assert str(refused.value) == (
        f"cannot open CAN bus socketcan:{channel}: not a CAN interface (its link type {link_type}; a CAN"
        " interface's is 280): set [can.bus] channel to the vehicle's CAN interface (`ip -br link` lists"
        " them; `ip link` shows it as link/can)"
    )
    assert time.monotonic() - t0 < 1.0  # not waited for: no waiting makes it a CAN interface
    assert binds == []
    _netdev(tmp_path, "can0", 280, 0x81, "up")  # IFF_UP | IFF_NOARP: a CAN interface goes on to the bind
    with pytest.raises(DriverError):
        open_bus(BusConfig(interface="socketcan", channel="can0", connect_timeout_s=3.0))
    assert binds == ["can0"]


def test_a_bus_off_interface_is_waited_for_then_refused_with_its_fix(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
):
    """Up (IFF_UP) with no carrier (operstate 'down'): a controller in bus-off. Its socket binds and
    its frames go nowhere; the driver took it, the preflight called it 'down (ip link set can0 up)'
    when it is up. `restart-ms` restarts it: waited for, as a booting interface is."""
    import runtime.drivers.can.bus as bus
    from runtime.drivers.can.bus import interface_problem, wait_for_interface

    _netdev(tmp_path, "can0", 280, 0x81, "down")
    assert interface_problem("can0", tmp_path) == "bus-off (up, no carrier)"
    threading.Timer(0.3, _netdev, (tmp_path, "can0", 280, 0x81, "up")).start()  # restart-ms
    assert wait_for_interface("can0", 5.0, tmp_path) is None
    monkeypatch.setattr(bus, "has_af_can", lambda: True)
    monkeypatch.setattr(bus, "SYS_CLASS_NET", tmp_path)
    _netdev(tmp_path, "can0", 280, 0x81, "down")
    with pytest.raises(DriverError) as refused:
        open_bus(BusConfig(interface="socketcan", channel="can0", connect_timeout_s=0.2))
    assert str(refused.value).startswith(
        "cannot open CAN bus socketcan:can0: bus-off (up, no carrier) after 0.2 s: restart it (`ip link set"
        " can0 down`, then up; `restart-ms 100` restarts it by itself, docs/can.md)"
    )
    assert "\n" not in str(refused.value)


def test_without_sysfs_the_driver_leaves_the_interface_to_the_bind(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
):
    """No /sys/class/net (sysfs not mounted: a container without /sys) says nothing of can0: the
    driver waited its 5 s and said "no such interface" of an interface it could not see."""
    import can

    import runtime.drivers.can.bus as bus
    from runtime.drivers.can.bus import interface_problem

    assert interface_problem("can0", tmp_path / "missing") is None
    assert interface_problem("../etc", tmp_path / "missing") == "no interface name"
    monkeypatch.setattr(bus, "has_af_can", lambda: True)
    monkeypatch.setattr(bus, "SYS_CLASS_NET", tmp_path / "missing")
    binds: list[str] = []
    monkeypatch.setattr(can, "Bus", _kernel_bind(binds))
    t0 = time.monotonic()
    with pytest.raises(DriverError, match="socketcan:can0: no such interface: bring it up"):
        open_bus(BusConfig(interface="socketcan", channel="can0", connect_timeout_s=3.0))
    assert binds == ["can0"] and time.monotonic() - t0 < 1.0


@pytest.mark.skipif(not Path("/sys/class/net/lo/type").exists(), reason="no sysfs here")
def test_this_computers_lo_is_not_a_can_interface():
    """The real /sys/class/net: `lo` is up, and of link type 772 (the driver called it fine)."""
    from runtime.drivers.can.bus import interface_problem

    assert (
        interface_problem("lo")
        == "not a CAN interface (its link type 772, loopback; a CAN interface's is 280)"
    )


def _can_interfaces() -> list[str]:
    return [p.parent.name for p in Path("/sys/class/net").glob("*/type") if p.read_text().strip() == "280"]


@pytest.mark.skipif(
    not has_af_can() or not _can_interfaces(),
    reason="no AF_CAN, or no CAN interface (ip link add vcan0 type vcan)",
)
def test_the_kernel_binds_what_the_driver_lets_through_and_refuses_what_it_refuses():
    """On a computer with SocketCAN and a CAN interface (a vehicle's can0, a vcan): the real sysfs
    and the real bind. A CAN interface that is up opens; `lo` is refused before the bind."""
    from runtime.drivers.can.bus import interface_problem

    channel = _can_interfaces()[0]
    if interface_problem(channel) is None:
        with open_bus(BusConfig(interface="socketcan", channel=channel, connect_timeout_s=0.5)):
            pass
    with pytest.raises(DriverError, match="socketcan:lo: not a CAN interface"):
        open_bus(BusConfig(interface="socketcan", channel="lo", connect_timeout_s=0.5))
