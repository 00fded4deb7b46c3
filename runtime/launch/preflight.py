"""Preflight: what a launch needs from its files and from this computer, checked before it starts.

`ugv launch FILE --check` runs every check and starts nothing. Why: each of these otherwise shows
only once the vehicle is being brought up, one at a time, as a node that keeps failing (a config
field out of range, a DBC that cannot carry the vehicle's limits, a missing TLS key: the router's
restarts), or not at all until the vehicle stands still (a clock that was never set makes every
lidar frame "from the future"; a computer and sensors that disagree make them stale). Here they
are one table, each naming its file and field or its cause, before anything moves.

Statuses: `fail` stops a launch (it would not come up, or would come up unsafe), `warn` runs
degraded or unknown (no real-time scheduling, a clock whose synchronisation is unknown, a process
with `required = false` that would keep failing, a CAN interface or serial port this computer's
sysfs or procfs cannot describe), `ok`. The checks reuse the nodes' own validation
(the same functions raise at a node's start) on the configs as the launcher hands them over (the
router's `--listen`, the nodes' `--connect`; `preflight`'s router_endpoint and log_dir stand for
`ugv launch`'s --router and --log-dir), and what they read of this computer goes through
`Probes`, so that tests give their own. No zenoh session is opened, no kernel compiled, no
process started; a log directory that does not exist yet is made and removed again, as the
launcher would make it (nothing is left behind).

Beside each process's own files, what the processes need of each other: the ports they bind
(the router's endpoints, the simulated CAN bus, the MAVLink bridge's telemetry port, a node's
fixed zenoh listen port, the tracker's warm spare's beside it) free now and not one port twice
once they all run, since a probe sees only what holds a port before the launch; the CAN nodes
pointed at the simulated bus the launch serves; and, with zenoh's user/password auth, every
node's login accepted by the router and by the other nodes (zenoh refuses a link silently: the
node times out, or two nodes never meet). A probe that binds for these uses 127.0.0.1 only, and
releases the port at once. In simulation, the lidar each world simulates (its scenario) against
the calibration the world, the perception bridge and the tracker read (their deployments'
`[perception]`, runtime/nodes/sim_calibration.py): a difference is a silent calibration error.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import ipaddress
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
from typing import TYPE_CHECKING, Any, Literal, NoReturn

from runtime.drivers.can.netif import BUS_OFF, NetInterface, SysfsMissing, bus_off_fix, read_net_interface
from runtime.errors import ConfigError
from runtime.launch.spec import ROUTER_NAME, SHADOW_NODES, LaunchSpec, ProcessSpec
from runtime.launch.supervisor import endpoint_host_port

if TYPE_CHECKING:
    import zenoh

    from runtime.drivers.can.bus import BusConfig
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
            return "in use (another process listens there: another router or launch?)"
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


def _has_af_can() -> bool:
    """Whether this kernel opens SocketCAN sockets, asked as the CAN driver asks at its start."""
    from runtime.drivers.can.bus import has_af_can

    return has_af_can()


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


def _creation_error(path: Path) -> str | None:
    """Why the launcher could not make the log directory `path`, None if it could: its missing
    directories are made as the launcher's mkdir(parents=True) makes them, checked as it checks
    them (writable and searchable), and removed again, deepest first. os.access alone said yes
    for root on procfs (/proc/nope/logs), where mkdir then fails."""
    made: list[Path] = []
    try:
        for directory in reversed([p for p in (path, *path.parents) if not p.exists()]):
            with contextlib.suppress(FileExistsError):  # made meanwhile by someone else: not ours
                directory.mkdir()
                made.append(directory)
        if not os.access(path, os.W_OK | os.X_OK):
            return "not writable"
        return None
    except OSError as exc:
        return exc.strerror or str(exc)
    finally:
        for directory in reversed(made):
            with contextlib.suppress(OSError):  # no longer empty: something else wrote there, keep it
                directory.rmdir()


PROC_TTY_DRIVERS = Path("/proc/tty/drivers")


def tty_numbers(drivers: str) -> list[tuple[int, range]]:
    """The device numbers each tty driver serves, (major, minors), from /proc/tty/drivers's text:
    `usbserial  /dev/ttyUSB  188 0-511 serial`, `serial  /dev/ttyS  4  64 serial`, one a line (read
    from the right: a driver's name is its own)."""
    numbers = []
    for line in drivers.splitlines():
        fields = line.split()
        if len(fields) < 5 or not fields[-3].isdigit():
            continue
        first, _, last = fields[-2].partition("-")
        if first.isdigit() and (last or first).isdigit():
            numbers.append((int(fields[-3]), range(int(first), int(last or first) + 1)))
    return numbers


def is_tty(st: os.stat_result, drivers: Path = PROC_TTY_DRIVERS) -> bool | None:
    """Whether `st` is a tty's device node (a UART, a USB serial adapter or modem, a pty): a
    character device whose number a tty driver serves, by the kernel's list of them
    (/proc/tty/drivers); None where that list cannot be read. Not a table of majors: many serial
    drivers take theirs dynamically (a Jetson's ttyTHS, a USB gadget's ttyGS); not /sys/class/tty:
    it lists no pty (a /dev/pts/N of socat or a simulator's bridge is a tty all the same); not
    isatty(): it opens the port, and an open raises DTR, which resets some radios and boards."""
    if not stat.S_ISCHR(st.st_mode):
        return False
    try:
        text = drivers.read_text()
    except (OSError, ValueError):
        return None
    major, minor = os.major(st.st_rdev), os.minor(st.st_rdev)
    return any(major == m and minor in minors for m, minors in tty_numbers(text))


def _read_write(path: str) -> bool:
    # pymavlink opens a serial port O_RDWR: read and write permission for this user
    return os.access(path, os.R_OK | os.W_OK)


@dataclass(frozen=True)
class Probes:
    """What the checks read of this computer."""

    now: Callable[[], float] = time.time
    ntp_synchronized: Callable[[], bool | None] = _ntp_synchronized
    bind_error: Callable[[Literal["tcp", "udp"], str, int], str | None] = _bind_error
    unix_in_use: Callable[[str], bool] = _unix_in_use
    net_interface: Callable[[str], NetInterface | None] = read_net_interface
    has_af_can: Callable[[], bool] = _has_af_can
    realtime_allowed: Callable[[int], bool] = _realtime_allowed
    writable: Callable[[Path], bool] = _writable
    # The log directory, as the launcher makes it: why it could not (made and removed again), or None
    creation_error: Callable[[Path], str | None] = _creation_error
    # The MAVLink bridge's serial device: what is there (os.stat: OSError if nothing), whether it is a
    # serial port (a tty; None: unknown), whether this user may open it read-write
    device_stat: Callable[[str], os.stat_result] = os.stat
    is_serial: Callable[[os.stat_result], bool | None] = is_tty
    device_read_write: Callable[[str], bool] = _read_write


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


# -- ports ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Binding:
    """A port that a process of the launch binds once it runs. The probes see only what holds a port
    before the launch: two of its own processes on one port are found by comparing these."""

    proc: ProcessSpec | None  # None: the [router]
    kind: Literal["tcp", "udp"]
    host: str
    port: int
    where: str  # what sets it (file and field), for the message
    spare: bool = False  # bound by the process's warm spare, beside the process itself

    @property
    def owner(self) -> str:
        name = ROUTER_NAME if self.proc is None else self.proc.name
        return f"{name}'s warm spare" if self.spare else name


def _address(host: str) -> str:
    """A host as binds compare it: an IP address's canonical form, `localhost` as 127.0.0.1, any
    other name as written (resolving it could ask DNS)."""
    host = host.strip("[]").lower()
    if host == "localhost":
        return "127.0.0.1"
    try:
        return str(ipaddress.ip_address(host))
    except ValueError:
        return host


def _is_wildcard(host: str) -> bool:
    """A bind on every interface, as the session's own check judges it (imported here: the
    session module loads zenoh, which a preflight of files alone need not)."""
    from runtime.bus.session import unspecified_host

    return unspecified_host(host)


def _overlap(a: str, b: str) -> bool:
    """Whether binds of one port on hosts a and b collide: one address, or either on every one."""
    return _is_wildcard(a) or _is_wildcard(b) or _address(a) == _address(b)


def collisions(bindings: list[Binding]) -> list[tuple[Binding, Binding]]:
    """Each pair (earlier, later) in the launcher's start order of one kind and port on overlapping
    addresses: the later finds the port taken (or, both with SO_REUSEADDR as pymavlink's UDP socket,
    the two share its datagrams). Port 0 is the OS's pick, never shared."""
    return [
        (a, b)
        for i, a in enumerate(bindings)
        for b in bindings[i + 1 :]
        if a.kind == b.kind and a.port == b.port != 0 and _overlap(a.host, b.host)
    ]


def _loopback_probe(host: str) -> str | None:
    """Where to probe a port that a process will bind on `host`: 127.0.0.1 for loopback and for
    every address (a holder there, or on 0.0.0.0, takes the port from it too); None for any other
    address, which the preflight does not bind."""
    return "127.0.0.1" if _is_wildcard(host) or _address(host) == "127.0.0.1" else None


def _probe_port(kind: Literal["tcp", "udp"], host: str, port: int, probes: Probes) -> tuple[Status, str]:
    """(ok, what was probed) or (fail / warn, why): a port to be bound on host, probed on loopback."""
    at = _loopback_probe(host)
    if at is None:
        return "warn", f"{kind.upper()} {host}:{port} not probed (the preflight binds on 127.0.0.1 only)"
    error = probes.bind_error(kind, at, port)
    if error is not None:
        return "fail", f"{kind.upper()} port {port} on {at}: {error}"
    return "ok", f"{kind.upper()} port {port} free" + ("" if _address(host) == at else f" (probed on {at})")


def _ports(report: _Report, bindings: list[Binding]) -> None:
    """The launch's ports against each other: one row per collision, or one listing them all."""
    pairs = collisions(bindings)
    for first, later in pairs:
        if later.spare and later.proc is first.proc:
            report.failed("ports", _spare_collision(first, later), later.proc)
            continue
        report.failed(
            "ports",
            f"{later.kind.upper()} port {later.port}: {first.owner} ({first.where}) and {later.owner}"
            f" ({later.where}) bind it: {later.owner}, started after {first.owner}, would find it taken;"
            " give one of them another port",
            later.proc,
        )
    if bindings and not pairs:
        each = "; ".join(f"{b.kind} {b.host}:{b.port} {b.owner}" for b in bindings if b.port)
        report.add("ports", "ok", f"{each}: no two processes of the launch on one port")


def _spare_collision(active: Binding, spare: Binding) -> str:
    return (
        f"{spare.kind.upper()} port {spare.port}: {spare.owner} runs in the shadow of {active.owner} (its"
        f" own session, subscribed before it is promoted) and listens where it does ({active.where}): it"
        " would find the port taken and exit, again every backoff_max_s, never ready, and a restart of"
        f" {active.owner} would be a cold one; listen on port 0 (the OS's pick, as"
        " deploy/zenoh/node.json5: the router's gossip tells the other nodes the port)"
    )


# -- endpoints --------------------------------------------------------------------------------


def _split_endpoint(endpoint: str) -> tuple[str, str]:
    """'tls/127.0.0.1:7448?x=1#iface=lo' -> ('tls', '127.0.0.1:7448'): zenoh's `proto/address`,
    without its metadata (after '?') and its config (after '#'); ValueError if it has no proto."""
    proto, sep, rest = endpoint.partition("/")
    if not sep or not proto or not rest:
        raise ValueError(endpoint)
    return proto, rest.split("#", 1)[0].split("?", 1)[0]


def _socket_endpoint(endpoint: str) -> tuple[Literal["tcp", "udp"], str, int] | None:
    """(socket kind, host, port) of a zenoh endpoint on a TCP or UDP link, read as the launcher
    reads it; None for other links; ValueError if it is not <proto>/<host>:<port>."""
    proto, _ = _split_endpoint(endpoint)
    if proto not in TCP_LINKS and proto not in UDP_LINKS:
        return None
    host, port = endpoint_host_port(endpoint)
    if not host or not 0 <= port <= 65535:  # what the launcher would only find at its start
        raise ValueError(endpoint)
    return ("tcp" if proto in TCP_LINKS else "udp"), host, port


def _listen(report: _Report, endpoint: str, main: bool, probes: Probes, where: str) -> Binding | None:
    """One router listen endpoint (set by `where`): free to bind, by its protocol's socket; the
    port it takes, for the launch's other ports."""
    name = "router: listen"
    try:
        proto, address = _split_endpoint(endpoint)
    except ValueError:
        report.failed(name, f"{endpoint}: not a zenoh endpoint <proto>/<address>")
        return None
    if main and proto not in TCP_LINKS:
        report.failed(
            name,
            f"{endpoint}: the launcher waits for its router to accept TCP connections on this"
            " endpoint: give [router].listen (or --router) as tcp/<host>:<port> (tls, ws too), other"
            " links in extra_listen",
        )
        return None
    binding = None
    if proto in TCP_LINKS or proto in UDP_LINKS:
        try:
            parsed = _socket_endpoint(endpoint)
        except ValueError:
            report.failed(name, f"{endpoint}: not {proto}/<host>:<port>")
            return None
        assert parsed is not None  # a TCP or UDP link
        kind, host, port = parsed
        binding = Binding(None, kind, host, port, f"{where} {endpoint}")
        error = probes.bind_error(kind, host, port)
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
        return None
    if error is None:
        report.add(name, "ok", endpoint)
    else:
        report.failed(name, f"{endpoint}: {error}")
    return binding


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
) -> zenoh.Config | None:
    """A zenoh config as its process loads it: the launcher's overrides (the router's --listen, the
    nodes' --connect), the credentials applied, the result checked as the session's open checks it;
    the effective config, or None where it failed."""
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
        return None
    problems = _config_problems(cfg)
    if problems:
        report.failed(name, f"{where}: {'; '.join(problems)}")
        return None
    report.add(name, "ok", f"{where}: mode {mode}, multicast scouting off")
    return cfg


