"""`ugv`: the command line. Argument parsing lives here only; every command calls a plain function."""

from __future__ import annotations

import argparse
import functools
import json
import os
import re
import signal
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from runtime.argtypes import non_negative, positive
from runtime.config import parse_assignments
from runtime.errors import ConfigError, DriverError

if TYPE_CHECKING:
    from runtime.launch.spec import LaunchSpec
    from runtime.nodes.settings import Deployment

console = Console(stderr=True)


def vehicle_id(value: str) -> str:
    """argparse type: runtime.messages.vehicle_id (imported when used: `ugv --help` stays light)."""
    from runtime import messages

    return messages.vehicle_id(value)


def vehicle_id_or_all(value: str) -> str:
    """argparse type: runtime.messages.vehicle_id_or_all, '*' or one vehicle (imported when used)."""
    from runtime import messages

    return messages.vehicle_id_or_all(value)


@contextmanager
def progress_bars() -> Iterator[Callable[[str, int], Callable[[], None]]]:
    """Yields make(label, total) -> tick(); bars draw on stderr (plain lines when not a terminal)."""
    with Progress(
        TextColumn("{task.description:<12}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=console,
        transient=False,
    ) as bars:

        def make(label: str, total: int) -> Callable[[], None]:
            task = bars.add_task(label, total=total)
            return lambda: bars.advance(task)

        yield make


def add_set_option(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="set a tracker-file value before validation: a dotted KEY, a TOML VALUE (repeatable; e.g. "
        "--set predictor.atp.omega_max=0.25); recorded with the results",
    )
    p.add_argument(
        "--scenario-set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="the same for the scenario file (e.g. --scenario-set stage_blend=glide); recorded with "
        "the results",
    )


def cmd_bench_paper(args: argparse.Namespace) -> int:
    from runtime.bench import paper

    t0 = time.perf_counter()
    with progress_bars() as make:
        results = paper.run(
            args.scenario,
            args.tracker,
            args.seeds,
            Path(args.out),
            make,
            parse_assignments(args.set),
            parse_assignments(args.scenario_set, "--scenario-set"),
        )
    for w in results["warnings"]:
        console.print(f"[yellow]warning:[/yellow] {w}", markup=True, highlight=False)
    table = Table(title=f"estimation, scenario {results['scenario']}, seeds {results['seeds']}")
    for col in ("estimator", "disturbed mean (m)", "smooth mean (m)", "overall RMSE (m)"):
        table.add_column(col)
    for name, st in results["estimation"].items():
        table.add_row(
            name,
            f"{st['disturbed']['mean_error_m']:.4f}",
            f"{st['smooth']['mean_error_m']:.4f}",
            f"{st['overall']['rmse_m']:.4f}",
        )
    Console().print(table)
    _print_paper_prediction(results)
    _print_paper_tracking(results)
    print(f"wrote {args.out}/results.json, results.md (every table, with the paper's numbers) and figures")
    print(f"wall time {time.perf_counter() - t0:.1f} s")
    return 0


def _print_paper_prediction(results: dict) -> None:
    """Table II's RMSE at the horizon, one row per predictor (results.md has max, mean, bias)."""
    pred = results.get("prediction")
    if not pred:
        return
    table = Table(title=f"prediction, h = {pred['horizon_s']:g} s: RMSE (mm)")
    for col in ("predictor", "disturbed", "smooth"):
        table.add_column(col)
    for name, st in pred.items():
        if name != "horizon_s":
            table.add_row(name, f"{st['disturbed']['rmse_mm']:.1f}", f"{st['smooth']['rmse_mm']:.1f}")
    Console().print(table)


def _print_paper_tracking(results: dict) -> None:
    """The closed loop's error per pipeline (results.md has lateral, steering, the true-forecast floor)."""
    trk = results.get("tracking")
    if not trk:
        return
    table = Table(title="tracking (closed loop), RMS / max error (m)")
    for col in ("pipeline", "disturbed", "smooth", "overall"):
        table.add_column(col)
    for name, st in trk.items():
        table.add_row(
            name,
            *(
                f"{st[s]['rms_error_m']:.4f} / {st[s]['max_error_m']:.3f}"
                for s in ("disturbed", "smooth", "overall")
            ),
        )
    Console().print(table)


def cmd_bench_tune(args: argparse.Namespace) -> int:
    from runtime.bench import tune
    from runtime.scenario.model import load_scenario
    from runtime.tracker_config import load_tracker

    t0 = time.perf_counter()
    scenario_overrides = parse_assignments(args.scenario_set, "--scenario-set")
    scenario = load_scenario(args.scenario, scenario_overrides)
    overrides = parse_assignments(args.set)
    tracker = load_tracker(args.tracker, overrides)
    seeds = tune.tuning_seeds(scenario, args.seeds)
    grids = None
    if args.grid:
        if args.family != "controller":
            raise ConfigError(f"--grid {args.grid}: grid files are read for --family controller only")
        from runtime.bench.tune_control import read_grids

        grids = read_grids(args.grid)
    if args.pipeline and args.family != "controller":
        raise ConfigError(f"--pipeline {args.pipeline}: tunes a pipeline's controller (--family controller)")
    if args.true_forecast and args.family != "controller":
        raise ConfigError("--true-forecast: drives the controllers' closed loops (--family controller)")
    if args.only and args.family != "controller":  # before any bar draws (the cores check them again)
        tune.check_names(args.only, tune.family_grids(args.family), args.family)
    with progress_bars() as make:
        if args.family == "estimator":
            result = tune.tune_estimators(
                scenario, tracker, seeds, args.only or None, make("tuning", len(seeds))
            )
        elif args.family == "controller":
            from runtime.bench import tune_control

            if args.pipeline:
                names = tune_control.pipeline_names(tracker, args.pipeline, args.only)
            else:
                names = args.only or (list(grids) if grids else tune_control.DEFAULT_NAMES)
            bar = make("tuning", tune_control.n_runs(names, len(seeds), grids, tracker))
            result = tune_control.tune_controllers(
                scenario,
                tracker,
                seeds,
                names,
                bar,
                grids,
                pipeline=args.pipeline,
                true_forecast=args.true_forecast,
            )
        else:
            from runtime.predictor import TUNING_GRID

            names = args.only or list(TUNING_GRID)
            result = tune.tune_predictors(scenario, tracker, seeds, names, make("tuning", len(names)))
    for name, r in result.items():
        table = Table(title=f"{name}: best {r['best']} (score {r['score']:.4f} m)")
        table.add_column("params")
        table.add_column("score (m)")
        for params, score in r["table"][: args.top]:
            table.add_row(json.dumps(params), f"{score:.5f}")
        Console().print(table)
    if args.pipeline:
        from runtime.bench.tune_control import pipeline_override

        (best,) = (r["best"] for r in result.values())
        print(f"to ship it, in {tracker.source}:\n  {pipeline_override(tracker, args.pipeline, best)}")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        record = {
            "seeds": seeds,
            "tracker_overrides": overrides,
            "scenario_overrides": scenario_overrides,
            args.family: result,
        }
        if args.grid:
            record["grid_file"] = args.grid
        if args.pipeline:
            record["pipeline"] = args.pipeline
        if args.true_forecast:
            record["true_forecast"] = args.true_forecast
        Path(args.json).write_text(json.dumps(record, indent=2) + "\n")
    print(f"tuning seeds {seeds}; wall time {time.perf_counter() - t0:.1f} s")
    return 0


def cmd_compile(args: argparse.Namespace) -> int:
    """Build every shipped pipeline's cores once: their numba kernels compile into the cache (or
    load from it), so that no node compiles at its start on the vehicle (runtime/precompile.py)."""
    from runtime.jit import CACHE_DIR, prune_old_caches
    from runtime.precompile import compile_pipelines

    n, seconds = compile_pipelines(args.tracker)
    removed = prune_old_caches()
    print(
        f"kernels of {n} pipelines ready in {seconds:.1f} s (cache {CACHE_DIR}; {len(removed)} older removed)"
    )
    return 0


def cmd_config_doc(args: argparse.Namespace) -> int:
    from runtime.config_doc import render

    sys.stdout.write(render())
    return 0


def cmd_launch(args: argparse.Namespace) -> int:
    import threading

    from runtime.launch.spec import load_launch
    from runtime.launch.supervisor import Supervisor, install_stop_handlers

    spec = load_launch(args.file)
    if args.check:
        return _preflight(spec, args.file, router=args.router, log_dir=args.log_dir)
    stop = threading.Event()
    install_stop_handlers(stop)
    sup = Supervisor(spec, router_endpoint=args.router, log_dir=Path(args.log_dir) if args.log_dir else None)
    return sup.run(stop)


def _preflight(spec: LaunchSpec, source: str, router: str | None = None, log_dir: str | None = None) -> int:
    """`ugv launch FILE --check`: the preflight table; 1 if any check fails (nothing started).

    `router`, `log_dir`: the launch's --router and --log-dir, checked in place of the file's."""
    from rich.text import Text

    from runtime.launch.preflight import preflight

    checks = preflight(spec, router_endpoint=router, log_dir=log_dir)
    style = {"ok": "green", "warn": "yellow", "fail": "bold red"}
    # Names, details and the title as plain Text: they carry paths, endpoints (tcp/[::1]:7447) and
    # error messages, whose brackets rich would read as markup (dropped, or a MarkupError)
    table = Table(title=Text(f"preflight: {source}"))
    table.add_column("check", overflow="fold")
    table.add_column("status", no_wrap=True, min_width=6)  # "fail" stays whole on a narrow terminal
    table.add_column("detail", overflow="fold")
    for c in checks:
        table.add_row(Text(c.name), Text(c.status, style=style[c.status]), Text(c.detail))
    Console().print(table)
    failed = sum(c.status == "fail" for c in checks)
    warned = sum(c.status == "warn" for c in checks)
    verdict = ": not ready to launch" if failed else ""
    print(f"{len(checks)} checks: {failed} failed, {warned} warnings{verdict}")
    return 1 if failed else 0


_STANDBY_SIGNALS = {signal.SIGUSR1, signal.SIGTERM, signal.SIGINT}


def _wait_promotion(name: str, deployment: Deployment) -> bool:
    """A warm spare: imports done; wait for SIGUSR1 (promoted: True) or SIGTERM / SIGINT (False)."""
    import importlib

    from runtime.launch.supervisor import STANDBY_READY
    from runtime.precompile import KERNEL_NODES, compile_pipelines

    for module in ("runtime.bus.node", "runtime.bus.session", "zenoh"):  # the rest of a start-up
        importlib.import_module(module)
    if name in KERNEL_NODES:  # its kernels into this process now: a promotion must not compile
        compile_pipelines(deployment.resolve(deployment.tracker))

    print(STANDBY_READY, flush=True)
    sig = signal.sigwait(_STANDBY_SIGNALS)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, _STANDBY_SIGNALS)
    return sig == signal.SIGUSR1


