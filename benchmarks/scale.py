"""Large runs on one machine: ``consensus run`` at N = 64, 128, 256, ring and random, exact and complete?

One command, each case a real ``consensus run FILE --allow-large`` (the launcher's defaults: secure,
peers linked to their neighbours, started by fork, telemetry and the monitor on), run one after the
other (never two large runs at once).  Scenarios: ``runtime_steps.scenario_toml`` (the paper's plants
in turn, x0 in the file), ``--steps`` RK4 steps.  Per case:

* the exit code and the verdict's own words (0: every agent done, identical to the reference, the
  recording complete);
* wall time of the command, launch to first step (max over agents, from their results);
* RSS and PSS per agent (median and max, from their results: measured at their end) and the peak RSS
  and PSS of the router and of the monitor (sampled from ``/proc`` while the run goes);
* whether the monitor kept up: its summary's rows against the expected rows;
* the load average before and after.

    python benchmarks/scale.py                          # N = 64, 128, 256; ring, random (~15-30 min)
    python benchmarks/scale.py --ns 256 --topologies ring
    python benchmarks/scale.py --quick                  # N = 16, ring: checks the command works
    python benchmarks/scale.py --start exec --agent-mode client   # the other ways, for comparison
    python benchmarks/scale.py --ns 64,128,256 --topologies ring --variants peer:fork,client:fork,peer:exec
                                        # the ways side by side, interleaved per N (like with like)
    python benchmarks/plot_scaling.py --input benchmarks/results/scale.json   # steps/s and launch against N

Run it alone on the machine: a 256-agent start takes both cores.
"""
from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import consensus_argv, descendants, make_parser, print_table, run_main, write_results  # noqa: E402
from runtime_steps import H, scenario_toml  # noqa: E402

from agent_runtime.system.processes import memory_mb  # noqa: E402


class PeakMemory:
    """Samples the router's and the monitor's RSS/PSS (the launcher's children) while the run goes."""

    def __init__(self, launcher_pid: int, period: float = 1.0) -> None:
        self.pid = launcher_pid
        self.period = period
        self.peak: dict[str, dict[str, float]] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _role(self, pid: int) -> str | None:
        try:
            argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        except OSError:
            return None
        for role in (b"router", b"monitor", b"agent_runtime.cli.fork_server"):
            if role in argv:
                return role.decode().rsplit(".", 1)[-1]
        return None

    def _run(self) -> None:
        while not self._stop.wait(self.period):
            for pid in descendants(self.pid):
                role = self._role(pid)
                if role is None:
                    continue
                rss, pss = memory_mb(pid)
                peak = self.peak.setdefault(role, {"rss_mb": 0.0, "pss_mb": 0.0})
                peak["rss_mb"] = max(peak["rss_mb"], rss or 0.0)
                peak["pss_mb"] = max(peak["pss_mb"], pss or 0.0)

    def stop(self) -> dict[str, dict[str, float]]:
        self._stop.set()
        self._thread.join(timeout=5)
        return self.peak


def _stats(values: list[float]) -> dict[str, float | None]:
    vals = [v for v in values if v is not None]
    return {"median": statistics.median(vals) if vals else None, "max": max(vals) if vals else None}


def parse_variants(text: str) -> list[tuple[str, str, int]]:
    """``peer:fork,client:fork:3`` -> [("peer", "fork", 1), ("client", "fork", 3)]: agent mode, start and sites
    (routers, ``consensus run --sites``) of each variant."""
    out = []
    for item in (x.strip() for x in text.split(",") if x.strip()):
        mode, _, rest = item.partition(":")
        start, _, sites = rest.partition(":")
        if mode not in ("peer", "client") or start not in ("fork", "exec") or not (sites or "1").isdigit():
            raise SystemExit(f"--variants: {item!r} is not MODE:START[:SITES] with MODE peer or client, START fork "
                             "or exec and SITES a number of routers")
        out.append((mode, start, int(sites or 1)))
    if not out:
        raise SystemExit("--variants: no variant given")
    return out


def way(mode: str, start: str, sites: int) -> str:
    return f"{mode}/{start}" + (f"/{sites} sites" if sites > 1 else "")


