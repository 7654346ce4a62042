"""Lockstep rounds over mosaik 3 (the co-simulation scheduler), one simulator process per agent.

The same ring lockstep as ``lockstep_helics.py``, done the mosaik way: one
scenario process (``mosaik.AsyncWorld``: the scheduler) starts N simulator
processes through a ``cmd`` entry of its ``sim_config`` (this script again,
``--mosaik-sim HOST:PORT``), each speaking mosaik's API (``mosaik_api_v3``,
JSON over TCP) and holding one entity ``Agent`` with an output ``out`` and an
input ``inp``. For each in-neighbour j of agent i (``lockstep_zenoh.make_graph``)
the scenario connects ``j.out -> i.inp``.

Time-based simulators, time resolution 1, step size 1: one mosaik step is one
exchange round. In step t simulator i gets ``inp = {full id of j: value}``,
checks it, returns t + 1, and ``get_data`` then gives ``out = i * CODE + t``.
A ring is a cycle in the data flow, which mosaik refuses for plain
connections (``ScenarioError``); every connection is therefore made with
``time_shifted=True`` (and ``initial_data`` = j * CODE - 1, "round -1"): the
value i sees in step t is j's output of step t - 1, the lockstep's "each
agent sees its in-neighbours' previous values". Weak connections are the
other way mosaik closes a cycle, but they resolve it *within* one time step
(same-time iterations of event-based simulators in a group), which is not an
exchange round. Round r (r = 0, 1, ...) is: publish (i, r) in step r, and
receive (j, r) in step r + 1; the run is ``world.run(until = warm-up + rounds + 1)``.

Checks (in the simulator, every step): the set of senders is exactly the
in-neighbours, and every value equals j * CODE + (t - 1) exactly: a stale,
skipped or foreign value makes the simulator raise, the scenario fail and the
trial fail; it is never a fast run.

Measured, like HELICS: each simulator stamps CLOCK_MONOTONIC and os.times at
the start of step ``warm-up`` and at step ``warm-up + rounds`` (it has then
received round warm-up + rounds - 1); rounds/s = rounds / (latest end -
earliest start). CPU per round of all simulator processes (their own
os.times over that span) and, separately, of the mosaik scheduler process
(sampled by the driver from /proc over the same span: the rate times the
span over the rounds); per-simulator RSS (VmRSS at the end) and the
scheduler's peak RSS (its own process, sampled); startup = spawn of the
scenario to the last simulator's first step. Key names follow
``lockstep_helics`` ("federate" = simulator process) so consumers can treat
the peers alike.

Robustness: the scenario process runs in its own process group (the
simulators it starts are in it too) and everything is killed on failure,
timeout or Ctrl-C; every process has a hard deadline (SIGALRM) and dies with
its parent (PR_SET_PDEATHSIG).

    pip install mosaik            # optional extra `bench`: mosaik 3 + mosaik-api-v3
    python benchmarks/lockstep_mosaik.py --quick      # N = 4, 16
    python benchmarks/lockstep_mosaik.py --ns 4,16,32
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import tempfile
import time
import uuid
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402
from lockstep_zenoh import make_graph  # noqa: E402  (pure python graphs)

NAME = "lockstep_mosaik"
CODE = 1_000_000.0  # value = sender * CODE + round: exact in a double (and in JSON) for our sizes
SIM_FLAG = "--mosaik-sim"
CPU_TICK = 0.1  # s between /proc samples of the scheduler's CPU and RSS


def sim_id(i: int) -> str:
    return f"A{i}"


def full_id(i: int) -> str:
    """mosaik's full entity id ``<sim id>.<eid>`` of agent i (one entity per simulator)."""
    return f"{sim_id(i)}.a{i}"


# --------------------------------------------------------------------------
# simulator process (started by mosaik: ``python lockstep_mosaik.py --mosaik-sim HOST:PORT``)
# --------------------------------------------------------------------------

