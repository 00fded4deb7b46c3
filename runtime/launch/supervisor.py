"""The supervisor: start processes, prefix and collect their logs, restart with backoff, stop cleanly.

Each child runs in its own session (process group). When it exits (before any restart) or is stopped,
the launcher SIGKILLs its group, so whatever it spawned goes with it. If the launcher itself dies,
SIGKILL included, the kernel SIGTERMs its direct children (PR_SET_PDEATHSIG) and the guardian
(runtime/launch/guardian.py: a small process in a session of its own, reading a pipe from the
launcher that closes however the launcher ends) SIGTERMs every child's group, then SIGKILLs what
is left after the longest stop timeout: the children's own children go too. What can still
outlive the launcher: a descendant that left its child's group (setsid: a daemon), and everything
if the guardian is killed with the launcher (a `kill -9` of both); under systemd,
KillMode=control-group covers those.

Restarts back off exponentially; a process that cannot be started (a missing executable) counts
as one that failed at once. A required process that keeps failing (more than `max_restarts`
within `restart_window_s`) stops the whole launch with exit code 1, as does a `log_dir` that cannot
be created (checked before anything starts). A child's output is read to its end whatever becomes
of the lines: a log file that fails (a full disk) is given up, a launcher output that fails (a
closed pipe: `ugv launch ... | head`) drops them, and the child never blocks on a full pipe.

Warm spares (`standby = true` on a node process): a second copy of the node is started with
`--standby`; it does its imports (most of a Python node's start-up: numpy, pydantic, zenoh, the
solver), prints STANDBY_READY and waits for SIGUSR1. When the active process dies, the spare is
promoted at once (no backoff, no imports) and a new spare is started `spare_delay_s` later, so
its imports do not compete with the promoted process's start. A spare not ready yet is not
promoted: the restart is then a cold one, as without a spare. The tracker's spare (SHADOW_NODES
in runtime/launch/spec.py) does more while it waits: it subscribes and runs its filter unannounced, so
that it is promoted with warm state; to the launcher it is a spare like the others.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

from runtime.launch.spec import ROUTER_NAME, LaunchSpec, ProcessSpec

_PR_SET_PDEATHSIG = 1
STANDBY_READY = "ugv-node-standby-ready"  # the line a spare prints once it waits for SIGUSR1


def _die_with_parent() -> None:  # runs in the child between fork and exec
    with contextlib.suppress(Exception):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)


def _child_setup(realtime_priority: int | None) -> Callable[[], None]:
    """A raw command's setup between fork and exec: die with the launcher, and SCHED_FIFO if asked.

    Nodes and the router switch themselves once they are up (runtime/launch/priority.py), so that
    their start-up does not run real-time; a raw command cannot, so it gets the policy at exec
    (threads inherit it). Refused without CAP_SYS_NICE: the default scheduler stays.
    """

    def setup() -> None:
        _die_with_parent()
        if realtime_priority is not None:
            with contextlib.suppress(OSError):
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(realtime_priority))

    return setup


def has_exited(proc: subprocess.Popen[bytes]) -> bool:
    """Whether `proc` has exited, without reaping it: until `proc.wait()` its zombie keeps its pid, and
    so its process group's id, from being reused, and a SIGKILL to the group cannot hit a stranger."""
    if proc.returncode is not None:
        return True
    try:
        return os.waitid(os.P_PID, proc.pid, os.WEXITED | os.WNOHANG | os.WNOWAIT) is not None
    except ChildProcessError:  # reaped meanwhile by a `poll` in another thread (a harness)
        return proc.poll() is not None


def _wait_exited(proc: subprocess.Popen[bytes], timeout_s: float) -> bool:
    """`has_exited` within `timeout_s`; False if it is still running then."""
    deadline = time.monotonic() + timeout_s
    while not has_exited(proc):
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.01)
    return True


def _kill_group(pgid: int, sig: int = signal.SIGKILL) -> None:
    with contextlib.suppress(ProcessLookupError, PermissionError):  # an empty group: nothing left
        os.killpg(pgid, sig)