def _credentials(report: _Report, path: Path) -> bool:
    """The nodes' credentials file, refused as `ugv node` refuses it (readable by group or others,
    not one `user:password` line as zenoh reads its dictionary: a `#` comment, say)."""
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


# -- user/password auth -----------------------------------------------------------------------

DICTIONARY = "transport/auth/usrpwd/dictionary_file"


def _router_dictionary(report: _Report, cfg: zenoh.Config, source: str) -> None:
    """The router's dictionary (every password of the vehicle): private as the nodes' credentials
    must be (auth.check_private), and as zenoh reads it. Unreadable: the router's zenoh row says so."""
    from runtime.bus.auth import check_private, read_dictionary
    from runtime.bus.session import config_value

    path = config_value(cfg, DICTIONARY)
    if not isinstance(path, str) or not path or _file_problem(path, pem=False) is not None:
        return
    name, where = "router: dictionary", f"the router's {DICTIONARY} in {source}"
    try:
        check_private(path)
        users = read_dictionary(path)
    except ConfigError as exc:
        report.failed(name, f"{exc} ({where})")
        return
    report.add(name, "ok", f"{path}: private, users {', '.join(sorted(users)) or 'none'}")


@dataclass(frozen=True)
class Login:
    """A session's side of zenoh's user/password auth: the user/password it presents when it links
    (a node's [zenoh] credentials, applied), and the dictionary it checks the links it accepts
    against (auth is on for it with a dictionary or a user of its own). Who accepts: the router
    every node's link; a peer node the other peers' (the greater id dials: either way round)."""

    proc: ProcessSpec | None  # None: the [router]
    source: str  # its zenoh config, or its deployment file for a node
    peer: bool
    credentials: Path | None
    user_password: tuple[str, str] | None
    dictionary: str | None

    @property
    def who(self) -> str:
        return "the router" if self.proc is None else f"node {self.proc.name}"


