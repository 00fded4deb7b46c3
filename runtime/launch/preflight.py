"""Preflight: what a launch needs from its files and from this computer, checked before it starts.

`ugv launch FILE --check` runs every check and starts nothing. Why: each of these otherwise shows
only once the vehicle is being brought up, one at a time, as a node that keeps failing (a config
field out of range, a DBC that cannot carry the vehicle's limits, a missing TLS key: the router's
restarts), or not at all until the vehicle stands still (a clock that was never set makes every
lidar frame "from the future"; a computer and sensors that disagree make them stale). Here they
are one table, each naming its file and field or its cause, before anything moves.

Statuses: `fail` stops a launch (it would not come up, or would come up unsafe), `warn` runs
degraded (no real-time scheduling, a clock whose synchronisation is unknown, a process with
`required = false` that would keep failing), `ok`. The checks reuse the nodes' own validation
(the same functions raise at a node's start) on the configs as the launcher hands them over (the
router's `--listen`, the nodes' `--connect`; `preflight`'s router_endpoint and log_dir stand for
`ugv launch`'s --router and --log-dir), and what they read of this computer goes through
`Probes`, so that tests give their own. No zenoh session is opened, no kernel compiled, no
process started.
"""

from __future__ import annotations

import errno
import os
import shlex
import shutil
import socket
import stat
import subprocess
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from runtime.errors import ConfigError
from runtime.launch.spec import ROUTER_NAME, LaunchSpec, ProcessSpec
from runtime.launch.supervisor import endpoint_host_port

if TYPE_CHECKING:
    import zenoh

    from runtime.nodes.settings import Deployment

Status = Literal["ok", "warn", "fail"]

# A wall clock before this has never been set (a computer without a real-time clock boots at its
# epoch, or at its image's build time): every sensor stamp would read years in its future.
CLOCK_FLOOR = time.mktime((2025, 1, 1, 0, 0, 0, 0, 0, -1))

# zenoh link protocols by the socket their listener binds. The launcher waits for its router with
# a TCP connect (supervisor.wait_listening), so the router's own `listen` must be one of TCP_LINKS.
TCP_LINKS = frozenset({"tcp", "tls", "ws"})
UDP_LINKS = frozenset({"udp", "quic"})
UNIX_LINKS = frozenset({"unixsock-stream"})
TLS_LINKS = frozenset({"tls", "quic"})

# What a failure to load a file raises: ConfigError from our loaders; OSError, ValueError (a NUL
# byte in a path, a pydantic error) and RuntimeError (pathlib's "Symlink loop") from below them.
LOAD_ERRORS = (ConfigError, OSError, ValueError, RuntimeError)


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


def _bind_error(kind: Literal["tcp", "udp"], host: str, port: int) -> str | None:
    """Why a `kind` socket cannot bind host:port (as the router's listener would), or None if it can."""
    sock_type = socket.SOCK_STREAM if kind == "tcp" else socket.SOCK_DGRAM
    try:
        # The address as zenoh resolves it (a name, an IPv6 literal): bind what it resolves to.
        family, _, _, _, address = socket.getaddrinfo(host, port, type=sock_type)[0]
        with socket.socket(family, sock_type) as s:
            if kind == "tcp":  # a socket of a stopped router in TIME_WAIT does not stop a new one
                s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind(address)
    except UnicodeError:  # a host name the resolver cannot encode ("a..b")
        return "cannot bind it: not a host name"
    except OSError as exc:
        if exc.errno == errno.EADDRINUSE:
            return "in use (another router or launch listens there)"
        return f"cannot bind it: {exc.strerror or exc}"
    return None


def _unix_in_use(path: str) -> bool:
    """Whether a process accepts connections on the Unix socket `path` (zenoh would take it over)."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(0.2)
        try:
            s.connect(path)
        except (OSError, ValueError):
            return False
    return True


def _can_interface(channel: str) -> str | None:
    """A SocketCAN interface's state ('up', 'down', ...), or None if there is no such interface."""
    state = Path("/sys/class/net") / channel / "operstate"
    try:
        return state.read_text().strip()
    except (OSError, ValueError):  # ValueError: a NUL in the name, no interface of that name
        return None


