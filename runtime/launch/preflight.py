"""Preflight: what a launch needs from its files and from this computer, checked before it starts.

`ugv launch FILE --check` runs every check and starts nothing. Why: each of these otherwise shows
only once the vehicle is being brought up, one at a time, as a node that keeps failing (a config
field out of range, a DBC that cannot carry the vehicle's limits, a missing TLS key: the router's
restarts), or not at all until the vehicle stands still (a clock that was never set makes every
lidar frame "from the future"; a computer and sensors that disagree make them stale). Here they
are one table, each naming its file and field or its cause, before anything moves.

Statuses: `fail` stops a launch (it would not come up, or would come up unsafe), `warn` runs
degraded (no real-time scheduling, a clock whose synchronisation is unknown), `ok`. The checks
reuse the nodes' own validation (the same functions raise at a node's start), and what they read
of this computer goes through `Probes`, so that tests give their own.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Literal

from runtime.errors import ConfigError
from runtime.launch.spec import LaunchSpec
from runtime.launch.supervisor import endpoint_host_port

if TYPE_CHECKING:
    import zenoh

    from runtime.nodes.settings import Deployment

Status = Literal["ok", "warn", "fail"]

# A wall clock before this has never been set (a computer without a real-time clock boots at its
# epoch, or at its image's build time): every sensor stamp would read years in its future.
CLOCK_FLOOR = time.mktime((2025, 1, 1, 0, 0, 0, 0, 0, -1))
# Nodes whose deployment section names a tracker file (and through it the vehicle file).
TRACKER_NODES = frozenset({"tracker", "controller"})


@dataclass(frozen=True)
class Check:
    name: str
    status: Status
    detail: str


def _ntp_synchronized() -> bool | None:
    """systemd's word on the clock's synchronisation (NTPSynchronized): None where it cannot say."""
    tool = shutil.which("timedatectl")
    if tool is None:
        return None
    try:
        out = subprocess.run(
            [tool, "show", "--property=NTPSynchronized", "--value"],
            capture_output=True,
            text=True,
            timeout=2.0,
            check=False,
        )
    except (OSError, subprocess.TimeoutExpired):
        return None
    value = out.stdout.strip()
    return {"yes": True, "no": False}.get(value) if out.returncode == 0 else None


def _port_free(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def _can_interface(channel: str) -> str | None:
    """A SocketCAN interface's state ('up', 'down', ...), or None if there is no such interface."""
    state = Path("/sys/class/net") / channel / "operstate"
    try:
        return state.read_text().strip()
    except OSError:
        return None


CAP_SYS_NICE = 23  # linux/capability.h


def _realtime_allowed() -> bool:
    """Whether this process may take SCHED_FIFO: CAP_SYS_NICE in its effective set (root has it;
    a unit may grant it, AmbientCapabilities=) or an RLIMIT_RTPRIO above 0."""
    import resource

    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("CapEff:") and int(line.split()[1], 16) >> CAP_SYS_NICE & 1:
                return True
    except (OSError, ValueError, IndexError):
        if os.geteuid() == 0:
            return True
    soft, _ = resource.getrlimit(resource.RLIMIT_RTPRIO)
    return soft == resource.RLIM_INFINITY or soft > 0


@dataclass(frozen=True)
class Probes:
    """What the checks read of this computer."""

    now: Callable[[], float] = time.time
    ntp_synchronized: Callable[[], bool | None] = _ntp_synchronized
    port_free: Callable[[str, int], bool] = _port_free
    can_interface: Callable[[str], str | None] = _can_interface
    has_af_can: Callable[[], bool] = lambda: hasattr(socket, "AF_CAN")
    realtime_allowed: Callable[[], bool] = _realtime_allowed
    writable: Callable[[Path], bool] = lambda p: os.access(p, os.W_OK)


@dataclass
class _Report:
    checks: list[Check] = field(default_factory=list)

    def add(self, name: str, status: Status, detail: str) -> None:
        self.checks.append(Check(name, status, detail))


def _files(cfg: zenoh.Config, keys: tuple[str, ...]) -> Iterator[tuple[str, str]]:
    from runtime.bus.session import config_value

    for key in keys:
        value = config_value(cfg, key)
        if isinstance(value, str) and value:
            yield key, value