def _login(proc: ProcessSpec | None, source: str, cfg: zenoh.Config, credentials: Path | None) -> Login:
    from runtime.bus.session import config_value

    user = config_value(cfg, "transport/auth/usrpwd/user")
    password = config_value(cfg, "transport/auth/usrpwd/password")
    dictionary = config_value(cfg, DICTIONARY)
    return Login(
        proc,
        source,
        config_value(cfg, "mode") == "peer",
        credentials,
        (user, password) if isinstance(user, str) and isinstance(password, str) else None,
        dictionary if isinstance(dictionary, str) and dictionary else None,
    )


def _refused(dialer: Login, acceptor: Login, users: dict[str, str] | None, who: str) -> str | None:
    """Why `acceptor` (`who`: it and the acceptors like it) refuses `dialer`'s link (zenoh logs it; the
    dialer times out, or never links), or None. `users`: its dictionary as zenoh reads it."""
    if not users and acceptor.user_password is None:  # no usrpwd on the accepting side
        if dialer.user_password is None:
            return None
        none = f"{acceptor.source} has no {DICTIONARY}" if acceptor.proc is None else "no [zenoh] credentials"
        return (
            f"{dialer.credentials}: a user/password, but {who} asks for none ({none}), and zenoh refuses a"
            f" login it does not ask for: remove [zenoh] credentials from {dialer.source}, or give {who} a"
            " dictionary"
        )
    if dialer.user_password is None:
        return (
            f"{dialer.source}: no [zenoh] credentials, but {who} asks for a user/password ({DICTIONARY}"
            f" {acceptor.dictionary}): set [zenoh] credentials to a user:password file of that dictionary"
        )
    user, password = dialer.user_password
    if users is None:  # a user of its own and no dictionary: zenoh's lookup is empty
        return f"{who} has a user/password of its own but no {DICTIONARY}: it accepts no login; give it one"
    if user not in users:
        return (
            f"{dialer.credentials}: user {user!r} is not in {acceptor.dictionary}, the dictionary of {who}:"
            f" add its `{user}:<password>` line there"
        )
    if users[user] != password:  # never the passwords themselves in a row
        return (
            f"{dialer.credentials}: the password of user {user!r} is not the one in {acceptor.dictionary},"
            f" the dictionary of {who}: make them one"
        )
    return None


