"""`ugv monitor`: the live view (rich) of one vehicle or a fleet, or one JSON snapshot.

The adapter around `GroundState`: one subscriber on ugv/<id>/** (or ugv/** for a fleet) and one
liveliness subscriber on the health tokens (with history: tokens alive before we came are
reported). zenoh calls both from its own threads; a lock keeps the state consistent for the
renderer. When the router goes, zenoh drops the tokens it had reported (the nodes show down) and
reconnects by itself; when it comes back, the tokens and samples come back with it.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from dataclasses import dataclass
from typing import Any

import zenoh

from runtime.groundstation.connect import GroundLink, open_with_retry
from runtime.groundstation.state import GroundState
from runtime.messages import HEALTH, fleet_key, parse_key

__all__ = [
    "OneShot",
    "heard",
    "render",
    "run_monitor",
    "snapshot_once",
    "vehicles_on_bus",
    "view",
    "watching",
]


def _prefix(vehicle: str) -> str:
    return "ugv" if vehicle == "*" else f"ugv/{vehicle}"


@contextmanager
def watching(session: zenoh.Session, state: GroundState, lock: threading.Lock) -> Iterator[None]:
    """Feed `state` from `session` for the duration of the block."""

    def on_sample(sample: zenoh.Sample) -> None:
        t = time.time()
        try:
            data = sample.payload.to_bytes()
            with lock:
                state.on_sample(str(sample.key_expr), data, t)
        except Exception:  # a bug of ours: never into zenoh's thread, but counted (snapshot "errors")
            with lock:
                state.errors += 1

    def on_token(sample: zenoh.Sample) -> None:
        t = time.time()
        with lock:
            state.on_liveliness(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT, t)

    prefix = _prefix(state.vehicle)
    sub = session.declare_subscriber(f"{prefix}/**", on_sample)
    health = "ugv/*/health/*" if state.vehicle == "*" else f"{prefix}/health/*"
    tokens = session.liveliness().declare_subscriber(health, on_token, history=True)
    try:
        yield
    finally:
        for s in (tokens, sub):
            with suppress(zenoh.ZError):
                s.undeclare()


@dataclass(frozen=True)
class OneShot:
    """What `ugv monitor --once` saw: the snapshot and, when it heard nothing of the vehicle(s) it
    watched, the vehicles whose nodes hold a health token on the bus (a mistyped --vehicle gave an
    empty snapshot and no hint)."""

    snapshot: dict[str, Any]
    on_bus: tuple[str, ...] = ()


def heard(snap: dict[str, Any]) -> bool:
    """Whether the snapshot has anything of its vehicle(s): a node's token or a key's sample."""
    return bool(snap["nodes"] or snap["keys"])


def vehicles_on_bus(session: zenoh.Session, timeout_s: float = 1.0) -> tuple[str, ...]:
    """The vehicle ids that have a node's health token (ugv/<id>/health/<node>) on the bus now."""
    replies = session.liveliness().get(fleet_key(HEALTH), timeout=timeout_s)
    ids = set()
    for r in replies:
        if r.ok:
            with suppress(ValueError):  # not one of our keys (parse_key's rules): no vehicle of ours
                ids.add(parse_key(str(r.ok.key_expr))[0])
    return tuple(sorted(ids))


def snapshot_once(
    link: GroundLink,
    state: GroundState,
    *,
    window_s: float,
    connect_timeout_s: float = 10.0,
) -> OneShot | None:
    """Connect, listen for `window_s`, return the snapshot (None when no router answered); with
    the vehicles on the bus when it heard nothing."""
    if not (window_s >= 0 and connect_timeout_s >= 0):  # nan too: time.sleep raised after connecting
        raise ValueError(f"window_s and connect_timeout_s must be >= 0, got {window_s}, {connect_timeout_s}")
    stop = threading.Event()
    session = open_with_retry(link, stop, deadline_s=connect_timeout_s)
    if session is None:
        return None
    lock = threading.Lock()
    with session:
        with watching(session, state, lock):
            time.sleep(window_s)
            with lock:
                snap = state.snapshot(time.time())
        return OneShot(snap) if heard(snap) else OneShot(snap, vehicles_on_bus(session))


# -- the live view ------------------------------------------------------------------------------


def _fmt(v: Any, spec: str = ".3f") -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return format(v, spec)
    return str(v)


def _by_count(counts: dict[str, int]) -> str:
    """The counts as `reason n, ...`, the largest first; "-" for none."""
    return ", ".join(f"{k} {n}" for k, n in sorted(counts.items(), key=lambda kv: -kv[1])) or "-"


def _perception_row(p: dict[str, Any]) -> str:
    """diag/perception/stats in one line (the state has checked its shape: counts only)."""
    unplaced = p["unplaced"]
    return (
        f"frames {p['frames']} ({_by_count(p['outcomes'])})  losses {p['losses']}  "
        f"overruns {p['overruns']}  unplaced {sum(unplaced.values())}"
        + (f" ({_by_count(unplaced)})" if unplaced else "")
    )


