"""The virtual bench under the harness's control: launcher, pids, recorder, liveliness, CAN tap.

    with Bench(out, duration_s=120) as bench:
        bench.wait_moving(10.0)
        bench.kill("controller")
        ...

Same processes and files as `ugv demo` (runtime/demo.py: free ports, the sim deployment and
launch file), but on the long chaos scenario (deploy/scenarios/chaos.toml) so that a run can
outlast the paper's 36 s, and with what the harness needs: the pid of every process, every
sample's arrival time (harness puts carry the CHAOS attachment, so they are told apart from the
nodes' own), the liveliness tokens as they come and go, and every frame on the simulated CAN bus.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import threading
import time
from collections import defaultdict, deque
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from runtime.demo import DEPLOY, Ports, replaced, sim_launch, write_deployment
from runtime.launch.supervisor import Supervisor, has_exited

CHAOS = b"chaos"  # attachment of every harness put
CHAOS_SCENARIO = DEPLOY / "scenarios" / "chaos.toml"


def read_counters(session: Any, vehicle_id: str, timeout_s: float = 2.0) -> dict[str, Any]:
    """{node: its drop_report()} from every running node's diag/<node>/drops queryable.

    A query, not the 1 Hz puts on the same key that the tape also gets: the harness takes the
    counts before and after a run, and a put may be up to a second old (runtime/bus/node.py).
    """
    out: dict[str, Any] = {}
    for reply in session.get(f"ugv/{vehicle_id}/diag/*/drops", timeout=timeout_s):
        if reply.ok is None:
            continue
        node = str(reply.ok.key_expr).split("/")[-2]
        with contextlib.suppress(ValueError):
            out[node] = json.loads(reply.ok.payload.to_bytes())
    return out


@dataclass
class Sample:
    t: float  # arrival, wall clock
    short: str  # key under ugv/<id>/
    data: bytes
    chaos: bool  # put by the harness


@dataclass
class CanRecord:
    t: float
    arbitration_id: int
    data: bytes


@dataclass
class Tape:
    """What the harness saw, append-only (a lock guards it: zenoh calls back from its threads)."""

    samples: list[Sample] = field(default_factory=list)
    liveliness: list[tuple[float, str, bool]] = field(default_factory=list)  # (t, node, alive)
    can: list[CanRecord] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)
    keep: frozenset[str] | None = None  # record only these keys (None: all)
    recent: dict[str, deque[bytes]] = field(default_factory=lambda: defaultdict(lambda: deque(maxlen=20)))
    last_seen: dict[str, float] = field(default_factory=dict)

    def since(self, t0: float) -> list[Sample]:
        with self.lock:
            return [s for s in self.samples if s.t >= t0]


def write_chaos_deployment(out: Path, ports: Ports, seed: int | None, scenario: Path) -> Path:
    path = write_deployment(out, ports, seed=seed)
    scenarios = str(DEPLOY / "scenarios" / "paper.toml")
    path.write_text(replaced(path.read_text(), scenarios, str(scenario), path))
    return path


class Bench:
    """See the module docstring. Not reentrant; one per run."""

    def __init__(
        self,
        out: Path,
        *,
        seed: int | None = None,
        scenario: Path = CHAOS_SCENARIO,
        keep: frozenset[str] | None = None,
        can_tap: bool = True,
        standby: bool = True,
        process_env: Mapping[str, Mapping[str, str]] | None = None,
    ) -> None:
        from runtime.nodes.settings import load_deployment

        self.out = out.resolve()
        self.out.mkdir(parents=True, exist_ok=True)
        self.ports = Ports.pick()
        self.deployment_path = write_chaos_deployment(self.out, self.ports, seed, scenario)
        self.dep = load_deployment(self.deployment_path)
        self.vid = self.dep.vehicle_id
        spec, self.endpoint = sim_launch(self.deployment_path, self.ports, self.out / "logs")
        if standby:  # warm spares for every node: a killed node is replaced without its imports
            procs = [p.model_copy(update={"standby": True}) if p.node else p for p in spec.process]
            spec = spec.model_copy(update={"process": procs})
        if process_env:  # extra environment per process name (e.g. a faked clock for some of them)
            unknown = set(process_env) - {p.name for p in spec.process}
            if unknown:
                raise ValueError(f"process_env names no process of the launch: {sorted(unknown)}")
            procs = [
                p.model_copy(update={"env": {**p.env, **process_env[p.name]}}) if p.name in process_env else p
                for p in spec.process
            ]
            spec = spec.model_copy(update={"process": procs})
        self.log_lines: list[str] = []
        self.sup = Supervisor(spec, router_endpoint=self.endpoint, sink=self.log_lines.append)
        self.tape = Tape(keep=keep)
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._stack = contextlib.ExitStack()
        self._can_tap = can_tap
        self.session: Any = None
        self.epoch: float | None = None
        self.launcher_exit: int | None = None
        self.last_counter: dict[int, int] = {}  # per CAN id, from the tap
        self._can_tx: Any = None  # the harness's own CAN client (injection), opened on first use
        self.injected: set[tuple[int, bytes]] = set()  # frames the harness put on the bus

    # -- lifetime ----------------------------------------------------------------------------

    def __enter__(self) -> Bench:
        from runtime.bus.session import open_session

        th = threading.Thread(target=self._launch, name="launcher", daemon=True)
        th.start()
        self._threads.append(th)
        try:
            self.session = self._stack.enter_context(
                open_session(DEPLOY / "zenoh" / "node.json5", connect=[self.endpoint])
            )
            root = f"ugv/{self.vid}/"
            self._stack.callback(self.session.declare_subscriber(root + "**", self._on_sample).undeclare)
            live = self.session.liveliness().declare_subscriber(
                root + "health/*", self._on_liveliness, history=True
            )
            self._stack.callback(live.undeclare)
            self._wait_epoch(40.0)
            if self._can_tap:
                tap = threading.Thread(target=self._tap_can, name="can-tap", daemon=True)
                tap.start()
                self._threads.append(tap)
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        if self._can_tx is not None:
            self._can_tx.shutdown()
        self._stack.close()
        for th in self._threads:
            th.join(timeout=30)
        (self.out / "launch.log").write_text("\n".join(self.log_lines) + "\n")

    def _launch(self) -> None:
        self.launcher_exit = self.sup.run(self._stop)

    def _wait_epoch(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while self.epoch is None:
            if time.monotonic() > deadline or self.sup.failed:
                raise RuntimeError(f"the virtual bench did not start: see {self.out / 'logs'}")
            time.sleep(0.05)

    # -- what we see -------------------------------------------------------------------------

    def _on_sample(self, sample: Any) -> None:
        t = time.time()
        key = str(sample.key_expr)
        short = key.split("/", 2)[2] if key.count("/") >= 2 else key
        att = sample.attachment
        chaos = att is not None and att.to_bytes() == CHAOS
        data = sample.payload.to_bytes()
        tape = self.tape
        with tape.lock:
            if tape.keep is None or short in tape.keep or chaos:
                tape.samples.append(Sample(t, short, data, chaos))
            if not chaos:
                tape.last_seen[short] = t
                tape.recent[short].append(data)
        if short == "sim/epoch" and self.epoch is None and not chaos:
            with contextlib.suppress(ValueError, KeyError):
                self.epoch = float(json.loads(data)["epoch"])

    def _on_liveliness(self, sample: Any) -> None:
        import zenoh

        node = str(sample.key_expr).rsplit("/", 1)[-1]
        with self.tape.lock:
            self.tape.liveliness.append((time.time(), node, sample.kind == zenoh.SampleKind.PUT))

    def _tap_can(self) -> None:
        from runtime.drivers.can.bus import open_bus

        try:
            bus = open_bus(self.dep.can.bus)
        except Exception as exc:  # the tap is evidence, not a requirement: say so, keep running
            self.log_lines.append(f"[chaos] CAN tap failed: {exc}")
            return
        try:
            while not self._stop.is_set():
                msg = bus.recv(timeout=0.1)
                if msg is not None:
                    # The bus server's stamp (its arrival time), not ours: a tap that falls behind
                    # reads a backlog, and stamping old frames now would misdate them.
                    now = time.time()
                    t = msg.timestamp if abs(now - msg.timestamp) < 10.0 else now
                    rec = CanRecord(t, msg.arbitration_id, bytes(msg.data))
                    with self.tape.lock:
                        self.tape.can.append(rec)
                        if len(rec.data) == 8:  # the E2E trailer: counter in byte 6's high nibble
                            self.last_counter[rec.arbitration_id] = rec.data[6] >> 4
        finally:
            bus.shutdown()

    def alive_nodes(self) -> set[str]:
        """Nodes whose liveliness token is up now (from the token events seen)."""
        state: dict[str, bool] = {}
        with self.tape.lock:
            for _, node, up in self.tape.liveliness:
                state[node] = up
        return {n for n, up in state.items() if up}

    def last_seen(self, short: str) -> float | None:
        with self.tape.lock:
            return self.tape.last_seen.get(short)

    def recent(self) -> dict[str, list[bytes]]:
        with self.tape.lock:
            return {k: list(v) for k, v in self.tape.recent.items()}

    def speed(self) -> float | None:
        """The simulated vehicle's latest true speed (sim/vehicle_truth), m/s."""
        with self.tape.lock:
            data = self.tape.recent.get("sim/vehicle_truth")
            last = data[-1] if data else None
        return None if last is None else float(json.loads(last)["speed"])

    def wait_moving(self, timeout_s: float, min_speed: float = 0.5, max_speed: float = math.inf) -> bool:
        """Until the vehicle's speed is within [min_speed, max_speed] (False on timeout)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            v = self.speed()
            if v is not None and min_speed <= abs(v) <= max_speed:
                return True
            time.sleep(0.05)
        return False

    def counters(self, timeout_s: float = 2.0) -> dict[str, Any]:
        """Every node's drop/delivery counters, exact at the moment asked (`read_counters`)."""
        return read_counters(self.session, self.vid, timeout_s)

    # -- faults ------------------------------------------------------------------------------

    def pid(self, name: str) -> int:
        pid = self.sup.pids().get(name)
        if pid is None:
            raise RuntimeError(f"process {name!r} is not running")
        return pid

    def signal(self, name: str, sig: int) -> float:
        """Send `sig` to process `name` (by its pid, never by name); returns the wall time."""
        pid = self.pid(name)
        t = time.time()
        os.kill(pid, sig)
        return t

    def kill(self, name: str, *, cold: bool = False) -> float:
        """SIGKILL the active process; `cold`: its warm spare first, so the restart is a cold one."""
        if cold:
            spare = self.spare_pid(name)
            if spare is not None:
                os.kill(spare, signal.SIGKILL)
                # until the launcher has seen it die: else it could promote the dying spare
                deadline = time.monotonic() + 2.0
                while self._spare_known(name, spare) and time.monotonic() < deadline:
                    time.sleep(0.01)
        return self.signal(name, signal.SIGKILL)

    def _spare_known(self, name: str, pid: int) -> bool:
        return any(
            c.spec.name == name and c.spare is not None and c.spare.pid == pid for c in self.sup.children
        )

    def spare_pid(self, name: str) -> int | None:
        for c in self.sup.children:
            # Without reaping it (the supervisor must reap its own children: runtime/launch/supervisor.py
            # has_exited), so that the group's id cannot be reused before the supervisor kills it.
            if c.spec.name == name and c.spare is not None and not has_exited(c.spare):
                return c.spare.pid
        return None

    def starts(self, name: str) -> int:
        for c in self.sup.children:
            if c.spec.name == name:
                return len(c.starts)
        raise KeyError(name)

    def put_can(self, arbitration_id: int, data: bytes) -> None:
        """Inject a frame on the simulated CAN bus from the harness's own client."""
        import can

        from runtime.drivers.can.bus import open_bus

        if self._can_tx is None:
            self._can_tx = open_bus(self.dep.can.bus)
        with self.tape.lock:
            self.injected.add((arbitration_id, bytes(data)))
        self._can_tx.send(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False))

    def put_raw(self, short: str, data: bytes | None) -> None:
        """A harness put on ugv/<id>/<short> (data None: a DELETE sample), tagged CHAOS."""
        key = f"ugv/{self.vid}/{short}"
        if data is None:
            self.session.delete(key, attachment=CHAOS)
        else:
            self.session.put(key, data, attachment=CHAOS)