def _logins(report: _Report, router: Login | None, nodes: list[Login]) -> None:
    """Each node's login at the router and at the other peer nodes, where any of them uses
    user/password auth (the virtual bench does not: no rows). A dictionary zenoh refuses stops
    its own process: the router's row says so, a node's own row here."""
    from runtime.bus.auth import read_dictionary

    everyone = [login for login in (router, *nodes) if login is not None]
    if not any(login.user_password or login.dictionary for login in everyone):
        return
    read: dict[str, dict[str, str] | ConfigError] = {}

    def users(login: Login) -> dict[str, str] | ConfigError | None:
        if login.dictionary is None:
            return None
        if login.dictionary not in read:
            try:
                read[login.dictionary] = read_dictionary(login.dictionary)
            except ConfigError as exc:
                read[login.dictionary] = exc
        return read[login.dictionary]

    for node in nodes:
        assert node.proc is not None
        own = users(node)
        problems = [f"{own}: the node's session would not open"] if isinstance(own, ConfigError) else []
        acceptors = [router] if router is not None else []
        if node.peer:
            acceptors += [other for other in nodes if other.peer and other is not node]
        # The other nodes mostly share one deployment and dictionary: one message for them all
        alike: dict[tuple[bool, str, str | None, bool], list[Login]] = {}
        for acceptor in acceptors:
            key = (
                acceptor.proc is None,
                acceptor.source,
                acceptor.dictionary,
                acceptor.user_password is None,
            )
            alike.setdefault(key, []).append(acceptor)
        for group in alike.values():
            known = users(group[0])
            if isinstance(known, ConfigError):  # its own row says why
                continue
            names = [a.proc.name for a in group if a.proc is not None]
            who = group[0].who if len(group) == 1 else f"nodes {', '.join(names)}"
            if (problem := _refused(node, group[0], known, who)) is not None:
                problems.append(problem)
        name = f"{node.proc.name}: login"
        if problems:
            report.failed(name, "; ".join(problems), node.proc)
        elif node.user_password is None:
            report.add(name, "ok", "no user/password, and none asked")
        else:
            at = ", ".join(dict.fromkeys(a.who.removeprefix("node ") for a in acceptors)) or "nobody"
            report.add(name, "ok", f"user {node.user_password[0]} ({node.credentials}): accepted by {at}")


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
    if node == "can_driver":  # the vehicle's limits it clamps every command into, loaded as it does
        from runtime.nodes.can_driver import command_limits
        from runtime.tracker_config import load_tracker, vehicle_path

        command_limits(dep)
        tracker_path = dep.resolve(dep.tracker)
        parts.append(f"tracker {Path(tracker_path).resolve()}")
        parts.append(f"vehicle {vehicle_path(load_tracker(tracker_path)).resolve()}")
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


@dataclass(frozen=True)
class SimBus:
    """The simulated CAN bus a raw command of the launch serves: where, and which channels."""

    proc: str
    host: str
    port: int
    channels: tuple[str, ...]


