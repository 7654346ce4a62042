"""Every figure of BENCHMARKS.md in one command: each one a ratio of cases measured in this command.

    python benchmarks/run_all.py              # full: 3 interleaved trials of every case -> results/run_all.json
    python benchmarks/run_all.py --quick      # smoke: N = 4 only, short runs, 1 trial -> results/run_all_quick.json
    python benchmarks/run_all.py --dry-run    # the plan and its estimated duration; nothing runs
    python benchmarks/report.py               # the BENCHMARKS.md tables (Markdown) from results/run_all.json

Cases (every trial of every case is a fresh set of processes on 127.0.0.1):

  reference          agent_runtime.core.network.simulate on the paper and on ring-16 (designs not
                     timed), and agent_runtime.core.fast_reference.simulate_fast when that module exists
  paper              consensus run scenarios/paper.toml: the defaults (mutual TLS + every node's
                     access control, agents linked directly to their neighbours (--agent-mode peer,
                     the default since issue 19), telemetry on: monitor + .rrd)
  paper-tel-off      ... --no-telemetry
  paper-insecure     ... --insecure (plain TCP)
  paper-peer         ... --insecure --agent-mode peer (direct links without TLS; NOTE: with peers the
                     default, 'paper' itself is peers now: a '--agent-mode client' case is needed for
                     the peer/client comparison)
  paper-express      ... --express
  paper-shm-on/off   ... --zenoh-cfg transport/shared_memory/enabled=true|false (true is zenoh's default)
  ring-N             consensus run ring-N --no-telemetry (secure default), N in --ns (4, 16, 64)
  ring-N-insecure    ... --insecure, N in --insecure-ns (4, 16)
  bare-N-tls         lockstep_zenoh.run_case: the runtime's exchange with no math, same transport
                     (the runtime's default links: a client of one router for the tokens and a peer
                     session linked to the neighbours for the stage values; the runtime's key layout,
                     stage-message-sized payloads, the runtime's secure mode: mutual TLS + the same
                     default-deny policies; one zenoh thread per agent, as the runtime's agents)
  bare-N-plain       ... plain TCP, no policy
  helics-N           lockstep_helics.run_case, ring, N in --helics-ns (4, 16)
  mosaik-N           lockstep_mosaik.run_case: mosaik 3, one simulator process per agent, time-shifted
                     connections, ring, same N (--peers chooses the peers: helics,mosaik,dora)
  dora-N             lockstep_dora.run_case: dora-rs `dora run`, one Python node per agent, ring, same N

The ring scenarios are runtime_steps.scenario_toml("ring", N) with fewer steps as N grows
(1000 at N = 4, 400 at 16, 200 at 64); bare and the peers (HELICS, mosaik, dora) do the same number
of rounds (4 per step); a peer that is not importable is left out with a note.
Trials are interleaved: trial 1 of every case, then trial 2 of every case, and so on. Before each
trial the 1-minute load average is read; above --load-max (1.5) the trial is held until it drops
(the rerun the figures need, without running it at the high load first), for at most --load-wait
seconds, out of a --wait-budget shared equally over the trials (a share not used carries over), and
the record says so ("gate": ok, dropped, or never_dropped with the load it started at). Each trial also records the CPU that processes outside
this benchmark used meanwhile (foreign_cpu_share of the machine; /proc/stat minus our own). Each
case reports the median and the worst trial; a ratio is reported as the ratio of the medians and as
the trials' paired ratios (median and worst). A case whose trial failed (non-zero exit code,
timeout, missing result) makes its figures "failed"; the other trials' numbers stay for the record.

Bounds: every trial has a timeout (runtime_steps.run_bounds and the lockstep scripts' own),
--budget caps the whole command (the remaining trials are skipped and listed), and after each
runtime trial every process still carrying its run id is killed by pid. The JSON is rewritten
after every trial, so a stopped run keeps what it measured.
"""

from __future__ import annotations

import os
import re
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402
import runtime_steps  # noqa: E402

NAME = "run_all"
ROOT = common.BENCH_DIR.parent
SHM_KEY = "transport/shared_memory/enabled"

# the figures' cases, in the order of one trial round (N-dependent ones are added per N)
PAPER_CASES = [
    ("paper", "defaults: secure (mutual TLS + ACL), clients of the router, telemetry on", ()),
    ("paper-tel-off", "--no-telemetry", ()),
    ("paper-insecure", "--insecure (plain TCP)", ("--insecure",)),
    ("paper-peer", "--insecure --agent-mode peer", ("--insecure", "--agent-mode", "peer")),
    ("paper-express", "--express", ("--express",)),
    ("paper-shm-on", f"--zenoh-cfg {SHM_KEY}=true (zenoh's default)", ("--zenoh-cfg", f"{SHM_KEY}=true")),
    ("paper-shm-off", f"--zenoh-cfg {SHM_KEY}=false", ("--zenoh-cfg", f"{SHM_KEY}=false")),
]


