"""`ugv chaos fuzz` and `ugv chaos faults` on a running Bench; results as the issue's JSON.

fuzz.json:   {"payloads_sent", "nodes_alive", "invalid_acted_on", "dropped_by_node"}
faults.json: {"faults": [{"node", "kind", "vehicle_stopped_s", "recovered_s"}, ...],
              "router_restart_recovered_s", "invalid_acted_on"}
Details beside them (fuzz_detail.json, faults_detail.json): kinds sent, findings, counters.

Times are wall-clock seconds from the fault (SIGKILL / SIGSTOP sent, router killed):
- vehicle_stopped_s: until the ECU's status frame on the CAN bus first reports speed 0 (the CAN
  tap sees it even while zenoh is down); null for faults that need not stop the vehicle (the
  MAVLink side is optional, and the ECU *is* the simulated vehicle), or when it did not stop.
- recovered_s: until the node's liveliness token is back (after its loss, for a kill) and its key
  carries data again (after SIGCONT, for a pause); null if not within `recover_timeout_s`.
"""

from __future__ import annotations

import json
import signal
import time
from collections import Counter, defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from runtime.chaos.bench import Bench
from runtime.chaos.evidence import Finding, check_can, check_outputs
from runtime.chaos.fuzz import MARK_COMMAND, FuzzGenerator
from runtime.drivers.can.codec import Frame
from runtime.launch.supervisor import wait_listening
from runtime.messages import KEYS

# node -> the key that shows it works (its own output)
NODE_KEY: dict[str, str] = {
    "perception": "perception/detection",
    "tracker": "target/estimate",
    "controller": "control/command",
    "can_driver": "vehicle/status",
    "mavlink": "target/truth",
    "drone": "target/truth",
    "world": "vehicle/pose",
    "ecu": "sim/vehicle_truth",
}
NODES = tuple(NODE_KEY)
# Faults after which the vehicle need not stop: the optional MAVLink side; the ECU is the vehicle.
NEED_NOT_STOP = frozenset({"mavlink", "drone", "ecu"})
# "kill_cold": the warm spare is killed first, so the node restarts from scratch (the launcher's
# cold path, and the ECU's timeout stop, which a promoted spare can beat); faults.json says "kill".
FULL_PLAN: tuple[tuple[str, str], ...] = (
    ("controller", "kill"),
    ("can_driver", "kill"),
    ("controller", "kill_cold"),
    ("can_driver", "kill_cold"),
    ("controller", "pause"),
    ("can_driver", "pause"),
    ("perception", "kill"),
    ("tracker", "kill"),
    ("mavlink", "kill"),
    ("drone", "kill"),
    ("world", "kill"),
    ("ecu", "kill"),
    ("router", "router"),
)
STOPPED_MPS = 0.0015  # the status frame's speed resolution is 1 mm/s

Progress = Callable[[str], None]


def _quiet(_: str) -> None:
    pass


# -- fuzz ---------------------------------------------------------------------------------------