# Files a zenoh config names that zenoh opens only when it starts (the router's TLS and passwords).
ZENOH_FILE_KEYS = (
    "transport/auth/usrpwd/dictionary_file",
    "transport/link/tls/listen_certificate",
    "transport/link/tls/listen_private_key",
    "transport/link/tls/root_ca_certificate",
    "transport/link/tls/connect_certificate",
    "transport/link/tls/connect_private_key",
)


def _zenoh(report: _Report, name: str, path: Path, router: bool) -> None:
    from runtime.bus.session import config_value, load_config

    try:
        cfg = load_config(path)
    except ConfigError as exc:  # multicast on, no mode, no endpoints, every interface: refused here too
        report.add(name, "fail", str(exc))
        return
    mode = config_value(cfg, "mode")
    if router and mode != "router":
        report.add(name, "fail", f"{path}: not a router config (mode {mode!r})")
        return
    missing = [f"{key} = {value}" for key, value in _files(cfg, ZENOH_FILE_KEYS) if not Path(value).is_file()]
    if missing:
        report.add(name, "fail", f"{path}: no such file: {'; '.join(missing)}")
        return
    report.add(name, "ok", f"{path}: mode {mode}, multicast scouting off")


def _deployment(
    report: _Report, spec: LaunchSpec, node: str, config: str, probes: Probes
) -> Deployment | None:
    """A node's deployment file and what it names, checked as the node checks them at its start;
    the deployment, or None if it does not load."""
    from runtime.nodes.settings import load_deployment

    path = spec.resolve(config).resolve()
    name = f"{node}: config"
    try:
        dep = load_deployment(path)
        detail = f"{path}"
        if node in TRACKER_NODES:
            detail += "; " + _tracker_files(dep, node)
        if node in ("world", "drone"):  # the simulated world's scenario
            from runtime.scenario.model import load_scenario

            load_scenario(dep.resolve(dep.sim.scenario))
            detail += f"; scenario {dep.resolve(dep.sim.scenario).resolve()}"
        if node in ("can_driver", "ecu", "controller"):
            from runtime.drivers.can.codec import CanCodec

            CanCodec(str(dep.resolve(dep.can.dbc)))
    except ConfigError as exc:
        report.add(name, "fail", str(exc))
        return None
    except (OSError, ValueError) as exc:  # a DBC that cannot be read or parsed
        report.add(name, "fail", f"{path}: {exc}")
        return None
    report.add(name, "ok", detail)
    if node == "can_driver":
        _can(report, dep.can.bus.interface, dep.can.bus.channel, probes)
    if node == "perception" and dep.cpu_latency.hold:
        device = Path(dep.cpu_latency.device)
        if device.exists() and probes.writable(device):
            report.add("perception: cpu latency", "ok", f"{device} writable")
        else:
            report.add(
                "perception: cpu latency",
                "warn",
                f"{device} not writable: idle CPUs may sleep deeply (docs/deploy.md, the udev rule)",
            )
    return dep


def _tracker_files(dep: Deployment, node: str) -> str:
    """Load the tracker and vehicle files as the node does (ConfigError naming file and field)."""
    from runtime.nodes.controller import check_forecast_covers_timeout, check_vehicle_fits_can
    from runtime.tracker_config import load_tracker, vehicle_path
    from runtime.vehicle.params import load_vehicle

    tracker = load_tracker(dep.resolve(dep.tracker))
    tracker.pipeline(dep.control.pipeline)
    vehicle = load_vehicle(vehicle_path(tracker))
    if node == "controller":
        from runtime.drivers.can.codec import CanCodec

        check_forecast_covers_timeout(tracker, dep.control.prediction_timeout_s)
        codec = CanCodec(str(dep.resolve(dep.can.dbc)))
        check_vehicle_fits_can(vehicle, str(vehicle_path(tracker)), codec)
    return f"tracker {Path(tracker.source).resolve()}, vehicle {vehicle_path(tracker).resolve()}"