def render(snap: dict[str, Any], status: str = "") -> Any:
    """The snapshot as rich renderables (tables of nodes, keys and each vehicle)."""
    from rich.console import Group
    from rich.table import Table
    from rich.text import Text

    nodes = Table(title="nodes (liveliness)", expand=False)
    for col in ("node", "state", "for (s)", "dropped payloads"):
        nodes.add_column(col)
    for name, n in snap["nodes"].items():
        state = Text("alive", style="green") if n["alive"] else Text("DOWN", style="bold red")
        drops = ", ".join(f"{k}: {sum(r.values())}" for k, r in n["dropped"].items()) or "0"
        nodes.add_row(name, state, f"{n['since_s']:.1f}", drops)
    keys = Table(title=f"keys (rate over {snap['window_s']:g} s)")
    for col in ("key", "rate (Hz)", "expected", "ok", "age (s)", "count", "invalid"):
        keys.add_column(col)
    vehicles = {key.split("/")[1] for key in snap["keys"]}
    diag = 0
    for key, k in snap["keys"].items():
        short = key.split("/", 2)[2]
        if short.startswith("diag/"):  # shown through the tables below (counters), not as rates
            diag += 1
            continue
        ok = k.get("rate_ok")
        mark = Text("-") if ok is None else Text("ok", style="green") if ok else Text("OFF", style="bold red")
        keys.add_row(
            short if len(vehicles) == 1 else key, f"{k['rate_hz']:.1f}", _fmt(k["expected_hz"], ".0f"), mark,
            _fmt(k["age_s"], ".2f"),
            str(k["count"]), str(k["invalid"]),
        )  # fmt: skip
    if diag:
        keys.caption = f"+ {diag} diagnostics keys (diag/...)"
    parts: list[Any] = [Text(status)] if status else []
    parts += [nodes, keys]
    for vid, v in snap["vehicles"].items():
        t = Table(title=f"vehicle {vid}", show_header=False)
        t.add_column("what")
        t.add_column("value")
        if "estimate" in v:
            e = v["estimate"]
            t.add_row("target estimate", f"x {e['x']:.3f}  y {e['y']:.3f}  ({e['status']})")
        if "prediction" in v:
            p = v["prediction"]
            t.add_row(
                "prediction",
                f"{p['method']}: {p['points']} pts over {p['horizon_s']:.2f} s -> "
                f"({p['end'][0]:.2f}, {p['end'][1]:.2f})  J {_fmt(p['j_score'], '.2f')}  "
                f"w {'-' if p['weights'] is None else ', '.join(f'{w:.2f}' for w in p['weights'])}",
            )
        if "pose" in v:
            q = v["pose"]
            t.add_row(
                "UGV pose", f"x {q['x']:.3f}  y {q['y']:.3f}  heading {q['heading']:.3f}  v {q['speed']:.2f}"
            )
        if "command" in v:
            c = v["command"]
            t.add_row(
                "command",
                f"v {c['speed']:.2f}  steer {c['steer']:.3f}  {c['mode']}  QP {c['qp_status']}  "
                f"solve {c['solve_ms']:.2f} ms",
            )
        err = v["errors"]
        if err.get("truth"):
            t.add_row(
                "errors vs MAVLink truth",
                f"estimation {_fmt(err.get('estimation_m'))} m (mean {_fmt(err.get('estimation_mean_m'))}), "
                f"tracking {_fmt(err.get('tracking_m'))} m (lateral {_fmt(err.get('tracking_lateral_m'))})",
            )
        else:
            t.add_row("errors vs MAVLink truth", "no truth (target/truth silent)")
        if v["can"]:
            c = v["can"]
            t.add_row(
                "CAN",
                f"sent {c.get('commands_sent')}  status {c.get('status_received')}  "
                f"rejected {c.get('rejected')}  lost {c.get('status_lost')}",
            )
        if v["mavlink"]:
            m = v["mavlink"]
            t.add_row("MAVLink", ", ".join(f"{k} {m[k]}" for k in list(m)[:6] if not isinstance(m[k], dict)))
        if v.get("perception"):
            t.add_row("perception", _perception_row(v["perception"]))
        if v.get("tracker"):
            k = v["tracker"]
            counts = f"re-anchored {k['reanchored']}  rejected {k['rejected']}  withheld {k['withheld']}"
            if k.get("frame_rate_departures"):  # a newer tracker's: the lidar off the tuned rate
                counts += f"  lidar rate off the tuned one {k['frame_rate_departures']}x"
            t.add_row("tracker", counts)
        parts.append(t)
    return Group(*parts)


def view(state: GroundState, status: str = "", lock: threading.Lock | None = None) -> Any:
    """The state's snapshot, rendered; or the error as text: the live view must outlive a snapshot
    it cannot take or draw (a bug of ours, since the state validates what it stores). `lock`: the
    one zenoh's callbacks update the state under, held for the snapshot only, not the drawing."""
    try:
        if lock is None:
            snap = state.snapshot(time.time())
        else:
            with lock:
                snap = state.snapshot(time.time())
        return render(snap, status)
    except Exception as exc:
        from rich.text import Text

        return Text(f"{status}\nthe view failed: {type(exc).__name__}: {exc}", style="bold red")


def run_monitor(
    link: GroundLink,
    state: GroundState,
    stop: threading.Event,
    *,
    refresh_hz: float = 2.0,
) -> int:
    """The live view until `stop`: waits for the router, then redraws at `refresh_hz`."""
    from rich.console import Console
    from rich.live import Live

    console = Console()
    lock = threading.Lock()
    status = ["connecting..."]
    with Live(view(state, status[0]), console=console, auto_refresh=False) as live:

        def waiting(msg: str) -> None:
            status[0] = f"waiting for the router: {msg[:100]}"
            live.update(view(state, status[0]), refresh=True)

        session = open_with_retry(link, stop, on_wait=waiting)
        if session is None:
            return 0
        with session, watching(session, state, lock):
            while not stop.wait(1.0 / refresh_hz):
                routers = len(list(session.info.routers_zid()))
                status[0] = "connected" if routers else "router lost: reconnecting (zenoh retries, <= 1 s)"
                live.update(view(state, status[0], lock), refresh=True)
    return 0


def dumps(snap: dict[str, Any]) -> str:
    return json.dumps(snap, indent=2, sort_keys=False, default=str)