def run_case(topology: str, n: int, steps: int, args, workdir: Path, agent_mode: str, start: str,
             sites: int = 1, trial: int = 0) -> dict:
    scenario = workdir / f"{topology}-{n}.toml"
    scenario.write_text(scenario_toml(topology, n, t_final=steps * H))
    run_id = f"scale-{topology}-{n}-{agent_mode}-{start}-{sites}-{trial}-{os.getpid()}"
    cmd = consensus_argv() + ["run", str(scenario), "--runs-dir", str(workdir), "--run-id", run_id,
                              "--allow-large", "--barrier-timeout", str(args.barrier_timeout),
                              "--agent-mode", agent_mode, "--start", start, "--sites", str(sites)]
    load_before = os.getloadavg()
    t0 = time.monotonic()
    out_path = workdir / f"{run_id}.out"
    with open(out_path, "wb") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
        mem = PeakMemory(proc.pid)
        try:
            code = proc.wait(timeout=args.timeout)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, 15)
            code = proc.wait()
        peaks = mem.stop()
    wall = time.monotonic() - t0
    folder = workdir / run_id
    results = []
    for i in range(1, n + 1):
        try:
            results.append(json.loads((folder / f"agent-{i}.json").read_text()))
        except (OSError, ValueError):
            pass
    monitor = {}
    try:
        monitor = json.loads((folder / "monitor.json").read_text())
    except (OSError, ValueError):
        pass
    rows = monitor.get("rows") or {}
    text = out_path.read_text(errors="replace")
    verdict = [ln.strip() for ln in text.splitlines() if "in-process reference" in ln or "recording" in ln][:2]
    return {
        "case": f"{topology}-{n}", "topology": topology, "n": n, "agent_mode": agent_mode, "start": start,
        "sites": sites, "way": way(agent_mode, start, sites), "trial": trial,
        "steps": steps, "exit_code": code, "exact_and_complete": code == 0, "wall_s": wall,
        "agents_done": sum(1 for r in results if r.get("status") == "done"),
        # each agent's own steps over its own stepping time; the slowest bounds the run's pace
        "steps_per_s": _stats([r.get("steps_per_second") for r in results]),
        "steps_per_s_min": min((r["steps_per_second"] for r in results if r.get("steps_per_second")), default=None),
        "launch_to_first_step_max_s": _stats([r.get("launch_to_first_step") for r in results])["max"],
        "agent_rss_mb": _stats([r.get("rss_mb") for r in results]),
        "agent_pss_mb": _stats([r.get("pss_mb") for r in results]),
        "peak_mb": peaks,
        "monitor_rows_min": min((int(v) for v in rows.values()), default=0), "monitor_rows_expected": steps + 1,
        "load_before": load_before, "load_after": os.getloadavg(), "verdict": verdict,
        "output": str(out_path),
    }


def per_way(cases: list[dict], variants: list[tuple[str, str, int]]) -> list[dict]:
    """Per case and way: the median and worst trial of the slowest agent's steps/s and of the launch, and the
    steps/s as a ratio to the first way's in the same trial (like with like: same N, same graph, same round)."""
    first = way(*variants[0])
    base = {(c["case"], c["trial"]): c["steps_per_s_min"] for c in cases if c["way"] == first}
    rows = []
    for case in dict.fromkeys(c["case"] for c in cases):
        for v in variants:
            mine = [c for c in cases if c["case"] == case and c["way"] == way(*v)]
            rates = [c["steps_per_s_min"] for c in mine if c["steps_per_s_min"]]
            ratios = [c["steps_per_s_min"] / base[(case, c["trial"])] for c in mine
                      if c["steps_per_s_min"] and base.get((case, c["trial"]))]
            launch = [c["launch_to_first_step_max_s"] for c in mine if c["launch_to_first_step_max_s"] is not None]
            rows.append({"case": case, "way": way(*v), "ok": f"{sum(c['exit_code'] == 0 for c in mine)}/{len(mine)}",
                         "steps/s median": statistics.median(rates) if rates else None,
                         "steps/s worst": min(rates) if rates else None,
                         f"/ {first} median": statistics.median(ratios) if ratios else None,
                         f"/ {first} worst": min(ratios) if ratios else None,
                         "launch s median": statistics.median(launch) if launch else None})
    return rows