def simulator_main(addr: str) -> None:
    """One agent: a time-based mosaik simulator with one entity; its cfg arrives in ``init``."""
    t_launch = time.monotonic()
    common.worker_setup(float(os.environ.get("LOCKSTEP_MOSAIK_DEADLINE", "600")))
    import asyncio

    import mosaik_api_v3

    meta = {"api_version": "3.0", "type": "time-based",
            "models": {"Agent": {"public": True, "params": [], "attrs": ["out", "inp"]}}}

    class AgentSim(mosaik_api_v3.Simulator):
        def __init__(self) -> None:
            super().__init__(meta)
            self.t_import = time.monotonic()

        def init(self, sid, time_resolution=1.0, **cfg):
            if time_resolution != 1.0:
                raise ValueError(f"time resolution {time_resolution}, expected 1")
            self.cfg = cfg
            self.i = cfg["i"]
            self.expected = {full_id(j): j for j in cfg["in"]}
            self.warm, self.rounds = cfg["warmup"], cfg["rounds"]
            self.t_first = self.t0 = self.cpu0 = None
            self.t_init = time.monotonic()
            return self.meta

        def create(self, num, model, **params):
            if num != 1 or model != "Agent":
                raise ValueError(f"one Agent per simulator, got {num} x {model}")
            self.eid = f"a{self.i}"
            return [{"eid": self.eid, "type": "Agent"}]

        def step(self, t, inputs, max_advance):
            now = time.monotonic()
            if self.t_first is None:
                self.t_first = now
            if t == self.warm:
                self.t0, self.cpu0 = now, os.times()
                Path(self.cfg["mark_dir"], f"{self.i}.start").touch()
            got = inputs.get(self.eid, {}).get("inp", {})
            if set(got) != set(self.expected):
                raise RuntimeError(f"agent {self.i} step {t}: senders {sorted(got)}, "
                                   f"expected {sorted(self.expected)}")
            for src, v in got.items():
                want = self.expected[src] * CODE + (t - 1)
                if v != want:
                    raise RuntimeError(f"agent {self.i} step {t}: from {src} got {v!r}, expected {want!r}")
            self.t = t
            if t == self.warm + self.rounds:
                self._finish(now)
            return t + 1

        def get_data(self, outputs):
            return {self.eid: {"out": self.i * CODE + self.t}}

        def _finish(self, t1: float) -> None:
            cpu1 = os.times()
            Path(self.cfg["mark_dir"], f"{self.i}.end").touch()
            res = {"i": self.i, "t0": self.t0, "t1": t1, "rounds": self.rounds, "t_ready": self.t_first,
                   "cpu_s": (cpu1.user - self.cpu0.user) + (cpu1.system - self.cpu0.system),
                   "startup_s": {"import": self.t_import - t_launch, "to_init": self.t_init - self.t_import,
                                 "init_to_first_step": self.t_first - self.t_init},
                   **common.rss_kb()}
            path = Path(self.cfg["out_dir"], f"{self.i}.json")
            tmp = path.with_suffix(".tmp")
            tmp.write_text(json.dumps(res))
            tmp.replace(path)

    host, port = addr.rsplit(":", 1)
    asyncio.run(mosaik_api_v3.run_as_client(AgentSim(), host, int(port)))


# --------------------------------------------------------------------------
# scenario process: the mosaik scheduler
# --------------------------------------------------------------------------

