"""Soak: many ``consensus run`` in a row, counting the failures (a soak script, not a test).

Each run is ``consensus run FILE --runs-dir DIR --run-id ID --barrier-timeout B [--no-telemetry]
[--insecure]`` on a ring scenario made by ``runtime_steps.scenario_toml`` (the paper's
plants cycled, h = 0.01, a fixed ring), with a short horizon:

  ring-16   t_final 3.0   (300 steps)   --ring16 runs with telemetry on and as many off
  ring-64   t_final 1.5   (150 steps)   --ring64 runs with telemetry on and as many off

Telemetry on and off alternate, ring-16 first. A run counts as ok only when the launcher
exits 0 (every agent finished, the numbers equal the in-process reference, nothing was
rejected, the recording is complete) and it left no process behind. Per run the JSON holds
the exit code, the wall time, steps/s (min over agents) and launch-to-first-step (max over
agents) from the agents' result files, the load average before the run and, for a failure,
the launcher's FAILED lines, the agents that did not finish and the run folder, kept.

    python benchmarks/soak.py --quick      # 3 + 1 runs per telemetry setting (8 runs)
    python benchmarks/soak.py              # 50 + 10 per setting (120 runs); results/soak.json

Every run is bounded by a timeout (the launcher is stopped with SIGTERM, then SIGKILL, with its
process group); after each run /proc is searched for any process whose command line still
names the soak's folder or the run id, and each one is recorded and killed by pid. The JSON
is rewritten after every run, so a soak that is stopped keeps what it measured. Exit code 0
only if every run was ok.
"""

from __future__ import annotations

import os
import shutil
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402
import runtime_steps  # noqa: E402

NAME = "soak"
ROOT = common.BENCH_DIR.parent
sys.path.insert(0, str(ROOT))
from agent_runtime.contract.protocol import AgentResult, AgentStatus  # noqa: E402
from agent_runtime.contract.run_folder import RunFolder  # noqa: E402
from agent_runtime.core.errors import ConsensusError  # noqa: E402
from agent_runtime.core.scenario import load_scenario  # noqa: E402

SIZES = (16, 64)
FULL_RUNS = {16: 50, 64: 10}    # per telemetry setting
QUICK_RUNS = {16: 3, 64: 1}
T_FINAL = {16: 3.0, 64: 1.5}    # 300 and 150 steps of h = 0.01
LEFTOVER_GRACE_S = 3.0          # a child killed by PDEATHSIG may take a moment to go


def run_timeout(n: int, n_steps: int) -> tuple[float, float]:
    """(--barrier-timeout, the driver's timeout): runtime_steps' bounds plus what ``--no-check`` saves
    there (the launcher's in-process reference, designs included) and the monitor's grace."""
    from agent_runtime.launch.launcher import MONITOR_GRACE

    barrier, timeout = runtime_steps.run_bounds(n, n_steps)
    return barrier, timeout + MONITOR_GRACE + 20.0 + 0.5 * n


def failed_lines(summary: str) -> list[str]:
    """The lines of the launcher's summary under ``FAILED:`` (empty if it has none)."""
    lines = summary.splitlines()
    try:
        k = lines.index("FAILED:")
    except ValueError:
        return []
    return [ln.strip() for ln in lines[k + 1:] if ln.strip()]


def leftovers(tags: list[str]) -> list[dict]:
    """Processes still naming one of ``tags`` after the grace period; each is killed by pid."""
    end = time.monotonic() + LEFTOVER_GRACE_S
    while True:
        pids = sorted({p for t in tags for p in common.pids_with(t)})
        if not pids or time.monotonic() > end:
            break
        time.sleep(0.1)
    found = []
    for pid in pids:
        try:
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        found.append({"pid": pid, "cmdline": cmd.strip()[:300]})
    for t in tags:
        common.reap_leftovers(t)
    return found