CAP_SYS_NICE = 23  # linux/capability.h


def _has_cap_sys_nice() -> bool | None:
    """CAP_SYS_NICE in this process's effective set (root has it; a unit may grant it,
    AmbientCapabilities=); None where /proc cannot say."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("CapEff:"):
                return bool(int(line.split()[1], 16) >> CAP_SYS_NICE & 1)
    except (OSError, ValueError, IndexError):
        pass
    return None


def _rtprio_limit() -> float:
    """The soft RLIMIT_RTPRIO: the highest SCHED_FIFO priority an unprivileged process may take."""
    import resource

    soft, _ = resource.getrlimit(resource.RLIMIT_RTPRIO)
    return float("inf") if soft == resource.RLIM_INFINITY else float(soft)


def _realtime_allowed(priority: int) -> bool:
    """Whether this process may take SCHED_FIFO at `priority`: CAP_SYS_NICE, or an RLIMIT_RTPRIO of
    at least `priority` (the kernel refuses a priority above it: a limit of 5 refuses the 10 asked)."""
    cap = _has_cap_sys_nice()
    if cap or (cap is None and os.geteuid() == 0):
        return True
    return _rtprio_limit() >= priority


def _writable(path: Path) -> bool:
    # A directory takes files only with search permission too (the supervisor asks W_OK | X_OK)
    return os.access(path, os.W_OK | (os.X_OK if path.is_dir() else 0))


@dataclass(frozen=True)
class Probes:
    """What the checks read of this computer."""

    now: Callable[[], float] = time.time
    ntp_synchronized: Callable[[], bool | None] = _ntp_synchronized
    bind_error: Callable[[Literal["tcp", "udp"], str, int], str | None] = _bind_error
    unix_in_use: Callable[[str], bool] = _unix_in_use
    can_interface: Callable[[str], str | None] = _can_interface
    has_af_can: Callable[[], bool] = lambda: hasattr(socket, "AF_CAN")
    realtime_allowed: Callable[[int], bool] = _realtime_allowed
    writable: Callable[[Path], bool] = _writable


@dataclass
class _Report:
    checks: list[Check] = field(default_factory=list)
    # The first row of each failure message: a broken file the sim launch's eight nodes share is
    # written out once, the other rows point at it.
    first_with: dict[str, str] = field(default_factory=dict)

    def add(self, name: str, status: Status, detail: str, proc: ProcessSpec | None = None) -> None:
        if status == "fail" and proc is not None and not proc.required:
            # The launcher runs on without a process that is not required: degraded, not stopped
            status, detail = "warn", f"{detail} (required = false: the launch runs on without it)"
        self.checks.append(Check(name, status, detail))

    def failed(self, name: str, detail: str, proc: ProcessSpec | None = None) -> None:
        first = self.first_with.setdefault(detail, name)
        if first != name:
            detail = f"{detail.splitlines()[0]} (as for {first}, above)"
        self.add(name, "fail", detail, proc)


# -- endpoints --------------------------------------------------------------------------------


def _split_endpoint(endpoint: str) -> tuple[str, str]:
    """'tls/127.0.0.1:7448?x=1#iface=lo' -> ('tls', '127.0.0.1:7448'): zenoh's `proto/address`,
    without its metadata (after '?') and its config (after '#'); ValueError if it has no proto."""
    proto, sep, rest = endpoint.partition("/")
    if not sep or not proto or not rest:
        raise ValueError(endpoint)
    return proto, rest.split("#", 1)[0].split("?", 1)[0]


def _listen(report: _Report, endpoint: str, main: bool, probes: Probes) -> None:
    """One router listen endpoint: free to bind, by its protocol's socket."""
    name = "router: listen"
    try:
        proto, address = _split_endpoint(endpoint)
    except ValueError:
        report.failed(name, f"{endpoint}: not a zenoh endpoint <proto>/<address>")
        return
    if main and proto not in TCP_LINKS:
        report.failed(
            name,
            f"{endpoint}: the launcher waits for its router to accept TCP connections on this"
            " endpoint: give [router].listen (or --router) as tcp/<host>:<port> (tls, ws too), other"
            " links in extra_listen",
        )
        return
    if proto in TCP_LINKS or proto in UDP_LINKS:
        try:
            host, port = endpoint_host_port(endpoint)  # as the launcher reads it
            if not host or not 0 <= port <= 65535:  # what the launcher would only find at its start
                raise ValueError(endpoint)
        except ValueError:
            report.failed(name, f"{endpoint}: not {proto}/<host>:<port>")
            return
        error = probes.bind_error("tcp" if proto in TCP_LINKS else "udp", host, port)
    elif proto in UNIX_LINKS:
        path = Path(address)
        if not (path.parent.is_dir() and probes.writable(path.parent)):
            error = f"{path.parent} is not a writable directory (zenoh creates the socket there)"
        elif probes.unix_in_use(address):
            error = "in use (another router or launch listens there; zenoh would take the path over)"
        else:
            error = None
    else:
        report.add(name, "warn", f"{endpoint}: a {proto} link, not checked here")
        return
    if error is None:
        report.add(name, "ok", endpoint)
    else:
        report.failed(name, f"{endpoint}: {error}")


