"""RK4 steps per second of the in-process reference: the exact mode against the fast mode.

    exact  agent_runtime.core.network.simulate         (the lockstep kernel; the runtime matches it bit for bit)
    fast   agent_runtime.core.fast_reference.simulate_fast   (one matrix per RK4 step, equal up to round-off)

Scenarios: scenarios/paper.toml (4 agents, G1/G2 switching), scenarios/random16.toml
(16 agents, random balanced digraph) and ring-16 (runtime_steps.scenario_toml("ring", 16):
the paper's plants cycled on an undirected ring).  The designs are made once and not
timed; each timed call is the whole simulation (for the fast mode: building its
matrices included).  Trials are interleaved (exact, fast, exact, fast, ... with the
order alternating per trial) so that both modes see the same load; the load average
is recorded before every trial.  Each trial also records max |fast - exact| / max
|exact| over the states, so a speed-up is never reported for wrong numbers.

    python benchmarks/reference_speed.py --quick     # 1000 steps, 3 trials (~30 s)
    python benchmarks/reference_speed.py             # the scenarios' horizons (3000 steps), 5 trials
"""

from __future__ import annotations

import os
import statistics
import sys
import time
import tomllib
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

NAME = "reference_speed"
ROOT = Path(__file__).resolve().parents[1]


def scenarios(t_final: float | None):
    from runtime_steps import scenario_toml

    from agent_runtime import api

    yield api.scenario(ROOT / "scenarios" / "paper.toml", t_final=t_final)
    yield api.scenario(ROOT / "scenarios" / "random16.toml", t_final=t_final)
    raw = tomllib.loads(scenario_toml("ring", 16))
    yield api.scenario(raw, t_final=t_final if t_final is not None else 30.0)


def timed(fn, spec, dyn):
    t0 = time.perf_counter()
    res = fn(spec, dyn)
    return time.perf_counter() - t0, res


def main() -> int:
    import numpy as np

    from agent_runtime.core.agent_designs import dynamics_of
    from agent_runtime.core.fast_reference import simulate_fast
    from agent_runtime.core.network import simulate

    p = common.make_parser(__doc__.splitlines()[0])
    p.add_argument("--trials", type=int, default=None, help="trials per scenario and mode (quick 3, full 5)")
    args = p.parse_args()
    trials = args.trials or (3 if args.quick else 5)
    cases = []
    for spec in scenarios(10.0 if args.quick else None):
        dyn = dynamics_of(spec)
        simulate_fast(spec, dyn, n_steps=10)                 # warm imports and caches, not timed
        simulate(spec, dyn, n_steps=10)
        rows = []
        for k in range(trials):
            load = os.getloadavg()
            order = [("exact", simulate), ("fast", simulate_fast)]
            if k % 2:
                order.reverse()
            times, results = {}, {}
            for mode, fn in order:
                times[mode], results[mode] = timed(fn, spec, dyn)
            a = np.hstack([results["exact"].states[i] for i in spec.ids])
            b = np.hstack([results["fast"].states[i] for i in spec.ids])
            rows.append({"trial": k, "loadavg": load, "exact_s": times["exact"], "fast_s": times["fast"],
                         "exact_steps_per_s": spec.n_steps / times["exact"],
                         "fast_steps_per_s": spec.n_steps / times["fast"],
                         "speedup": times["exact"] / times["fast"],
                         "max_rel_deviation": float(np.abs(a - b).max() / np.abs(a).max())})
        cases.append({
            "scenario": spec.name, "agents": len(spec.ids), "state_size": sum(d.size for d in dyn.values()),
            "n_steps": spec.n_steps, "trials": rows,
            "exact_steps_per_s": statistics.median(r["exact_steps_per_s"] for r in rows),
            "fast_steps_per_s": statistics.median(r["fast_steps_per_s"] for r in rows),
            "speedup": statistics.median(r["speedup"] for r in rows),
            "max_rel_deviation": max(r["max_rel_deviation"] for r in rows),
            "loadavg_1min": [r["loadavg"][0] for r in rows],
        })
    common.print_table([{k: c[k] for k in ("scenario", "agents", "state_size", "n_steps", "exact_steps_per_s",
                                           "fast_steps_per_s", "speedup", "max_rel_deviation")} for c in cases],
                       title=f"in-process reference, median of {trials} interleaved trials "
                             f"(load average {os.getloadavg()[0]:.2f})")
    path = common.write_results(NAME, {"quick": args.quick, "cases": cases}, args.out)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    common.run_main(main)