#: the peers' lockstep cases (kind = key prefix = the --peers name): what each runs
PEER_WHAT = {
    "helics": "HELICS lockstep, ring-{n} (zmq core, helics_broker)",
    "mosaik": "mosaik lockstep, ring-{n} (time-based simulators, time-shifted connections)",
    "dora": "dora lockstep, ring-{n} (dora run, Python nodes, backpressure input queues)",
}
PEER_AVAILABLE = {"helics": runtime_steps.helics_available, "mosaik": runtime_steps.mosaik_available,
                  "dora": runtime_steps.dora_available}


def ring_steps(n: int, quick: bool, length: float = 1.0) -> int:
    """RK4 steps of ring-N: fewer as N grows (start-up, not stepping, dominates a big run's wall time).

    ``length`` scales them (and the bare and peer rounds, which follow): on a fast hour of the machine a
    ring-4 trial of 1000 steps steps for under a second, and a longer one averages more of the noise.
    """
    if quick:
        return max(1, round(200 * length))
    return max(1, round(length * min(1000, max(200, 6400 // n))))


# --------------------------------------------------------------------------
# the plan
# --------------------------------------------------------------------------

def build_plan(args) -> list[dict]:
    """One trial round: every case once, in order (paired cases next to each other)."""
    plan: list[dict] = [{"key": "reference", "kind": "reference", "n": None,
                         "what": "in-process reference: " + ", ".join(["paper", f"ring-{args.ref_n}"])}]
    for key, what, extra in PAPER_CASES:
        extra = tuple(a for a in extra if a not in ("--agent-mode", "peer"))
        plan.append({"key": key, "kind": "runtime", "n": 4, "scenario": "paper", "what": what,
                     "telemetry": key != "paper-tel-off", "mode": "peer" if key == "paper-peer" else "default",
                     "extra": list(extra) + (["--t-final", repr(args.paper_t_final)] if args.paper_t_final else []),
                     "n_steps": args.paper_steps, "sample_cpu": True})
    for n in args.ns:
        steps = ring_steps(n, args.quick, args.length)
        plan.append({"key": f"ring-{n}", "kind": "runtime", "n": n, "scenario": f"ring-{n}", "telemetry": False,
                     "mode": "default", "extra": [], "n_steps": steps, "sample_cpu": True,
                     "what": f"consensus run ring-{n} --no-telemetry ({steps} steps, secure)"})
        # the bare lockstep runs twice the runtime's rounds: about 5x faster, it needs them for a /proc window
        plan.append({"key": f"bare-{n}-tls", "kind": "bare", "n": n, "secure": True, "rounds": 8 * steps,
                     "what": f"bare Zenoh lockstep, ring-{n}, direct links, mutual TLS + ACL, one zenoh thread"})
        if n in args.insecure_ns:
            plan.append({"key": f"ring-{n}-insecure", "kind": "runtime", "n": n, "scenario": f"ring-{n}",
                         "telemetry": False, "mode": "default", "extra": ["--insecure"], "n_steps": steps,
                         "sample_cpu": True, "what": f"consensus run ring-{n} --no-telemetry --insecure"})
        plan.append({"key": f"bare-{n}-plain", "kind": "bare", "n": n, "secure": False, "rounds": 8 * steps,
                     "what": f"bare Zenoh lockstep, ring-{n}, direct links, plain TCP, one zenoh thread"})
        if n in args.helics_ns:
            for peer in args.peers:
                plan.append({"key": f"{peer}-{n}", "kind": peer, "n": n, "rounds": 4 * steps,
                             "what": PEER_WHAT[peer].format(n=n)})
    if args.only:
        keep = args.only
        plan = [c for c in plan if any(c["key"] == k or c["key"].startswith(k.rstrip("*")) and k.endswith("*")
                                       for k in keep)]
    return plan


def estimate_trial_s(case: dict) -> float:
    """A rough model of one trial's wall time on this machine (from the earlier full runs):
    start-up about 1 s per agent process, a pace of about 1000/N RK4 steps/s."""
    n = case.get("n") or 4
    if case["kind"] == "runtime":
        return 5.0 + 1.05 * n + case["n_steps"] * n / 1000.0 + 0.05 * n
    if case["kind"] == "bare":
        rate = {4: 1170.0, 16: 830.0, 64: 120.0}.get(n, 4800.0 / n)
        return 2.0 + (0.3 if case["secure"] else 0.1) * n + case["rounds"] / rate
    if case["kind"] == "helics":
        return 3.0 + 0.3 * n + case["rounds"] / (1600.0 / n)
    if case["kind"] == "mosaik":  # N = 4 and 16 --quick runs of 2026-12-22 on an idle machine
        return 2.0 + 0.1 * n + case["rounds"] / (2400.0 / n)
    if case["kind"] == "dora":
        return 2.0 + 0.1 * n + case["rounds"] / (5800.0 / n)
    return 8.0  # reference: imports + designs + the simulations


# --------------------------------------------------------------------------
# running one trial of one case
# --------------------------------------------------------------------------

def _median(xs):
    xs = [x for x in xs if x is not None]
    return common.median(xs) if xs else None


def run_trial(case: dict, trial: int, ctx: dict) -> dict:
    """One trial of one case: {"ok", "status", "exit_code", "m": {metric: value}, "raw": ...}."""
    kind = case["kind"]
    rec: dict = {"case": case["key"], "trial": trial, "kind": kind}
    if kind == "runtime":
        run_id = f"{ctx['tag']}-t{trial}-{case['key']}"
        row = runtime_steps.run_runtime(ctx["files"][case["scenario"]], run_id, case["n"], case["n_steps"],
                                        case["telemetry"], case["mode"], ctx["runs_dir"],
                                        extra_args=tuple(case["extra"]), check=ctx["check"],
                                        sample_cpu=case["sample_cpu"])
        rec["exit_code"] = row.get("exit_code")
        rec["ok"] = row["status"] == "ok" and row.get("exit_code") == 0
        rec["status"] = "ok" if rec["ok"] else "failed"
        m = {}
        if row["status"] == "ok":
            cpr = row.get("cpu_s_per_round_per_agent") or []
            proc = (row.get("cpu_proc") or {}).get("per_agent_s_per_round") or []
            m = {"steps_per_s": row["steps_per_s"], "rounds_per_s": row["rounds_per_s"],
                 "launch_to_first_step_max_s": row.get("launch_to_first_step_max_s"),
                 "launch_wall_to_stepping_s": row.get("launch_wall_to_stepping_s"),
                 "rss_mb_max": row.get("rss_mb_max"), "wall_s": row["wall_s"],
                 "cpu_us_per_round_agent_median": 1e6 * _median(cpr) if cpr else None,
                 "cpu_us_per_round_agent_max": 1e6 * max(cpr) if cpr else None,
                 "cpu_proc_us_per_round_agent_median": (1e6 * _median(proc) if _median(proc) is not None
                                                         else None),
                 "cpu_proc_us_per_round_agent_max": (1e6 * max(x for x in proc if x is not None)
                                                      if any(x is not None for x in proc) else None),
                 "cpu_proc_us_per_round_launcher": (1e6 * row["cpu_proc"]["launcher_s_per_round"]
                                                    if (row.get("cpu_proc") or {}).get("launcher_s_per_round")
                                                    else None)}
        rec["m"] = {k: v for k, v in m.items() if v is not None}
        rec["raw"] = {k: v for k, v in row.items() if k not in ("argv",)}
        rec["argv"] = row.get("argv")
        return rec

    try:
        if kind == "bare":
            import lockstep_zenoh
            row = lockstep_zenoh.run_case(case["n"], "ring", "direct", case["rounds"], False, 2, 1, None,
                                          secure=case["secure"], payload=ctx["message_bytes"], sample_cpu=True,
                                          zenoh_runtime=lockstep_zenoh.agent_zenoh_runtime())
            self_cpu = row["cpu_s_per_round_per_agent"]
            proc = (row.get("cpu_proc") or {}).get("per_agent_s_per_round") or []
            procv = [x for x in proc if x is not None]
            m = {"rounds_per_s": row["rounds_per_s_per_agent"]["min"], "rounds_per_s_window": row["rounds_per_s"],
                 "steps_per_s": row["rounds_per_s_per_agent"]["min"] / 4.0,
                 "startup_s": row["startup_s_max"],
                 "cpu_us_per_round_agent_median": 1e6 * _median(self_cpu),
                 "cpu_us_per_round_agent_max": 1e6 * max(self_cpu),
                 "cpu_proc_us_per_round_agent_median": 1e6 * _median(procv) if procv else None,
                 "cpu_proc_us_per_round_agent_max": 1e6 * max(procv) if procv else None,
                 "cpu_proc_us_per_round_router": (1e6 * row["cpu_proc"]["router_s_per_round"]
                                                  if (row.get("cpu_proc") or {}).get("router_s_per_round")
                                                  else None)}
        elif kind in PEER_WHAT:  # helics, mosaik, dora: the same run_case signature and keys
            import importlib
            row = importlib.import_module(f"lockstep_{kind}").run_case(case["n"], "ring", case["rounds"], 2, 1, None)
            m = {"rounds_per_s": row["rounds_per_s_per_agent"]["min"], "rounds_per_s_window": row["rounds_per_s"],
                 "steps_per_s": row["rounds_per_s_per_agent"]["min"] / 4.0, "startup_s": row["startup_s_max"],
                 "cpu_us_per_round_agent_mean": 1e6 * row["cpu_s_per_round_federates"] / case["n"]}
            for key in ("scheduler", "daemon"):  # mosaik's scheduler process, dora's `dora run` process
                if row.get(f"cpu_s_per_round_{key}") is not None:
                    m[f"cpu_proc_us_per_round_{key}"] = 1e6 * row[f"cpu_s_per_round_{key}"]
        else:  # reference
            refs = runtime_steps.run_references({k: ctx["ref_files"][k] for k in ctx["ref_keys"]}, ctx["tag"], 1,
                                                timeout=60 + 4.0 * sum(ctx["files_n"][k] for k in ctx["ref_keys"]))
            row = {"references": refs}
            m = {}
            for k, r in refs.items():
                m[f"{k}:ref_steps_per_s"] = r["ref_steps_per_s"]
                if r.get("fast_steps_per_s"):
                    m[f"{k}:fast_steps_per_s"] = r["fast_steps_per_s"]
                    m[f"{k}:fast_over_ref"] = r["fast_steps_per_s"] / r["ref_steps_per_s"]
                ctx["message_bytes"] = r["stage_message_bytes"]  # the bare lockstep pads to this size
        rec.update({"ok": True, "status": "ok", "exit_code": 0, "m": {k: v for k, v in m.items() if v is not None},
                    "raw": row})
    except common.WorkerError as e:
        rec.update({"ok": False, "status": "failed", "exit_code": None, "m": {}, "error": str(e)[-3000:]})
    return rec


# --------------------------------------------------------------------------
# summaries and figures
# --------------------------------------------------------------------------

HIGHER_IS_WORSE = ("cpu", "launch", "startup", "wall", "rss")


def _worse_is_higher(metric: str) -> bool:
    return any(w in metric for w in HIGHER_IS_WORSE)


def summarize_cases(trials: list[dict], plan: list[dict]) -> dict:
    """Per case: status, exit codes, and per metric the values in trial order, the median and the worst."""
    out = {}
    for case in plan:
        ts = sorted((t for t in trials if t["case"] == case["key"]), key=lambda t: t["trial"])
        if not ts:
            out[case["key"]] = {"status": "missing", "trials": 0}
            continue
        metrics = sorted({k for t in ts for k in t["m"]})
        ms = {}
        for k in metrics:
            vals = [t["m"].get(k) if t["ok"] else None for t in ts]
            good = [v for v in vals if v is not None]
            ms[k] = {"values": vals, "median": common.median(good) if good else None,
                     "worst": (max(good) if _worse_is_higher(k) else min(good)) if good else None,
                     "best": (min(good) if _worse_is_higher(k) else max(good)) if good else None}
        out[case["key"]] = {
            "status": "ok" if all(t["ok"] for t in ts) else "failed",
            "what": case.get("what"), "trials": len(ts), "trials_ok": sum(t["ok"] for t in ts),
            "exit_codes": [t.get("exit_code") for t in ts],
            "load_start": [t.get("load_start") for t in ts], "gates": [t.get("gate") for t in ts],
            "foreign_cpu_share": [t.get("foreign_cpu_share") for t in ts],
            "errors": [t.get("error") or (t.get("raw") or {}).get("error") for t in ts if not t["ok"]],
            "metrics": ms,
        }
    return out


def stat(cases: dict, key: str, metric: str) -> dict:
    """One case's metric: median, worst, the trials' values and the case's status."""
    c = cases.get(key)
    if not c or c.get("status") == "missing":
        return {"case": key, "metric": metric, "status": "missing"}
    m = c["metrics"].get(metric) or {}
    return {"case": key, "metric": metric, "status": c["status"], "median": m.get("median"),
            "worst": m.get("worst"), "values": m.get("values", []), "exit_codes": c["exit_codes"]}


def ratio(cases: dict, num: str, den: str, metric: str, better: str | None = "higher",
          metric_den: str | None = None) -> dict:
    """num/den of a metric: the ratio of the medians, and the trials' paired ratios (trial k of num over
    trial k of den: measured next to each other) with their median and the worst (by ``better``)."""
    a, b = stat(cases, num, metric), stat(cases, den, metric_den or metric)
    out = {"num": num, "den": den, "metric": metric, "better": better}
    if "missing" in (a["status"], b["status"]):
        out["status"] = "missing"
        return out
    out["status"] = "ok" if a["status"] == b["status"] == "ok" else "failed"
    out["of_medians"] = a["median"] / b["median"] if a.get("median") and b.get("median") else None
    paired = [x / y if x is not None and y else None for x, y in zip(a["values"], b["values"])]
    good = [p for p in paired if p is not None]
    out["paired"] = paired
    out["paired_median"] = common.median(good) if good else None
    out["paired_min"] = min(good) if good else None
    out["paired_max"] = max(good) if good else None
    out["worst"] = (out["paired_min"] if better == "higher" else out["paired_max"] if better == "lower" else None)
    return out


def figures(cases: dict, args_doc: dict) -> dict:
    ns, insecure_ns, helics_ns = args_doc["ns"], args_doc["insecure_ns"], args_doc["helics_ns"]
    f: dict = {}
    f["paper"] = {"tel_on": stat(cases, "paper", "steps_per_s"), "tel_off": stat(cases, "paper-tel-off", "steps_per_s"),
                  "on_over_off": ratio(cases, "paper", "paper-tel-off", "steps_per_s")}
    peers = args_doc.get("peers", ["helics"])
    vs_bare, cpu = [], []
    vs_peer: dict[str, list] = {peer: [] for peer in PEER_WHAT}
    for n in ns:
        for sec, rkey, bkey in (("tls", f"ring-{n}", f"bare-{n}-tls"), ("plain", f"ring-{n}-insecure", f"bare-{n}-plain")):
            if sec == "plain" and n not in insecure_ns:
                continue
            vs_bare.append({"n": n, "security": sec, "runtime": stat(cases, rkey, "rounds_per_s"),
                            "bare": stat(cases, bkey, "rounds_per_s"),
                            "ratio": ratio(cases, rkey, bkey, "rounds_per_s")})
            row = {"n": n, "security": sec}
            for src, metric in (("result", "cpu_us_per_round_agent_median"),
                                ("proc", "cpu_proc_us_per_round_agent_median")):
                row[f"runtime_{src}"] = stat(cases, rkey, metric)
                row[f"bare_{src}"] = stat(cases, bkey, metric)
                row[f"ratio_{src}"] = ratio(cases, rkey, bkey, metric, better="lower")
            row["runtime_result_max_agent"] = stat(cases, rkey, "cpu_us_per_round_agent_max")
            row["bare_result_max_agent"] = stat(cases, bkey, "cpu_us_per_round_agent_max")
            row["runtime_launcher_proc"] = stat(cases, rkey, "cpu_proc_us_per_round_launcher")
            row["bare_router_proc"] = stat(cases, bkey, "cpu_proc_us_per_round_router")
            cpu.append(row)
            if n in helics_ns:
                for peer in peers:
                    vs_peer[peer].append({"n": n, "security": sec, "runtime": stat(cases, rkey, "rounds_per_s"),
                                          peer: stat(cases, f"{peer}-{n}", "rounds_per_s"),
                                          "ratio": ratio(cases, rkey, f"{peer}-{n}", "rounds_per_s")})
    f["runtime_vs_bare"], f["cpu_per_round"] = vs_bare, cpu
    for peer in PEER_WHAT:  # runtime_vs_helics always (report.py reads it), the others when asked for
        if peer == "helics" or peer in peers:
            f[f"runtime_vs_{peer}"] = vs_peer[peer]
    f["launch_to_first_step"] = [
        {"n": n, "case": f"ring-{n}", "agents_max_s": stat(cases, f"ring-{n}", "launch_to_first_step_max_s"),
         "launcher_wall_s": stat(cases, f"ring-{n}", "launch_wall_to_stepping_s")} for n in ns]
    f["launch_to_first_step"].insert(0, {"n": 4, "case": "paper",
                                         "agents_max_s": stat(cases, "paper", "launch_to_first_step_max_s"),
                                         "launcher_wall_s": stat(cases, "paper", "launch_wall_to_stepping_s")})
    refs = []
    for key, rcase in (("paper", "paper"), (f"ring-{args_doc['ref_n']}", f"ring-{args_doc['ref_n']}")):
        refs.append({"scenario": key, "reference": stat(cases, "reference", f"{key}:ref_steps_per_s"),
                     "fast": stat(cases, "reference", f"{key}:fast_steps_per_s"),
                     "fast_over_reference": stat(cases, "reference", f"{key}:fast_over_ref"),
                     "runtime_case": rcase, "runtime": stat(cases, rcase, "steps_per_s"),
                     "runtime_over_reference": ratio(cases, rcase, "reference", "steps_per_s",
                                                     metric_den=f"{key}:ref_steps_per_s")})
    f["in_process_reference"] = refs
    f["completes"] = [{"case": k, "what": c.get("what"), "status": c["status"], "exit_codes": c.get("exit_codes"),
                       "trials": c.get("trials"), "trials_ok": c.get("trials_ok")} for k, c in cases.items()]
    tls = ratio(cases, "paper", "paper-insecure", "steps_per_s")
    f["tls_cost"] = {"secure": stat(cases, "paper", "steps_per_s"), "insecure": stat(cases, "paper-insecure", "steps_per_s"),
                     "secure_over_insecure": tls, "goal_min_ratio": 0.85,
                     "met_median": (tls.get("of_medians") or 0) >= 0.85 if tls["status"] == "ok" else None,
                     "met_worst": (tls.get("worst") or 0) >= 0.85 if tls["status"] == "ok" else None,
                     "rings": [{"n": n, "runtime": ratio(cases, f"ring-{n}", f"ring-{n}-insecure", "rounds_per_s"),
                                "bare": ratio(cases, f"bare-{n}-tls", f"bare-{n}-plain", "rounds_per_s")}
                               for n in ns if n in insecure_ns]}
    f["transport_choices"] = [
        {"choice": "peers instead of clients of the router", "case": "paper-peer", "vs": "paper",
         "ratio": ratio(cases, "paper-peer", "paper", "steps_per_s", better=None),
         "vs_same_security": ratio(cases, "paper-peer", "paper-insecure", "steps_per_s", better=None),
         "note": "peer mode needs --insecure: vs_same_security compares with paper-insecure"},
        {"choice": "express on", "case": "paper-express", "vs": "paper",
         "ratio": ratio(cases, "paper-express", "paper", "steps_per_s", better=None)},
        {"choice": "plain TCP instead of TLS", "case": "paper-insecure", "vs": "paper",
         "ratio": ratio(cases, "paper-insecure", "paper", "steps_per_s", better=None)},
        {"choice": "shared memory on (zenoh's default, set explicitly)", "case": "paper-shm-on", "vs": "paper",
         "ratio": ratio(cases, "paper-shm-on", "paper", "steps_per_s", better=None),
         "note": "the same configuration as the default: its spread is the noise of the other ratios"},
        {"choice": "shared memory off", "case": "paper-shm-off", "vs": "paper",
         "ratio": ratio(cases, "paper-shm-off", "paper", "steps_per_s", better=None)},
    ]
    return f


# --------------------------------------------------------------------------
# main
# --------------------------------------------------------------------------

def _ints(text: str) -> list[int]:
    return [int(x) for x in text.split(",") if x.strip()]


def parse_args():
    p = common.make_parser(__doc__.split("\n\n")[0])
    p.add_argument("--trials", type=int, default=None, help="interleaved trials per case (default 3; quick 1)")
    p.add_argument("--ns", type=_ints, default=None, help="ring sizes (default 4,16,64; quick 4)")
    p.add_argument("--insecure-ns", type=_ints, default=None,
                   help="ring sizes also run with --insecure (default 4,16; quick 4)")
    p.add_argument("--helics-ns", "--peer-ns", dest="helics_ns", type=_ints, default=None,
                   help="ring sizes run with the peers (HELICS, mosaik, dora; default 4,16; quick 4)")
    p.add_argument("--peers", default=",".join(PEER_WHAT),
                   help=f"comma-separated peers, of {','.join(PEER_WHAT)} (default all; '' for none)")
    p.add_argument("--ref-n", type=int, default=None,
                   help="the ring of the in-process reference besides the paper (default 16; quick 4; must be in --ns)")
    p.add_argument("--paper-t-final", type=float, default=None,
                   help="--t-final of the paper cases (default: the file's 30 = 3000 steps; quick 3)")
    p.add_argument("--length", type=float, default=1.0,
                   help="scale the ring cases' RK4 steps, and the bare and peer rounds with them (default 1: "
                        "ring-4 1000 steps; 3 suits a fast hour, when a trial otherwise steps for under a second)")
    p.add_argument("--load-max", type=float, default=1.5, help="hold a trial while the 1-minute load is above this")
    p.add_argument("--load-wait", type=float, default=None,
                   help="seconds a trial is held at most (default 90; quick 10)")
    p.add_argument("--wait-budget", type=float, default=None,
                   help="seconds of holding in all, shared out equally over the trials (a share not used is "
                        "carried over to the next trial); default 1200; quick 60")
    p.add_argument("--budget", type=float, default=None,
                   help="seconds for the whole command; the remaining trials are then skipped (default 4200; quick 900)")
    p.add_argument("--check", action="store_true",
                   help="keep the launcher's in-process reference check (default: --no-check; it runs after the "
                        "agents and does not change steps/s, but costs a design of the whole network per run)")
    p.add_argument("--only", default=None, help="comma-separated case keys (a trailing * matches a prefix), "
                                                 "e.g. paper,ring-4*  (development)")
    p.add_argument("--plot", type=Path, default=None, help="the scaling plot (default results/scaling.png; "
                                                          "quick results/scaling_quick.png)")
    p.add_argument("--no-plot", action="store_true")
    p.add_argument("--dry-run", action="store_true", help="print the plan and the estimated duration; run nothing")
    args = p.parse_args()
    q = args.quick
    args.trials = args.trials or (1 if q else 3)
    args.ns = args.ns or ([4] if q else [4, 16, 64])
    args.insecure_ns = args.insecure_ns if args.insecure_ns is not None else ([4] if q else [4, 16])
    args.helics_ns = args.helics_ns if args.helics_ns is not None else ([4] if q else [4, 16])
    args.peers = [x for x in args.peers.split(",") if x]
    if any(x not in PEER_WHAT for x in args.peers):
        p.error(f"--peers: choose from {','.join(PEER_WHAT)}")
    args.ref_n = args.ref_n or (16 if 16 in args.ns else min(args.ns, key=lambda n: abs(n - 16)))
    if args.ref_n not in args.ns:
        p.error(f"--ref-n {args.ref_n} must be one of --ns {args.ns}")
    if args.paper_t_final is None and q:
        args.paper_t_final = 3.0
    if not args.length > 0:
        p.error(f"--length must be a positive factor, got {args.length}")
    args.paper_steps = round((args.paper_t_final or 30.0) / 0.01)
    args.load_wait = args.load_wait if args.load_wait is not None else (10.0 if q else 90.0)
    args.wait_budget = args.wait_budget if args.wait_budget is not None else (60.0 if q else 1200.0)
    args.budget = args.budget or (900.0 if q else 4200.0)
    args.only = [x for x in args.only.split(",") if x] if args.only else None
    if args.out is None:
        args.out = common.RESULTS_DIR / ("run_all_quick.json" if q else "run_all.json")
    if args.plot is None:
        args.plot = common.RESULTS_DIR / ("scaling_quick.png" if q else "scaling.png")
    return args


def main() -> None:
    args = parse_args()
    runtime_steps.MODES.update(runtime_steps.runtime_modes())
    plan = build_plan(args)
    peer_notes = {peer: PEER_AVAILABLE[peer]() for peer in args.peers}  # a note = not importable: left out
    plan = [c for c in plan if not peer_notes.get(c["kind"])]
    helics_note = "; ".join(note for note in peer_notes.values() if note)
    est_run = args.trials * sum(estimate_trial_s(c) for c in plan)
    n_trials = args.trials * len(plan)
    print(f"run_all ({'quick' if args.quick else 'full'}): {len(plan)} cases x {args.trials} interleaved trials = "
          f"{n_trials} trials; estimated {est_run / 60:.0f} min of running, plus at most "
          f"{args.wait_budget / 60:.0f} min held for the load (> {args.load_max} holds a trial up to "
          f"{args.load_wait:.0f} s); budget {args.budget / 60:.0f} min; load now {os.getloadavg()[0]:.2f} on "
          f"{os.cpu_count()} CPUs" + (f"; {helics_note}" if helics_note else ""), flush=True)
    for c in plan:
        print(f"  {c['key']:18s} {estimate_trial_s(c):6.0f} s/trial  {c.get('what', '')}", flush=True)
    if args.dry_run:
        return

    t_begin = time.monotonic()
    tag = f"ra{os.getpid()}x{int(time.time()) % 100000}"
    tmp = Path(tempfile.mkdtemp(prefix="run-all-"))
    scen_dir, runs_dir = tmp / "scenarios", tmp / "runs"
    scen_dir.mkdir()
    runs_dir.mkdir()
    files: dict[str, Path] = {"paper": runtime_steps.PAPER}
    files_n: dict[str, int] = {"paper": 4}
    for n in args.ns:
        f = scen_dir / f"ring-{n}.toml"
        f.write_text(runtime_steps.scenario_toml("ring", n, ring_steps(n, args.quick, args.length) * runtime_steps.H))
        files[f"ring-{n}"], files_n[f"ring-{n}"] = f, n
    ref_files = dict(files)
    if args.paper_t_final:  # the paper cases run scenarios/paper.toml --t-final T: the reference simulates the same
        text, count = re.subn(r"(?m)^t_final\s*=.*$", f"t_final = {args.paper_t_final!r}",
                              runtime_steps.PAPER.read_text())
        if count != 1:
            raise SystemExit(f"cannot set t_final in a copy of {runtime_steps.PAPER}: {count} t_final lines")
        ref_files["paper"] = scen_dir / "paper.toml"
        ref_files["paper"].write_text(text)
    ctx = {"tag": tag, "files": files, "ref_files": ref_files, "files_n": files_n, "runs_dir": runs_dir,
           "check": args.check, "message_bytes": 95, "ref_keys": ["paper", f"ring-{args.ref_n}"]}
    params = {"trials": args.trials, "ns": args.ns, "insecure_ns": args.insecure_ns, "helics_ns": args.helics_ns,
              "peers": args.peers,
              "ref_n": args.ref_n, "paper_steps": args.paper_steps, "paper_t_final": args.paper_t_final,
              "ring_steps": {str(n): ring_steps(n, args.quick, args.length) for n in args.ns},
              "length": args.length, "load_max": args.load_max,
              "load_wait_s": args.load_wait, "wait_budget_s": args.wait_budget, "budget_s": args.budget,
              "check": args.check, "h": runtime_steps.H, "scenario_generator": "runtime_steps.scenario_toml('ring', N)"}
    doc: dict = {"env": common.env_info(), "quick": args.quick, "params": params, "plan": plan, "notes": [],
                 "skipped": [], "trials": [], "finished": False, "estimate_s": est_run}
    doc["notes"] += [note for note in peer_notes.values() if note]
    waited_total = 0.0
    bank = 0.0  # seconds of holding this trial may use: an equal share per trial, unused shares carried over

    def save() -> Path:
        doc["cases"] = summarize_cases(doc["trials"], plan)
        doc["figures"] = figures(doc["cases"], params)
        doc["elapsed_s"] = time.monotonic() - t_begin
        doc["waited_total_s"] = waited_total
        return common.write_results(NAME, doc, args.out)

    try:
        for trial in range(args.trials):
            for case in plan:
                label = f"[{trial + 1}/{args.trials}] {case['key']}"
                if time.monotonic() - t_begin > args.budget:
                    doc["skipped"].append({"case": case["key"], "trial": trial})
                    print(f"  {label:28s} SKIPPED (budget {args.budget:.0f} s passed)", flush=True)
                    continue
                bank += args.wait_budget / n_trials
                gate = common.wait_for_load(args.load_max, max(0.0, min(args.load_wait, bank)))
                bank -= gate["waited_s"]
                waited_total += gate["waited_s"]
                before = common.MachineCpu()
                me0 = os.times()
                t0 = time.monotonic()
                rec = run_trial(case, trial, ctx)
                rec["case_wall_s"] = time.monotonic() - t0
                me1 = os.times()
                rec["driver_cpu_s"] = (me1.user - me0.user) + (me1.system - me0.system)  # our sampling's own cost
                rec.update(gate)
                rec.update(before.foreign(common.MachineCpu()))
                rec["load_end"] = os.getloadavg()[0]
                doc["trials"].append(rec)
                save()
                head = (f"  {label:28s} {'ok    ' if rec['ok'] else 'FAILED'} exit {rec.get('exit_code')}  "
                        f"{rec['case_wall_s']:6.1f} s  load {gate['load_first']:.2f}"
                        + (f" -> {gate['load_start']:.2f} after {gate['waited_s']:.0f} s ({gate['gate']})"
                           if gate["gate"] != "ok" else "")
                        + (f"  foreign cpu {100 * rec['foreign_cpu_share']:.0f}%"
                           if rec.get("foreign_cpu_share") is not None else ""))
                m = rec["m"]
                what = ""
                if "steps_per_s" in m and case["kind"] == "runtime":
                    what = f"  {m['steps_per_s']:.1f} steps/s"
                elif "rounds_per_s" in m:
                    what = f"  {m['rounds_per_s']:.0f} rounds/s"
                elif case["kind"] == "reference":
                    what = "  " + ", ".join(f"{k.split(':')[0]} {v:.0f}" for k, v in m.items()
                                            if k.endswith("ref_steps_per_s")) + " steps/s in process"
                if "cpu_us_per_round_agent_median" in m:
                    what += f"  cpu {m['cpu_us_per_round_agent_median']:.0f} us/round/agent"
                if not rec["ok"]:
                    err = rec.get("error") or (rec.get("raw") or {}).get("error") or ""
                    what += "  " + (err.strip().splitlines() or [""])[0][:160]
                print(head + what, flush=True)
        doc["finished"] = True
    finally:
        left = common.reap_leftovers(tag) + common.reap_leftovers(str(tmp))
        if left:
            doc["notes"].append(f"killed leftover processes {left}")
        shutil.rmtree(tmp, ignore_errors=True)
        path = save()
    print(f"\nwrote {path}  ({doc['elapsed_s'] / 60:.1f} min, {waited_total / 60:.1f} min of it held for the load)")
    import report
    print()
    print(report.render(doc, old=report.old_figures(common.RESULTS_DIR)))
    if not args.no_plot:
        try:
            import plot_scaling
            print(f"wrote {plot_scaling.plot_run_all(doc, args.plot)}")
        except Exception as exc:  # the numbers are written; a plot failure must not hide them
            print(f"plot failed: {type(exc).__name__}: {exc}")
    if not doc["finished"] or any(c["status"] != "ok" for c in doc["cases"].values()):
        raise SystemExit(1)


if __name__ == "__main__":
    common.run_main(main)
