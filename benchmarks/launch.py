"""Launch to first step: from the ``consensus run`` command to every agent stepping, per case, per version.

Per case (``paper``: scenarios/paper.toml; ``ring-N``: ``runtime_steps.scenario_toml("ring", N)``), each a
real ``consensus run`` with the launcher's defaults (secure, peers, started by fork, the monitor on) and a
short horizon (``--t-final``), T trials; with several ``--code`` checkouts (an old version beside this one)
the versions run in turn within each trial, so an A/B is like with like in one command:

* *command to stepping*: wall seconds from starting the command until every agent's result file says
  it passed the start barrier (polled every 10 ms from outside, so any version is timed alike);
* *agent age at its first step* (``launch_to_first_step`` of the results, max over agents): seconds
  from the agent process's own start (its fork) to its first step;
* the agents' memory (``rss_mb`` and ``pss_mb`` of the results, median over agents);
* the command's exit code (0: exact and complete) and its wall time, and the load average before.

    python benchmarks/launch.py                                  # paper, ring-4, ring-16, ring-64; 5 trials
    python benchmarks/launch.py --cases paper,ring-4 --code /tmp/old --code .   # old against new
    python benchmarks/launch.py --quick                          # paper, one trial

Run it alone on the machine.
"""
from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import consensus_argv, env_running, make_parser, print_table, run_main, write_results  # noqa: E402
from runtime_steps import scenario_toml  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
PAST_THE_BARRIER = ("running", "done", "left")
POLL = 0.01  # s


def scenario_of(case: str, workdir: Path) -> tuple[Path, int]:
    """The scenario file of a case and its number of agents."""
    if case == "paper":
        return ROOT / "scenarios" / "paper.toml", 4
    kind, _, n = case.partition("-")
    if kind != "ring" or not n.isdigit():
        raise SystemExit(f"--cases: {case!r} is not 'paper' or 'ring-N'")
    path = workdir / f"{case}.toml"
    path.write_text(scenario_toml("ring", int(n), t_final=1.0))
    return path, int(n)


def _status(folder: Path, i: int) -> str | None:
    try:
        return json.loads((folder / f"agent-{i}.json").read_text()).get("status")
    except (OSError, ValueError):
        return None


def run_case(case: str, code: Path, workdir: Path, t_final: float, trial: int, timeout: float) -> dict:
    scenario, n = scenario_of(case, workdir)
    run_id = f"launch-{case}-{trial}-{os.getpid()}-{abs(hash(str(code))) % 10000}"
    folder = workdir / run_id
    cmd = consensus_argv() + ["run", str(scenario), "--runs-dir", str(workdir), "--run-id", run_id,
                              "--t-final", str(t_final), "--allow-large"]
    env = env_running(code)
    load = os.getloadavg()[0]
    t0 = time.monotonic()
    stepping = None
    with open(workdir / f"{run_id}.out", "wb") as out:
        # cwd: the scratch folder, so no checkout's folder shadows the one under test in a child started
        # with ``python -m`` (versions before ``run_options.module_argv``'s -P)
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=env, start_new_session=True,
                                cwd=workdir)
        while proc.poll() is None and time.monotonic() - t0 < timeout:
            if stepping is None and all(_status(folder, i) in PAST_THE_BARRIER for i in range(1, n + 1)):
                stepping = time.monotonic() - t0
            time.sleep(POLL)
        if proc.poll() is None:
            os.killpg(proc.pid, 15)
        code_ = proc.wait()
    wall = time.monotonic() - t0
    results = []
    for i in range(1, n + 1):
        try:
            results.append(json.loads((folder / f"agent-{i}.json").read_text()))
        except (OSError, ValueError):
            results.append({})
    ages, rss, pss = ([r.get(k) for r in results if r.get(k)] for k in ("launch_to_first_step", "rss_mb", "pss_mb"))
    return {"case": case, "code": str(code), "trial": trial, "exit_code": code_, "wall_s": wall,
            "command_to_stepping_s": stepping, "agent_age_at_first_step_max_s": max(ages, default=None),
            "agent_rss_mb_median": statistics.median(rss) if rss else None,
            "agent_pss_mb_median": statistics.median(pss) if pss else None, "load_before": load}


def main() -> None:
    p = make_parser(__doc__.split("\n\n")[0])
    p.add_argument("--cases", default="paper,ring-4,ring-16,ring-64", help="paper, ring-N (comma-separated)")
    p.add_argument("--code", action="append", type=Path, default=None,
                   help="a checkout of this project to run (repeatable: the versions run in turn in each trial); "
                        "default: this one")
    p.add_argument("--trials", type=int, default=5)
    p.add_argument("--t-final", type=float, default=0.5, help="simulated seconds per run (default 0.5)")
    p.add_argument("--timeout", type=float, default=300.0, help="s per run before it is stopped")
    args = p.parse_args()
    cases = ["paper"] if args.quick else args.cases.split(",")
    trials = 1 if args.quick else args.trials
    codes = [c.resolve() for c in (args.code or [ROOT])]
    runs = []
    with tempfile.TemporaryDirectory(prefix="launch-") as tmp:
        for trial in range(trials):
            for case in cases:
                for code in codes:
                    r = run_case(case, code, Path(tmp), args.t_final, trial, args.timeout)
                    runs.append(r)
                    print(f"{case} {code} #{trial + 1}: exit {r['exit_code']}, to stepping "
                          f"{r['command_to_stepping_s']}, agent age {r['agent_age_at_first_step_max_s']}, "
                          f"load {r['load_before']:.1f}", file=sys.stderr, flush=True)
    rows = []
    for case in cases:
        for code in codes:
            mine = [r for r in runs if r["case"] == case and r["code"] == str(code)]
            ok = sum(r["exit_code"] == 0 for r in mine)
            rows.append({"case": case, "code": str(code), "ok": f"{ok}/{len(mine)}",
                         **{f"{what} {stat.__name__}": stat(vals) if vals else None
                            for what, key in (("to stepping s", "command_to_stepping_s"),
                                              ("agent age s", "agent_age_at_first_step_max_s"),
                                              ("agent RSS MB", "agent_rss_mb_median"),
                                              ("agent PSS MB", "agent_pss_mb_median"))
                            for vals in [[r[key] for r in mine if r[key] is not None]]
                            for stat in (statistics.median, max)},
                         "load": f"{min(r['load_before'] for r in mine):.1f}-{max(r['load_before'] for r in mine):.1f}"})
    print_table(rows)
    path = write_results("launch_quick" if args.quick else "launch",
                         {"args": {k: v for k, v in vars(args).items() if k != "out"}, "runs": runs, "table": rows},
                         args.out)
    print(f"wrote {path}", file=sys.stderr)
    if not all(r["exit_code"] == 0 for r in runs):
        raise SystemExit(1)


if __name__ == "__main__":
    run_main(main)