def scenario_worker(cfg: dict) -> None:
    common.worker_setup(cfg["deadline_s"])
    t_launch = time.monotonic()
    import asyncio

    import mosaik
    from loguru import logger

    # mosaik's run() logs a simulator's exception (a failed check) and returns normally: keep its
    # ERROR lines on stderr (the driver shows them) and check the simulators' results below
    logger.remove()
    logger.add(sys.stderr, level="ERROR")
    logger.enable("mosaik")

    n, warm, rounds = cfg["n"], cfg["warmup"], cfg["rounds"]
    sim_cfg = {"Agent": {"cmd": f"%(python)s {Path(__file__).resolve()} {SIM_FLAG} %(addr)s",
                         "env": {"LOCKSTEP_MOSAIK_DEADLINE": str(cfg["deadline_s"])}}}
    marks: dict = {}

    async def run() -> None:
        world = mosaik.AsyncWorld(sim_cfg, mosaik_config={"start_timeout": 30 + 2.0 * n, "stop_timeout": 5},
                                  time_resolution=1.0, configure_logging=False, skip_greetings=True)
        try:
            base = {"warmup": warm, "rounds": rounds, "mark_dir": cfg["mark_dir"], "out_dir": cfg["out_dir"]}
            # the N simulator processes start at once (each world.start waits for its own connection)
            starts = [world.start("Agent", sim_id=sim_id(i), i=i, **base, **{"in": cfg["in"][i]}) for i in range(n)]
            factories = await asyncio.gather(*starts)
            marks["started"] = time.monotonic()
            ents = [(await f.Agent.create(1))[0] for f in factories]
            for i in range(n):
                for j in cfg["in"][i]:  # every edge closes a cycle of the ring: all are time-shifted
                    world.connect(ents[j], ents[i], ("out", "inp"), time_shifted=True,
                                  initial_data={"out": j * CODE - 1.0})
            marks["connected"] = time.monotonic()
            await world.run(until=warm + rounds + 1, print_progress=False)
            marks["ran"] = time.monotonic()
        finally:
            try:
                await world.shutdown()
            except OSError as e:  # a simulator that failed has closed its socket already
                sys.stderr.write(f"mosaik shutdown: {type(e).__name__}: {e}\n")

    asyncio.run(run())
    missing = [i for i in range(n) if not Path(cfg["out_dir"], f"{i}.json").exists()]
    if missing:  # a simulator raised (its check failed) or died: mosaik logged why, above
        raise SystemExit(f"mosaik run ended without the results of simulators {missing}")
    common.emit_result({"t_launch": t_launch, **marks, **common.rss_kb()})


# --------------------------------------------------------------------------
# driver
# --------------------------------------------------------------------------