SIMBUS_MODULE = "runtime.drivers.can.simbus"


class _RaisingParser(argparse.ArgumentParser):
    """The server's parser (simbus.parser) raising ValueError where it would print and exit: a row,
    never an exit of the preflight."""

    def error(self, message: str) -> NoReturn:
        raise ValueError(message)

    def exit(self, status: int = 0, message: str | None = None) -> NoReturn:
        raise ValueError(message or "-h/--help prints the server's help")

    def print_help(self, file: Any = None) -> None:  # --help: the exit above says it, not a print
        pass


def simbus_of(proc: ProcessSpec) -> SimBus | None:
    """The simulated CAN bus that `proc` serves if its command is `... -m runtime.drivers.can.simbus
    [OPTIONS]` (its `args` appended, as the launcher does), read by the server's own parser; None
    for any other command; ValueError for options the server refuses (it would exit at its start)."""
    from runtime.drivers.can import simbus

    argv = [*(proc.command or ()), *proc.args]
    starts = [i + 2 for i in range(len(argv) - 1) if argv[i : i + 2] == ["-m", SIMBUS_MODULE]]
    if not starts:
        return None
    args = simbus.parser(_RaisingParser).parse_args(argv[starts[0] :])  # what python -m hands main
    return SimBus(proc.name, args.host, args.port, tuple(args.channels or [simbus.DEFAULT_CHANNEL]))


def _simbus_port(report: _Report, proc: ProcessSpec, probes: Probes, seen: _Seen) -> None:
    """The simulated CAN bus's server port: fixed (its clients name it), free."""
    name, command = f"{proc.name}: port", shlex.join([*(proc.command or ()), *proc.args])
    try:
        bus = simbus_of(proc)
    except ValueError as exc:
        report.add(name, "fail", f"{command}: {exc} (the simulated CAN bus would exit at its start)", proc)
        return
    if bus is None:
        return
    if bus.port == 0:
        report.add(
            name,
            "fail",
            f"{command}: --port 0 lets the OS pick the port, which the CAN nodes' [can.bus] options.port"
            " cannot name: give it a fixed port",
            proc,
        )
        return
    where = f"its command's --host {bus.host} --port {bus.port}"
    seen.bindings.append(Binding(proc, "tcp", bus.host, bus.port, where))
    status, detail = _probe_port("tcp", bus.host, bus.port, probes)
    if status == "fail":
        detail += (
            ": stop what holds it, or move the simbus's --port and the CAN nodes' [can.bus] options.port"
        )
    report.add(
        name, status, f"the simulated CAN bus ({where}, channels {', '.join(bus.channels)}): {detail}", proc
    )


def _can(
    report: _Report, proc: ProcessSpec, source: Path, bus: BusConfig, probes: Probes, seen: _Seen
) -> None:
    name = f"{proc.name}: bus"
    where = f"{source}: [can.bus]"
    if bus.interface == "socketcand":
        _socketcand(report, proc, where, bus, seen.simbuses)
        return
    channel = bus.channel
    if bus.interface != "socketcan":
        report.add(name, "ok", f"{bus.interface} {channel} (not SocketCAN: no interface to check)")
        return
    if not probes.has_af_can():
        report.add(
            name,
            "fail",
            f"{where} socketcan {channel}: this kernel has no SocketCAN (AF_CAN): load it (modprobe can_raw)"
            " or run on the vehicle's computer",
            proc,
        )
        return
    try:
        interface = probes.net_interface(channel)
    except SysfsMissing as exc:  # the node goes to its bind all the same (interface_problem)
        report.add(
            name,
            "warn",
            f"{where} socketcan {channel!r}: cannot check the interface: {exc} (sysfs not mounted: a"
            " container or a chroot without /sys); the node's bind will say whether it is there, CAN and up",
            proc,
        )
        return
    if interface is None:
        report.add(
            name,
            "fail",
            f"{where} socketcan {channel!r}: no such interface (ip link): bring it up (docs/deploy.md"
            " step 2), or set channel to the vehicle's CAN interface",
            proc,
        )
    elif not interface.is_can:
        report.add(
            name,
            "fail",
            f"{where} socketcan {channel!r}: not a CAN interface ({interface.link_type()}): the node's CAN"
            " socket cannot bind to it (ENODEV); set channel to the vehicle's CAN interface (`ip link`"
            " shows it as link/can)",
            proc,
        )
    elif interface.bus_off:
        report.add(name, "fail", f"{where} socketcan {channel}: {BUS_OFF}: {bus_off_fix(channel)}", proc)
    elif not interface.is_up:
        state = interface.operstate or "down"
        report.add(name, "fail", f"{where} socketcan {channel}: {state} (ip link set {channel} up)", proc)
    else:
        report.add(name, "ok", f"socketcan {channel}: {interface.operstate or 'up'}")


