"""The BENCHMARKS.md tables, as Markdown, from a run of ``run_all.py``, with the old figures beside.

    python benchmarks/report.py                                   # results/run_all.json
    python benchmarks/report.py --input benchmarks/results/run_all_quick.json > /tmp/tables.md

The "old" column comes from the files of the earlier runs that stay in benchmarks/results/:
runtime_steps.json (the final full run of 2026-12-12, before secure mode: plain TCP, one trial
per case except the headline cases) and runtime_profile_client.json (CPU per step, paper, client
agents). A figure the old runs did not measure reads "-". Every new figure reads "median (worst
w)" over the trials of this command; a ratio reads "ratio of the medians (paired trials: median,
worst)". A failed case shows as **failed** with its exit codes.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

# --------------------------------------------------------------------------
# the old figures
# --------------------------------------------------------------------------

def _load(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def old_figures(results_dir: Path) -> dict:
    """What the earlier result files say about the same figures (absent ones are left out)."""
    out: dict = {}
    rs = _load(results_dir / "runtime_steps.json")
    if rs:
        out["source"] = f"runtime_steps.json ({rs.get('env', {}).get('timestamp', '?')}, plain TCP)"

        def case(name, tel, mode="default"):
            return next((c for c in rs.get("cases", []) if c["case"] == name and c["telemetry"] == tel
                         and c["agent_mode"] == mode), None)
        for tel, key in ((True, "paper_tel_on"), (False, "paper_tel_off")):
            c = case("paper", tel)
            if c and c["status"] == "ok":
                out[key] = c["steps_per_s"]
        ls = rs.get("lockstep_zenoh") or {}
        for n in (4, 16, 64):
            c = case(f"ring-{n}", False)
            b = ls.get(str(n))
            if c and c["status"] == "ok" and b:
                out[f"vs_bare_{n}"] = c["rounds_per_s"] / b["rounds_per_s"]
            elif c and c["status"] != "ok":
                out[f"vs_bare_{n}"] = "ring-%d telemetry off failed" % n
            if b:
                out[f"bare_cpu_us_{n}"] = 1e6 * b["cpu_s_per_round"] / n  # mean per process
            on = case(f"ring-{n}", True)
            use = c if c and c["status"] == "ok" else on
            if use and use["status"] == "ok" and use.get("launch_to_first_step_max_s") is not None:
                out[f"launch_{n}"] = (use["launch_to_first_step_max_s"],
                                      "telemetry off" if use is c else "telemetry on")
            peer = case(f"ring-{n}", True, "peer")
            if peer and on and peer["status"] == on["status"] == "ok":
                out[f"peer_over_client_ring_{n}"] = peer["steps_per_s"] / on["steps_per_s"]
            if c:
                out[f"ring_{n}_off_status"] = c["status"]
        for v in (rs.get("ratios") or {}).get("vs_helics", []):
            if not v["telemetry"]:
                out[f"vs_helics_{v['n']}"] = v["ratio"]
        refs = rs.get("references") or {}
        for k in ("paper", "ring-16"):
            if k in refs:
                out[f"ref_{k}"] = refs[k]["ref_steps_per_s"]
        c = case("paper", True)
        if c and c["status"] == "ok":
            out["launch_paper"] = (c["launch_to_first_step_max_s"], "telemetry on")
    prof = _load(results_dir / "runtime_profile_client.json")
    if prof:
        run = next((r for r in prof.get("runs", []) if not r.get("profiler")), None)
        if run:
            agents = [v["total"] for k, v in run["cpu_us_per_step"].items() if k != "router"]
            out["paper_cpu_us_per_round_agent"] = common.median(agents) / 4.0
            if "router" in run["cpu_us_per_step"]:
                out["paper_cpu_us_per_round_router"] = run["cpu_us_per_step"]["router"]["total"] / 4.0
    return out


# --------------------------------------------------------------------------
# formatting
# --------------------------------------------------------------------------

def _num(x, digits: int = 3) -> str:
    if x is None:
        return "-"
    if isinstance(x, str):
        return x
    if abs(x) >= 100:
        return f"{x:.0f}"
    if abs(x) >= 10:
        return f"{x:.1f}"
    return f"{x:.{digits - 1}f}" if abs(x) >= 1 else f"{x:.{digits}f}"


def _codes(s: dict) -> str:
    return ", ".join("timeout" if c is None else str(c) for c in s.get("exit_codes") or [])


def fs(s: dict | None, unit: str = "") -> str:
    """A case's metric: median (worst w); failed or missing said so."""
    if not s or s.get("status") == "missing":
        return "not run"
    u = f" {unit}" if unit else ""
    if s.get("median") is None:
        return f"**failed** (exit {_codes(s)})" if s.get("status") == "failed" else "-"
    text = f"{_num(s['median'])}{u} (worst {_num(s['worst'])})"
    if s.get("status") == "failed":
        text = f"**failed** (exit {_codes(s)}); ok trials: {text}"
    return text