def _can(report: _Report, interface: str, channel: str, probes: Probes) -> None:
    if interface != "socketcan":
        report.add("can_driver: bus", "ok", f"{interface} {channel} (not SocketCAN: no interface to check)")
        return
    if not probes.has_af_can():
        report.add("can_driver: bus", "fail", f"socketcan {channel}: this kernel or Python has no AF_CAN")
        return
    state = probes.can_interface(channel)
    if state is None:
        report.add("can_driver: bus", "fail", f"socketcan {channel}: no such interface (ip link)")
    elif state not in ("up", "unknown"):  # a vcan reports 'unknown' once up
        report.add("can_driver: bus", "fail", f"socketcan {channel}: {state} (ip link set {channel} up)")
    else:
        report.add("can_driver: bus", "ok", f"socketcan {channel}: {state}")


def _clock(report: _Report, probes: Probes) -> None:
    now = probes.now()
    stamp = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime(now))
    if not now >= CLOCK_FLOOR:
        report.add(
            "clock",
            "fail",
            f"the wall clock reads {stamp}: never set; every sensor stamp would be from its future"
            ' (docs/deploy.md "Clocks")',
        )
        return
    synced = probes.ntp_synchronized()
    if synced:
        report.add("clock", "ok", f"{stamp}, synchronised (NTP)")
    elif synced is None:
        report.add("clock", "warn", f"{stamp}; synchronisation unknown (no timedatectl): check chrony / PTP")
    else:
        report.add(
            "clock",
            "warn",
            f"{stamp}, not synchronised: a step once it is would stop the vehicle if its sensors"
            ' disagree (docs/deploy.md "Clocks")',
        )


def preflight(spec: LaunchSpec, probes: Probes | None = None) -> list[Check]:
    """Every check of the launch, in the order of the table; nothing is started."""
    probes = probes or Probes()
    report = _Report()
    _clock(report, probes)
    if spec.router is not None:
        for endpoint in (spec.router.listen, *spec.router.extra_listen):
            try:
                host, port = endpoint_host_port(endpoint)
            except ValueError:
                report.add("router: listen", "fail", f"{endpoint}: not <proto>/<host>:<port>")
                continue
            free = probes.port_free(host, port)
            report.add(
                "router: listen",
                "ok" if free else "fail",
                f"{endpoint}" + ("" if free else ": in use (another router or launch listens there)"),
            )
        if spec.router.config is not None:
            _zenoh(report, "router: zenoh", spec.resolve(spec.router.config).resolve(), router=True)
    seen: set[Path] = set()  # the zenoh configs and credential files checked (nodes share them)
    for proc in spec.process:
        if proc.node is None or proc.config is None:
            continue
        dep = _deployment(report, spec, proc.node, proc.config, probes)
        if dep is None:
            continue
        path = dep.resolve(dep.zenoh.config).resolve()
        if path not in seen:
            seen.add(path)
            _zenoh(report, "nodes: zenoh", path, router=False)
        if dep.zenoh.credentials is not None:
            cred = dep.resolve(dep.zenoh.credentials).resolve()
            if cred not in seen:
                seen.add(cred)
                ok = cred.is_file() and os.access(cred, os.R_OK)
                status: Status = "ok" if ok else "fail"
                report.add("nodes: credentials", status, f"{cred}" + ("" if ok else ": cannot be read"))
    wants_rt = [p.name for p in spec.process if p.realtime_priority is not None]
    if spec.router is not None and spec.router.realtime_priority is not None:
        wants_rt.insert(0, "router")
    if wants_rt:
        allowed = probes.realtime_allowed()
        report.add(
            "realtime",
            "ok" if allowed else "warn",
            f"SCHED_FIFO for {', '.join(wants_rt)}"
            + ("" if allowed else ": not permitted (CAP_SYS_NICE); they run on the default scheduler"),
        )
    if spec.log_dir is not None:
        log_dir = spec.resolve(spec.log_dir)
        parent = next((p for p in (log_dir, *log_dir.parents) if p.exists()), None)
        ok = parent is not None and parent.is_dir() and probes.writable(parent)
        report.add("logs", "ok" if ok else "fail", f"{log_dir}" + ("" if ok else ": cannot be written"))
    return report.checks