def _socketcand(
    report: _Report, proc: ProcessSpec, where: str, bus: BusConfig, simbuses: list[SimBus]
) -> None:
    """A socketcand client (the simulated bus's: the ECU, the CAN driver): pointed at a bus the launch
    serves, on a channel it serves (else the node finds no server, or its `open` is refused)."""
    name = f"{proc.name}: bus"
    host, port = bus.options["host"], bus.options["port"]  # BusConfig requires both for socketcand
    at = f"{host}:{port}"
    if not isinstance(port, int) or isinstance(port, bool):
        report.add(name, "fail", f"{where} options.port = {port!r}: not a port number", proc)
        return
    if not simbuses:
        report.add(
            name, "ok", f"socketcand {bus.channel} at {at} (no simbus in this launch: a socketcand server)"
        )
        return
    served = [s for s in simbuses if s.port == port and _overlap(str(host), s.host)]
    if not served:
        theirs = ", ".join(f"{s.proc} serves {s.host}:{s.port}" for s in simbuses)
        report.add(
            name,
            "fail",
            f"{where} options host/port {at}: no simulated CAN bus of this launch there ({theirs}, its"
            " command's --host/--port): the node would find no CAN server and exit; point options.host and"
            " options.port at it",
            proc,
        )
        return
    if bus.channel not in served[0].channels:
        report.add(
            name,
            "fail",
            f"{where} channel {bus.channel!r}: {served[0].proc} serves {', '.join(served[0].channels)} (its"
            " --channel): the node's open would be refused; set channel to one of them",
            proc,
        )
        return
    report.add(name, "ok", f"socketcand {bus.channel} at {at}: served by {served[0].proc}")


# The bridge's connection forms that bind a port (the others dial out, or open a serial port).
MAVLINK_LISTENS: dict[str, Literal["tcp", "udp"]] = {"udpin": "udp", "tcpin": "tcp"}


def _telemetry(
    report: _Report, proc: ProcessSpec, source: Path, connection: str, probes: Probes, seen: _Seen
) -> None:
    """The MAVLink bridge's telemetry channel: a port it binds free and fixed (the radio, or the sim's
    drone emulator, sends there), a destination it dials well-formed, a serial port there."""
    name = f"{proc.name}: telemetry"
    where = f"{source}: [mavlink].connection {connection!r}"
    if connection.startswith("/dev/"):
        _serial(report, proc, where, connection.split(",", 1)[0], probes)
        return
    # check_connection_string accepted FORM:HOST:PORT when the file loaded, HOST without a ':' (no
    # IPv6 address, which pymavlink cannot open)
    from runtime.drivers.mavlink.link import network_parts

    parts = network_parts(connection)
    assert parts is not None
    form, host, port_text = parts
    port = int(port_text)
    kind = MAVLINK_LISTENS.get(form)
    if kind is None:  # udpout, tcp: the bridge dials out, binding nothing of its own
        if port == 0:
            report.add(
                name, "fail", f"{where}: port 0 is no destination: give the port the telemetry serves", proc
            )
        else:
            report.add(name, "ok", f"{connection}: dials {host}:{port} (binds no fixed port)")
        return
    if port == 0:
        report.add(
            name,
            "fail",
            f"{where}: port 0 lets the OS pick the port, which the radio (in simulation, the drone emulator)"
            " cannot know: give the port it sends to",
            proc,
        )
        return
    seen.bindings.append(Binding(proc, kind, host, port, f"{source}: [mavlink].connection"))
    status, detail = _probe_port(kind, host, port, probes)
    if status == "fail":
        detail += (
            ": the bridge would not receive the drone there; stop what holds it (ss -lnp names it), or move"
            " [mavlink].connection and the radio's output to a free port"
        )
    report.add(name, status, f"{where}: {detail}" if status != "ok" else f"{connection}: {detail}", proc)


def _serial(report: _Report, proc: ProcessSpec, where: str, device: str, probes: Probes) -> None:
    """The telemetry radio's serial port: there, a serial port (a tty, `is_tty`: /dev/null is a
    character device too), and one this user (the launch's) may open read-write: else pymavlink's
    open is refused (EACCES) and the bridge exits at its start."""
    name = f"{proc.name}: telemetry"
    try:
        st = probes.device_stat(device)
    except OSError as exc:
        report.add(name, "fail", f"{where}: {exc.strerror}: is the telemetry radio plugged in?", proc)
        return
    tty = probes.is_serial(st)
    if tty is False:
        what = (
            f"character device {os.major(st.st_rdev)}:{os.minor(st.st_rdev)}, which no tty driver serves"
            f" ({PROC_TTY_DRIVERS})"
            if stat.S_ISCHR(st.st_mode)
            else "not a character device"
        )
        report.add(name, "fail", f"{where}: {device} is not a serial port (a tty): {what}", proc)
        return
    user = _user_name(os.geteuid())
    if probes.device_read_write(device):
        if tty:
            detail = f"{device}: a character device of a tty (the radio's serial port), read-write by {user}"
            report.add(name, "ok", detail)
        else:  # the kernel's list unreadable: what is known is said, and the bridge's open will tell
            report.add(
                name,
                "warn",
                f"{device}: a character device, read-write by {user}; whether a tty (a serial port) is"
                f" unknown: {PROC_TTY_DRIVERS} unreadable",
                proc,
            )
        return
    group = _group_name(st.st_gid)
    fix = serial_access_fix(
        Path(os.path.realpath(device)).name,  # a /dev/serial/by-id/ link: the kernel's name for the rule
        user,
        group,
        owner=st.st_uid == os.geteuid(),
        group_rw=st.st_mode & 0o060 == 0o060,
        in_group=st.st_gid in {os.getegid(), *os.getgroups()},
        listed=_listed_in(user, st.st_gid),
    )
    report.add(
        name,
        "fail",
        f"{where}: {user} cannot open {device} read-write (owner {_user_name(st.st_uid)}, group {group},"
        f" mode {stat.filemode(st.st_mode)}): the bridge would exit at its start (EACCES); {fix}",
        proc,
    )