def run_fuzz(
    bench: Bench,
    count: int,
    *,
    seed: int = 1,
    rate_hz: float = 800.0,
    can_every: int = 80,
    progress: Progress = _quiet,
) -> tuple[dict[str, Any], dict[str, Any]]:
    """Publish `count` malformed payloads at `rate_hz`; the issue's fuzz.json and the details.

    Every `can_every` payloads a malformed CAN frame goes on the simulated bus as well (to the
    ECU or to the CAN driver; 10 per second at the default rate: fast enough to count, slow
    enough that the counter jumps, which cost the ECU its next real frame, never starve it into
    a timeout). They are reported in the details, not in payloads_sent.
    """
    from runtime.chaos.fuzz import CanFuzzGenerator
    from runtime.drivers.can.codec import CanCodec

    codec = CanCodec(str(bench.dep.resolve(bench.dep.can.dbc)))
    can_gen = CanFuzzGenerator(seed, codec)
    can_kinds: Counter[str] = Counter()
    bench.wait_moving(20.0)
    before = bench.counters()
    starts = {n: bench.starts(n) for n in NODES}
    gen = FuzzGenerator(seed)
    tags: dict[str, set[float]] = defaultdict(set)
    kinds: Counter[str] = Counter()
    per_key: Counter[str] = Counter()
    t0 = time.time()
    recent = bench.recent()
    period = 1.0 / rate_hz
    next_t = time.monotonic()
    for i in range(count):
        if i % 100 == 0:
            recent = bench.recent()
            if i % 2000 == 0:
                progress(f"fuzz: {i}/{count}")
        m = gen.next(time.time(), recent)
        bench.put_raw(m.short, m.data)
        if m.stamp is not None:
            tags[m.short].add(m.stamp)
        kinds[m.kind] += 1
        per_key[m.short] += 1
        if can_every and i % can_every == can_every - 1:
            with bench.tape.lock:
                counters = dict(bench.last_counter)
            f = can_gen.next(counters)
            bench.put_can(f.arbitration_id, f.data)
            can_kinds[f"{f.target}:{f.kind}"] += 1
        next_t += period
        delay = next_t - time.monotonic()
        if delay > 0:
            time.sleep(delay)
    t_end = time.time()
    time.sleep(1.5)  # effects of the last payloads, if any, reach the outputs
    after = bench.counters()
    alive_tokens = bench.alive_nodes()
    nodes_alive = {n: n in alive_tokens and bench.starts(n) == starts[n] for n in NODES}
    findings = _findings(bench, t0, tags)
    ecu = _ecu_acceptance(bench, codec, t0)
    if ecu.get("excess", 0) > 0:
        findings.append(Finding("can/UGV_Command", "the ECU accepted more frames than were sent", t_end))
    dropped = {
        n: _diff(after.get(n, {}).get("dropped", {}), before.get(n, {}).get("dropped", {})) for n in after
    }
    result = {
        "payloads_sent": count,
        "nodes_alive": nodes_alive,
        "invalid_acted_on": len(findings),
        "dropped_by_node": dropped,
    }
    detail = {
        "seed": seed,
        "rate_hz": count / max(1e-9, t_end - t0),
        "kinds": dict(kinds),
        "per_key": dict(per_key),
        "can_frames_sent": dict(can_kinds),
        "can_receivers": ecu,
        "findings": [f.__dict__ for f in findings[:100]],
        "received_by_node": {n: sum(sum(r.values()) for r in d.values()) for n, d in dropped.items()},
        "counters_after": after,
    }
    return result, detail


def _ecu_acceptance(bench: Bench, codec: Any, t0: float) -> dict[str, Any]:
    """The ECU's and the CAN driver's counters over the fuzz, and the ECU's accepted frames
    against the real command frames on the bus between the same two ECU stats samples."""
    with bench.tape.lock:
        stats = [(s.t, s.data) for s in bench.tape.samples if s.short in ("diag/ecu/stats",)]
        drv = [(s.t, s.data) for s in bench.tape.samples if s.short == "diag/can_driver/stats"]
        frames = [r for r in bench.tape.can if r.arbitration_id == codec.command_id]
    before = [x for x in stats if x[0] < t0]
    if not before or len(stats) < 2:
        return {}
    (ta, a), (tb, b) = before[-1], stats[-1]
    da, db = json.loads(a), json.loads(b)
    # Real frames are the CAN driver's: our injected ones carry the marker (or fail decoding).
    real = 0
    for r in frames:
        if ta - 0.05 <= r.t <= tb + 0.05:
            f = codec.decode(Frame(arbitration_id=r.arbitration_id, data=r.data))
            real += hasattr(f, "speed") and abs(f.speed - MARK_COMMAND[0]) > 1e-3
    accepted = int(db["commands_received"]) - int(da["commands_received"])
    rej_b, rej_a = db.get("rejected_by_reason", {}), da.get("rejected_by_reason", {})
    d_drv = {}
    if drv:
        first = next((x for x in drv if x[0] >= t0), drv[-1])
        ra, rb = json.loads(first[1]).get("rejected_by_reason", {}), json.loads(drv[-1][1]).get(
            "rejected_by_reason", {}
        )
        d_drv = {k: v - ra.get(k, 0) for k, v in rb.items() if v - ra.get(k, 0)}
    return {
        "ecu_accepted": accepted,
        "real_command_frames": real,
        "excess": max(0, accepted - real - 2),  # two frames may be in flight at the window's edges
        "ecu_rejected_by_reason": {k: v - rej_a.get(k, 0) for k, v in rej_b.items() if v - rej_a.get(k, 0)},
        "can_driver_rejected_by_reason": d_drv,
    }


