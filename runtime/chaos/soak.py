"""`ugv chaos soak`: the virtual bench at real time for M minutes, every process sampled.

Every `sample_s` seconds, for each supervised process (by its pid): resident memory (VmRSS of
/proc/<pid>/status) and CPU use over the interval (utime + stime of /proc/<pid>/stat). The
pipeline latency (perception bridge publication -> CAN command frame computed from that
detection, minus the deliberate wait for the control tick: the figure of `ugv demo`) is binned by
minute. The verdict, the issue's targets:

- RSS growth of every process over the last 20 minutes (for runs shorter than 30 minutes: over
  the last two thirds) under 5 %: mean of the window's first three samples against its last three;
- latency p99 of the last minute within 20 % of the first minute's (the first minute starts once
  the drone flies: the hover at t < 2 s is left out).

Writes DIR/soak.json (series and verdict) and DIR/soak.md (the report).
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from runtime.chaos.bench import Bench

_TICK = os.sysconf("SC_CLK_TCK")
_PAGE_KB = os.sysconf("SC_PAGE_SIZE") / 1024


def read_proc(pid: int) -> tuple[float, float] | None:
    """(rss_kb, cpu_seconds) of a process, None if it is gone."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            fields = fh.read().rsplit(")", 1)[1].split()
        with open(f"/proc/{pid}/statm") as fh:
            rss_pages = int(fh.read().split()[1])
    except (FileNotFoundError, ProcessLookupError, IndexError, ValueError):
        return None
    # fields[0] is the state (field 3 of stat); utime, stime are fields 14 and 15
    cpu = (int(fields[11]) + int(fields[12])) / _TICK
    return rss_pages * _PAGE_KB, cpu


def pipeline_latencies(
    detections: Sequence[tuple[float, bytes]], sends: Sequence[tuple[float, bytes]]
) -> list[tuple[float, float]]:
    """(t_send, ms) of the first CAN send computed from each detection (pure)."""
    sent: dict[int, float] = {}
    for _, data in detections:
        d = json.loads(data)
        if d.get("sent") is not None:
            sent[d["seq"]] = d["sent"]
    out, seen = [], set()
    for _, data in sends:
        tx = json.loads(data)
        seq = tx.get("detection_seq")
        if seq is None or seq in seen or seq not in sent:
            continue
        seen.add(seq)
        out.append((tx["t_send"], (tx["t_send"] - sent[seq] - (tx.get("wait_ms") or 0.0) / 1e3) * 1e3))
    return out


def rss_growth(series: Sequence[tuple[float, float]], window_s: float) -> float | None:
    """Percent growth of RSS over the last `window_s` of a (t, rss) series."""
    if not series:
        return None
    t_end = series[-1][0]
    window = [r for t, r in series if t >= t_end - window_s]
    if len(window) < 6:
        return None
    first, last = float(np.mean(window[:3])), float(np.mean(window[-3:]))
    return 100.0 * (last - first) / first