def run_once(k: int, tag: str, scenario: Path, n: int, n_steps: int, telemetry: bool, insecure: bool,
             soak_dir: Path, runs_dir: Path, keep: bool) -> dict:
    """One ``consensus run``; the record of it (``ok`` False on any failure)."""
    name = f"ring-{n}"
    run_id = f"{tag}-{k:03d}-ring{n}-{'on' if telemetry else 'off'}"
    barrier, timeout = run_timeout(n, n_steps)
    argv = common.consensus_argv() + ["run", str(scenario), "--runs-dir", str(runs_dir), "--run-id", run_id,
                                      "--barrier-timeout", repr(barrier)]
    if not telemetry:
        argv.append("--no-telemetry")
    if insecure:
        argv.append("--insecure")
    rec: dict = {"index": k, "run_id": run_id, "scenario": name, "n": n, "n_steps": n_steps,
                 "telemetry": telemetry, "secure": not insecure, "loadavg_before": list(os.getloadavg()),
                 "timeout_s": timeout}
    run = RunFolder(runs_dir, run_id)
    folder = run.path
    t_begin = time.monotonic()
    with common.WorkerPool() as pool:
        proc = pool.spawn(argv, name=f"consensus run {run_id}", cwd=str(ROOT))
        try:
            pool.wait([proc], timeout=timeout, require_result=False)
        except common.WorkerError:
            pass  # a non-zero exit or the timeout (then the pool has stopped it): told apart below
        rec["wall_s"] = time.monotonic() - t_begin
        rc = proc.popen.returncode
        timed_out = rec["wall_s"] > timeout
        stdout, stderr = proc.stdout_text(), proc.stderr_tail(20000)
        folder.mkdir(parents=True, exist_ok=True)  # the launcher's files stay together with its output
        (folder / "launcher.out").write_text(stdout)
        (folder / "launcher.err").write_text(stderr)
    rec["exit_code"] = None if timed_out else rc
    rec["timed_out"] = timed_out
    rec["leftovers"] = leftovers([run_id, str(soak_dir)])

    results = {i: _read(run.agent_result(i)) for i in range(1, n + 1)}
    good = [r for r in results.values() if isinstance(r, AgentResult)]
    done = [r for r in good if r.status == AgentStatus.DONE]
    sps = [r.steps_per_second for r in done if r.steps_per_second]
    l2f = [r.launch_to_first_step for r in good if r.launch_to_first_step is not None]
    statuses: dict[str, int] = {}
    for r in results.values():
        s = str(r.status) if isinstance(r, AgentResult) else "no result"
        statuses[s] = statuses.get(s, 0) + 1
    rec.update({
        "agents_done": len(done), "agent_statuses": statuses,
        "steps_per_s": min(sps) if len(sps) == n else None,
        "steps_per_s_min_done": min(sps) if sps else None,
        "launch_to_first_step_s": max(l2f) if l2f else None,
        "rss_mb_max": max((r.rss_mb for r in done if r.rss_mb), default=None),
    })
    rec["ok"] = rec["exit_code"] == 0 and not rec["leftovers"]
    if not rec["ok"]:
        rec["failed"] = failed_lines(stdout)
        if rec["leftovers"]:
            rec["failed"].append(f"left {len(rec['leftovers'])} processes behind: "
                                 + ", ".join(str(x["pid"]) for x in rec["leftovers"]))
        if timed_out:
            rec["failed"].insert(0, f"timeout: the launcher was still running after {timeout:.0f} s and was stopped")
        if not rec["failed"]:  # e.g. exit 2 (a refused option) or a crash: no summary
            rec["launcher_tail"] = (stdout[-1500:] + "\n--- stderr:\n" + stderr[-1500:]).strip()
        rec["agents_not_done"] = [
            {"agent": i, "result": r} if isinstance(r, str) else
            {"agent": i, "status": str(r.status), "step": r.step, "fault": None if r.fault is None else str(r.fault),
             "culprit": r.culprit, "error": (r.error or "")[:400]}
            for i, r in results.items() if not (isinstance(r, AgentResult) and r.status == AgentStatus.DONE)][:12]
    if rec["ok"] and not keep:
        shutil.rmtree(folder, ignore_errors=True)
        run.recording.unlink(missing_ok=True)
    else:
        rec["kept"] = str(folder)
    rec["cycle_s"] = time.monotonic() - t_begin  # the run plus the soak's own work around it
    return rec


