"""The supervisor: start processes, prefix and collect their logs, restart with backoff, stop cleanly.

Each child runs in its own session (process group), so a stop reaches whatever it spawned, and asks
the kernel to SIGTERM it if the launcher itself dies (PR_SET_PDEATHSIG): no orphans even on a
SIGKILL of the launcher. Restarts back off exponentially; a required process that keeps failing
(more than `max_restarts` within `restart_window_s`) stops the whole launch with exit code 1.

Warm spares (`standby = true` on a node process): a second copy of the node is started with
`--standby`; it does its imports (most of a Python node's start-up: numpy, pydantic, zenoh, the
solver), prints STANDBY_READY and waits for SIGUSR1. When the active process dies, the spare is
promoted at once (no backoff, no imports) and a new spare is started `spare_delay_s` later, so
its imports do not compete with the promoted process's start. A spare not ready yet is not
promoted: the restart is then a cold one, as without a spare. The tracker's spare (SHADOW_NODES
in runtime/cli.py) does more while it waits: it subscribes and runs its filter unannounced, so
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


def endpoint_host_port(endpoint: str) -> tuple[str, int]:
    """'tcp/127.0.0.1:7447' -> ('127.0.0.1', 7447)."""
    _, _, addr = endpoint.partition("/")
    host, _, port = addr.rpartition(":")
    return host.strip("[]"), int(port)


def wait_listening(endpoint: str, timeout_s: float) -> bool:
    host, port = endpoint_host_port(endpoint)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with contextlib.suppress(OSError), socket.create_connection((host, port), timeout=0.2):
            return True
        time.sleep(0.05)
    return False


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
    ) -> None:
        self.spec = spec
        self.router_endpoint = router_endpoint or (spec.router.listen if spec.router else None)
        self.sink = sink or (lambda line: print(line, flush=True))
        self.log_dir = log_dir or (spec.resolve(spec.log_dir) if spec.log_dir else None)
        self.spare_delay_s = spare_delay_s
        self._lock = threading.Lock()
        self.children: list[Child] = []
        if spec.router is not None:
            argv = [sys.executable, "-m", "runtime.bus.router", "--listen", self.router_endpoint or ""]
            for extra in spec.router.extra_listen:
                argv += ["--listen", extra]
            if spec.router.config:
                argv += ["--config", str(spec.resolve(spec.router.config))]
            if spec.router.realtime_priority is not None:
                argv += ["--realtime", str(spec.router.realtime_priority)]
            router = ProcessSpec(name=ROUTER_NAME, command=argv, max_restarts=1000, backoff_s=0.1)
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
        text = f"[{name}] {line}"
        with self._lock:
            self.sink(text)

    def _pump(self, child: Child, stream: IO[bytes], log_file: IO[str] | None, spare: bool = False) -> None:
        for raw in iter(stream.readline, b""):
            line = raw.decode(errors="replace").rstrip("\n")
            if spare and line == STANDBY_READY:
                child.spare_ready = True
            self._log(child.spec.name, line)
            if log_file:
                log_file.write(line + "\n")
                log_file.flush()
        stream.close()
        if log_file:
            log_file.close()

    # -- lifecycle -------------------------------------------------------------------------
    def _spawn(self, child: Child, *, spare: bool = False) -> None:
        env = {**os.environ, **child.spec.env, "PYTHONUNBUFFERED": "1"}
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
        if spare:
            child.spare, child.spare_ready = proc, False
        else:
            child.proc = proc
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
            self.log_dir.mkdir(parents=True, exist_ok=True)
            log_file = (self.log_dir / f"{child.spec.name}.log").open("a")
        assert proc.stdout is not None
        pump = threading.Thread(target=self._pump, args=(child, proc.stdout, log_file, spare), daemon=True)
        pump.start()
        if spare:
            child.spare_pump = pump
            self._log("launch", f"started a warm spare of {child.spec.name} (pid {proc.pid})")
        else:
            child.pump = pump
            self._log("launch", f"started {child.spec.name} (pid {proc.pid})")

    def _promote(self, child: Child) -> bool:
        """Hand the role to the ready spare (SIGUSR1); False if there is none."""
        spare = child.spare
        if spare is None or not child.spare_ready or spare.poll() is not None:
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

    def start(self) -> None:
        # The kernel nodes' kernels into the cache first (runtime/precompile.py): a second when it
        # is warm; after an update it compiles here once rather than in every node at once.
        from runtime.precompile import compile_for_launch

        seconds = compile_for_launch(self.spec)
        if seconds:
            self._log("launch", f"kernels ready in {seconds:.1f} s")
        for child in self.children:
            child.spare_due = time.monotonic() + self.spare_delay_s  # spares once everyone is up
            self._spawn(child)
            listening = child is not self.router or not self.router_endpoint
            if not listening and not wait_listening(str(self.router_endpoint), 10.0):
                self.failed = "router did not start listening"
                return
        self.started.set()

    def pids(self) -> dict[str, int]:
        return {c.spec.name: c.proc.pid for c in self.children if c.proc and c.proc.poll() is None}

    def poll(self) -> None:
        """Reap exited children and restart them per their policy."""
        now = time.monotonic()
        for child in self.children:
            if child.done:
                continue
            if child.spec.standby and now >= child.spare_due:
                if child.spare is not None and child.spare.poll() is not None:
                    child.spare = None  # a spare that dies is replaced, but not in a tight loop
                    child.spare_due = now + child.spec.backoff_max_s
                elif child.spare is None:
                    self._spawn(child, spare=True)
            if child.proc is not None and child.proc.poll() is None:
                continue
            if child.proc is not None:  # it has just exited
                rc = child.proc.returncode
                child.last_rc, child.proc = rc, None
                self._log("launch", f"{child.spec.name} exited with {rc}")
                policy = child.spec.restart
                if policy == "never" or (policy == "on-failure" and rc == 0):
                    child.done = True
                    continue
                recent = [s for s in child.starts if now - s < child.spec.restart_window_s]
                if len(recent) > child.spec.max_restarts:
                    child.done = True
                    window = child.spec.restart_window_s
                    msg = f"{child.spec.name} keeps failing ({len(recent)} starts in {window} s)"
                    self._log("launch", msg)
                    if child.spec.required:
                        self.failed = msg
                    continue
                child.backoff = min(
                    child.spec.backoff_max_s, child.backoff * 2 if child.backoff else child.spec.backoff_s
                )
                # A child that ran well for a while starts its backoff afresh.
                if child.starts and now - child.starts[-1] > 10 * child.spec.backoff_max_s:
                    child.backoff = child.spec.backoff_s
                child.next_start = now + child.backoff
                if self._promote(child):
                    continue
                self._log("launch", f"restarting {child.spec.name} in {child.backoff:.1f} s")
            if now >= child.next_start:
                self._spawn(child)

    def run(self, stop: threading.Event) -> int:
        self.start()
        while not stop.is_set() and self.failed is None:
            self.poll()
            if all(c.done for c in self.children):
                break
            stop.wait(0.05)
        self.shutdown()
        if self.failed:
            self._log("launch", f"failed: {self.failed}")
            return 1
        return 0

    def shutdown(self) -> None:
        """Stop every process group in three waves, each SIGTERMed at once and waited for (SIGKILL
        after its stop timeout): the processes, then the `stop_last` ones (a bus the others still
        write to while they stop: their last frames, e.g. the CAN driver's stop frame, arrive), then
        the router."""
        for child in self.children:  # spares first: they hold no session, nothing to drain
            spare, child.spare = child.spare, None
            if spare is not None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(spare.pid, signal.SIGKILL)
                spare.wait(timeout=5)
        router = [self.router] if self.router is not None else []
        last = [c for c in self.children if c.spec.stop_last and c not in router]
        first = [c for c in self.children if c not in router and c not in last]
        for wave in (first, last, router):
            self._stop_wave(wave)

    def _stop_wave(self, wave: list[Child]) -> None:
        for child in wave:
            proc = child.proc
            if proc is None or proc.poll() is not None:
                continue
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGTERM)
        for child in wave:
            proc = child.proc
            if proc is None:
                continue
            try:
                proc.wait(timeout=child.spec.stop_timeout_s)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(timeout=5)
            # Descendants left in the group (a node's own children) go too.
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(proc.pid, signal.SIGKILL)
            child.done = True
        for child in self.children:
            if child.pump:
                child.pump.join(timeout=2)


def install_stop_handlers(stop: threading.Event) -> None:
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