# -- zenoh configs ----------------------------------------------------------------------------


def _endpoint_list(cfg: zenoh.Config, key: str) -> list[str]:
    from runtime.bus.session import config_value

    value = config_value(cfg, key)
    if isinstance(value, dict):  # zenoh allows one list per mode
        value = value.get(config_value(cfg, "mode"))
    return [v for v in value or () if isinstance(v, str)]


def _config_problems(cfg: zenoh.Config) -> list[str]:
    """What zenoh would refuse once it starts on the effective config: each file it opens then (the
    usrpwd dictionary; the TLS files of the TLS links it listens on or dials, and only those: one
    named for a link the config does not use is never opened) unreadable or not PEM, and a TLS
    listener without its certificate or key."""
    from runtime.bus.session import config_value

    listen = _endpoint_list(cfg, "listen/endpoints")
    tls_listen = [ep for ep in listen if ep.partition("/")[0] in TLS_LINKS]
    tls_connect = any(ep.partition("/")[0] in TLS_LINKS for ep in _endpoint_list(cfg, "connect/endpoints"))
    mtls = config_value(cfg, "transport/link/tls/enable_mtls") is True
    tls = "transport/link/tls/"
    wanted = (
        ("transport/auth/usrpwd/dictionary_file", True, False),
        (tls + "listen_certificate", bool(tls_listen), True),
        (tls + "listen_private_key", bool(tls_listen), True),
        (tls + "root_ca_certificate", tls_connect or (bool(tls_listen) and mtls), True),
        (tls + "connect_certificate", tls_connect, True),
        (tls + "connect_private_key", tls_connect, True),
    )
    problems = []
    for key, used, pem in wanted:
        value = config_value(cfg, key)
        if used and isinstance(value, str) and value and (problem := _file_problem(value, pem)) is not None:
            problems.append(f"{key} = {value}: {problem}")
    for ep in tls_listen:
        # An endpoint's own settings after '#' ("k=v;k=v", zenoh's `<what>_file|_raw|_base64`) come
        # before the config's
        own = dict(item.partition("=")[::2] for item in ep.partition("#")[2].split(";") if item)
        for what in ("listen_certificate", "listen_private_key"):
            if f"{what}_file" in own:
                if (problem := _file_problem(own[f"{what}_file"], True)) is not None:
                    problems.append(f"{ep}: {what}_file = {own[f'{what}_file']}: {problem}")
            elif (
                f"{what}_raw" not in own
                and f"{what}_base64" not in own
                and not (config_value(cfg, tls + what) or config_value(cfg, tls + what + "_base64"))
            ):
                problems.append(f"{tls}{what} not set: zenoh cannot create the TLS listener {ep}")
    return problems


def _file_problem(path: str, pem: bool) -> str | None:
    """Why zenoh could not use the file (relative paths: from this directory, as the launcher's
    processes inherit it), or None."""
    try:
        if not stat.S_ISREG(os.stat(path).st_mode):  # a FIFO would block the read below
            return "not a regular file"
        with open(path, "rb") as fh:
            head = fh.read(1 << 16)
    except (OSError, ValueError) as exc:
        return f"cannot be read ({getattr(exc, 'strerror', None) or exc})"
    if pem and b"-----BEGIN " not in head:  # zenoh's rustls reads PEM only
        return "not PEM (no -----BEGIN line)"
    return None