def _diff(after: dict[str, dict[str, int]], before: dict[str, dict[str, int]]) -> dict[str, dict[str, int]]:
    out: dict[str, dict[str, int]] = {}
    for key, reasons in after.items():
        d = {r: n - before.get(key, {}).get(r, 0) for r, n in reasons.items()}
        d = {r: n for r, n in d.items() if n}
        if d:
            out[key] = d
    return out


def _findings(
    bench: Bench,
    t0: float,
    tags: dict[str, set[float]] | None = None,
    restarts: Sequence[tuple[float, str]] = (),
) -> list[Finding]:
    from runtime.drivers.can.codec import CanCodec, CommandFrame, Frame

    dep = bench.dep
    real = [(s.t, s.short, s.data) for s in bench.tape.since(t0) if not s.chaos]
    found = check_outputs(
        real,
        tags or {},
        command_timeout_s=dep.control.command_timeout_s,
        prediction_timeout_s=dep.control.prediction_timeout_s,
        restarts=restarts,
    )
    codec = CanCodec(str(dep.resolve(dep.can.dbc)))
    with bench.tape.lock:
        cid, injected = codec.command_id, bench.injected
        frames = [r for r in bench.tape.can if r.t >= t0 and r.arbitration_id == cid]
        frames = [r for r in frames if (cid, r.data) not in injected]  # ours are not the nodes' output
    decoded = []
    for r in frames:
        f = codec.decode(Frame(arbitration_id=r.arbitration_id, data=r.data))
        if isinstance(f, CommandFrame):
            decoded.append((r.t, f.speed, f.steer_front))
    return found + check_can(decoded)


# -- faults -------------------------------------------------------------------------------------


@dataclass
class _Fault:
    node: str
    kind: str
    t: float  # fault onset
    t_resume: float  # SIGCONT (pauses), router back (router), else = t


def run_faults(
    bench: Bench,
    plan: Sequence[tuple[str, str]] = FULL_PLAN,
    *,
    pause_s: float = 1.5,
    recover_timeout_s: float = 10.0,
    cruise_mps: tuple[float, float] = (0.9, 1.3),
    progress: Progress = _quiet,
) -> tuple[dict[str, Any], dict[str, Any]]:
    """Each (node, kind) of `plan` in turn; the issue's faults.json and the details.

    Before each fault the vehicle is back at cruise, its speed within `cruise_mps` (the drone
    flies at 1.0 m/s; the UGV is faster only while catching up), so that vehicle_stopped_s is a
    stop from cruise (docs/reliability.md gives the stop time against speed).
    """
    t0 = time.time()
    entries: list[dict[str, Any]] = []
    details: list[dict[str, Any]] = []
    restarts: list[tuple[float, str]] = []
    router_recovered: float | None = None
    for node, kind in plan:
        moving = bench.wait_moving(15.0, min_speed=cruise_mps[0], max_speed=cruise_mps[1])
        v_before = bench.speed()
        spare = bench.spare_pid(node) is not None if node in NODE_KEY else False
        if kind in ("kill", "kill_cold"):
            f = _Fault(node, "kill", bench.kill(node, cold=kind == "kill_cold"), 0.0)
            f.t_resume = f.t
            spare = spare and kind == "kill"
        elif kind == "pause":
            t = bench.signal(node, signal.SIGSTOP)
            time.sleep(pause_s)
            f = _Fault(node, kind, t, bench.signal(node, signal.SIGCONT))
        elif kind == "router":
            t = bench.kill("router")
            up = wait_listening(bench.endpoint, recover_timeout_s)
            f = _Fault("router", kind, t, time.time() if up else t)
        else:
            raise ValueError(f"unknown fault kind {kind!r}: kill, kill_cold, pause, router")
        progress(f"faults: {kind} {node}")
        recovered = _wait_recovered(bench, f, recover_timeout_s)
        stopped = None if node in NEED_NOT_STOP else _stopped_after(bench, f.t, window_s=5.0)
        if f.kind == "kill":
            restarts.extend((f.t, k) for k in _outputs_of(node))
        if kind == "router":
            router_recovered = recovered
            restarts.extend((f.t, k) for n in NODES for k in _outputs_of(n))
        entries.append({"node": node, "kind": f.kind, "vehicle_stopped_s": stopped, "recovered_s": recovered})
        details.append(
            {**entries[-1], "plan": kind, "warm_spare": spare, "moving_at_fault": moving,
             "speed_at_fault": v_before, "t": f.t - t0, "resumed_s": f.t_resume - f.t}
        )  # fmt: skip
    time.sleep(1.0)
    findings = _findings(bench, t0, None, restarts)
    result = {
        "faults": entries,
        "router_restart_recovered_s": router_recovered,
        "invalid_acted_on": len(findings),
    }
    detail = {
        "pause_s": pause_s,
        "faults": details,
        "findings": [x.__dict__ for x in findings[:100]],
        "starts": {n: bench.starts(n) for n in (*NODES, "router")},
    }
    return result, detail