def fr(r: dict | None) -> str:
    """A ratio: of the medians (paired trials: median, worst or range)."""
    if not r or r.get("status") == "missing":
        return "not run"
    if r.get("of_medians") is None:
        return "**failed**" if r.get("status") == "failed" else "-"
    if r.get("worst") is not None:
        spread = f"paired {_num(r['paired_median'])}, worst {_num(r['worst'])}"
    else:
        spread = f"paired {_num(r['paired_median'])}, range {_num(r['paired_min'])}-{_num(r['paired_max'])}"
    text = f"**{_num(r['of_medians'])}** ({spread})"
    if r.get("status") == "failed":
        text = f"**failed** ({text} over the ok trials)"
    return text


def _old(old: dict, key: str, fmt=_num) -> str:
    v = old.get(key)
    if v is None:
        return "-"
    if isinstance(v, tuple):
        return f"{_num(v[0])} s ({v[1]})"
    return fmt(v) if not isinstance(v, str) else v


def _table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


# --------------------------------------------------------------------------
# the tables
# --------------------------------------------------------------------------

#: the peers besides HELICS that run_all.py may measure: (name, label, what runs)
PEERS = (("mosaik", "mosaik", "mosaik 3, one time-based simulator process per agent, time-shifted connections"),
         ("dora", "dora", "dora-rs `dora run`, one Python node per agent, backpressure input queues"))


