"""What one exchange round costs an agent, per version: its Python alone, and its CPU in a real run.

Two measurements, each for every ``--code`` checkout (the versions in turn within each trial, so an
A/B of an old version against this one is like with like in one command):

* *the agent's Python per round, alone* (``python``): agent 1 of ring-4 built as ``consensus agent``
  builds it (``agent.agent.Agent``: its receive path, its departure policy, the lockstep kernel, the
  stage encoder), its link's rings replaced by lists of its in-neighbours' real stage messages and its
  publisher by one that drops what it is given. No zenoh, no other process: the interpreter's work per
  round (decode and check two messages, encode one, the kernel's math), wall and CPU, single-threaded.
* *a real run* (``run``): ``consensus run ring-N --no-telemetry`` (secure default, one process per
  agent, the launcher's defaults), the slowest agent's steps/s and the median agent's CPU per round
  (``AgentResult.cpu_seconds / rounds``: every thread of the agent, zenoh's included).

On this 2-core machine the interpreter's work costs about three times more inside a run than alone
(every round switches between the agents' threads and zenoh's), so the first figure is the stable
one to compare versions by, the second the one users see.

    python benchmarks/round_cost.py                                  # this checkout, 5 trials
    python benchmarks/round_cost.py --code /tmp/old --code .         # old against new
    python benchmarks/round_cost.py --quick

Run it alone on the machine.
"""
from __future__ import annotations

import json
import os
import shutil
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
PYTHON_AGENT = 1  # the agent of ring-4 whose Python is timed (in-neighbours 2 and 4)


# --------------------------------------------------------------------------- the agent's Python, alone

def agent_python_worker(steps: int, repeats: int = 3) -> dict:
    """Run agent PYTHON_AGENT of ring-4 for ``steps`` steps with its neighbours' messages in lists, ``repeats``
    times afresh; the fastest repeat is the figure (what else ran on the machine only ever slows one down)."""
    import gc
    import tomllib

    from agent_runtime import api
    from agent_runtime.agent.agent import Agent, AgentConfig
    from agent_runtime.contract import protocol
    from agent_runtime.contract.run_options import RunOptions
    from agent_runtime.core.agent_designs import dynamics_of

    spec = api.scenario(tomllib.loads(scenario_toml("ring", 4)), t_final=steps * 0.01)
    i = PYTHON_AGENT
    dyn = dynamics_of(spec)[i]

    class Payload:  # what zenoh's sample.payload gives the receive path
        __slots__ = ("data",)

        def __init__(self, data: bytes) -> None:
            self.data = data

        def to_bytes(self) -> bytes:
            return self.data

    class Sample:
        __slots__ = ("payload",)

        def __init__(self, data: bytes) -> None:
            self.payload = Payload(data)

    class ListRing:  # a neighbour's ring that always holds its next message
        def __init__(self, j: int, env) -> None:
            writer = protocol.Writer(env, protocol.Origin.new(j))
            self.samples = iter([Sample(writer.stage(k, s, (0.1 * j,))) for k in range(steps + 1) for s in range(4)])

        def try_recv(self):
            return next(self.samples, None)

        recv = try_recv

    class DroppingPublisher:
        def put(self, payload: bytes) -> None:
            pass

    best: dict = {}
    for _ in range(repeats):
        agent = Agent(AgentConfig(RunOptions(scenario="ring-4", run_id="round-cost", telemetry=False,
                                             monitor=False), i), spec, dyn, "")
        agent.link.rings.update({j: ListRing(j, agent.env) for j in agent.union_in})
        agent.link.z_pub = DroppingPublisher()
        gc.collect()
        gc.freeze()  # the prepared messages are not the agent's: no collection of the agent's should walk them
        t0, c0 = time.perf_counter(), time.process_time()
        agent.run_steps()
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        gc.unfreeze()
        rounds = agent.result.rounds
        if not best or cpu / rounds < best["cpu_us_per_round"] / 1e6:
            best = {"rounds": rounds, "in_neighbours": len(agent.union_in), "repeats": repeats,
                    "wall_us_per_round": 1e6 * wall / rounds, "cpu_us_per_round": 1e6 * cpu / rounds}
    return best


def measure_python(code: Path, steps: int, timeout: float) -> dict:
    env = env_running(code)
    load = os.getloadavg()[0]
    out = subprocess.run([sys.executable, "-P", __file__, "--worker", json.dumps({"steps": steps})], env=env,
                         capture_output=True, text=True, timeout=timeout, cwd=tempfile.gettempdir())
    if out.returncode != 0:
        raise SystemExit(f"the agent-Python worker of {code} failed:\n{out.stderr[-2000:]}")
    return {**json.loads(out.stdout.strip().splitlines()[-1]), "load_before": load}


# --------------------------------------------------------------------------- a real run