def _zenoh(
    report: _Report,
    name: str,
    source: Path | Mapping[str, Any],
    *,
    listen: list[str] | None = None,
    connect: list[str] | None = None,
    credentials: Path | None = None,
    router: bool = False,
) -> None:
    """A zenoh config as its process loads it: the launcher's overrides (the router's --listen, the
    nodes' --connect), the credentials applied, the result checked as the session's open checks it."""
    from runtime.bus.auth import apply_auth
    from runtime.bus.session import check_config, config_value, load_config

    where = str(source) if isinstance(source, Path) else "[router] (no config: a loopback router)"
    try:
        cfg = load_config(source, listen=listen, connect=connect)
        mode = config_value(cfg, "mode")
        if router and mode != "router":
            raise ConfigError(f"{source}: not a router config (mode {mode!r})")
        if credentials is not None:
            apply_auth(cfg, credentials=credentials, source=str(source))
            check_config(cfg, str(source))
    except LOAD_ERRORS as exc:  # multicast on, no mode, no endpoints, every interface: refused here too
        detail = str(exc).removeprefix("<config mapping>: ")
        report.failed(name, detail if isinstance(source, Path) else f"{where}: {detail}")
        return
    problems = _config_problems(cfg)
    if problems:
        report.failed(name, f"{where}: {'; '.join(problems)}")
        return
    report.add(name, "ok", f"{where}: mode {mode}, multicast scouting off")


def _credentials(report: _Report, path: Path) -> bool:
    """The nodes' credentials file, refused as `ugv node` refuses it (readable by group or others,
    not one `user:password` line)."""
    from runtime.bus.auth import check_private, read_credentials

    try:
        check_private(path)
        if not path.is_file():  # a FIFO would block the read
            raise ConfigError(f"{path}: not a regular file")
        read_credentials(path)
    except ConfigError as exc:
        report.failed("nodes: credentials", str(exc))
        return False
    report.add("nodes: credentials", "ok", f"{path}: private, one user:password line")
    return True


# -- processes --------------------------------------------------------------------------------


def _config_path(spec: LaunchSpec, proc: ProcessSpec) -> Path | None:
    """The node's deployment file as the launcher hands it over: `config` (relative to the launch
    file), or a `--config` in the process's `args` (passed as written: relative to this directory)."""
    if proc.config is not None:
        return spec.resolve(proc.config)
    args = proc.args
    for i, arg in enumerate(args):
        if arg == "--config" and i + 1 < len(args):
            return Path(args[i + 1])
        if arg.startswith("--config="):
            return Path(arg.partition("=")[2])
    return None


def _node_files(dep: Deployment, node: str, worlds: dict[tuple[Path, int], str]) -> str:
    """What `node` loads at its start beside its deployment, loaded as the node does (a ConfigError
    naming file and field); the files, for the row."""
    parts: list[str] = []
    if node in ("tracker", "controller", "ecu"):
        from runtime.tracker_config import load_tracker, vehicle_path
        from runtime.vehicle.params import load_vehicle

        if node == "controller":
            from runtime.nodes.controller import checked_files

            tracker, vehicle = checked_files(dep)  # the controller's own start-up checks
        else:
            tracker = load_tracker(dep.resolve(dep.tracker))
            if node == "tracker":
                tracker.pipeline(dep.control.pipeline)
            else:
                vehicle = load_vehicle(vehicle_path(tracker))
        parts.append(f"tracker {Path(tracker.source).resolve()}")
        if node != "tracker":
            parts.append(f"vehicle {vehicle_path(tracker).resolve()}")
        if node == "ecu":
            from runtime.sim.ecu import EcuParams

            try:
                EcuParams.from_vehicle(vehicle, command_timeout_s=dep.can.command_timeout_s)
            except ValueError as exc:
                raise ConfigError(f"{vehicle_path(tracker)}: the simulated ECU refuses it: {exc}") from None
    if node in ("world", "drone", "ecu"):  # the simulated world's scenario
        from runtime.scenario.model import load_scenario

        scenario_path = dep.resolve(dep.sim.scenario).resolve()
        scenario = load_scenario(scenario_path)
        parts.append(f"scenario {scenario_path}")
        key = (scenario_path, dep.sim.seed)
        if node != "ecu" and key not in worlds:
            # The world and the drone build it at their start: a recorded track (CSV, tlog) is read here
            from runtime.sim.world import make_world

            make_world(scenario, dep.sim.seed)
            worlds[key] = node
    if node in ("can_driver", "ecu"):
        from runtime.drivers.can.codec import CanCodec

        CanCodec(str(dep.resolve(dep.can.dbc)))
        parts.append(f"DBC {dep.resolve(dep.can.dbc).resolve()}")
    return "; ".join(parts)


