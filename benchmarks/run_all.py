"""Run every benchmark in turn, each as its own bounded subprocess, then draw the scaling plot.

    python benchmarks/run_all.py --quick          # every script's --quick form (about 5 minutes)
    python benchmarks/run_all.py                  # the full forms (about an hour on 2 cores)
    python benchmarks/run_all.py --only runtime_steps,plot_scaling
    python benchmarks/run_all.py --dry-run        # print the commands only

Order: zenoh_latency, lockstep_zenoh, lockstep_helics (skipped, with a note,
if helics is not importable), runtime_steps, plot_scaling. Each writes its
own benchmarks/results/<name>.json (plot_scaling: results/scaling.png).
Every script runs in its own process group under common.WorkerPool with a
timeout; a failing or timed-out script is reported and the next one runs
(exit code 1 at the end if any failed). Ctrl-C stops the running script and
everything under it.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

# name, extra args, timeout quick (s), timeout full (s)
STEPS = [
    ("zenoh_latency", [], 120, 600),
    ("lockstep_zenoh", ["--keep-going"], 300, 2400),
    ("lockstep_helics", [], 240, 1200),
    ("runtime_steps", [], 330, 1800),
    ("plot_scaling", [], 120, 120),
]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="each benchmark's --quick form")
    ap.add_argument("--only", default=None, help="comma-separated subset of " + ",".join(s[0] for s in STEPS))
    ap.add_argument("--skip", default="", help="comma-separated names to leave out")
    ap.add_argument("--dry-run", action="store_true", help="print the commands and exit")
    args = ap.parse_args()
    names = [s[0] for s in STEPS]
    only = set(args.only.split(",")) if args.only else set(names)
    skip = set(x for x in args.skip.split(",") if x)
    for x in (only | skip) - set(names):
        ap.error(f"unknown benchmark {x!r}; choose from {names}")
    helics_note = None
    try:
        import helics  # noqa: F401
    except Exception as e:
        helics_note = f"helics not importable ({type(e).__name__}); lockstep_helics skipped"

    summary = []
    t_all = time.monotonic()
    for name, extra, t_quick, t_full in STEPS:
        if name not in only or name in skip:
            continue
        if name == "lockstep_helics" and helics_note:
            print(f"== {name}: SKIPPED: {helics_note}", flush=True)
            summary.append({"benchmark": name, "status": "skipped", "seconds": 0.0, "note": helics_note})
            continue
        argv = [sys.executable, str(common.BENCH_DIR / f"{name}.py"), *extra]
        if args.quick and name != "plot_scaling":
            argv.append("--quick")
        timeout = t_quick if args.quick else t_full
        print(f"== {name}: {' '.join(argv[1:])}  (timeout {timeout} s, load {os.getloadavg()[0]:.2f})", flush=True)
        if args.dry_run:
            continue
        t0 = time.monotonic()
        with common.WorkerPool() as pool:
            proc = pool.spawn(argv, name=name, cwd=str(common.BENCH_DIR.parent))
            status = "ok"
            try:
                pool.wait([proc], timeout=timeout, require_result=False)
            except common.WorkerError as e:
                status = "FAILED: " + str(e).splitlines()[0][:200]
            out = proc.stdout_text()
        dt = time.monotonic() - t0
        tail = "\n".join(out.rstrip().splitlines()[-25:])
        print(tail, flush=True)
        print(f"== {name}: {status} in {dt:.0f} s\n", flush=True)
        summary.append({"benchmark": name, "status": status, "seconds": dt})
    if args.dry_run:
        return
    print()
    common.print_table(summary, ["benchmark", "status", "seconds"],
                       title=f"run_all ({'quick' if args.quick else 'full'}): {time.monotonic() - t_all:.0f} s")
    if any(s["status"].startswith("FAILED") for s in summary):
        raise SystemExit(1)


if __name__ == "__main__":
    common.run_main(main)