def _read(path: Path) -> AgentResult | str:
    try:
        return AgentResult.read(path)
    except ConsensusError as err:
        return str(err)


def groups(runs: list[dict]) -> list[dict]:
    """One row per (scenario, telemetry): counts and the spread of the measures."""
    out = []
    for n in SIZES:
        for tel in (True, False):
            rs = [r for r in runs if r["n"] == n and r["telemetry"] == tel]
            if not rs:
                continue

            def spread(key: str) -> dict:
                return common.summarize([r[key] for r in rs if r.get(key) is not None])
            out.append({"scenario": f"ring-{n}", "n": n, "telemetry": tel, "runs": len(rs),
                        "failed": sum(not r["ok"] for r in rs), "timeouts": sum(r["timed_out"] for r in rs),
                        "failed_indices": [r["index"] for r in rs if not r["ok"]],
                        "steps_per_s": spread("steps_per_s"),
                        "launch_to_first_step_s": spread("launch_to_first_step_s"),
                        "wall_s": spread("wall_s"), "cycle_s": spread("cycle_s"),
                        "loadavg_1min_before": common.summarize(r["loadavg_before"][0] for r in rs)})
    return out


def estimate_s(rows: list[dict], counts: dict[int, int]) -> float | None:
    """The duration of a soak of ``counts`` runs per setting, from the mean cycle time of each group."""
    total = 0.0
    for n in SIZES:
        for tel in (True, False):
            row = next((g for g in rows if g["n"] == n and g["telemetry"] == tel), None)
            if counts[n] and (row is None or not row["cycle_s"].get("n")):
                return None
            if counts[n]:
                total += counts[n] * row["cycle_s"]["mean"]
    return total


def print_summary(doc: dict) -> None:
    def med(d: dict) -> float | None:
        return d.get("median")
    table = [{"scenario": g["scenario"], "tel": "on" if g["telemetry"] else "off", "runs": g["runs"],
              "failed": g["failed"], "timeouts": g["timeouts"],
              "steps/s med": med(g["steps_per_s"]), "steps/s min": g["steps_per_s"].get("min"),
              "1st step med s": med(g["launch_to_first_step_s"]),
              "1st step max s": g["launch_to_first_step_s"].get("max"),
              "wall med s": med(g["wall_s"]), "wall max s": g["wall_s"].get("max"),
              "load med": med(g["loadavg_1min_before"])} for g in doc["groups"]]
    print()
    common.print_table(table, title=f"soak: consensus run, {'secure' if doc['secure'] else 'insecure'}; "
                                    "steps/s = min over agents, 1st step = launch to first step (max over agents)")
    bad = [r for r in doc["runs"] if not r["ok"]]
    for r in bad:
        print(f"\nFAILED run {r['index']} {r['run_id']} (exit {r['exit_code']}), kept in {r.get('kept')}:")
        for line in r.get("failed") or []:
            print("    " + line)
        if r.get("launcher_tail"):
            print("    " + r["launcher_tail"][-600:].replace("\n", "\n    "))
    est = doc.get("estimate_full_s")
    if est:
        print(f"\nestimated full soak ({FULL_RUNS[16]} + {FULL_RUNS[64]} runs per setting, "
              f"{2 * sum(FULL_RUNS.values())} runs): {est / 60:.0f} min")
    print(f"\n{len(doc['runs'])} runs, {len(bad)} failed, {doc['elapsed_s']:.0f} s")