def main() -> None:
    p = make_parser(__doc__.split("\n\n")[0])
    p.add_argument("--ns", default="64,128,256", help="agent counts (default 64,128,256)")
    p.add_argument("--topologies", default="ring,random", help="ring, random (default both)")
    p.add_argument("--steps", type=int, default=50, help="RK4 steps per run (default 50)")
    p.add_argument("--agent-mode", default="peer", choices=("peer", "client"))
    p.add_argument("--start", default="fork", choices=("fork", "exec"))
    p.add_argument("--variants", default=None, metavar="MODE:START[:SITES],...",
                   help="several ways in one command, e.g. peer:fork,client:fork,peer:exec or client:fork,"
                        "client:fork:3 (one router against three: `consensus run --sites 3`), one case of each per "
                        "N and topology, in turn; default: --agent-mode:--start")
    p.add_argument("--trials", type=int, default=1, help="rounds of every case, interleaved (default 1)")
    p.add_argument("--barrier-timeout", type=float, default=300.0, help="s (default 300: a 256-agent start)")
    p.add_argument("--timeout", type=float, default=900.0, help="s per case before it is stopped")
    p.add_argument("--keep", type=Path, default=None,
                   help="keep every run folder (logs, results, recording) in this directory, for a look afterwards")
    args = p.parse_args()
    ns = [16] if args.quick else [int(x) for x in args.ns.split(",")]
    topologies = ["ring"] if args.quick else args.topologies.split(",")
    steps = 10 if args.quick else args.steps
    variants = parse_variants(args.variants) if args.variants else [(args.agent_mode, args.start, 1)]
    cases = []
    with tempfile.TemporaryDirectory(prefix="scale-") as tmp:
        if args.keep is not None:
            args.keep.mkdir(parents=True, exist_ok=True)
            tmp = str(args.keep)
        for n in ns:
            for topology in topologies:
                for trial in range(args.trials):  # the ways of one N interleaved, trial by trial
                    for mode, start, sites in variants:
                        name = f"{topology}-{n} {way(mode, start, sites)}"
                        name += f" #{trial + 1}" if args.trials > 1 else ""
                        print(f"{name}: running (load {os.getloadavg()[0]:.1f})", file=sys.stderr, flush=True)
                        case = run_case(topology, n, steps, args, Path(tmp), mode, start, sites, trial)
                        case.pop("output")
                        cases.append(case)
                        print(f"{name}: exit {case['exit_code']}, {case['wall_s']:.1f} s, "
                              f"{case['agents_done']}/{n} done", file=sys.stderr, flush=True)
    rows = [{"case": c["case"], "way": c["way"], "trial": c["trial"] + 1,
             "exit": c["exit_code"],
             "done": f"{c['agents_done']}/{c['n']}", "wall s": round(c["wall_s"], 1),
             "launch s": c["launch_to_first_step_max_s"], "steps/s (min)": c["steps_per_s_min"],
             "RSS MB (med)": c["agent_rss_mb"]["median"], "PSS MB (med)": c["agent_pss_mb"]["median"],
             "router PSS MB": c["peak_mb"].get("router", {}).get("pss_mb"),
             "monitor rows": f"{c['monitor_rows_min']}/{c['monitor_rows_expected']}",
             "load": round(c["load_before"][0], 1)} for c in cases]
    print_table(rows)
    ways = per_way(cases, variants) if len(variants) > 1 else []
    if ways:
        print_table(ways, title="per way: the slowest agent's steps/s over the trials, and against the first way")
    path = write_results("scale_quick" if args.quick else "scale",
                         {"args": {k: v for k, v in vars(args).items() if k != "out"}, "cases": cases,
                          "per_way": ways}, args.out)
    print(f"wrote {path}", file=sys.stderr)
    if not all(c["exit_code"] == 0 for c in cases):
        raise SystemExit(1)


if __name__ == "__main__":
    run_main(main)