def _can(report: _Report, proc: ProcessSpec, interface: str, channel: str, probes: Probes) -> None:
    name = f"{proc.name}: bus"
    if interface != "socketcan":
        report.add(name, "ok", f"{interface} {channel} (not SocketCAN: no interface to check)")
        return
    if not probes.has_af_can():
        report.add(name, "fail", f"socketcan {channel}: this kernel or Python has no AF_CAN", proc)
        return
    state = probes.can_interface(channel)
    if state is None:
        report.add(name, "fail", f"socketcan {channel!r}: no such interface (ip link)", proc)
    elif state not in ("up", "unknown"):  # a vcan reports 'unknown' once up
        report.add(name, "fail", f"socketcan {channel}: {state} (ip link set {channel} up)", proc)
    else:
        report.add(name, "ok", f"socketcan {channel}: {state}")


def _command(report: _Report, proc: ProcessSpec) -> None:
    """A raw command's program, found as the launcher's Popen finds it (the process's PATH)."""
    assert proc.command is not None
    name = f"{proc.name}: command"
    if not proc.command:
        report.add(name, "fail", "an empty command", proc)
        return
    program = sys.executable if proc.command[0] == "{python}" else proc.command[0]
    if "/" in program:
        found = program if os.path.isfile(program) and os.access(program, os.X_OK) else None
    else:
        path = os.pathsep.join(os.get_exec_path({**os.environ, **proc.env}))
        found = shutil.which(program, path=path)
    if found is None:
        report.add(name, "fail", f"{shlex.join(proc.command)}: no executable {program!r}", proc)
    else:
        report.add(name, "ok", found)


@dataclass
class _Seen:
    """The zenoh configs and credential files checked: the nodes share them, one row each."""

    zenoh: set[tuple[Path, Path | None, tuple[str, ...]]] = field(default_factory=set)
    credentials: dict[Path, bool] = field(default_factory=dict)
    worlds: dict[tuple[Path, int], str] = field(default_factory=dict)


def _node(
    report: _Report,
    spec: LaunchSpec,
    proc: ProcessSpec,
    connect: list[str] | None,
    seen: _Seen,
    probes: Probes,
) -> None:
    """A node process: its deployment file and what it names, checked as the node checks them at
    its start, then its zenoh config and credentials."""
    from runtime.nodes.settings import load_deployment

    assert proc.node is not None
    name = f"{proc.name}: config"
    given = _config_path(spec, proc)
    if given is None:
        report.add(name, "fail", f"node {proc.node} without `config`: `ugv node` needs --config", proc)
        return
    try:
        path = given.resolve()
        dep = load_deployment(path)
        files = _node_files(dep, proc.node, seen.worlds)
    except LOAD_ERRORS as exc:
        detail = str(exc)
        if not isinstance(exc, ConfigError):  # the loaders' ConfigErrors name their file already
            detail = f"{given}: {detail}"
        report.failed(name, detail, proc)
        return
    report.add(name, "ok", f"{path}; {files}" if files else str(path))
    if proc.node in ("can_driver", "ecu"):
        _can(report, proc, dep.can.bus.interface, dep.can.bus.channel, probes)
    if proc.node == "perception" and dep.cpu_latency.hold:
        device = Path(dep.cpu_latency.device)
        if device.exists() and probes.writable(device):
            report.add(f"{proc.name}: cpu latency", "ok", f"{device} writable")
        else:
            report.add(
                f"{proc.name}: cpu latency",
                "warn",
                f"{device} not writable: idle CPUs may sleep deeply (docs/deploy.md, the udev rule)",
            )
    credentials = None
    if dep.zenoh.credentials is not None:
        credentials = dep.resolve(dep.zenoh.credentials).resolve()
        if credentials not in seen.credentials:
            seen.credentials[credentials] = _credentials(report, credentials)
        if not seen.credentials[credentials]:
            credentials = None  # failed above; the zenoh config is checked without it
    zenoh_path = dep.resolve(dep.zenoh.config).resolve()
    key = (zenoh_path, credentials, tuple(connect or ()))
    if key not in seen.zenoh:
        seen.zenoh.add(key)
        _zenoh(report, "nodes: zenoh", zenoh_path, connect=connect, credentials=credentials)


