"""`ugv chaos fuzz | faults | soak`: each starts the virtual bench, runs, writes its JSON."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from runtime.chaos.bench import Bench
from runtime.chaos.harness import FULL_PLAN, run_faults, run_fuzz, write_json


def _progress(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def main(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if args.chaos == "fuzz":
        with Bench(out) as bench:
            result, detail = run_fuzz(
                bench, args.count, seed=args.seed, rate_hz=args.rate, progress=_progress
            )
        write_json(out / "fuzz.json", result)
        write_json(out / "fuzz_detail.json", detail)
        print(json.dumps(result, indent=2))
        ok = result["invalid_acted_on"] == 0 and all(result["nodes_alive"].values())
        return 0 if ok else 1
    if args.chaos == "faults":
        known = sorted({node for node, _ in FULL_PLAN})
        unknown = sorted(set(args.only or ()) - set(known))
        if unknown:  # an empty plan ran and passed
            raise SystemExit(
                f"ugv chaos faults: --only {' '.join(unknown)}: not in the plan ({', '.join(known)})"
            )
        plan = [f for f in FULL_PLAN if not args.only or f[0] in args.only]
        with Bench(out) as bench:
            result, detail = run_faults(bench, plan, pause_s=args.pause, progress=_progress)
        write_json(out / "faults.json", result)
        write_json(out / "faults_detail.json", detail)
        print(json.dumps(result, indent=2))
        return 0 if result["invalid_acted_on"] == 0 else 1
    if args.chaos == "soak":
        from runtime.chaos.soak import run_soak

        report = run_soak(out, args.minutes, sample_s=args.sample, progress=_progress)
        print(json.dumps(report["verdict"], indent=2))
        return 0
    raise ValueError(f"unknown chaos command {args.chaos!r}")
