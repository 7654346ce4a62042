"""The asynchronous mode under injected faults, in process: exact sums and 1e-6 errors, against a naive baseline.

The rows 1-3 of the goal table of issue 18 (docs/async.md):

    loss 0.1, delay 0-20 ms, clock drift +-1 %     every seed: drift after the flush <= 1e-12, |y_i(T) - target| <= 1e-6
    loss 0.3, delay 0-100 ms, clock drift +-1 %    the same bounds
    loss 0.5, delay 0-100 ms, clock drift +-1 %    the same bounds
    the naive baseline (last received z_j used directly, no flows) on the same seeds: its drift and bias beside

on scenarios/async.toml: 16 agents with weights w_i not all equal, an undirected random graph, own
steps h_i in {0.005, 0.01, 0.02}, each on its own clock.  Everything runs in this process
(agent_runtime.core.async_network, no Zenoh, one core): per fault seed, the flow mode and the
naive baseline meet the same fates (the k-th message on a link is lost or delayed alike in both).

Per run: the relative drift |sum w_i z_i(end) - sum w_i z_i(0)| / sum w_i |z_i(0)| (math.fsum; after
the flush for the flow mode), the largest |y_i(T) - target| with the target from the initial outputs
alone, whether the flush completed, the oldest value any step used, the message counters and the
CPU seconds.  For the first seed of each row the replay of every agent's record is checked bit for
bit (``--replay-all`` for every run).  The 1-minute load average is recorded before every run.

    python benchmarks/async_sweep.py --quick      # 3 seeds per row
    python benchmarks/async_sweep.py              # 20 seeds per row: 6-7 CPU s (flows) + 5 (naive) per seed and row
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

NAME = "async_sweep"
ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "scenarios" / "async.toml"
DRIFT_GOAL = 1e-12
ERROR_GOAL = 1e-6
#: (label, loss, delay in ms, clock drift)
ROWS = (("loss 0.1, delay 0-20 ms", 0.1, (0.0, 20.0), 0.01),
        ("loss 0.3, delay 0-100 ms", 0.3, (0.0, 100.0), 0.01),
        ("loss 0.5, delay 0-100 ms", 0.5, (0.0, 100.0), 0.01))


def one_run(spec, dyn, faults, naive: bool, replay: bool) -> dict:
    import numpy as np

    from agent_runtime.core.async_network import async_setups, initial_states, simulate_async
    from agent_runtime.core.async_replay import replay_network, same_bits

    load = os.getloadavg()[0]
    cpu0, wall0 = time.process_time(), time.perf_counter()
    res = simulate_async(spec, dyn, faults, naive=naive)
    cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
    # the target from the initial outputs alone, here again: sum w_i y_i(0) / sum w_i
    w = np.array(spec.weights)
    y0 = spec.initial_outputs()
    target = (w[:, None] * y0).sum(axis=0) / w.sum()
    y_end = res.y_final
    out = {
        "naive": naive, "fault_seed": faults.fault_seed, "t_final": spec.t_final,
        "drift": res.drift, "largest_error": float(np.abs(y_end - target).max()),
        "spread": float(np.ptp(y_end, axis=0).max()),  # how far apart the outputs still are
        "bias": float(np.abs(y_end.mean(axis=0) - target).max()),  # where they agree, against the target
        "flush_complete": res.flush_complete, "in_flight": res.in_flight, "max_age_s": res.max_age,
        "counters": res.counters.__dict__, "cpu_s": cpu, "wall_s": wall, "load_before": load,
        "steps": sum(r.steps for r in res.runs.values()),
    }
    if replay:
        again = replay_network(async_setups(spec, dyn, naive=naive), initial_states(spec, dyn),
                               {i: r.record for i, r in res.runs.items()})
        out["replay_bit_identical"] = all(same_bits(again[i].states, res.runs[i].states)
                                          and again[i].final_z == res.runs[i].final_z for i in spec.ids)
    return out


def main() -> None:
    p = common.make_parser(__doc__.split("\n")[0])
    p.add_argument("--seeds", type=int, default=None, help="fault seeds per row (default 20; --quick 3)")
    p.add_argument("--t-final", type=float, default=None, help="the horizon (default: the scenario's)")
    p.add_argument("--replay-all", action="store_true", help="check the replay of every run, not only the first")
    args = p.parse_args()
    n_seeds = args.seeds if args.seeds is not None else (3 if args.quick else 20)

    from agent_runtime.core.agent_designs import dynamics_of
    from agent_runtime.core.async_faults import FaultSpec
    from agent_runtime.core.scenario import load_scenario

    spec = load_scenario(SCENARIO, t_final=args.t_final)
    dyn = dynamics_of(spec)
    t0 = time.perf_counter()
    load_start = os.getloadavg()
    rows, runs = [], []
    for label, loss, delay, drift in ROWS:
        for seed in range(1, n_seeds + 1):
            faults = FaultSpec(loss=loss, delay_ms=delay, clock_drift=drift, fault_seed=seed)
            for naive in (False, True):
                r = one_run(spec, dyn, faults, naive, replay=args.replay_all or seed == 1)
                r["row"] = label
                runs.append(r)
                print(f"  {label}, seed {seed:>2}, {'naive' if naive else 'flows'}: drift {r['drift']:.2e}, "
                      f"largest |e| {r['largest_error']:.2e}, {r['cpu_s']:.1f} CPU s", flush=True)
        flows = [r for r in runs if r["row"] == label and not r["naive"]]
        naive = [r for r in runs if r["row"] == label and r["naive"]]
        rows.append({
            "row": label, "T": spec.t_final, "seeds": len(flows),
            "drift max": max(r["drift"] for r in flows), "|e| max": max(r["largest_error"] for r in flows),
            "goal met": all(r["drift"] <= DRIFT_GOAL and r["largest_error"] <= ERROR_GOAL for r in flows),
            "flushed": sum(r["flush_complete"] for r in flows),
            "oldest value s": max(r["max_age_s"] for r in flows),
            "naive drift min": min(r["drift"] for r in naive), "naive drift max": max(r["drift"] for r in naive),
            "naive bias min": min(r["bias"] for r in naive), "naive spread max": max(r["spread"] for r in naive),
        })
    wall = time.perf_counter() - t0
    per_seed = [{"row": r["row"], "seed": r["fault_seed"], "mode": "naive" if r["naive"] else "flows",
                 "T": r["t_final"], "drift": r["drift"], "|e| max": r["largest_error"], "bias": r["bias"],
                 "lost": r["counters"]["lost"], "superseded": r["counters"]["superseded"],
                 "oldest s": r["max_age_s"], "replay": r.get("replay_bit_identical", "")} for r in runs]
    common.print_table(per_seed, title="per seed (drift: relative, after the flush for the flow mode)")
    print()
    common.print_table(rows, title=f"{spec.name}: 16 agents, T = {spec.t_final:g} s, clock drift +-1 %")
    replays = [r["replay_bit_identical"] for r in runs if "replay_bit_identical" in r]
    print(f"\nreplays checked: {len(replays)}, bit-identical: {sum(replays)}; wall {wall:.0f} s; "
          f"load average at the start {load_start[0]:.2f}, at the end {os.getloadavg()[0]:.2f}")
    path = common.write_results(NAME, {
        "scenario": str(SCENARIO.relative_to(ROOT)), "t_final": spec.t_final, "seeds": n_seeds,
        "goals": {"drift": DRIFT_GOAL, "largest_error": ERROR_GOAL}, "rows": rows, "runs": runs,
        "wall_s": wall, "load_start": load_start, "load_end": os.getloadavg(),
        "all_goals_met": all(r["goal met"] for r in rows), "replays_bit_identical": all(replays),
    }, args.out)
    print(f"wrote {path}")
    if not all(r["goal met"] for r in rows) or not all(replays):
        raise SystemExit(1)


if __name__ == "__main__":
    common.run_main(main)