def _clock(report: _Report, probes: Probes) -> None:
    now = probes.now()
    stamp = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime(now)) if now == now else str(now)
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


def _logs(report: _Report, log_dir: Path, probes: Probes) -> None:
    """The log directory: created by the launcher before anything starts (its parents too)."""
    try:
        parent = next((p for p in (log_dir, *log_dir.parents) if p.exists()), None)
        ok = parent is not None and parent.is_dir() and probes.writable(parent)
    except (OSError, ValueError):  # a NUL in the path: mkdir would raise too
        ok = False
    report.add("logs", "ok" if ok else "fail", f"{log_dir}" + ("" if ok else ": cannot be written"))


def preflight(
    spec: LaunchSpec,
    probes: Probes | None = None,
    *,
    router_endpoint: str | None = None,
    log_dir: str | Path | None = None,
) -> list[Check]:
    """Every check of the launch, in the order of the table; nothing is started.

    `router_endpoint` and `log_dir`: `ugv launch`'s --router and --log-dir, which replace the launch
    file's [router].listen and log_dir (the nodes then connect to that endpoint, with or without a
    [router]).
    """
    probes = probes or Probes()
    report = _Report()
    _clock(report, probes)
    endpoint = router_endpoint or (spec.router.listen if spec.router else None)
    if spec.router is not None and endpoint is not None:
        listen = [endpoint, *spec.router.extra_listen]  # the router's --listen, replacing the file's
        for i, ep in enumerate(listen):
            _listen(report, ep, i == 0, probes)
        if spec.router.config is None:
            from runtime.bus.session import loopback_config

            _zenoh(report, "router: zenoh", loopback_config("router", listen=listen), router=True)
        else:
            try:
                router_config = spec.resolve(spec.router.config).resolve()
            except LOAD_ERRORS as exc:
                report.failed("router: zenoh", f"{spec.resolve(spec.router.config)}: {exc}")
            else:
                _zenoh(report, "router: zenoh", router_config, listen=listen, router=True)
    connect = [endpoint] if endpoint else None  # the launcher's --connect for every node
    seen = _Seen()
    for proc in spec.process:
        try:
            if proc.command is not None:
                _command(report, proc)
            else:
                _node(report, spec, proc, connect, seen, probes)
        except Exception as exc:  # a check's own fault: a row, never a traceback in place of the table
            report.add(f"{proc.name}: check", "fail", f"the preflight could not check it: {exc!r}", proc)
    wanted = [(p.name, p.realtime_priority) for p in spec.process if p.realtime_priority is not None]
    if spec.router is not None and spec.router.realtime_priority is not None:
        wanted.insert(0, (ROUTER_NAME, spec.router.realtime_priority))
    if wanted:
        highest = max(priority for _, priority in wanted)
        allowed = probes.realtime_allowed(highest)
        report.add(
            "realtime",
            "ok" if allowed else "warn",
            f"SCHED_FIFO for {', '.join(n for n, _ in wanted)}"
            + (
                ""
                if allowed
                else f": priority {highest} not permitted (CAP_SYS_NICE, or an RLIMIT_RTPRIO of at least"
                " it); they run on the default scheduler"
            ),
        )
    if log_dir is not None:
        _logs(report, Path(log_dir), probes)
    elif spec.log_dir is not None:
        _logs(report, spec.resolve(spec.log_dir), probes)
    return report.checks