def render(doc: dict, old: dict | None = None) -> str:
    old = old or {}
    f = doc["figures"]
    p = doc["params"]
    env = doc.get("env", {})
    out: list[str] = []
    loads = [t.get("load_start") for t in doc["trials"] if t.get("load_start") is not None]
    foreign = [t.get("foreign_cpu_share") for t in doc["trials"] if t.get("foreign_cpu_share") is not None]
    gates = [t.get("gate") for t in doc["trials"]]
    out.append(
        f"run_all {'(quick) ' if doc.get('quick') else ''}of {env.get('timestamp', '?')}: {p['trials']} interleaved "
        f"trial(s) per case, {len(doc['trials'])} trials in {doc.get('elapsed_s', 0) / 60:.1f} min "
        f"({doc.get('waited_total_s', 0) / 60:.1f} min held for the load); {env.get('cpu_count', '?')} CPUs, "
        f"zenoh {env.get('zenoh_version', '?')}, helics {env.get('helics_version', '-')}, "
        f"mosaik {env.get('mosaik_version', '-')}, dora-rs {env.get('dora_version', '-')}, "
        f"Python {env.get('python', '?')}. 1-minute load at the trials' start: "
        + (f"{min(loads):.2f}-{max(loads):.2f} (median {common.median(loads):.2f}); " if loads else "")
        + f"held until <= {p['load_max']}: {gates.count('ok')} at once, {gates.count('dropped')} after a wait, "
        f"{gates.count('never_dropped')} never dropped within {p['load_wait_s']:.0f} s"
        + (f"; CPU used by other processes during a trial: median {100 * common.median(foreign):.0f} %, "
           f"max {100 * max(foreign):.0f} % of the machine" if foreign else "")
        + (f". Skipped (budget): {len(doc['skipped'])} trials" if doc.get("skipped") else "")
        + ("" if doc.get("finished") else ". **The run did not finish.**"))
    out.append("")
    oldsrc = old.get("source", "none")
    rows = []
    pa = f["paper"]
    rows.append(["paper scenario, steps/s, telemetry on / off", "`consensus run scenarios/paper.toml` "
                 f"({p['paper_steps']} steps, secure default) / `--no-telemetry`",
                 f"{fs(pa['tel_on'])} / {fs(pa['tel_off'])}; on/off {fr(pa['on_over_off'])}",
                 f"{_old(old, 'paper_tel_on')} / {_old(old, 'paper_tel_off')}"])
    for v in f["runtime_vs_bare"]:
        rows.append([f"runtime / bare Zenoh lockstep, rounds/s, ring-{v['n']}, {v['security']}",
                     f"ring, telemetry off, {p['ring_steps'][str(v['n'])]} steps; bare: same rounds, same links "
                     f"(direct), one zenoh thread, {'mutual TLS + ACL' if v['security'] == 'tls' else 'plain TCP'}",
                     f"{fr(v['ratio'])}; runtime {fs(v['runtime'])}, bare {fs(v['bare'])}",
                     _old(old, f"vs_bare_{v['n']}") + (" (plain)" if old.get(f"vs_bare_{v['n']}") else "")])
    for v in f["runtime_vs_helics"]:
        rows.append([f"runtime / HELICS, rounds/s, ring-{v['n']}, runtime {v['security']}",
                     "ring, telemetry off; HELICS zmq core, same rounds",
                     f"{fr(v['ratio'])}; runtime {fs(v['runtime'])}, HELICS {fs(v['helics'])}",
                     _old(old, f"vs_helics_{v['n']}") + (" (plain)" if old.get(f"vs_helics_{v['n']}") else "")])
    for peer, label, how in PEERS:
        for v in f.get(f"runtime_vs_{peer}", []):
            rows.append([f"runtime / {label}, rounds/s, ring-{v['n']}, runtime {v['security']}",
                         f"ring, telemetry off; {how}, same rounds",
                         f"{fr(v['ratio'])}; runtime {fs(v['runtime'])}, {label} {fs(v[peer])}", "-"])
    for v in f["launch_to_first_step"]:
        okey = "launch_paper" if v["case"] == "paper" else f"launch_{v['n']}"
        rows.append([f"launch to first step, {v['case']}",
                     "max over agents of AgentResult.launch_to_first_step; launcher: spawn of `consensus run` to "
                     "the last agent seen stepping",
                     f"agents {fs(v['agents_max_s'], 's')}; launcher {fs(v['launcher_wall_s'], 's')}", _old(old, okey)])
    for v in f["in_process_reference"]:
        fast = v["fast"]
        rows.append([f"in-process reference, steps/s, {v['scenario']}",
                     "`agent_runtime.core.network.simulate` (designs not timed)"
                     + ("; `fast_reference.simulate_fast`" if fast.get("median") else ""),
                     f"{fs(v['reference'])}"
                     + (f"; fast {fs(fast)} = {fs(v['fast_over_reference'])} x" if fast.get("median") else
                        "; fast_reference: not in this revision")
                     + f"; runtime / reference {fr(v['runtime_over_reference'])}",
                     _old(old, f"ref_{v['scenario']}") + (" (1000 steps)" if v["scenario"] != "paper"
                                                          and old.get(f"ref_{v['scenario']}") else "")])
    for c in f["completes"]:
        if c["case"].startswith("ring-16") and "insecure" not in c["case"] or c["case"] == f"ring-{p['ref_n']}":
            rows.append([f"{c['case']} telemetry off completes", "every trial's exit code (0 = every check passed)",
                         f"{'**yes**' if c['status'] == 'ok' else '**no**'}: exit codes {_codes(c)}",
                         _old(old, "ring_16_off_status")])
            break
    for v in f["cpu_per_round"]:
        rows.append([f"CPU per exchange round per agent process, ring-{v['n']}, {v['security']}",
                     "user+sys: AgentResult.cpu_seconds/rounds (median agent) vs the bare workers' own os.times; "
                     "and /proc/<pid>/stat over the stepping",
                     f"runtime {fs(v['runtime_result'], 'us')} vs bare {fs(v['bare_result'], 'us')} = "
                     f"{fr(v['ratio_result'])}; /proc: {fs(v['runtime_proc'], 'us')} vs {fs(v['bare_proc'], 'us')} = "
                     f"{fr(v['ratio_proc'])}",
                     (f"bare {_num(old.get('bare_cpu_us_%d' % v['n']))} us (mean, plain)"
                      if old.get("bare_cpu_us_%d" % v["n"]) else "-")
                     + (f"; paper agents {_num(old['paper_cpu_us_per_round_agent'])} us"
                        if v["n"] == 4 and old.get("paper_cpu_us_per_round_agent") else "")])
    t = f["tls_cost"]
    rows.append(["TLS cost: paper steps/s secure / `--insecure`", "goal: at most 15 % slower (ratio >= 0.85)",
                 f"{fr(t['secure_over_insecure'])}; secure {fs(t['secure'])}, insecure {fs(t['insecure'])}; goal "
                 + {True: "**met**", False: "**not met**", None: "n/a"}[t["met_median"]]
                 + (f" (worst paired trial: {'met' if t['met_worst'] else 'not met'})" if t["met_worst"] is not None
                    else ""), "-"])
    for v in t["rings"]:
        rows.append([f"TLS cost, ring-{v['n']} rounds/s secure / insecure", "runtime; and the bare lockstep",
                     f"runtime {fr(v['runtime'])}; bare {fr(v['bare'])}", "-"])
    for v in f["transport_choices"]:
        extra = f"; vs paper-insecure {fr(v['vs_same_security'])}" if "vs_same_security" in v else ""
        okey = {"paper-peer": "peer_over_client_ring_4"}.get(v["case"])
        rows.append([f"transport: {v['choice']}", f"`{v['case']}` / `{v['vs']}`, steps/s",
                     fr(v["ratio"]) + extra,
                     (f"ring-4 peer/client {_num(old[okey])}, ring-16 {_num(old.get('peer_over_client_ring_16'))} "
                      "(tel on, plain)") if okey and old.get(okey) else "-"])
    out.append(_table(["figure", "definition", "this run: median (worst)", f"old ({oldsrc})"], rows))

    # every case, every trial
    out.append("")
    out.append("Every case (trial values in trial order; load = 1-minute load average at each trial's start):")
    out.append("")
    crow = []
    for key, c in doc["cases"].items():
        if c.get("status") == "missing":
            crow.append([key, "not run", "", "", "", ""])
            continue
        ms = c["metrics"]
        main = next((m for m in ("steps_per_s", "rounds_per_s") if m in ms), None)
        if key == "reference":
            main = next((m for m in ms if m.endswith("ref_steps_per_s")), None)
        vals = " ".join(_num(x) if x is not None else "x" for x in (ms.get(main) or {}).get("values", []))
        crow.append([key, c.get("what") or "", f"{c['trials_ok']}/{c['trials']} ok, exit {_codes(c)}",
                     f"{main}: {fs(stat_of(c, main))}" if main else "-", vals,
                     " ".join(f"{x:.1f}" for x in c["load_start"] if x is not None)
                     + (" (" + ", ".join(g for g in c["gates"] if g and g != "ok") + ")"
                        if any(g not in (None, "ok") for g in c["gates"]) else "")])
    out.append(_table(["case", "what", "trials", "median (worst)", "trials", "load"], crow))
    if doc.get("notes"):
        out.append("")
        out += [f"- note: {n}" for n in doc["notes"]]
    return "\n".join(out)


def stat_of(c: dict, metric: str) -> dict:
    m = c["metrics"].get(metric) or {}
    return {"status": c["status"], "median": m.get("median"), "worst": m.get("worst"), "exit_codes": c["exit_codes"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--input", type=Path, default=common.RESULTS_DIR / "run_all.json")
    ap.add_argument("--old-dir", type=Path, default=common.RESULTS_DIR,
                    help="where the earlier result files are (runtime_steps.json, runtime_profile_client.json)")
    args = ap.parse_args()
    doc = json.loads(args.input.read_text())
    print(render(doc, old_figures(args.old_dir)))


if __name__ == "__main__":
    main()