def measure_run(code: Path, n: int, steps: int, workdir: Path, tag: str, timeout: float) -> dict:
    scenario = workdir / f"ring-{n}.toml"
    if not scenario.exists():
        scenario.write_text(scenario_toml("ring", n))
    folder = workdir / tag
    cmd = consensus_argv() + ["run", str(scenario), "--t-final", repr(steps * 0.01), "--no-telemetry",
                              "--runs-dir", str(folder), "--allow-large"]
    env = env_running(code)
    load = os.getloadavg()[0]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout, cwd=workdir)
    results = [json.loads(p.read_text()) for p in folder.glob("*/agent-*.json")]
    shutil.rmtree(folder, ignore_errors=True)
    if out.returncode != 0 or len(results) != n:
        raise SystemExit(f"consensus run ring-{n} with {code} exited {out.returncode}:\n{out.stdout[-2000:]}")
    return {"exit_code": out.returncode, "load_before": load,
            "steps_per_s_slowest": min(r["steps_per_second"] for r in results),
            "cpu_us_per_round_median": statistics.median(1e6 * r["cpu_seconds"] / r["rounds"] for r in results)}


# --------------------------------------------------------------------------- the command

def main() -> None:
    p = make_parser(__doc__.split("\n\n")[0])
    p.add_argument("--code", action="append", type=Path, default=None,
                   help="a checkout of this project (repeatable: the versions run in turn in each trial); "
                        "default: this one")
    p.add_argument("--ns", default="4", help="ring sizes of the real runs (comma-separated; default 4)")
    p.add_argument("--trials", type=int, default=5)
    p.add_argument("--steps", type=int, default=3000, help="RK4 steps of each real run (default 3000)")
    p.add_argument("--python-steps", type=int, default=4000, help="RK4 steps of the agent alone (default 4000)")
    p.add_argument("--timeout", type=float, default=300.0, help="s per measurement before it is stopped")
    args = p.parse_args()
    if args.worker:
        print(json.dumps(agent_python_worker(json.loads(args.worker)["steps"])))
        return
    trials = 1 if args.quick else args.trials
    steps = 500 if args.quick else args.steps
    codes = [c.resolve() for c in (args.code or [ROOT])]
    ns = [int(x) for x in args.ns.split(",") if x]
    runs: list[dict] = []
    with tempfile.TemporaryDirectory(prefix="round-cost-") as tmp:
        for trial in range(trials):
            order = codes if trial % 2 == 0 else codes[::-1]  # neither version always goes first
            for code in order:
                r = {"what": "python", "code": str(code), "trial": trial,
                     **measure_python(code, args.python_steps, args.timeout)}
                runs.append(r)
                print(f"agent alone, {code} #{trial + 1}: {r['cpu_us_per_round']:.1f} us CPU per round, "
                      f"load {r['load_before']:.1f}", file=sys.stderr, flush=True)
            for n in ns:
                for code in order:
                    r = {"what": f"ring-{n}", "code": str(code), "trial": trial,
                         **measure_run(code, n, steps, Path(tmp), f"t{trial}-{n}-{codes.index(code)}", args.timeout)}
                    runs.append(r)
                    print(f"ring-{n}, {code} #{trial + 1}: {r['steps_per_s_slowest']:.0f} steps/s, "
                          f"{r['cpu_us_per_round_median']:.0f} us CPU per round, load {r['load_before']:.1f}",
                          file=sys.stderr, flush=True)
    rows = []
    for what in ["python"] + [f"ring-{n}" for n in ns]:
        for code in codes:
            mine = [r for r in runs if r["what"] == what and r["code"] == str(code)]
            key = "cpu_us_per_round" if what == "python" else "cpu_us_per_round_median"
            row = {"measure": "agent alone" if what == "python" else what, "code": str(code),
                   "CPU us/round median": statistics.median(r[key] for r in mine),
                   "CPU us/round max": max(r[key] for r in mine)}
            if what != "python":
                row["steps/s median"] = statistics.median(r["steps_per_s_slowest"] for r in mine)
                row["steps/s min"] = min(r["steps_per_s_slowest"] for r in mine)
            row["load"] = f"{min(r['load_before'] for r in mine):.1f}-{max(r['load_before'] for r in mine):.1f}"
            rows.append(row)
    if len(codes) == 2:  # the later --code over the first, paired per trial
        for what in ["python"] + [f"ring-{n}" for n in ns]:
            key = "cpu_us_per_round" if what == "python" else "cpu_us_per_round_median"
            pairs = [(a, b) for a in runs for b in runs if a["what"] == b["what"] == what and a["trial"] == b["trial"]
                     and a["code"] == str(codes[0]) and b["code"] == str(codes[1])]
            ratios = [b[key] / a[key] for a, b in pairs]
            row = {"measure": f"{'agent alone' if what == 'python' else what}: second / first, per trial",
                   "code": "", "CPU us/round median": statistics.median(ratios), "CPU us/round max": max(ratios)}
            if what != "python":
                speed = [b["steps_per_s_slowest"] / a["steps_per_s_slowest"] for a, b in pairs]
                row["steps/s median"], row["steps/s min"] = statistics.median(speed), min(speed)
            rows.append(row)
    print_table(rows, columns=["measure", "code", "CPU us/round median", "CPU us/round max", "steps/s median",
                              "steps/s min", "load"])
    path = write_results("round_cost_quick" if args.quick else "round_cost",
                         {"args": {k: str(v) for k, v in vars(args).items() if k != "out"}, "runs": runs,
                          "table": rows}, args.out)
    print(f"wrote {path}", file=sys.stderr)


if __name__ == "__main__":
    run_main(main)
