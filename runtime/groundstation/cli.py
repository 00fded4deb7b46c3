"""The ground station's commands of `ugv` (monitor, record, replay, report, estop): parsing only.

Registered by runtime.cli; each command calls a plain function of runtime.groundstation.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from rich.console import Console


def _link(args: argparse.Namespace, default: Path | None = None):
    from runtime.groundstation.connect import DEFAULT_CONFIG, GroundLink

    connect = list(args.connect or [])
    for i, ep in enumerate(connect):  # `@DIR/endpoint.txt` (what `ugv demo` writes) reads the endpoint
        if ep.startswith("@"):
            connect[i] = Path(ep[1:]).read_text().strip()
    return GroundLink(
        config=Path(args.zenoh) if args.zenoh else (default or DEFAULT_CONFIG),
        connect=tuple(connect),
        credentials=Path(args.credentials) if args.credentials else None,
        tls_ca=Path(args.tls_ca) if args.tls_ca else None,
    )


def cmd_monitor(args: argparse.Namespace) -> int:
    import threading

    from runtime.groundstation.monitor import dumps, heard, run_monitor, snapshot_once
    from runtime.groundstation.rates import expected_rates
    from runtime.groundstation.state import GroundState

    deployment = None
    if args.config:
        from runtime.nodes.settings import load_deployment

        deployment = load_deployment(args.config)
    rates = expected_rates(deployment)
    state = GroundState(args.vehicle, rates, window_s=args.window, tolerance=args.tolerance)
    link = _link(args)
    if args.once:
        shot = snapshot_once(link, state, window_s=args.window, connect_timeout_s=args.timeout)
        if shot is None:
            print(f"ugv monitor: no router answered within {args.timeout} s", file=sys.stderr)
            return 1
        if args.json:
            print(dumps(shot.snapshot))
        else:
            from runtime.groundstation.monitor import render

            Console().print(render(shot.snapshot))
        if not heard(shot.snapshot):  # printed all the same (the JSON's shape); exit 1, and who is there
            what = "any vehicle" if args.vehicle == "*" else f"vehicle {args.vehicle}"
            seen = (
                f"vehicles on the bus: {', '.join(shot.on_bus)}" if shot.on_bus else "no vehicle on the bus"
            )
            print(f"ugv monitor: nothing from {what} within {args.window:g} s; {seen}", file=sys.stderr)
            return 1
        return 0
    from runtime.bus.node import handle_stop_signals

    stop = threading.Event()
    with handle_stop_signals(stop):
        return run_monitor(link, state, stop)


def cmd_record(args: argparse.Namespace) -> int:
    import threading

    from runtime.bus.node import handle_stop_signals
    from runtime.groundstation.record import record

    stop = threading.Event()
    with handle_stop_signals(stop):
        counts = record(_link(args), args.file, stop, vehicle=args.vehicle, duration_s=args.duration)
    print(f"wrote {args.file}: {counts['written']} messages ({counts['skipped']} not JSON objects, skipped)")
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    import threading

    from runtime.bus.node import handle_stop_signals
    from runtime.groundstation.replay import SENSOR_KEYS, replay

    keys = list(SENSOR_KEYS) if args.sensors else (args.keys or None)
    stop = threading.Event()
    link = _link(args, default=Path(__file__).resolve().parents[2] / "deploy" / "zenoh" / "node.json5")
    with handle_stop_signals(stop), link.open() as session:
        counts = replay(session, args.file, stop, keys=keys, speed=args.speed, wait_for=args.wait_for or ())
    late = counts["max_late_ms"]
    skipped = f"; {counts['skipped']} skipped (not replayable)" if counts["skipped"] else ""
    print(f"replayed {counts['sent']} of {counts['records']} messages (at most {late} ms late){skipped}")
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from runtime.groundstation.report import make_report, summary_markdown

    summary = make_report(args.file, args.out, args.vehicle, args.scenario)
    print(summary_markdown(summary))
    figures = ", ".join(Path(f).name for f in summary["figures"])
    print(f"wrote {args.out}/summary.json, summary.md, {figures}")
    return 0


def cmd_estop(args: argparse.Namespace) -> int:
    import threading

    from runtime.bus.node import handle_stop_signals
    from runtime.groundstation.connect import open_with_retry
    from runtime.groundstation.estop import default_operator, request_estop

    action = "release" if args.release else "engage"
    stop = threading.Event()
    link = _link(args)
    with handle_stop_signals(stop):
        session = open_with_retry(link, stop, deadline_s=args.timeout)
        if session is None:
            print(
                f"ugv estop: no router answered within {args.timeout:g} s: {action} NOT sent", file=sys.stderr
            )
            return 1
        with session:
            operator = args.operator or default_operator()
            out = request_estop(session, args.vehicle, action, operator, timeout_s=args.timeout, stop=stop)
    seen = (
        "no vehicle/status"
        if out.status is None
        else f"status mode {out.status.mode}, faults " + (", ".join(out.status.faults) or "none")
    )
    if out.confirmed:
        done = "engaged: the ECU latched it" if action == "engage" else "released: the ECU's latch is clear"
        print(f"{args.vehicle}: e-stop {done} ({seen}; {out.requests} sent in {out.waited_s:.2f} s)")
        return 0
    why = (
        "is the vehicle's CAN driver up, and may this user publish? (user operator or vehicle may, the"
        " ground station's may not: docs/groundstation.md)"
        if out.status is None or action == "engage"
        else "the ECU releases only at rest, on a fresh request: try again once the vehicle stands"
    )
    print(
        f"ugv estop: {args.vehicle}: {action} NOT confirmed within {args.timeout:g} s ({seen};"
        f" {out.requests} sent): {why}",
        file=sys.stderr,
    )
    return 1


def cmd_secrets(args: argparse.Namespace) -> int:
    from runtime.groundstation.pki import make_secrets

    s = make_secrets(args.out, tuple(args.host), days=args.days)
    print(f"router (to /etc/ugv/zenoh/, mode 600 kept): {s.users}, {s.router_cert}, {s.router_key}")
    print(f"vehicle nodes: {s.vehicle}")
    print(f"ground station: {s.ca}, {s.groundstation} (docs/deploy.md, 'Ground station access')")
    print(f"operator's e-stop (ugv estop): {s.ca}, {s.operator}")
    return 0


def _connection_flags(p: argparse.ArgumentParser, default: str) -> None:
    p.add_argument("--zenoh", help=f"zenoh JSON5 config (default {default})")
    p.add_argument("--connect", action="append", help="router endpoint(s); @FILE reads one from FILE")
    p.add_argument("--credentials", help="file with one line `user:password` (mode 600)")
    p.add_argument("--tls-ca", help="CA certificate of the router's TLS certificate")


def _bus_errors(fn):
    """A router that never answered, an unreadable recording, a replay's --wait-for key the
    recording lacks or a file that cannot be written (the report's directory, an @FILE endpoint):
    one line and exit code 1."""

    def wrapped(args: argparse.Namespace) -> int:
        from runtime.bus.session import BusError
        from runtime.groundstation.mcapfile import RecordingError
        from runtime.groundstation.replay import ReplayError

        try:
            return fn(args)
        except (BusError, TimeoutError, RecordingError, ReplayError) as exc:
            print(f"ugv {args.command}: {exc}", file=sys.stderr)
            return 1
        except OSError as exc:
            what = f"{exc.filename}: {exc.strerror}" if exc.filename and exc.strerror else str(exc)
            print(f"ugv {args.command}: {what}", file=sys.stderr)
            return 1

    return wrapped


def _operator_name(text: str) -> str:
    """argparse type of `estop --operator`: what EstopRequest.operator takes."""
    import re

    from runtime.messages import IDENT_PATTERN

    if not re.fullmatch(IDENT_PATTERN, text):
        raise argparse.ArgumentTypeError(f"{text!r}: 1-32 of [a-z0-9_], starting with a letter")
    return text


def _router_host(text: str) -> str:
    """argparse type of `secrets --host` (pki.check_host; an empty one was a traceback)."""
    from runtime.groundstation.pki import check_host

    try:
        return check_host(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _validity_days(text: str) -> int:
    """argparse type of `secrets --days`: 1..pki.MAX_DAYS (0 wrote an expired certificate, exit 0)."""
    from runtime.argtypes import int_in_range
    from runtime.groundstation.pki import MAX_DAYS

    return int_in_range(1, MAX_DAYS, "days")(text)


def add_commands(sub: Any) -> None:
    """Register the ground station's commands on `ugv`'s subparsers."""
    # the command line's argument types
    from runtime.argtypes import non_negative, positive
    from runtime.cli import output_dir, vehicle_id, vehicle_id_or_all

    p = sub.add_parser("monitor", help="live view of a vehicle or a fleet (or one JSON snapshot)")
    _connection_flags(p, "deploy/zenoh/groundstation.json5")
    p.add_argument(
        "--vehicle", default="*", type=vehicle_id_or_all, help="vehicle id, or '*': every vehicle (default)"
    )
    p.add_argument("--config", help="the vehicle's deployment file: expected rates from its settings")
    p.add_argument("--once", action="store_true", help="print one snapshot after --window seconds")
    p.add_argument("--json", action="store_true", help="with --once: the snapshot as JSON")
    p.add_argument("--window", type=positive(float), default=5.0, help="rate window, s (default 5)")
    p.add_argument(
        "--tolerance",
        type=non_negative(float),
        default=0.10,
        help="rate_ok tolerance, relative (default 0.10)",
    )
    p.add_argument(
        "--timeout",
        type=non_negative(float),
        default=10.0,
        help="with --once: wait this long for the router, s (default 10; 0: one attempt)",
    )
    p.set_defaults(func=_bus_errors(cmd_monitor))

    p = sub.add_parser("record", help="record every key under ugv/** into an MCAP file")
    p.add_argument("file", help="the MCAP file to write")
    _connection_flags(p, "deploy/zenoh/groundstation.json5")
    p.add_argument("--vehicle", default="*", type=vehicle_id_or_all, help="vehicle id, or '*' (default)")
    p.add_argument("--duration", type=positive(float), help="seconds (default: until Ctrl-C)")
    p.set_defaults(func=_bus_errors(cmd_record))

    p = sub.add_parser("replay", help="publish a recording back at its recorded timing")
    p.add_argument("file", help="the MCAP recording to publish")
    _connection_flags(p, "deploy/zenoh/node.json5: a bench router on tcp/127.0.0.1:7447")
    p.add_argument(
        "--sensors", action="store_true", help="only the sensor-side keys (a live tracker recomputes)"
    )
    p.add_argument("--keys", nargs="*", help="only these short keys (fnmatch patterns, e.g. 'vehicle/*')")
    p.add_argument(
        "--speed", type=positive(float), default=1.0, help="time factor (default 1: recorded timing)"
    )
    p.add_argument(
        "--wait-for",
        nargs="*",
        metavar="KEY",
        help="start once these short keys have a subscriber "
        "(e.g. perception/detection vehicle/pose: a live tracker is listening); up to 30 s",
    )
    p.set_defaults(func=_bus_errors(cmd_replay))

    p = sub.add_parser("estop", help="an operator's e-stop of one vehicle (or its release), until confirmed")
    _connection_flags(p, "deploy/zenoh/groundstation.json5")
    p.add_argument("--vehicle", required=True, type=vehicle_id, help="the vehicle id (one vehicle)")
    p.add_argument(
        "--release",
        action="store_true",
        help="release a latched e-stop (the ECU takes it only at rest; default: engage)",
    )
    p.add_argument("--operator", type=_operator_name, help="who asks, for the vehicle's log (default: login)")
    p.add_argument(
        "--timeout",
        type=positive(float),
        default=5.0,
        help="wait this long for the router, then as long for the ECU's confirmation, s (default 5)",
    )
    p.set_defaults(func=_bus_errors(cmd_estop))

    p = sub.add_parser("secrets", help="generate a CA, the router's TLS certificate and the zenoh passwords")
    p.add_argument("out", type=output_dir, help="output directory (created; keys and passwords mode 600)")
    p.add_argument(
        "--host",
        action="append",
        required=True,
        type=_router_host,
        help="IP address or DNS name the router is reached at (repeatable)",
    )
    p.add_argument("--days", type=_validity_days, default=365, help="certificate validity (default 365)")
    p.set_defaults(func=cmd_secrets)

    p = sub.add_parser("report", help="paper-style figures and a summary table from a recording")
    p.add_argument("file", help="the MCAP recording to read")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--vehicle", type=vehicle_id, help="vehicle id (default: the first in the recording)")
    p.add_argument("--scenario", help="the run's scenario file: figures per stage (disturbed, smooth)")
    p.set_defaults(func=_bus_errors(cmd_report))
