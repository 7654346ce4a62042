"""Plot RK4 steps/s against N (log-log), from a run of run_all.py or of runtime_steps.py.

From ``benchmarks/results/run_all.json`` (the default; ``plot_run_all``): the runtime
(``consensus run`` ring-N, telemetry off; secure, the default, and ``--insecure``), the bare Zenoh
lockstep with the same transport (mutual TLS + ACL, and plain TCP) and the HELICS lockstep, all
as RK4 steps/s (rounds/s / 4) on the same axes; each point is the median of the trials, the bar
spans the worst to the best trial. The in-process reference and the paper scenario are marked.
Output: ``results/scaling.png``.

From ``benchmarks/results/runtime_steps.json`` (the earlier format): the runtime on rings and
random balanced digraphs with telemetry on and off, the pure Zenoh lockstep and the HELICS lockstep
(rounds/s / 4, the same ring), the in-process reference, the Zenoh latency ceiling 1 / (4 x
one-way), and a reference line of slope -1 in N x degree (cost per step growing linearly with the
number of messages), anchored at the runtime's ring with telemetry on at its smallest N >= 4.
Output: ``results/scaling_runtime_steps.png``.

From ``benchmarks/results/scale.json`` (``plot_scale``: the large runs of ``scale.py``): two panels
against N, one line per topology and way (agent mode / start): the slowest agent's RK4 steps/s, and
launch to first step (the last agent's) with the goals; a run that did not end exact and complete is
crossed. Output: ``results/scale.png``.

    python benchmarks/plot_scaling.py [--input JSON] [--output PNG]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402


def series(cases, topology, telemetry):
    pts = sorted((c["n"], c["steps_per_s"], c.get("union_edges")) for c in cases
                 if c.get("topology") == topology and c["telemetry"] == telemetry
                 and c["agent_mode"] in ("default", "auto") and c["status"] == "ok")
    return pts


def _median_bar(stat: dict | None, scale: float = 1.0):
    """(median, worst, best) of a run_all case metric, scaled; None if the case has no ok trial."""
    if not stat or stat.get("median") is None:
        return None
    return stat["median"] * scale, stat["worst"] * scale, stat["best"] * scale


def _save(fig, output: Path) -> Path:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    output = Path(output)
    output.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(output)
    plt.close(fig)
    return output


def _log_axes(ax, ns: list[int], pad: float, xlabel: str, ylabel: str) -> None:
    """Log-log axes over agent counts ``ns`` (base 2, one tick per N), with their labels."""
    ax.set_xscale("log", base=2)
    ax.set_yscale("log")
    ax.set_xticks(ns)
    ax.set_xticklabels([str(n) for n in ns])
    ax.set_xlim(min(ns) / pad, max(ns) * pad)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)


def plot_run_all(doc: dict, output: Path) -> Path:
    """steps/s against N: the runtime, the bare lockstep and HELICS on the same axes (run_all.json)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cases = doc["cases"]
    ns = doc["params"]["ns"]
    fig, ax = plt.subplots(figsize=(12.0, 6.4), dpi=120)
    lines = [
        ("ring-{n}", "steps_per_s", 1.0, "runtime (consensus run), secure default, telemetry off",
         dict(color="C0", marker="o", ls="-", lw=2.2)),
        ("ring-{n}-insecure", "steps_per_s", 1.0, "runtime, --insecure, telemetry off",
         dict(color="C0", marker="o", ls="--", lw=1.6, mfc="white")),
        ("bare-{n}-tls", "rounds_per_s", 0.25, "bare Zenoh lockstep, mutual TLS + ACL (rounds/s / 4)",
         dict(color="C2", marker="^", ls="-", lw=1.8)),
        ("bare-{n}-plain", "rounds_per_s", 0.25, "bare Zenoh lockstep, plain TCP (rounds/s / 4)",
         dict(color="C2", marker="^", ls="--", lw=1.4, mfc="white")),
        ("helics-{n}", "rounds_per_s", 0.25, "HELICS lockstep, zmq core (rounds/s / 4)",
         dict(color="C3", marker="D", ls="-", lw=1.8)),
    ]
    drawn = False
    for k, (pattern, metric, scale, label, style) in enumerate(lines):
        pts = []
        for n in ns:
            c = cases.get(pattern.format(n=n))
            if not c or c.get("status") == "missing":
                continue
            m = c["metrics"].get(metric)
            bar = _median_bar(m, scale)
            if bar:
                pts.append((n, *bar, c["status"]))
        if not pts:
            continue
        drawn = True
        dx = 1.0 + 0.025 * (k - 2)  # nudge the series apart so that their bars do not hide each other
        xs = [p[0] * dx for p in pts]
        ax.plot(xs, [p[1] for p in pts], label=label, ms=6, **style)
        ax.vlines(xs, [p[2] for p in pts], [p[3] for p in pts], color=style["color"], lw=1.0, alpha=0.7)
        for p, x in zip(pts, xs):
            if p[4] != "ok":
                ax.plot([x], [p[1]], marker="x", ms=11, mew=2.2, color="C3", ls="none")
    ref = cases.get("reference")
    if ref and ref.get("status") != "missing":
        rn = doc["params"]["ref_n"]
        for metric, n, lab, mk in ((f"ring-{rn}:ref_steps_per_s", rn, f"in-process reference, ring-{rn}", "."),
                                   ("paper:ref_steps_per_s", 4, "in-process reference, paper", "P"),
                                   (f"ring-{rn}:fast_steps_per_s", rn, f"fast reference, ring-{rn}", "*")):
            bar = _median_bar(ref["metrics"].get(metric))
            if bar:
                ax.plot([n], [bar[0]], marker=mk, ms=10, ls="none", color="0.4", label=lab)
    for key, lab, col in (("paper", "paper scenario (secure, telemetry on)", "C6"),
                          ("paper-insecure", "paper scenario, --insecure", "C5")):
        c = cases.get(key)
        bar = _median_bar((c or {}).get("metrics", {}).get("steps_per_s")) if c and c.get("status") != "missing" else None
        if bar:
            ax.errorbar([4 * 0.9], [bar[0]], yerr=[[bar[0] - bar[1]], [bar[2] - bar[0]]], marker="*", ms=13,
                        ls="none", color=col, label=lab)
    ax.axhline(1000, color="C5", ls=(0, (1, 3)), lw=1.2, label="target: paper >= 1000 steps/s")
    _log_axes(ax, ns, 1.5, "agents N (one OS process each), ring", "RK4 steps per second (4 exchange rounds each)")
    loads = [t["load_start"] for t in doc["trials"] if t.get("load_start") is not None]
    env = doc.get("env", {})
    ax.set_title("run_all%s: steps/s vs N, median of %d interleaved trials (bar: worst to best); %s CPUs, "
                 "1-min load at the trials' start %s" % (
                     " (quick)" if doc.get("quick") else "", doc["params"]["trials"], env.get("cpu_count", "?"),
                     f"{min(loads):.1f}-{max(loads):.1f}" if loads else "?"), fontsize=10)
    ax.grid(True, which="major", alpha=0.4)
    ax.grid(True, which="minor", alpha=0.12)
    if drawn:
        ax.legend(fontsize=8.5, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    return _save(fig, output)


#: launch-to-first-step goals of issue 19, by N (s)
LAUNCH_GOALS = {4: 1.5, 64: 8.0, 256: 30.0}


def plot_scale(doc: dict, output: Path) -> Path:
    """steps/s and launch to first step against N, per topology and way (scale.json)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cases = doc["cases"]

    def way_of(c: dict) -> tuple[str, str, str, int]:
        return c["topology"], c.get("agent_mode", "peer"), c.get("start", "fork"), c.get("sites", 1)
    ways = sorted({way_of(c) for c in cases})
    fig, (ax_rate, ax_launch) = plt.subplots(1, 2, figsize=(13.0, 5.6), dpi=120)
    for k, w in enumerate(ways):
        topo, mode, start, sites = w
        mine = [c for c in cases if way_of(c) == w]
        style = dict(color=f"C{k}", marker="os^Dv<>"[k % 7], ms=6, lw=1.8,
                     ls="-" if mode == "peer" else "--")
        label = f"{topo}, {mode}s, {start} start" + (f", {sites} routers" if sites > 1 else "")
        for ax, value in ((ax_rate, lambda c: c.get("steps_per_s_min")),
                          (ax_launch, lambda c: c.get("launch_to_first_step_max_s"))):
            # one point per N: the median over its trials; an x where a trial was not exact and complete
            pts = []
            for n in sorted({c["n"] for c in mine}):
                vals = [value(c) for c in mine if c["n"] == n and value(c)]
                if vals:
                    pts.append((n, statistics.median(vals), all(c["exit_code"] == 0 for c in mine if c["n"] == n)))
            if not pts:
                continue
            ax.plot([p[0] for p in pts], [p[1] for p in pts], label=label, **style)
            bad = [p for p in pts if not p[2]]
            if bad:
                ax.plot([p[0] for p in bad], [p[1] for p in bad], ls="none", marker="x", ms=11, mew=2.2, color="C3")
    ns = sorted({c["n"] for c in cases})
    goals = sorted((n, g) for n, g in LAUNCH_GOALS.items() if min(ns) <= n <= max(ns))
    if goals:
        ax_launch.plot([g[0] for g in goals], [g[1] for g in goals], ls="none", marker="_", ms=22, mew=2.5,
                       color="k", label="goal (issue 19)")
    for ax, ylabel in ((ax_rate, "RK4 steps/s of the slowest agent (4 exchange rounds each)"),
                       (ax_launch, "launch to first step, s (the last agent)")):
        _log_axes(ax, ns, 1.3, "agents N (one OS process each)", ylabel)
        ax.grid(True, which="major", alpha=0.4)
        ax.grid(True, which="minor", alpha=0.12)
        ax.legend(fontsize=8.5)
    loads = [c["load_before"][0] for c in cases if c.get("load_before")]
    env = doc.get("env", {})
    fig.suptitle("scale.py: consensus run, secure default, %d RK4 steps; %s CPUs, 1-min load before the cases %s "
                 "(x: not exact and complete)" % (cases[0]["steps"], env.get("cpu_count", "?"),
                                                   f"{min(loads):.1f}-{max(loads):.1f}" if loads else "?"),
                 fontsize=10)
    return _save(fig, output)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--input", type=Path, default=None,
                    help="run_all.json (default, if present), runtime_steps.json or scale.json")
    ap.add_argument("--output", type=Path, default=None,
                    help="default: results/scaling.png (run_all), results/scale.png (scale) or "
                         "results/scaling_runtime_steps.png")
    args = ap.parse_args()
    if args.input is None:
        args.input = next((p for p in (common.RESULTS_DIR / "run_all.json", common.RESULTS_DIR / "runtime_steps.json")
                           if p.exists()), common.RESULTS_DIR / "run_all.json")
    doc = json.loads(args.input.read_text())
    if doc.get("benchmark") == "run_all":
        print(f"wrote {plot_run_all(doc, args.output or common.RESULTS_DIR / 'scaling.png')}")
        return
    if doc.get("benchmark") in ("scale", "scale_quick"):
        print(f"wrote {plot_scale(doc, args.output or common.RESULTS_DIR / 'scale.png')}")
        return
    args.output = args.output or common.RESULTS_DIR / "scaling_runtime_steps.png"

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cases = doc["cases"]
    fig, ax = plt.subplots(figsize=(12.5, 6.4), dpi=120)
    styles = [
        ("ring", True, "runtime, ring, telemetry on", dict(color="C0", marker="o", ls="-", lw=2.2)),
        ("ring", False, "runtime, ring, telemetry off", dict(color="C0", marker="o", ls="--", lw=1.6,
                                                             mfc="white")),
        ("random", True, "runtime, random balanced, telemetry on", dict(color="C1", marker="s", ls="-", lw=2.2)),
        ("random", False, "runtime, random balanced, telemetry off", dict(color="C1", marker="s", ls="--",
                                                                          lw=1.6, mfc="white")),
    ]
    all_n = set()
    for topo, tel, label, st in styles:
        pts = series(cases, topo, tel)
        if pts:
            all_n.update(p[0] for p in pts)
            ax.plot([p[0] for p in pts], [p[1] for p in pts], label=label, ms=6, **st)

    failed = [c for c in cases if c["status"] != "ok" and (c.get("partial") or {}).get("steps_per_s_min_done")
              and c["agent_mode"] in ("default", "auto") and c["case"] != "paper"]
    if failed:
        ax.plot([c["n"] for c in failed], [c["partial"]["steps_per_s_min_done"] for c in failed], ls="none",
                marker="x", ms=10, mew=2.2, color="C3",
                label="failed run (%s): pace of the agents that finished" % ", ".join(
                    f"{c['case']} tel {'on' if c['telemetry'] else 'off'}" for c in failed))
    ls = doc.get("lockstep_zenoh") or {}
    if ls:
        pts = sorted((int(n), c["rounds_per_s"] / 4) for n, c in ls.items())
        ax.plot([p[0] for p in pts], [p[1] for p in pts], color="C2", marker="^", ls="-", lw=1.8, ms=7,
                label="pure Zenoh lockstep, ring (rounds/s / 4)")
    hc = doc.get("lockstep_helics") or {}
    if hc:
        pts = sorted((int(n), c["rounds_per_s"] / 4) for n, c in hc.items())
        ax.plot([p[0] for p in pts], [p[1] for p in pts], color="C3", marker="D", ls="-", lw=1.8, ms=7,
                label="HELICS lockstep, ring (rounds/s / 4)")
    refs = doc.get("references") or {}
    rpts = sorted((r["n_agents"], r["ref_steps_per_s"]) for k, r in refs.items() if k.startswith("ring-"))
    if rpts:
        ax.plot([p[0] for p in rpts], [p[1] for p in rpts], color="0.45", marker=".", ls=":", lw=1.4,
                label="in-process reference (one process), ring")

    ring_on = [p for p in series(cases, "ring", True) if p[0] >= 4 and p[2]]
    if ring_on:
        n0, s0, e0 = ring_on[0]
        xs = sorted(all_n | {n0})
        xs = [x for x in xs if x >= n0]
        # ring: N x degree = 2N, so slope -1 in N x degree is slope -1 in N
        ax.plot(xs, [s0 * e0 / (2.0 * x) for x in xs], color="k", ls="-.", lw=1.2,
                label="slope -1 in N x degree (linear cost), from ring N=%d" % n0)
    ow = (doc.get("ratios") or {}).get("one_way_us")
    if ow:
        ax.axhline(1e6 / ow / 4, color="C4", ls=":", lw=1.4,
                   label=f"Zenoh latency ceiling 1/(4 x {ow:.0f} us one-way)")
    ax.axhline(1000, color="C5", ls=(0, (1, 3)), lw=1.4, label="target: paper >= 1000 steps/s")
    paper = [c for c in cases if c["case"] == "paper" and c["status"] == "ok" and c["agent_mode"] in ("default", "auto")]
    for c in paper:  # 4 agents; nudged apart so that on and off do not hide each other
        ax.plot([4 * (0.93 if c["telemetry"] else 1.07)], [c["steps_per_s"]], marker="*", ms=14, ls="none",
                color="C6" if c["telemetry"] else "white", mec="C6",
                label=f"paper scenario, telemetry {'on' if c['telemetry'] else 'off'}")
    modes = sorted({(c["n"], c["effective_mode"]) for c in cases if c["agent_mode"] in ("default", "auto")})
    peers = [n for n, m in modes if m == "peer"]
    clients = [n for n, m in modes if m == "client"]
    if peers and clients and max(peers) < min(clients):  # the old 'auto' mode: shade the client range
        ax.axvspan((max(peers) * min(clients)) ** 0.5, 1000, color="0.93", zorder=0)
        ax.text(1.05 * (max(peers) * min(clients)) ** 0.5, 0.98, "agents: clients of the router\n(left: peers)",
                transform=ax.get_xaxis_transform(), va="top", fontsize=8.5, color="0.35")
    elif modes:
        ax.text(0.99, 0.98, "agents: %s (launcher default)" % "/".join(sorted({m for _, m in modes})),
                transform=ax.transAxes, ha="right", va="top", fontsize=8.5, color="0.35")

    _log_axes(ax, sorted(all_n) or [2, 4, 16], 1.25, "agents N (one OS process each)",
              "RK4 steps per second (4 exchange rounds each)")
    env = doc.get("env", {})
    loads = [c["loadavg_before"] for c in cases if c.get("loadavg_before") is not None]
    ax.set_title("consensus run: RK4 steps/s vs N  (%s, %s CPUs, shared; 1-min load before the cases %s)" % (
        "quick" if doc.get("quick") else "full run", env.get("cpu_count", "?"),
        f"{min(loads):.0f}-{max(loads):.0f}" if loads else "?"), fontsize=10.5)
    ax.grid(True, which="major", alpha=0.4)
    ax.grid(True, which="minor", alpha=0.12)
    ax.legend(fontsize=8.5, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    fig.tight_layout()
    args.output.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.output)
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