def cmd_node(args: argparse.Namespace) -> int:
    # A warm spare (runtime/launch/supervisor.py) blocks its signals before any import can start
    # a thread (numpy's BLAS pool): every thread then inherits the mask, and SIGUSR1 waits for sigwait.
    if args.standby:
        signal.pthread_sigmask(signal.SIG_BLOCK, _STANDBY_SIGNALS)
    import logging
    import threading

    from runtime.bus.node import handle_stop_signals
    from runtime.bus.session import BusError
    from runtime.launch.spec import SHADOW_NODES
    from runtime.nodes import NODES
    from runtime.nodes.settings import NodeContext, load_deployment
    from runtime.registry import resolve

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    run = resolve("node", NODES, args.name)
    deployment = load_deployment(args.config)
    await_promotion = None
    if args.standby:
        if args.name in SHADOW_NODES:  # it runs, unannounced, and waits once subscribed
            await_promotion = functools.partial(_wait_promotion, args.name, deployment)
        elif not _wait_promotion(args.name, deployment):
            return 0
    stop = threading.Event()
    ctx = NodeContext(
        args.name,
        deployment,
        args.vehicle or deployment.vehicle_id,
        args.connect or [],
        stop,
        realtime_priority=args.realtime,
        await_promotion=await_promotion,
    )
    from runtime.nodes.diag import start_drop_reporter

    start_drop_reporter(stop)  # dropped-payload counters for the ground station
    try:
        with handle_stop_signals(stop):
            return int(run(ctx))
    except BusError as exc:  # no router at the endpoints, a port taken: the cause is outside the node
        reason = re.sub(r"\.? at \S+\.rs:\d+\.?$", "", str(exc))  # zenoh's source line: not for operators
        print(f"ugv node {args.name}: {reason}; {_router_fix(deployment, args.connect)}", file=sys.stderr)
        return 1
    except DriverError as exc:  # no CAN interface, no bus server: outside too; the error names the fix
        print(f"ugv node {args.name}: {exc}", file=sys.stderr)
        return 1