def _outputs_of(node: str) -> list[str]:
    extra = {"controller": ["control/command"], "can_driver": ["diag/can_driver/tx"]}.get(node, [])
    return [NODE_KEY[node], *extra] if node in NODE_KEY else extra


def _wait_recovered(bench: Bench, f: _Fault, timeout_s: float) -> float | None:
    """Seconds from the fault until the node is alive again and its key flows (after resume)."""
    deadline = time.time() + timeout_s
    while time.time() < deadline:
        t = _recovered_at(bench, f)
        if t is not None:
            return t - f.t
        time.sleep(0.02)
    return None


def _recovered_at(bench: Bench, f: _Fault) -> float | None:
    tape = bench.tape
    if f.kind == "router":
        with tape.lock:
            firsts = {}
            for s in tape.samples:
                if s.t >= f.t_resume and not s.chaos and s.short in KEYS and s.short not in firsts:
                    firsts[s.short] = s.t
        return max(firsts.values()) if set(firsts) == set(KEYS) else None
    with tape.lock:
        events = [(t, up) for t, n, up in tape.liveliness if n == f.node and t >= f.t]
    if f.kind == "kill":
        lost = next((t for t, up in events if not up), None)
        back = next((t for t, up in events if up and lost is not None and t >= lost), None)
        if back is None:
            return None
    else:  # a pause: the token may survive (zenoh's lease is 3 s); it must be up now
        if f.node not in bench.alive_nodes():
            return None
        back = f.t_resume
    key = NODE_KEY[f.node]
    with tape.lock:
        flow = next((s.t for s in tape.samples if s.t >= back and s.short == key and not s.chaos), None)
    return None if flow is None else max(flow, back)


def _stopped_after(bench: Bench, t_fault: float, window_s: float) -> float | None:
    """Seconds from the fault until a status frame on the CAN bus reports speed 0."""
    from runtime.drivers.can.codec import CanCodec, Frame, StatusFrame

    codec = CanCodec(str(bench.dep.resolve(bench.dep.can.dbc)))
    deadline = time.time() + window_s
    seen = 0
    while True:
        with bench.tape.lock:
            recs = [r for r in bench.tape.can if r.t >= t_fault and r.arbitration_id == codec.status_id]
        for r in recs[seen:]:
            fr = codec.decode(Frame(arbitration_id=r.arbitration_id, data=r.data))
            if isinstance(fr, StatusFrame) and abs(fr.speed) < STOPPED_MPS:
                return r.t - t_fault
        seen = len(recs)
        if time.time() > deadline:
            return None
        time.sleep(0.05)


def write_json(path: Path, doc: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, indent=2, default=float) + "\n")