_OUTPUT_GONE = threading.Event()  # the default sink's reader is gone: its lines go nowhere


def _print_line(line: str) -> None:
    """The default sink: the launcher's stdout (once its reader is gone, every line is lost)."""
    if _OUTPUT_GONE.is_set():
        raise BrokenPipeError("the launcher's output is closed")
    try:
        print(line, flush=True)
    except BrokenPipeError:
        _OUTPUT_GONE.set()
        # The reader is gone for good (`ugv launch ... | head`): stdout goes to /dev/null, so that
        # neither the later lines nor the interpreter's flush at exit fail on the pipe again.
        with contextlib.suppress(OSError):
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
            os.close(devnull)
        raise


def _warn_stderr(msg: str) -> None:
    with contextlib.suppress(Exception):  # stderr may be the same closed pipe
        print(f"[launch] warning: {msg}", file=sys.stderr, flush=True)


# The guardian (see the module's docstring), a script of the standard library only.
_GUARDIAN = Path(__file__).with_name("guardian.py")


def endpoint_host_port(endpoint: str) -> tuple[str, int]:
    """'tcp/127.0.0.1:7447' -> ('127.0.0.1', 7447); zenoh's metadata (after '?') and config (after
    '#') left out ('tcp/[::1]:7447#iface=lo' raised on the port, a traceback out of the launch)."""
    _, _, addr = endpoint.partition("/")
    addr = addr.split("#", 1)[0].split("?", 1)[0]
    host, _, port = addr.rpartition(":")
    return host.strip("[]"), int(port)


def wait_listening(endpoint: str, timeout_s: float) -> bool:
    """Whether something accepts connections on `endpoint` within `timeout_s` (0: one try now)."""
    host, port = endpoint_host_port(endpoint)
    deadline = time.monotonic() + timeout_s
    while True:
        with contextlib.suppress(OSError), socket.create_connection((host, port), timeout=0.2):
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.05)


@dataclass
class Child:
    spec: ProcessSpec
    argv: list[str]
    proc: subprocess.Popen[bytes] | None = None
    starts: list[float] = field(default_factory=list)
    next_start: float = 0.0
    backoff: float = 0.0
    done: bool = False
    last_rc: int | None = None
    start_error: str | None = None  # why the last start failed (Popen's OSError), for the failure message
    pump: threading.Thread | None = None
    spare: subprocess.Popen[bytes] | None = None  # warm spare (standby = true)
    spare_ready: bool = False
    spare_due: float = 0.0
    spare_pump: threading.Thread | None = None