def _router_fix(deployment: Deployment, connect: list[str] | None) -> str:
    """Where the node looked for its router, and how to give it one."""
    from runtime.bus.session import config_value, load_config

    endpoints = list(connect or [])
    if not endpoints:
        try:
            cfg = load_config(deployment.resolve(deployment.zenoh.config))
            endpoints = list(config_value(cfg, "connect/endpoints") or [])
        except ConfigError:  # the session opened with it, or failed on it before: nothing to add
            pass
    return (
        f"the router at {', '.join(endpoints) or '(no connect endpoint)'} must be up first (`ugv launch "
        "FILE` starts it with the nodes; alone: python -m runtime.bus.router --listen EP), or --connect EP"
    )


def cmd_demo(args: argparse.Namespace) -> int:
    from rich.progress import Progress

    from runtime.demo import run_demo

    out = Path(args.out)
    with Progress(console=console) as bars:
        task = bars.add_task("virtual bench", total=1.0)

        def progress(done: float, total: float) -> None:
            bars.update(task, completed=done, total=total, description=f"virtual bench {done:5.1f} s")

        summary = run_demo(
            args.duration, out, progress, seed=args.seed, sensor=args.sensor, secure=args.secure
        )
    t = summary.get("tracking", {})
    table = Table(
        title="ugv demo: the virtual bench, separate processes over Zenoh and the simulated CAN bus"
    )
    table.add_column("figure")
    table.add_column("value")
    table.add_row(
        "tracking RMS / max error (m)",
        f"{t.get('rms_error_m', float('nan')):.3f} / {t.get('max_error_m', float('nan')):.3f}",
    )
    table.add_row(
        "estimation mean error (m)", f"{summary.get('estimation', {}).get('mean_error_m', float('nan')):.4f}"
    )
    can = summary["can"]
    table.add_row(
        "CAN commands / status / rejected",
        f"{can['commands_sent']} / {can['status_received']} / {can['rejected']}",
    )
    lat = summary["latency_ms"]
    for name in ("pipeline", "detection_age"):
        s = lat[name]
        table.add_row(
            f"latency {name} p50 / p99 / max (ms)", f"{s['p50']:.2f} / {s['p99']:.2f} / {s['max']:.2f}"
        )
    for key, k in summary["keys"].items():
        table.add_row(key, f"{k['count']} msgs, {k['rate_hz']:.1f} Hz")
    Console().print(table)
    print(f"wrote {out}/summary.json")
    return 0 if summary.get("launcher_exit") == 0 else 1


def cmd_bench_latency(args: argparse.Namespace) -> int:
    from runtime.bench import latency
    from runtime.demo import Overrides, write_summary

    hold = None if args.cpu_latency is None else args.cpu_latency == "hold"
    overrides = Overrides(tick_schedule=args.ticks, rehearse=args.rehearse, cpu_latency_hold=hold)
    result = latency.run(args.duration, Path(args.out), overrides)
    f, fp, fq = result["zenoh_floor"], result["zenoh_floor_paced"], result["zenoh_floor_paced_polling"]
    lat = result["latency_ms"]
    table = Table(title="latency (ms): the pipeline beside the zenoh floor, measured in one run")
    for col in ("figure", "p50", "p99", "max"):
        table.add_column(col)
    table.add_row(
        "zenoh hop, back to back (half round trip)", f"{f['hop_p50_ms']:.3f}", f"{f['hop_p99_ms']:.3f}", ""
    )
    table.add_row(
        f"zenoh hop, paced {fp.get('pace_ms', 0):.0f} ms, across processes",
        f"{fp['hop_p50_ms']:.3f}",
        f"{fp['hop_p99_ms']:.3f}",
        "",
    )
    if fq is not None:
        table.add_row(
            "  the same, CPUs polling (CPU latency request held)",
            f"{fq['hop_p50_ms']:.3f}",
            f"{fq['hop_p99_ms']:.3f}",
            "",
        )
    for name in ("pipeline", "detection_age", "detection_age_first_frame"):
        s = lat[name]
        table.add_row(name, f"{s['p50']:.2f}", f"{s['p99']:.2f}", f"{s['max']:.2f}")
    Console().print(table)
    stages = Table(title="where the pipeline's milliseconds go (first command of each detection)")
    for col in ("stage", "p50", "p99", "max", "share of p50"):
        stages.add_column(col)
    for name, s in lat.get("stages", {}).items():
        share = "" if name == "wait" else f"{s['share_of_p50']:.0%}"
        stages.add_row(name, f"{s['p50']:.3f}", f"{s['p99']:.3f}", f"{s['max']:.3f}", share)
    Console().print(stages)
    rehearsal = lat.get("rehearsal") or {}
    if rehearsal:
        parts = [
            f"{n} {r['ahead_share']:.0%} ahead (by {r['gap_p50_ms']:.2f} ms)" for n, r in rehearsal.items()
        ]
        print(f"rehearsals (docs/latency.md): {', '.join(parts)}")
    ticks = result.get("ticks") or {}
    iv = ticks.get("interval_ms") or {}
    if "p1" not in iv and "reasons" in ticks:  # runtime/latency.py tick_report: fewer than 2 ticks
        print(f"control ticks: too few for intervals ({sum(ticks['reasons'].values())} in the run)")
    elif iv:
        print(
            f"control ticks: {ticks['rate_hz']:.2f} Hz, interval p1 / p50 / p99 "
            f"{iv['p1']:.1f} / {iv['p50']:.1f} / {iv['p99']:.1f} ms, by reason {ticks['reasons']}"
        )
    driver = result.get("cpuidle_driver")
    if driver is not None:
        note = " (no idle states: the CPU latency request constrains nothing)" if driver == "none" else ""
        print(f"cpuidle driver: {driver}{note}")
    load = result["load_avg"]
    if load["before"]:
        print(
            f"machine load (1 min) before / after: {load['before'][0]:.2f} / {load['after'][0]:.2f}"
            f" on {os.cpu_count()} cores"
        )
    write_summary(Path(args.out) / "latency.json", result)  # strict JSON, as the demo's summary.json
    print(f"targets: pipeline p50 <= 2, p99 <= 5; detection_age p99 <= {result['control_period_ms'] + 5:.0f}")
    return 0