# The group that owns serial ports on Debian and Ubuntu (docs/deploy.md step 1: the `ugv` user is in it)
SERIAL_GROUP = "dialout"


def serial_access_fix(
    kernel_name: str, user: str, group: str, *, owner: bool, group_rw: bool, in_group: bool, listed: bool
) -> str:
    """How `user` gets read-write access to a serial device (`kernel_name`, of `group`) it cannot
    open: `owner` it owns it; `group_rw` the group may read and write it; `in_group` the group is
    among this process's; `listed` /etc/group puts the user in it (a login since would have it)."""
    rule = (
        f'a udev rule in /etc/udev/rules.d/ (SUBSYSTEM=="tty", KERNEL=="{kernel_name}",'
        f' GROUP="{SERIAL_GROUP}", MODE="0660"; then udevadm control --reload && udevadm trigger)'
    )
    if owner or not group_rw:
        return (
            f"give group {SERIAL_GROUP} read-write on it with {rule}, and {user} in that group (sudo usermod"
            f" -aG {SERIAL_GROUP} {user})"
        )
    if in_group:  # the mode lets the group in: an ACL or a security module refuses it
        return f"{user} is in group {group}, yet refused: an ACL (getfacl) or a security module; or {rule}"
    if listed:
        return f"{user} is in group {group} since this login began: log in again (or restart the service)"
    return (
        f"add {user} to group {group} (sudo usermod -aG {group} {user}: from its next login, or the"
        f" service's next start), or give the device to a group of {user} with {rule}"
    )


def _user_name(uid: int) -> str:
    import pwd

    try:
        return pwd.getpwuid(uid).pw_name
    except KeyError:  # a uid without a name (a container's)
        return str(uid)


def _group_name(gid: int) -> str:
    import grp

    try:
        return grp.getgrgid(gid).gr_name
    except KeyError:
        return str(gid)


def _listed_in(user: str, gid: int) -> bool:
    """Whether the user database puts `user` in group `gid` (its primary group, or a member)."""
    import grp
    import pwd

    try:
        return pwd.getpwnam(user).pw_gid == gid or user in grp.getgrgid(gid).gr_mem
    except KeyError:
        return False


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
    """The zenoh configs and credential files checked: the nodes share them, one row each; and what
    the processes need of each other, checked once all are seen."""

    # Each zenoh config, with the credentials and endpoints given: the effective config, or None
    zenoh: dict[tuple[Path, Path | None, tuple[str, ...]], zenoh.Config | None] = field(default_factory=dict)
    credentials: dict[Path, bool] = field(default_factory=dict)
    worlds: dict[tuple[Path, int], str] = field(default_factory=dict)
    simbuses: list[SimBus] = field(default_factory=list)  # the launch's simulated CAN buses
    bindings: list[Binding] = field(default_factory=list)  # in the launcher's start order
    spares: list[Binding] = field(default_factory=list)  # the warm spares': started once all are up
    logins: list[Login] = field(default_factory=list)  # the nodes'
    # Each node's deployment as loaded (its path resolved): the sim's calibration, compared once all are seen
    deployments: list[tuple[ProcessSpec, Path, Deployment]] = field(default_factory=list)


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
    seen.deployments.append((proc, path, dep))
    if proc.node in ("can_driver", "ecu"):
        _can(report, proc, path, dep.can.bus, probes, seen)
    if proc.node == "mavlink":
        _telemetry(report, proc, path, dep.mavlink.connection, probes, seen)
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
        seen.zenoh[key] = _zenoh(report, "nodes: zenoh", zenoh_path, connect=connect, credentials=credentials)
    cfg = seen.zenoh[key]
    if cfg is None:
        return
    for endpoint in _endpoint_list(cfg, "listen/endpoints"):
        # A fixed port (node.json5's is 0, the OS's pick) is taken by each process that loads the file
        with contextlib.suppress(ValueError):  # a malformed one: zenoh's own refusal, above
            if (parsed := _socket_endpoint(endpoint)) is not None and parsed[2] != 0:
                where = f"{zenoh_path}: listen/endpoints {endpoint}"
                seen.bindings.append(Binding(proc, parsed[0], parsed[1], parsed[2], where))
                if _spare_listens(proc):
                    seen.spares.append(Binding(proc, parsed[0], parsed[1], parsed[2], where, spare=True))
    if dep.zenoh.credentials is None or credentials is not None:  # a failed credentials file: judged above
        seen.logins.append(_login(proc, str(path), cfg, credentials))


def _spare_listens(proc: ProcessSpec) -> bool:
    """Whether the process's warm spare opens its zenoh session, and so its listeners, while the
    process runs: a shadow spare (SHADOW_NODES: the tracker's) does, and zenoh refuses a second
    listener on a port (EADDRINUSE; eclipse-zenoh 1.10.2). The others open it once promoted, their
    process gone: a session opened at once after a SIGKILL of the listener, links open, binds it."""
    return proc.standby and proc.node in SHADOW_NODES


