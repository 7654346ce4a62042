"""Plot RK4 steps/s against N from benchmarks/results/runtime_steps.json (log-log).

Lines: the runtime (``consensus run``) on rings and random balanced digraphs
with telemetry on and off, the pure Zenoh lockstep and the HELICS lockstep
(rounds/s / 4, the same ring), the in-process reference, the Zenoh latency
ceiling 1 / (4 x one-way), and a reference line of slope -1 in N x degree
(cost per step growing linearly with the number of messages), anchored at the
runtime's ring with telemetry on at its smallest N >= 4.

    python benchmarks/plot_scaling.py [--input JSON] [--output PNG]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402


def series(cases, topology, telemetry):
    pts = sorted((c["n"], c["steps_per_s"], c.get("union_edges")) for c in cases
                 if c.get("topology") == topology and c["telemetry"] == telemetry
                 and c["agent_mode"] in ("default", "auto") and c["status"] == "ok")
    return pts


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--input", type=Path, default=common.RESULTS_DIR / "runtime_steps.json")
    ap.add_argument("--output", type=Path, default=common.RESULTS_DIR / "scaling.png")
    args = ap.parse_args()
    doc = json.loads(args.input.read_text())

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

    ax.set_xscale("log", base=2)
    ax.set_yscale("log")
    ns = sorted(all_n) or [2, 4, 16]
    ax.set_xticks(ns)
    ax.set_xticklabels([str(n) for n in ns])
    ax.set_xlim(min(ns) / 1.25, max(ns) * 1.25)
    ax.set_xlabel("agents N (one OS process each)")
    ax.set_ylabel("RK4 steps per second (4 exchange rounds each)")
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