def cmd_bench_ticks(args: argparse.Namespace) -> int:
    from runtime.bench.ticks import compare

    r = compare(list(range(1, args.seeds + 1)))
    table = Table(
        title=f"lockstep closed loop, seeds 1-{args.seeds}: fixed 20 Hz ticks vs phase-locked ticks"
    )
    for col in ("ticks", "RMS / max disturbed (m)", "RMS / max smooth (m)", "detection age p50 / p99 (ms)"):
        table.add_column(col)
    for name in ("fixed", "phase_locked"):
        t, a = r[name]["tracking"], r[name]["detection_age_ms"]
        table.add_row(
            name,
            f"{t['disturbed']['rms_error_m']:.4f} / {t['disturbed']['max_error_m']:.3f}",
            f"{t['smooth']['rms_error_m']:.4f} / {t['smooth']['max_error_m']:.3f}",
            f"{a['p50']:.1f} / {a['p99']:.1f}",
        )
    Console().print(table)
    iv = r["phase_locked"]["interval_ms"]
    print(
        f"phase-locked intervals p1 / p50 / p99 / mean: {iv['p1']:.1f} / {iv['p50']:.1f} / {iv['p99']:.1f} / "
        f"{iv['mean']:.2f} ms; ticks {r['phase_locked']['ticks']} vs {r['fixed']['ticks']}"
    )
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(r, indent=2) + "\n")
    return 0


def cmd_bench_rejoin(args: argparse.Namespace) -> int:
    from runtime.bench.rejoin import STARTS, compare
    from runtime.tracker_config import load_tracker

    tracker = load_tracker(args.tracker)  # the file compare() reads: its pipelines, before any run
    unknown = [p for p in args.pipelines if p not in tracker.tracking.pipelines]
    if unknown:
        known = ", ".join(tracker.tracking.pipelines)
        raise ConfigError(f"--pipelines {' '.join(unknown)}: not in {tracker.source} (pipelines: {known})")
    kwargs: dict[str, object] = {"pipelines": args.pipelines}
    if args.scenario:
        kwargs["scenario_path"] = Path(args.scenario)
    if args.tracker:
        kwargs["tracker_path"] = Path(args.tracker)
    seeds = list(range(1, args.seeds + 1))
    r = compare(seeds, starts=args.starts or tuple(STARTS), **kwargs)
    table = Table(
        title=f"rejoin: the vehicle started at rest off the drone (runtime/bench/rejoin.py STARTS), seeds "
        f"1-{args.seeds}; joined: the error below {r['join_m']} m from then on, s into the run (the drone "
        f"moves from {r['from_s']:g} s)"
    )
    table.add_column("start", no_wrap=True)
    for pipe in args.pipelines:
        table.add_column(f"{pipe} joined, mean / worst s")
        table.add_column(f"{pipe} max m")
    for name, row in r["starts"].items():
        cells = [name]
        for pipe in args.pipelines:
            f = row[pipe]
            when = "" if f["join_s_mean"] is None else f" {f['join_s_mean']:.1f} / {f['join_s_max']:.1f}"
            cells += [f"{f['joined']}/{len(seeds)}{when}", f"{f['max_error_m']:.2f}"]
        table.add_row(*cells)
    Console().print(table)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(r, indent=2) + "\n")
    return 0