# The nodes that read the deployment's [perception] against the simulated lidar: the bridge and the
# tracker place what it sees with it, and the world refuses to start on a difference in its own.
CALIBRATED_NODES = ("world", "perception", "tracker")


def _sim_calibration(report: _Report, deployments: list[tuple[ProcessSpec, Path, Deployment]]) -> None:
    """In simulation, each world's scenario against the [perception] of every deployment the world,
    the perception bridge and the tracker read (runtime/nodes/sim_calibration.py): one row per world
    and file; a difference fails, or warns with the world's sim.allow_calibration_mismatch."""
    from runtime.nodes.sim_calibration import OPT_IN, sim_mismatches
    from runtime.scenario.model import load_scenario

    readers: dict[Path, tuple[Deployment, list[str]]] = {}
    for proc, path, dep in deployments:
        if proc.node in CALIBRATED_NODES:
            readers.setdefault(path, (dep, []))[1].append(proc.name)
    for world, world_path, world_dep in deployments:
        if world.node != "world":
            continue
        scenario_path = world_dep.resolve(world_dep.sim.scenario).resolve()
        scenario = load_scenario(scenario_path)  # loaded in the world's config row: it loads
        allowed = world_dep.sim.allow_calibration_mismatch
        for path, (dep, names) in readers.items():
            name = f"{world.name}: calibration"
            found = sim_mismatches(dep.perception, scenario, world_dep.sim.sensor)
            who = ", ".join(names)
            if not found:
                report.add(name, "ok", f"{who} ({path}): [perception] as the lidar of {scenario_path}")
                continue
            lines = "; ".join(m.describe(str(path), str(scenario_path)) for m in found)
            if allowed:
                report.add(
                    name,
                    "warn",
                    f"{who}: a calibration-error experiment ({OPT_IN} in {world_path}): {lines}",
                    world,
                )
            else:
                report.add(
                    name,
                    "fail",
                    f"{who}: {lines}. Set them equal, or {OPT_IN} in {world_path} for a calibration-error"
                    " experiment (the world refuses to start otherwise)",
                    world,
                )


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
    """The log directory: created by the launcher before anything starts (its parents too); the
    nearest directory that exists must be writable, and the missing ones are made and removed
    again as the launcher would make them (`Probes.creation_error`)."""
    why = None
    try:
        parent = next((p for p in (log_dir, *log_dir.parents) if p.exists()), None)
        if parent is None or not parent.is_dir() or not probes.writable(parent):
            why = "cannot be written"
        elif (error := probes.creation_error(log_dir)) is not None:
            why = f"cannot be created: {error}"
    except (OSError, ValueError):  # a NUL in the path: mkdir would raise too
        why = "cannot be written"
    report.add("logs", "fail" if why else "ok", f"{log_dir}" + (f": {why}" if why else ""))


def _router(
    report: _Report, spec: LaunchSpec, endpoint: str, given: bool, probes: Probes, seen: _Seen
) -> Login | None:
    """The [router] on `endpoint` (`given`: by --router) and its extra_listen: its ports, its zenoh
    config as it loads it, its dictionary; its side of the nodes' logins (None: its config failed)."""
    assert spec.router is not None
    listen = [endpoint, *spec.router.extra_listen]  # the router's --listen, replacing the file's
    for i, ep in enumerate(listen):
        where = "[router].extra_listen" if i else "--router" if given else "[router].listen"
        if (binding := _listen(report, ep, i == 0, probes, where)) is not None:
            seen.bindings.append(binding)
    if spec.router.config is None:
        from runtime.bus.session import loopback_config

        cfg = _zenoh(report, "router: zenoh", loopback_config("router", listen=listen), router=True)
        source = "[router] (no config: the launcher's loopback router)"
    else:
        try:
            path = spec.resolve(spec.router.config).resolve()
        except LOAD_ERRORS as exc:
            report.failed("router: zenoh", f"{spec.resolve(spec.router.config)}: {exc}")
            return None
        cfg = _zenoh(report, "router: zenoh", path, listen=listen, router=True)
        source = str(path)
    if cfg is None:
        return None
    _router_dictionary(report, cfg, source)
    return _login(None, source, cfg, None)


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
    seen = _Seen()
    _clock(report, probes)
    router: Login | None = None
    endpoint = router_endpoint or (spec.router.listen if spec.router else None)
    if spec.router is not None and endpoint is not None:
        router = _router(report, spec, endpoint, router_endpoint is not None, probes, seen)
    connect = [endpoint] if endpoint else None  # the launcher's --connect for every node
    for proc in spec.process:
        with contextlib.suppress(ValueError):  # refused in its own row
            if proc.command is not None and (bus := simbus_of(proc)) is not None:
                seen.simbuses.append(bus)
    for proc in spec.process:
        try:
            if proc.command is not None:
                _command(report, proc)
                _simbus_port(report, proc, probes, seen)
            else:
                _node(report, spec, proc, connect, seen, probes)
        except Exception as exc:  # a check's own fault: a row, never a traceback in place of the table
            report.add(f"{proc.name}: check", "fail", f"the preflight could not check it: {exc!r}", proc)
    _logins(report, router, seen.logins)
    try:
        _sim_calibration(report, seen.deployments)
    except Exception as exc:  # as a process's: a row, never a traceback
        report.add("calibration: check", "fail", f"the preflight could not check it: {exc!r}")
    _ports(report, [*seen.bindings, *seen.spares])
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