def default_rounds(n: int, quick: bool) -> int:
    return max(200, 2000 // n) if quick else max(400, 20000 // n)


def run_case(n: int, topology: str, rounds: int, degree: int, seed: int,
             timeout: float | None) -> dict:
    """One trial: a fresh scenario process and N simulator processes; the measured figures."""
    in_nbrs = make_graph(topology, n, degree, seed)
    run = "m" + uuid.uuid4().hex[:7]
    warmup = 20
    if timeout is None:
        timeout = 60 + 3.0 * n + (rounds + warmup) * 0.004 * n
    work = Path(tempfile.mkdtemp(prefix="lockstep-mosaik-"))
    mark_dir, out_dir = work / "marks", work / "out"
    mark_dir.mkdir()
    out_dir.mkdir()
    cpu = common.CpuWindows()
    sched_rss = [0]
    cfg = {"role": "scenario", "run": run, "n": n, "in": in_nbrs, "rounds": rounds, "warmup": warmup,
           "mark_dir": str(mark_dir), "out_dir": str(out_dir), "deadline_s": timeout + 10}
    try:
        with common.WorkerPool() as pool:
            t_spawn = time.monotonic()
            scen = pool.spawn_worker(__file__, cfg, name="mosaik scenario")

            def tick() -> None:  # the scheduler's own RSS, and its CPU over the measured rounds
                if scen.popen.poll() is not None:
                    return
                sched_rss[0] = max(sched_rss[0], common.rss_kb(scen.pid)["vmrss_kb"])
                if any(mark_dir.glob("*.start")) and len(list(mark_dir.glob("*.end"))) < n:
                    cpu.sample("scheduler", scen.pid, True)

            (sres,) = pool.wait([scen], timeout=timeout, tick=tick, tick_every=CPU_TICK)
            missing = [i for i in range(n) if not (out_dir / f"{i}.json").exists()]
            if missing:
                raise common.WorkerError(f"simulators {missing} wrote no result:\n{scen.stderr_tail()}")
        results = [json.loads((out_dir / f"{i}.json").read_text()) for i in range(n)]
    finally:
        shutil.rmtree(work, ignore_errors=True)
    t_first = min(r["t0"] for r in results)
    wall = max(r["t1"] for r in results) - t_first
    cpu_fed = sum(r["cpu_s"] for r in results)
    win = cpu.result().get("scheduler")
    sched_cpu = (win["cpu_s"] / win["window_s"]) * wall / rounds if win else None
    return {
        "run": run, "n": n, "topology": topology, "tool": "mosaik", "simulator_type": "time-based",
        "connections": "time_shifted", "federate": "mosaik simulator process (one Agent entity)",
        "degree": max(len(x) for x in in_nbrs), "rounds": rounds, "warmup_rounds": warmup,
        "wall_s": wall, "rounds_per_s": rounds / wall,
        "rounds_per_s_per_agent": common.summarize(r["rounds"] / (r["t1"] - r["t0"]) for r in results),
        "rss_kb_per_federate": common.summarize(r["vmrss_kb"] for r in results),
        "vmhwm_kb_max": max(r["vmhwm_kb"] for r in results),
        "scheduler_peak_rss_kb": sched_rss[0] or None, "scheduler_vmhwm_kb": sres.get("vmhwm_kb"),
        "cpu_s_total_federates": cpu_fed, "cpu_s_per_round_federates": cpu_fed / rounds,
        "cpu_s_per_round_scheduler": sched_cpu,
        "cpu_s_per_round_total": cpu_fed / rounds + (sched_cpu or 0.0),
        "scheduler_cpu_window_s": win["window_s"] if win else None, "cpu_tick_s": CPU_TICK,
        "startup_s_max": max(r["t_ready"] for r in results) - t_spawn,
        "startup_s_phases": {"scenario_to_sims_started": sres["started"] - t_spawn,
                             "connect": sres["connected"] - sres["started"],
                             "simulator_import_max": max(r["startup_s"]["import"] for r in results)},
        "messages_per_s": rounds * sum(len(x) for x in in_nbrs) / wall,
    }


def main() -> None:
    if len(sys.argv) == 3 and sys.argv[1] == SIM_FLAG:  # started by the mosaik scenario
        simulator_main(sys.argv[2])
        return
    p = common.make_parser(__doc__.split("\n\n")[0])
    common.add_peer_options(p)
    args = p.parse_args()
    if args.worker:
        scenario_worker(json.loads(args.worker))
        return
    try:
        import mosaik  # noqa: F401
        import mosaik_api_v3  # noqa: F401
    except ImportError:
        raise SystemExit("mosaik is not installed (pip install mosaik); this benchmark is optional")

    cases, rows = common.run_peer_cases(
        args, lambda n, topo, rounds: run_case(n, topo, rounds, args.degree, args.seed, args.timeout),
        default_rounds, lambda c: {
            "sim_cpu_ms/round": 1000 * c["cpu_s_per_round_federates"],
            "sched_cpu_ms/round": (1000 * c["cpu_s_per_round_scheduler"]
                                   if c["cpu_s_per_round_scheduler"] is not None else None),
            "sim_rss_MB_med": c["rss_kb_per_federate"]["median"] / 1024,
            "sched_rss_MB": (c["scheduler_peak_rss_kb"] or 0) / 1024,
            "startup_s": c["startup_s_max"]})
    print()
    common.print_table(rows, title="mosaik lockstep rounds (time-based, time-shifted ring, one process per simulator)")
    path = common.write_results(NAME, {"quick": args.quick, "cases": cases}, args.out)
    print(f"\nwrote {path}")


if __name__ == "__main__":
    common.run_main(main)