def cmd_bench_closed_loop(args: argparse.Namespace) -> int:
    from runtime.bench import closed_loop
    from runtime.nodes.settings import load_deployment
    from runtime.scenario.model import load_scenario
    from runtime.tracker_config import load_tracker

    scenario_overrides = parse_assignments(args.scenario_set, "--scenario-set")
    overrides = parse_assignments(args.set)
    scenario = load_scenario(args.scenario, scenario_overrides or None)
    tracker = load_tracker(args.tracker, overrides or None)
    detector = None
    if args.sensor == "points":
        dep = load_deployment(
            args.config or Path(__file__).resolve().parents[1] / "deploy" / "config" / "sim.toml"
        )
        detector = dep.perception.detector
    # The comparison's side: another pipeline, or the same one with other tracker-file values
    # (--against-set, on top of --set), so that a parameter is judged seed by seed on its own.
    against_overrides = parse_assignments(args.against_set, "--against-set")
    against = args.against or (args.pipeline if against_overrides else None)
    if args.against == args.pipeline and not against_overrides:
        raise ConfigError(
            f"--against {args.against}: the same pipeline as --pipeline, nothing to compare "
            "(--against-set KEY=VALUE compares it with other values)"
        )
    both = {**overrides, **against_overrides}
    tracker_b = load_tracker(args.tracker, both) if against_overrides else tracker
    closed_loop.check_pipeline(tracker, args.pipeline)  # both, before either runs
    if against:
        closed_loop.check_pipeline(tracker_b, against)
    label_b = f"{against} with {', '.join(args.against_set)}" if against_overrides else against
    first = scenario.seed if args.first_seed is None else args.first_seed
    seeds = list(range(first, first + args.seeds))
    t0 = time.perf_counter()
    with progress_bars() as make:
        r = closed_loop.run(
            scenario, tracker, seeds, args.pipeline, args.sensor, detector, args.workers,
            make(args.pipeline, len(seeds)),
        )  # fmt: skip
        if against:
            b = closed_loop.run(
                scenario, tracker_b, seeds, against, args.sensor, detector, args.workers,
                make(str(label_b), len(seeds)),
            )  # fmt: skip
            b["tracker_overrides"] = both
            r["against"], r["comparison"] = b, closed_loop.paired_comparison(r, b)
            r["comparison"]["against_overrides"] = against_overrides
    r["tracker_overrides"], r["scenario_overrides"] = overrides, scenario_overrides
    r["wall_time_s"] = round(time.perf_counter() - t0, 1)
    if args.per_seed:
        table = Table(
            title=f"{args.pipeline} on {args.sensor}, per seed (after the {r['warmup_s']:g} s warm-up)"
        )
        for col in ("seed", "RMS / max m (at s)", "rejected", "re-inits", "re-anchored", "withheld", "stops"):
            table.add_column(col)
        for o in r["per_seed"]:
            table.add_row(
                str(o["seed"]),
                f"{o['rms_error_m']:.4f} / {o['max_error_m']:.3f} ({o['max_error_t_s']:.2f})",
                str(o["rejected"]),
                " ".join(f"{t:.1f}" for t in o["reinit_s"]) or "0",
                str(o["reanchored"]),
                str(o["withheld"]),
                str(o["stops"]),
            )
        Console().print(table)
    for w in r["warnings"]:
        console.print(f"[yellow]warning:[/yellow] {w}", markup=True, highlight=False)
    s = r["summary"]
    table = Table(
        title=f"closed loop, pipeline {args.pipeline}, {args.sensor}, scenario {r['scenario']}, "
        f"seeds {seeds[0]}-{seeds[-1]}"
    )
    for col in ("figure", "value"):
        table.add_column(col)
    for stage in ("disturbed", "smooth", "overall"):
        t = r["tracking"][stage]
        table.add_row(f"{stage} RMS / max (m)", f"{t['rms_error_m']:.4f} / {t['max_error_m']:.3f}")
    table.add_row("worst max (m), its seed", f"{s['worst_max_error_m']:.3f}, seed {s['worst_seed']}")
    table.add_row("runs with a re-init / re-inits", f"{s['runs_with_reinit']} / {s['reinits']}")
    for key in ("rejected", "reanchored", "withheld", "stops", "qp_failures", "shifted"):
        table.add_row(key, str(s[key]))
    if "bridge_lost_frames" in s:
        table.add_row("bridge lost frames", str(s["bridge_lost_frames"]))
    Console().print(table)
    if "comparison" in r:
        c = r["comparison"]
        table = Table(
            title=f"{args.pipeline} against {label_b}, the same {len(seeds)} seeds: how much lower "
            f"{args.pipeline}'s RMS is (1 - mean / mean, as bench paper), its 95 % bootstrap interval"
        )
        for col in (
            "stage",
            f"{args.pipeline} RMS m",
            f"{against} RMS m" if not against_overrides else f"{against} --against-set RMS m",
            "lower by",
            "95 %",
            "seeds lower",
        ):
            table.add_column(col)
        for stage in ("disturbed", "smooth", "overall"):
            f = c[stage]
            if f is None:
                continue
            lo, hi = f["cut_95"]
            table.add_row(
                stage,
                f"{f['rms_a_m']:.4f}",
                f"{f['rms_b_m']:.4f}",
                f"{100 * f['cut']:+.1f} %",
                f"{100 * lo:+.1f}..{100 * hi:+.1f} %",
                f"{f['seeds_a_lower']} / {f['seeds']}",
            )
        Console().print(table)
    if args.json:
        from runtime.demo import write_summary  # strict JSON: null for a stage without a tick

        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        write_summary(Path(args.json), r)
        print(f"wrote {args.json}")
    print(f"wall time {r['wall_time_s']} s")
    return 0


def cmd_bench_predictors(args: argparse.Namespace) -> int:
    from runtime.predictor import PREDICTORS
    from runtime.predictor.timing import time_predictors
    from runtime.tracker_config import load_tracker

    tracker = load_tracker(args.tracker)
    names = args.only or list(PREDICTORS)
    timing = time_predictors(names, args.calls, params={n: tracker.predictor.get(n, {}) for n in names})
    table = Table(title=f"predictor per-call time (ms), {args.calls} calls each, 15 s of 10 Hz history")
    for col in ("predictor", "median", "p99", "max"):
        table.add_column(col)
    for name, t in timing.items():
        table.add_row(name, f"{t['p50_ms']:.3f}", f"{t['p99_ms']:.3f}", f"{t['max_ms']:.3f}")
    Console().print(table)
    return 0