def main() -> None:
    p = common.make_parser(__doc__.split("\n\n")[0])
    p.add_argument("--ring16", type=int, default=None, metavar="N",
                   help=f"ring-16 runs per telemetry setting (default {FULL_RUNS[16]}, quick {QUICK_RUNS[16]})")
    p.add_argument("--ring64", type=int, default=None, metavar="N",
                   help=f"ring-64 runs per telemetry setting (default {FULL_RUNS[64]}, quick {QUICK_RUNS[64]})")
    p.add_argument("--t-final", type=float, default=None, metavar="T",
                   help=f"the horizon of every run (default {T_FINAL[16]} for ring-16, {T_FINAL[64]} for ring-64; "
                        f"h = {runtime_steps.H})")
    p.add_argument("--insecure", action="store_true", help="plain TCP (default: the launcher's mutual TLS + ACL)")
    p.add_argument("--keep-runs", action="store_true",
                   help="keep every run's folder and recording (default: only the failed runs')")
    args = p.parse_args()
    base = QUICK_RUNS if args.quick else FULL_RUNS
    counts = {16: base[16] if args.ring16 is None else args.ring16,
              64: base[64] if args.ring64 is None else args.ring64}
    if min(counts.values()) < 0 or args.t_final is not None and not args.t_final > 0:
        p.error("--ring16 and --ring64 must be >= 0 and --t-final > 0")

    t_begin = time.monotonic()
    tag = f"soak{os.getpid()}x{int(time.time()) % 100000}"
    soak_dir = ROOT / "runs" / tag  # runs/ is git-ignored; failed runs stay here
    scen_dir, runs_dir = soak_dir / "scenarios", soak_dir / "runs"
    scen_dir.mkdir(parents=True)
    runs_dir.mkdir()
    files: dict[int, tuple[Path, int]] = {}
    for n in SIZES:
        path = scen_dir / f"ring-{n}.toml"
        path.write_text(runtime_steps.scenario_toml("ring", n, args.t_final or T_FINAL[n]))
        files[n] = (path, load_scenario(str(path)).n_steps)
    plan = [(n, tel) for n in SIZES for _ in range(counts[n]) for tel in (True, False)]
    print(f"soak: {len(plan)} runs ({counts[16]} ring-16 and {counts[64]} ring-64 per telemetry setting; "
          f"{files[16][1]} and {files[64][1]} steps), {'insecure' if args.insecure else 'secure'}; folder {soak_dir}; "
          f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs", flush=True)

    doc: dict = {"quick": args.quick, "secure": not args.insecure,
                 "counts_per_setting": {str(k): v for k, v in counts.items()},
                 "scenario_params": {"h": runtime_steps.H, "n_steps": {str(n): files[n][1] for n in SIZES},
                                     "generator": "runtime_steps.scenario_toml('ring', N, t_final)"},
                 "folder": str(soak_dir), "runs": [], "finished": False}

    def save() -> Path:
        doc["groups"] = groups(doc["runs"])
        doc["failures"] = sum(not r["ok"] for r in doc["runs"])
        doc["elapsed_s"] = time.monotonic() - t_begin
        doc["estimate_full_s"] = estimate_s(doc["groups"], FULL_RUNS)
        return common.write_results(NAME, doc, args.out)

    try:
        for k, (n, tel) in enumerate(plan):
            path, n_steps = files[n]
            rec = run_once(k, tag, path, n, n_steps, tel, args.insecure, soak_dir, runs_dir, args.keep_runs)
            doc["runs"].append(rec)
            save()
            sps = rec["steps_per_s"]
            l2f = rec["launch_to_first_step_s"]
            print(f"  [{k + 1:3d}/{len(plan)}] ring-{n:<2d} tel={'on ' if tel else 'off'} "
                  f"{'ok    ' if rec['ok'] else 'FAILED'} exit {rec['exit_code']}  wall {rec['wall_s']:6.1f} s  "
                  + (f"{sps:6.1f} steps/s  " if sps else "")
                  + (f"1st step {l2f:5.1f} s  " if l2f is not None else "")
                  + f"load {rec['loadavg_before'][0]:.2f}"
                  + (f"\n      {rec['failed'][0][:200]}" if not rec["ok"] and rec.get("failed") else ""), flush=True)
        doc["finished"] = True
    finally:
        left = leftovers([tag, str(soak_dir)])
        if left:
            doc["leftovers_at_end"] = left
        if all(r["ok"] for r in doc["runs"]) and not args.keep_runs:
            shutil.rmtree(soak_dir, ignore_errors=True)
        else:  # the failed runs' folders, with the scenario files to run them again
            doc["kept_folder"] = str(soak_dir)
        out = save()
    print_summary(doc)
    print(f"wrote {out}")
    if doc["failures"] or not doc["finished"]:
        raise SystemExit(1)


if __name__ == "__main__":
    common.run_main(main)