class Supervisor:
    def __init__(
        self,
        spec: LaunchSpec,
        *,
        router_endpoint: str | None = None,
        sink: Callable[[str], None] | None = None,
        log_dir: Path | None = None,
        spare_delay_s: float = 2.0,
        router_listen_timeout_s: float = 10.0,
    ) -> None:
        self.spec = spec
        self.router_endpoint = router_endpoint or (spec.router.listen if spec.router else None)
        self.sink = sink or _print_line
        self.log_dir = log_dir or (spec.resolve(spec.log_dir) if spec.log_dir else None)
        self.spare_delay_s = spare_delay_s
        self.router_listen_timeout_s = router_listen_timeout_s
        self._lock = threading.Lock()
        self._guardian: subprocess.Popen[bytes] | None = None
        self._warned: set[str] = set()  # each warning about lost lines once
        # Lines that could not be written, by destination ("output", "<name>.log"): reported at the end.
        self.lost_lines: dict[str, int] = {}
        self.children: list[Child] = []
        if spec.router is not None:
            argv = [sys.executable, "-m", "runtime.bus.router", "--listen", self.router_endpoint or ""]
            for extra in spec.router.extra_listen:
                argv += ["--listen", extra]
            if spec.router.config:
                argv += ["--config", str(spec.resolve(spec.router.config))]
            if spec.router.realtime_priority is not None:
                argv += ["--realtime", str(spec.router.realtime_priority)]
            # Restarted whatever its exit code: a router stopped from outside exits 0, and the
            # launch ran on without the bus its nodes talk over
            router = ProcessSpec(
                name=ROUTER_NAME, command=argv, restart="always", max_restarts=1000, backoff_s=0.1
            )
            self.router: Child | None = Child(router, argv)
            self.children.append(self.router)
        else:
            self.router = None
        for p in spec.process:
            self.children.append(Child(p, self._argv(p)))
        self.failed: str | None = None
        # Set once every process has been spawned (the router listening): a client of the launch
        # waits for it, since the kernels' compile before the spawns can take minutes after an
        # update (runtime/precompile.py), longer than any connect timeout.
        self.started = threading.Event()

    def _argv(self, p: ProcessSpec) -> list[str]:
        if p.command is not None:
            return [sys.executable if a == "{python}" else a for a in p.command] + list(p.args)
        argv = [sys.executable, "-m", "runtime.cli", "node", str(p.node), "--vehicle", self.spec.vehicle_id]
        if p.config:
            argv += ["--config", str(self.spec.resolve(p.config))]
        if self.router_endpoint:
            argv += ["--connect", self.router_endpoint]
        if p.realtime_priority is not None:
            argv += ["--realtime", str(p.realtime_priority)]
        return argv + list(p.args)

    # -- logging ---------------------------------------------------------------------------
    def _log(self, name: str, line: str) -> None:
        """A line to the sink; never raises (a pump that died would leave its child's pipe full)."""
        text = f"[{name}] {line}"
        with self._lock:
            try:
                self.sink(text)
                return
            except Exception as exc:  # a closed stdout (`ugv launch ... | head`), a sink's own failure
                self.lost_lines["output"] = self.lost_lines.get("output", 0) + 1
                error = None if "output" in self._warned else repr(exc)
                self._warned.add("output")
        if error is not None:
            _warn_stderr(f"cannot write to the launcher's output ({error}): its lines are dropped")

    def _pump(self, child: Child, stream: IO[bytes], log_file: IO[str] | None, spare: bool = False) -> None:
        # Read to the end whatever becomes of the lines: a child whose pipe nobody reads blocks on
        # its next write once the pipe is full (64 KiB), while it looks alive (no restart, its
        # liveliness token up).
        name, lost = child.spec.name, 0
        for raw in iter(stream.readline, b""):
            line = raw.decode(errors="replace").rstrip("\n")
            if spare and line == STANDBY_READY:
                child.spare_ready = True
            self._log(name, line)
            if log_file is None:
                lost += self.log_dir is not None  # given up below, or never opened
                continue
            try:
                log_file.write(line + "\n")
                log_file.flush()
            except (OSError, ValueError) as exc:  # a full disk: the file is given up, never the pipe
                lost += 1
                with contextlib.suppress(OSError, ValueError):
                    log_file.close()  # flushes again and fails again, but closes
                log_file = None
                self._warn_once(
                    f"{name}.log", f"{name}: its log file failed ({exc}): lines go only to the output"
                )
        with contextlib.suppress(OSError):
            stream.close()
        if log_file is not None:
            with contextlib.suppress(OSError, ValueError):
                log_file.close()
        if lost:
            with self._lock:
                self.lost_lines[f"{name}.log"] = self.lost_lines.get(f"{name}.log", 0) + lost

    def _warn_once(self, key: str, msg: str) -> None:
        with self._lock:
            if key in self._warned:
                return
            self._warned.add(key)
        self._log("launch", f"warning: {msg}")

    # -- the guardian ----------------------------------------------------------------------
    def _start_guardian(self) -> None:
        grace = max((c.spec.stop_timeout_s for c in self.children), default=3.0)
        try:
            self._guardian = subprocess.Popen(
                [sys.executable, "-I", str(_GUARDIAN), str(grace)],
                stdin=subprocess.PIPE,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
                start_new_session=True,  # neither the terminal's signals nor a kill of our group reach it
            )
        except OSError as exc:
            msg = (
                f"no guardian ({exc}): a SIGKILL of the launcher would leave the processes' children running"
            )
            self._log("launch", f"warning: {msg}")

    def _guard(self, op: str, pgid: int) -> None:
        guardian = self._guardian
        if guardian is None or guardian.stdin is None:
            return
        try:
            guardian.stdin.write(f"{op}{pgid}\n".encode())
            guardian.stdin.flush()
        except (OSError, ValueError) as exc:  # it died: the launch goes on without
            self._guardian = None
            self._log("launch", f"warning: the guardian is gone ({exc!r})")

    def _stop_guardian(self) -> None:
        guardian, self._guardian = self._guardian, None
        if guardian is None:
            return
        with contextlib.suppress(OSError, ValueError):
            if guardian.stdin is not None:
                guardian.stdin.close()  # its EOF: every group is gone already, it exits at once
        with contextlib.suppress(subprocess.TimeoutExpired):
            guardian.wait(timeout=2)

    # -- lifecycle -------------------------------------------------------------------------
    def _spawn(self, child: Child, *, spare: bool = False) -> bool:
        """Start the process (or its warm spare); False if it could not be started."""
        env = {**os.environ, **child.spec.env, "PYTHONUNBUFFERED": "1"}
        try:
            proc = subprocess.Popen(
                [*child.argv, "--standby"] if spare else child.argv,
                stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                env=env,
                start_new_session=True,
                # Nodes get --realtime instead (they switch once up); only raw commands at exec.
                preexec_fn=_child_setup(child.spec.realtime_priority if child.spec.command else None),
            )
        except (OSError, subprocess.SubprocessError) as exc:  # a missing executable, a full process table
            self._log("launch", f"cannot start {'a warm spare of ' if spare else ''}{child.spec.name}: {exc}")
            if spare:
                child.spare_due = time.monotonic() + child.spec.backoff_max_s
            else:
                child.starts.append(time.monotonic())  # counts as a start that failed at once
                child.start_error = str(exc)
            return False
        self._guard("+", proc.pid)
        if spare:
            child.spare, child.spare_ready = proc, False
        else:
            child.proc, child.start_error = proc, None
            child.starts.append(time.monotonic())
        if child.spec.command and child.spec.realtime_priority is not None:
            with contextlib.suppress(OSError):  # it may have exited already
                if os.sched_getscheduler(proc.pid) != os.SCHED_FIFO:
                    self._log(
                        "launch",
                        f"warning: {child.spec.name}: SCHED_FIFO refused (needs CAP_SYS_NICE), "
                        "running under the default scheduler",
                    )
        log_file = None
        if self.log_dir:
            try:
                log_file = (self.log_dir / f"{child.spec.name}.log").open("a")
            except OSError as exc:  # the directory was checked at start: removed since, or full
                name = child.spec.name
                self._warn_once(
                    f"{name}.log", f"{name}: cannot open its log file ({exc}): lines go only to the output"
                )
        assert proc.stdout is not None
        pump = threading.Thread(target=self._pump, args=(child, proc.stdout, log_file, spare), daemon=True)
        pump.start()
        if spare:
            child.spare_pump = pump
            self._log("launch", f"started a warm spare of {child.spec.name} (pid {proc.pid})")
        else:
            child.pump = pump
            self._log("launch", f"started {child.spec.name} (pid {proc.pid})")
        return True

    def _kill_and_reap(self, proc: subprocess.Popen[bytes]) -> bool:
        """SIGKILL `proc`'s group (it, and what it spawned), then reap it and strike it from the
        guardian's list; False, left unreaped, if it outlives the SIGKILL by 5 s (stuck in the
        kernel). Only for a process not reaped yet: its zombie holds the group's id until then."""
        _kill_group(proc.pid)
        if not _wait_exited(proc, 5.0):
            return False
        proc.wait()
        self._guard("-", proc.pid)
        return True

    def _reap(self, proc: subprocess.Popen[bytes]) -> int:
        """An exited process: SIGKILL what is left of its group (what it spawned), then reap it."""
        if proc.returncode is None:
            self._kill_and_reap(proc)  # exited: reaped at once
        else:
            # Reaped elsewhere already (a `poll` from another thread; our own code uses
            # has_exited): its pid may be anyone's now, so no signal, here or by the guardian, and
            # what it spawned is left running. Nothing in the runtime reaps a supervisor's child
            # but the supervisor.
            self._guard("-", proc.pid)
        return proc.wait()

    def _promote(self, child: Child) -> bool:
        """Hand the role to the ready spare (SIGUSR1); False if there is none."""
        spare = child.spare
        if spare is None or not child.spare_ready or has_exited(spare):
            return False
        try:
            os.kill(spare.pid, signal.SIGUSR1)
        except ProcessLookupError:
            return False
        child.proc, child.spare, child.spare_ready = spare, None, False
        child.pump, child.spare_pump = child.spare_pump, None
        child.starts.append(time.monotonic())
        child.spare_due = time.monotonic() + self.spare_delay_s
        self._log("launch", f"promoted the warm spare of {child.spec.name} (pid {spare.pid})")
        return True

    def start(self, stop: threading.Event | None = None) -> None:
        """Spawn every process (the router first, listening); `stop` set meanwhile spawns no more."""
        if self.log_dir is not None:
            # Checked before anything starts (and before the compile): else the first process runs
            # while the launch fails on the second one's log file.
            try:
                self.log_dir.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                self.failed = f"log_dir: cannot create {self.log_dir}: {exc}"
                return
            if not os.access(self.log_dir, os.W_OK | os.X_OK):
                self.failed = f"log_dir: {self.log_dir} is not writable"
                return
        # The kernel nodes' kernels into the cache first (runtime/precompile.py): a second when it
        # is warm; after an update it compiles here once rather than in every node at once.
        from runtime.precompile import compile_for_launch

        seconds = compile_for_launch(self.spec)
        if seconds:
            self._log("launch", f"kernels ready in {seconds:.1f} s")
        if stop is not None and stop.is_set():  # a SIGTERM during the compile (it may take minutes)
            self._log("launch", "stopped before any process was started")
            return
        if (
            self.router is not None
            and self.router_endpoint
            and wait_listening(str(self.router_endpoint), 0.0)
        ):
            # Something listens there already (another launch's router): ours would fail to bind,
            # and the nodes, finding the port open, would join that other vehicle's bus.
            self.failed = (
                f"router: {self.router_endpoint} is already in use (another router or launch listens there)"
            )
            return
        self._start_guardian()
        for child in self.children:
            if stop is not None and stop.is_set():
                return
            child.spare_due = time.monotonic() + self.spare_delay_s  # spares once everyone is up
            if not self._spawn(child):
                if child is self.router:
                    self.failed = f"cannot start the router: {child.start_error}"
                    return
                self._ended(child, time.monotonic(), None)  # its restart, as for a crash
                continue
            listening = child is not self.router or not self.router_endpoint
            if not listening and not wait_listening(str(self.router_endpoint), self.router_listen_timeout_s):
                self.failed = "router did not start listening"
                return
        self.started.set()

    def pids(self) -> dict[str, int]:
        return {c.spec.name: c.proc.pid for c in self.children if c.proc and not has_exited(c.proc)}

    def poll(self) -> None:
        """Reap exited children and restart them per their policy."""
        now = time.monotonic()
        for child in self.children:
            if child.done:
                continue
            if child.spec.standby and now >= child.spare_due:
                if child.spare is not None and has_exited(child.spare):
                    self._reap(child.spare)
                    child.spare = None  # a spare that dies is replaced, but not in a tight loop
                    child.spare_due = now + child.spec.backoff_max_s
                elif child.spare is None:
                    self._spawn(child, spare=True)
            if child.proc is not None:
                if not has_exited(child.proc):
                    continue
                rc = self._reap(child.proc)  # it has just exited
                child.last_rc, child.proc = rc, None
                self._log("launch", f"{child.spec.name} exited with {rc}")
                self._ended(child, now, rc)
                continue
            if now >= child.next_start and not self._spawn(child):
                self._ended(child, now, None)

    def _ended(self, child: Child, now: float, rc: int | None) -> None:
        """The restart policy for a process that has exited with `rc`, or could not start (None)."""
        policy = child.spec.restart
        if policy == "never" or (policy == "on-failure" and rc == 0):
            child.done = True
            if policy == "never" and rc != 0 and child.spec.required:
                # A required process that failed, and will not be restarted: the launch has failed
                # (it returned 0 with the rest running on without it)
                why = f"exited with {rc}" if rc is not None else f"cannot start it: {child.start_error}"
                self.failed = f"{child.spec.name} {why} (restart = never)"
                self._log("launch", self.failed)
            return
        recent = [s for s in child.starts if now - s < child.spec.restart_window_s]
        if len(recent) > child.spec.max_restarts:
            child.done = True
            window = child.spec.restart_window_s
            msg = f"{child.spec.name} keeps failing ({len(recent)} starts in {window} s)"
            if rc is None:
                msg += f": cannot start it: {child.start_error}"
            self._log("launch", msg)
            if child.spec.required:
                self.failed = msg
            return
        child.backoff = min(
            child.spec.backoff_max_s, child.backoff * 2 if child.backoff else child.spec.backoff_s
        )
        # A child that ran well for a while starts its backoff afresh.
        if child.starts and now - child.starts[-1] > 10 * child.spec.backoff_max_s:
            child.backoff = child.spec.backoff_s
        child.next_start = now + child.backoff
        if self._promote(child):
            return
        self._log("launch", f"restarting {child.spec.name} in {child.backoff:.1f} s")

    def run(self, stop: threading.Event) -> int:
        try:
            self.start(stop)
            while not stop.is_set() and self.failed is None:
                self.poll()
                if all(c.done for c in self.children):
                    break
                stop.wait(0.05)
        finally:
            # Also when something raises (a bug, KeyboardInterrupt): the processes, and what they
            # spawned, are stopped before it propagates.
            self.shutdown()
        if self.lost_lines:
            lost = ", ".join(f"{n} to {where}" for where, n in sorted(self.lost_lines.items()))
            _warn_stderr(f"lines that could not be written: {lost}")
        if self.failed:
            self._log("launch", f"failed: {self.failed}")
            return 1
        return 0

    def shutdown(self) -> None:
        """Stop every process group in three waves, each SIGTERMed at once and waited for (SIGKILL
        after its stop timeout): the processes, then the `stop_last` ones (a bus the others still
        write to while they stop: their last frames, e.g. the CAN driver's stop frame, arrive), then
        the router. Goes through every wave whatever one process does (one stuck in the kernel)."""
        for child in self.children:  # spares first: they hold no session, nothing to drain
            spare, child.spare = child.spare, None
            if spare is not None and spare.returncode is None:
                self._kill_and_reap(spare)
        router = [self.router] if self.router is not None else []
        last = [c for c in self.children if c.spec.stop_last and c not in router]
        first = [c for c in self.children if c not in router and c not in last]
        for wave in (first, last, router):
            self._stop_wave(wave)
        self._stop_guardian()

    def _stop_wave(self, wave: list[Child]) -> None:
        for child in wave:
            proc = child.proc
            if proc is None or has_exited(proc):
                continue
            _kill_group(proc.pid, signal.SIGTERM)
        for child in wave:
            try:
                self._stop_child(child)
            except Exception as exc:  # the next waves (the bus, the router) must still stop
                self._log("launch", f"warning: stopping {child.spec.name}: {exc!r}")
            child.done = True
        for child in wave:  # their last lines, before the next wave's
            if child.pump:
                child.pump.join(timeout=2)

    def _stop_child(self, child: Child) -> None:
        proc = child.proc
        if proc is None or proc.returncode is not None:  # reaped already: its group with it
            return
        _wait_exited(proc, child.spec.stop_timeout_s)
        # The group: the process itself if it outlived its stop timeout, and what it spawned.
        if not self._kill_and_reap(proc):
            self._log(
                "launch",
                f"warning: {child.spec.name} (pid {proc.pid}) outlives its SIGKILL (stuck in the kernel)",
            )


def install_stop_handlers(stop: threading.Event) -> None:
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