def cmd_bench_mpc(args: argparse.Namespace) -> int:
    from runtime.controller.timing import bench_mpc, shipped_params

    params = shipped_params(args.tracker)  # time what ships, not the model's defaults
    r = bench_mpc(args.steps, params=params)
    table = Table(
        title=f"MPC step vs piqp bare vs cvxpy, the same {args.steps} QPs (ms): \\[controller.mpc] of "
        f"{args.tracker or 'deploy/tracker.toml'}, horizon {params.horizon}, "
        f"control horizon {params.control_horizon}"
    )
    for col in ("what", "p50", "p99", "max"):
        table.add_column(col)
    for key in ("mpc_step_ms", "qp_solve_ms", "piqp_bare_ms", "cvxpy_ms"):
        if r.get(key):
            t = r[key]
            table.add_row(key, f"{t['p50']:.3f}", f"{t['p99']:.3f}", f"{t['max']:.3f}")
    Console().print(table)
    if "cvxpy_compile_ms" in r:
        print(f"cvxpy's first solve (its compile, not in cvxpy_ms): {r['cvxpy_compile_ms']:.1f} ms")
    if not r.get("cvxpy_ms"):
        print("cvxpy: not installed (or none of its PIQP/Clarabel/OSQP backends): no modelling-tool column;"
              " `pip install -e '.[bench]'`")  # fmt: skip
    for name, value in r.get("ratios", {}).items():
        print(f"{name}: {value:.2f}")
    return 0


def cmd_bench_perception(args: argparse.Namespace) -> int:
    from runtime.bench import perception
    from runtime.nodes.settings import load_deployment

    dep = load_deployment(
        args.config or Path(__file__).resolve().parents[1] / "deploy" / "config" / "sim.toml"
    )
    with progress_bars() as make:
        r = perception.run(
            args.scenario,
            args.tracker,
            args.seeds,
            Path(args.out),
            dep.perception.detector,
            make("seeds", args.seeds),
        )
    d = r.pop("details")
    table = Table(title=f"perception from point clouds, scenario {d['scenario']}, seeds {d['seeds']}")
    for col in ("figure", "value", "target"):
        table.add_column(col)
    table.add_row("frames", str(r["frames"]), "")
    table.add_row(f"recall (gate {d['recall_gate_m']} m)", f"{r['recall']:.4f}", ">= 0.99")
    table.add_row("false_rate", f"{r['false_rate']:.4f}", "<= 0.005")
    table.add_row(
        f"estimation_error_ratio ({d['estimator']})", f"{r['estimation_error_ratio']:.3f}", "<= 1.10"
    )
    table.add_row(
        f"cloud_ms p50 / p99 ({d['points_per_frame']} points)",
        f"{r['cloud_ms']['p50']:.2f} / {r['cloud_ms']['p99']:.2f}",
        "p99 <= 20",
    )
    Console().print(table)
    print(f"wrote {args.out}/perception.json and perception_details.json")
    return 0


def cmd_chaos(args: argparse.Namespace) -> int:
    from runtime.chaos import cli as chaos_cli

    return chaos_cli.main(args)


# -- argument types ------------------------------------------------------------------------------
# Each refuses at parsing, in argparse's one line (exit 2), what a command otherwise took and failed
# on later: after a bench's set-up, in a worker pool, or in a node under the launcher (a crash loop).


def _nearest_existing(path: Path) -> Path | None:
    return next((p for p in (path, *path.parents) if p.exists()), None)


def output_dir(text: str) -> str:
    """An argparse type: a directory that exists or can be created (a file at the path, or in its
    way, raised FileExistsError once the run had set up)."""
    path = Path(text)
    existing = _nearest_existing(path)
    if existing is not None and not existing.is_dir():
        what = "is a file" if existing == path else f"cannot be made: {existing} is a file"
        raise argparse.ArgumentTypeError(f"{text!r} {what}, not a directory")
    return text


def output_file(text: str) -> str:
    """An argparse type: a file to write at the end of a run (a directory at the path raised
    IsADirectoryError after the whole run)."""
    path = Path(text)
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} is a directory, not a file")
    existing = _nearest_existing(path.parent)
    if existing is not None and not existing.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} cannot be written: {existing} is a file")
    return text


def realtime_priority(text: str) -> int:
    """An argparse type: a SCHED_FIFO priority (a node checked it once up: under the launcher, a
    crash loop)."""
    from runtime.launch.priority import parse_priority

    return parse_priority(text)


def rehearsing_nodes(text: str) -> tuple[str, ...]:
    """An argparse type for `bench latency --rehearse`: comma-separated nodes of the deployment's
    control.rehearse, or 'none' (a wrong name failed after the bench's first 6 s, naming the
    generated deployment file's field rather than the option)."""
    from typing import get_args

    from runtime.nodes.settings import ControlSection

    (name_type, _) = get_args(ControlSection.model_fields["rehearse"].annotation)  # tuple[Literal, ...]
    known = get_args(name_type)
    if text == "none":
        return ()
    names = tuple(n for n in text.split(",") if n)
    unknown = [n for n in names if n not in known]
    if unknown or not names:
        raise argparse.ArgumentTypeError(
            f"{text!r}: {'not a node that rehearses: ' + ', '.join(unknown) if unknown else 'no node'}"
            f" (nodes: {', '.join(known)}; or 'none')"
        )
    return names