def minute_stats(lat: Sequence[tuple[float, float]], t0: float) -> list[dict[str, float]]:
    bins: dict[int, list[float]] = {}
    for t, ms in lat:
        if t >= t0:
            bins.setdefault(int((t - t0) // 60.0), []).append(ms)
    return [
        {"minute": m, "n": len(v), "p50": float(np.percentile(v, 50)), "p99": float(np.percentile(v, 99))}
        for m, v in sorted(bins.items())
        if len(v) >= 50  # a partial last minute says little
    ]


def run_soak(
    out: Path, minutes: float, *, sample_s: float = 5.0, progress: Callable[[str], None] = print
) -> dict[str, Any]:
    out = Path(out)
    keep = frozenset({"perception/detection", "diag/can_driver/tx"})
    duration = 60.0 * minutes
    series: dict[str, list[tuple[float, float, float]]] = {}  # name -> (t, rss_kb, cpu_pct)
    last_cpu: dict[int, tuple[float, float]] = {}
    with Bench(out, keep=keep, can_tap=False, standby=False) as bench:
        assert bench.epoch is not None
        t_start = time.time()
        starts0 = {c.spec.name: len(c.starts) for c in bench.sup.children}
        next_sample = time.monotonic()
        next_report = t_start + 60.0
        while time.time() - t_start < duration and not bench.sup.failed:
            now = time.time()
            for name, pid in bench.sup.pids().items():
                got = read_proc(pid)
                if got is None:
                    continue
                rss, cpu = got
                prev = last_cpu.get(pid)
                last_cpu[pid] = (now, cpu)
                if prev is not None and now > prev[0]:
                    pct = 100.0 * (cpu - prev[1]) / (now - prev[0])
                    series.setdefault(name, []).append((now - t_start, rss, pct))
            if now >= next_report:
                next_report += 60.0
                progress(f"soak: {(now - t_start) / 60:.0f}/{minutes:g} min")
            next_sample += sample_s
            time.sleep(max(0.0, next_sample - time.monotonic()))
        restarts = {c.spec.name: len(c.starts) - starts0.get(c.spec.name, 0) for c in bench.sup.children}
        samples = bench.tape.since(0.0)
        epoch = bench.epoch
    det = [(s.t, s.data) for s in samples if s.short == "perception/detection" and not s.chaos]
    tx = [(s.t, s.data) for s in samples if s.short == "diag/can_driver/tx" and not s.chaos]
    lat = pipeline_latencies(det, tx)
    minutes_lat = minute_stats(lat, epoch + 2.0)
    window = 20 * 60.0 if duration >= 30 * 60.0 else duration * 2.0 / 3.0
    growth = {n: rss_growth([(t, r) for t, r, _ in s], window) for n, s in series.items()}
    p99_first = minutes_lat[0]["p99"] if minutes_lat else None
    p99_last = minutes_lat[-1]["p99"] if minutes_lat else None
    ratio = p99_last / p99_first if p99_first and p99_last else None
    worst = max((g for g in growth.values() if g is not None), default=None)
    verdict = {
        "minutes": minutes,
        "rss_window_s": window,
        "rss_growth_pct_max": worst,
        "rss_ok": worst is not None and worst < 5.0,
        "latency_p99_first_ms": p99_first,
        "latency_p99_last_ms": p99_last,
        "latency_p99_ratio": ratio,
        "latency_ok": ratio is not None and ratio <= 1.2,
        "restarts": {n: k for n, k in restarts.items() if k},
    }
    report = {
        "verdict": verdict,
        "rss_growth_pct": growth,
        "cpu_pct_mean": {n: float(np.mean([c for _, _, c in s])) for n, s in series.items() if s},
        "rss_kb_last": {n: s[-1][1] for n, s in series.items() if s},
        "latency_by_minute": minutes_lat,
        "series": {n: [list(x) for x in s] for n, s in series.items()},
    }
    (out / "soak.json").write_text(json.dumps(report, indent=1) + "\n")
    (out / "soak.md").write_text(_markdown(report))
    return report


def _markdown(r: dict[str, Any]) -> str:
    v = r["verdict"]

    def f(x: Any, fmt: str = ".2f") -> str:
        return "n/a" if x is None else format(x, fmt)

    lines = [
        f"# Soak: {v['minutes']:g} minutes of the virtual bench",
        "",
        f"- RSS growth, worst process, over the last {v['rss_window_s'] / 60:.1f} min: "
        f"{f(v['rss_growth_pct_max'])} % (target < 5 %): {'ok' if v['rss_ok'] else 'NOT MET'}",
        f"- pipeline latency p99, first / last minute: {f(v['latency_p99_first_ms'])} / "
        f"{f(v['latency_p99_last_ms'])} ms, ratio {f(v['latency_p99_ratio'])} (target <= 1.2): "
        f"{'ok' if v['latency_ok'] else 'NOT MET'}",
        f"- restarts during the soak: {v['restarts'] or 'none'}",
        "",
        "| process | RSS last (MB) | RSS growth (%) | CPU mean (%) |",
        "| --- | --- | --- | --- |",
    ]
    for n in sorted(r["rss_kb_last"]):
        lines.append(
            f"| {n} | {r['rss_kb_last'][n] / 1024:.1f} | {f(r['rss_growth_pct'].get(n))} | "
            f"{r['cpu_pct_mean'].get(n, 0.0):.1f} |"
        )
    lines += ["", "| minute | n | p50 (ms) | p99 (ms) |", "| --- | --- | --- | --- |"]
    lines += [
        f"| {m['minute']} | {m['n']} | {m['p50']:.2f} | {m['p99']:.2f} |" for m in r["latency_by_minute"]
    ]
    return "\n".join(lines) + "\n"