def rejoin_start(text: str) -> str:
    """An argparse type: a start of runtime/bench/rejoin.py STARTS (imported when used: `ugv --help`
    stays light; an unknown one raised KeyError after the scenario had loaded)."""
    from runtime.bench.rejoin import STARTS

    if text not in STARTS:
        raise argparse.ArgumentTypeError(f"{text!r} is not a start (starts: {', '.join(STARTS)})")
    return text


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ugv", description="UGV dynamic-tracking runtime")
    sub = parser.add_subparsers(dest="command", required=True)
    bench = sub.add_parser("bench", help="lockstep benchmarks").add_subparsers(dest="bench", required=True)

    p = bench.add_parser("paper", help="the paper's tables on a scenario, over seeds")
    p.add_argument("--scenario", help="scenario TOML (default deploy/scenarios/paper.toml)")
    p.add_argument("--tracker", help="tracker TOML (default deploy/tracker.toml)")
    p.add_argument("--seeds", type=positive(int), default=5, help="number of seeds (default 5)")
    p.add_argument("--out", type=output_dir, required=True, help="output directory")
    add_set_option(p)
    p.set_defaults(func=cmd_bench_paper)

    p = bench.add_parser("perception", help="the bridge from simulated point clouds vs direct detections")
    p.add_argument("--scenario", help="scenario TOML (default deploy/scenarios/paper.toml)")
    p.add_argument("--tracker", help="tracker TOML (default deploy/tracker.toml)")
    p.add_argument(
        "--config", help="deployment whose [perception.detector] is used (default deploy/config/sim.toml)"
    )
    p.add_argument("--seeds", type=positive(int), default=5, help="number of seeds (default 5)")
    p.add_argument("--out", type=output_dir, required=True, help="output directory")
    p.set_defaults(func=cmd_bench_perception)

    p = bench.add_parser("mpc", help="our MPC step beside piqp's bare solve and cvxpy, same QPs")
    p.add_argument(
        "--steps",
        type=positive(int),
        default=400,
        help="closed-loop MPC steps whose QPs are timed (default 400)",
    )
    p.add_argument(
        "--tracker", help="tracker file whose [controller.mpc] is timed (default: the shipped one)"
    )
    p.set_defaults(func=cmd_bench_mpc)

    p = bench.add_parser("predictors", help="each predictor's per-call time (median, p99)")
    p.add_argument(
        "--tracker", help="tracker TOML whose [predictor.*] are timed (default deploy/tracker.toml)"
    )
    p.add_argument("--calls", type=positive(int), default=2000, help="calls per predictor (default 2000)")
    p.add_argument("--only", nargs="*", help="predictor names (default: every predictor)")
    p.set_defaults(func=cmd_bench_predictors)

    p = bench.add_parser("latency", help="the virtual bench's latency beside the zenoh floor")
    p.add_argument(
        "--duration", type=positive(float), default=20.0, help="seconds of the virtual bench (default 20)"
    )
    p.add_argument(
        "--out", type=output_dir, default="runs/latency", help="output directory (default runs/latency)"
    )
    p.add_argument(
        "--ticks",
        choices=("phase_locked", "fixed"),
        default=None,
        help="the controller's tick rule (default: the deployment's, phase_locked)",
    )
    p.add_argument(
        "--rehearse",
        type=rehearsing_nodes,
        default=None,
        metavar="NODES",
        help="comma-separated nodes that rehearse (tracker,controller,can_driver), or 'none' "
        "(default: the deployment's control.rehearse, the controller only; docs/latency.md)",
    )
    p.add_argument(
        "--cpu-latency",
        choices=("hold", "off"),
        default=None,
        help="whether the perception bridge holds the CPU latency request, keeping idle CPUs out of deep "
        'idle states (default: the deployment\'s cpu_latency.hold, true; docs/latency.md "CPU idle states")',
    )
    p.set_defaults(func=cmd_bench_latency)
    p = bench.add_parser("ticks", help="tracking with fixed vs phase-locked control ticks (lockstep)")
    p.add_argument("--seeds", type=positive(int), default=3, help="seeds 1..N (default 3)")
    p.add_argument("--json", type=output_file, default=None, help="also write the figures to this file")
    p.set_defaults(func=cmd_bench_ticks)

    p = bench.add_parser("rejoin", help="the closed loop started at rest off the drone (lockstep)")
    p.add_argument("--seeds", type=positive(int), default=3, help="seeds 1..N (default 3)")
    p.add_argument(
        "--starts",
        nargs="*",
        type=rejoin_start,
        help="start names (default: all; runtime/bench/rejoin.py STARTS)",
    )
    p.add_argument(
        "--pipelines", nargs="+", default=["mpc", "pp"], help="tracker-file pipelines (default mpc pp)"
    )
    p.add_argument("--scenario", help="scenario TOML (default deploy/scenarios/paper.toml)")
    p.add_argument("--tracker", help="tracker TOML (default deploy/tracker.toml)")
    p.add_argument("--json", type=output_file, default=None, help="also write the figures to this file")
    p.set_defaults(func=cmd_bench_rejoin)

    p = bench.add_parser(
        "closed-loop", help="one pipeline's closed loop over many seeds, with its events (lockstep)"
    )
    p.add_argument("--pipeline", default="mpc", help="tracker-file pipeline (default mpc)")
    p.add_argument("--seeds", type=positive(int), default=5, help="number of seeds (default 5)")
    p.add_argument(
        "--first-seed",
        type=non_negative(int),
        default=None,
        help="the first seed (default: the scenario's seed, as bench paper; tuning seeds start 1000 later)",
    )
    p.add_argument(
        "--sensor",
        choices=("detections", "points"),
        default="detections",
        help="the lidar as direct detections, or as point clouds through the perception bridge "
        "(default detections)",
    )
    p.add_argument("--scenario", help="scenario TOML (default deploy/scenarios/paper.toml)")
    p.add_argument("--tracker", help="tracker TOML (default deploy/tracker.toml)")
    p.add_argument(
        "--config",
        help="with --sensor points: the deployment whose [perception.detector] is used "
        "(default deploy/config/sim.toml)",
    )
    p.add_argument("--workers", type=positive(int), default=None, help="processes (default: one per core)")
    p.add_argument(
        "--against",
        metavar="PIPELINE",
        default=None,
        help="also run this pipeline on the same seeds and compare the two, seed by seed "
        "(e.g. --pipeline mpc --against pp)",
    )
    p.add_argument(
        "--against-set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="the compared run takes this tracker-file value too, on top of --set (repeatable); "
        "without --against it runs --pipeline itself: a parameter judged seed by seed (e.g. "
        "--against-set 'tracking.pipelines.mpc.predictor_params={ lags_s = [0.15] }')",
    )
    p.add_argument("--per-seed", action="store_true", help="also print every seed's row")
    p.add_argument("--json", type=output_file, default=None, help="also write the figures to this file")
    add_set_option(p)
    p.set_defaults(func=cmd_bench_closed_loop)

    p = bench.add_parser("tune", help="grid-search every method's parameters on tuning seeds")
    p.add_argument("--scenario", help="scenario TOML (default deploy/scenarios/paper.toml)")
    p.add_argument(
        "--tracker", help="tracker TOML whose values the grids search around (default deploy/tracker.toml)"
    )
    p.add_argument(
        "--seeds",
        type=positive(int),
        default=5,
        help="number of tuning seeds: the scenario's seed + 1000, + 1001, ... (disjoint from bench paper's; "
        "default 5)",
    )
    p.add_argument(
        "--family",
        choices=["estimator", "predictor", "controller"],
        default="estimator",
        help="which methods to tune (default estimator)",
    )
    p.add_argument("--only", nargs="*", help="method names (default: all with a grid)")
    p.add_argument("--top", type=positive(int), default=5, help="rows shown per method")
    p.add_argument("--json", type=output_file, help="write the full tables here")
    add_set_option(p)
    p.add_argument(
        "--grid",
        metavar="FILE",
        help="TOML of grids to search instead of the shipped ones, a table per controller (or cascade) "
        'of parameter = [values] (--family controller; docs/control.md "Tuning grids")',
    )
    p.add_argument(
        "--pipeline",
        metavar="NAME",
        help="tune this tracking pipeline's controller on it (--family controller; e.g. pp_paper): its "
        "best goes into [tracking.pipelines.NAME] controller_params",
    )
    p.add_argument(
        "--true-forecast",
        nargs="?",
        const="truth",
        choices=("truth", "drift"),
        help="drive every closed loop by the true future instead of its predictor (--family controller): "
        "each law's own best when the forecast is perfect; 'drift': without the drone's high-frequency "
        "jitter (default 'truth')",
    )
    p.set_defaults(func=cmd_bench_tune)
    p = sub.add_parser("demo", help="the virtual bench end to end as separate processes")
    p.add_argument("--duration", type=positive(float), help="seconds (default: the scenario's duration)")
    p.add_argument("--seed", type=non_negative(int), help="the run's seed (default: the deployment's)")
    p.add_argument("--out", type=output_dir, default="runs/demo", help="output directory (default runs/demo)")
    p.add_argument(
        "--sensor", choices=["detections", "points"], help="the lidar's output (default: detections)"
    )
    p.add_argument(
        "--secure", action="store_true", help="the vehicle's router: TLS, passwords, access control"
    )
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("node", help="run one node of the distributed runtime")
    p.add_argument("name", help="perception, tracker, controller, can_driver, mavlink, world, ecu, drone")
    p.add_argument("--config", required=True, help="the deployment file (e.g. deploy/config/sim.toml)")
    p.add_argument("--vehicle", type=vehicle_id, help="vehicle id (default: the deployment's)")
    p.add_argument("--connect", action="append", help="zenoh endpoint(s) of the router")
    p.add_argument(
        "--standby", action="store_true", help="a warm spare: load, then wait for SIGUSR1 (the launcher's)"
    )
    p.add_argument(
        "--realtime",
        type=realtime_priority,
        default=None,
        metavar="PRIO",
        help="SCHED_FIFO at PRIO (1..99) once the node is up",
    )
    p.set_defaults(func=cmd_node)

    p = sub.add_parser("launch", help="start the router and every process of a launch file")
    p.add_argument("file", help="launch TOML (e.g. deploy/launch/sim.toml)")
    p.add_argument("--router", help="override the router endpoint (tcp/127.0.0.1:PORT)")
    p.add_argument("--log-dir", help="write each process's log here")
    p.add_argument(
        "--check",
        action="store_true",
        help="preflight: check the files, the clock, ports, telemetry, the CAN bus or interface, logins"
        " and permissions; start nothing",
    )
    p.set_defaults(func=cmd_launch)

    chaos = sub.add_parser("chaos", help="malformed payloads, faults and a soak against the virtual bench")
    chaos_sub = chaos.add_subparsers(dest="chaos", required=True)
    p = chaos_sub.add_parser("fuzz", help="N seeded malformed payloads on every key -> DIR/fuzz.json")
    p.add_argument("--count", type=positive(int), default=10_000, help="payloads to send (default 10000)")
    p.add_argument("--seed", type=int, default=1, help="the payloads' random seed (default 1)")
    p.add_argument("--rate", type=positive(float), default=800.0, help="payloads per second (default 800)")
    p.add_argument("--out", type=output_dir, required=True, help="output directory")
    p.set_defaults(func=cmd_chaos)
    p = chaos_sub.add_parser("faults", help="kill / pause each node, restart the router -> DIR/faults.json")
    p.add_argument("--only", nargs="*", help="node names (default: every node, then the router)")
    p.add_argument("--pause", type=positive(float), default=1.5, help="SIGSTOP duration, s (default 1.5)")
    p.add_argument("--out", type=output_dir, required=True, help="output directory")
    p.set_defaults(func=cmd_chaos)
    p = chaos_sub.add_parser("soak", help="the bench for M minutes; RSS, CPU, latency per process -> report")
    p.add_argument(
        "--minutes", type=positive(float), default=30.0, help="soak duration, minutes (default 30)"
    )
    p.add_argument("--sample", type=positive(float), default=5.0, help="sampling period, s (default 5)")
    p.add_argument("--out", type=output_dir, required=True, help="output directory")
    p.set_defaults(func=cmd_chaos)

    from runtime.groundstation.cli import add_commands as add_groundstation_commands

    add_groundstation_commands(sub)  # monitor, record, replay, report

    p = sub.add_parser("compile", help="compile the hot path's kernels into numba's cache (after an install)")
    p.add_argument("--tracker", type=Path, default=None, help="tracker file (default: deploy/tracker.toml)")
    p.set_defaults(func=cmd_compile)

    config = sub.add_parser("config", help="configuration tools").add_subparsers(dest="config", required=True)
    p = config.add_parser("doc", help="print the configuration reference (docs/config.md)")
    p.set_defaults(func=cmd_config_doc)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except ConfigError as exc:
        print(f"ugv: configuration error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
