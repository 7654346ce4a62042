"""RK4 steps per second of the real runtime (``consensus run``), with its baselines in one run.

Every case is a real ``consensus run FILE --runs-dir TMP --run-id ID --no-check``:
one OS process per agent (own Zenoh session) plus the monitor and the
launcher's router, four lockstep exchange rounds per RK4 step. Scenarios
(written as TOML into a temporary directory):

  paper        scenarios/paper.toml as is (4 agents, G1/G2 switching, 3000 steps)
  ring-N       preset "ring", N agents
  random-N     preset "random_balanced" (fixed graph seed), N agents

Rings and random digraphs have heterogeneous SISO plants cycling through the
paper's four agents (agent 3 with C = [0, 0, 1]: minimal, no zero at s = 0),
x0 given in the file, h = 0.01, t_final = 10 (1000 steps), schedule "fixed".

Per case, from the agents' result files (runs/<id>/agent-<i>.json):
steps/s = the minimum over agents (the pace of the run; in lockstep they
agree to a few %), per-agent RSS (max and median, VmRSS at the end),
launch_to_first_step (max), plus the wall time of the whole command. Each
case runs with telemetry on (the default: monitor + .rrd recording) and with
``--no-telemetry``; the agent mode is the launcher's default (no ``--agent-mode``; read from
the runtime's parser: formerly ``auto`` = peer for N <= 8, client of the
router above, now ``client``) and, at N = 4 and 16, also every other mode,
to show the choice.

In the same command, so that ratios are taken within one run on a noisy
machine:
  * the in-process reference ``agent_runtime.core.network.simulate`` on the same
    scenario (designs not timed), in a worker process -> reference steps/s;
  * the Zenoh round trip (``zenoh_latency.run_variant``, the runtime's stage
    message size, express off, blocking recv) at the start and at the end;
  * the pure Zenoh lockstep (``lockstep_zenoh.run_case``, ring) on the runtime's own transport:
    secure (mutual TLS, the same default-deny policies), the links of the runtime's default agent
    mode (``direct``: a peer session linked to the neighbours, for peers; ``router``: clients of
    one router, for clients) and the runtime's agents' zenoh threads (one, ``AGENT_ZENOH_RUNTIME``);
  * the peers' ring lockstep at N = 4 and 16 (``--peer-ns``; ``--peers``, default all three):
    HELICS (``lockstep_helics.run_case``), mosaik 3 (``lockstep_mosaik.run_case``: one
    simulator process per agent, time-shifted connections) and dora-rs (``lockstep_dora.run_case``:
    one Python node per agent under ``dora run``); each skipped with a note if it is not importable.

    python benchmarks/runtime_steps.py --quick     # N = 2, 4, 16 + paper, < 3 min
    python benchmarks/runtime_steps.py             # N = 2..64, < 25 min

Every child runs under common.WorkerPool (own process group, killed on
timeout, failure or Ctrl-C); after each runtime case the script also looks
for any process still carrying the run id and kills it by pid.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

NAME = "runtime_steps"
ROOT = common.BENCH_DIR.parent
PAPER = ROOT / "scenarios" / "paper.toml"
H = 0.01
T_FINAL = 10.0          # 1000 steps
GRAPH_SEED = 7          # random_balanced(N, seed = GRAPH_SEED)
X0_SEED = 2024
MODES = {"choices": [], "default": None, "auto_peer_max": 8}  # filled by runtime_modes() in main
CPU_TICK = 0.1          # s between /proc samples of the agents' CPU (run_runtime(sample_cpu=True)), N <= 16


def cpu_tick(n: int) -> float:
    """The /proc sampling period for n agents: each tick reads 2 small files per agent in the driver."""
    return CPU_TICK if n <= 16 else 0.25


def runtime_modes() -> dict:
    """What ``consensus run --agent-mode`` accepts and defaults to, read from the runtime's own parser
    (the option has changed: 'auto' = peer up to AUTO_PEER_MAX agents, client beyond, or 'client')."""
    import argparse
    sys.path.insert(0, str(ROOT))
    from agent_runtime.cli import build_parser

    info = {"choices": [], "default": None, "auto_peer_max": 8}
    for a in build_parser()._actions:
        if isinstance(a, argparse._SubParsersAction) and "run" in a.choices:
            for b in a.choices["run"]._actions:
                if "--agent-mode" in b.option_strings:
                    info["choices"], info["default"] = list(b.choices or []), b.default
    try:
        from agent_runtime.launch.launcher import AUTO_PEER_MAX
        info["auto_peer_max"] = AUTO_PEER_MAX
    except ImportError:
        pass
    return info


def effective_mode(n: int, mode: str) -> str:
    """The zenoh mode the agents really get: 'default' = no --agent-mode flag."""
    m = MODES["default"] if mode == "default" else mode
    if m == "auto":
        return "peer" if n <= MODES["auto_peer_max"] else "client"
    return m or "peer"


def lockstep_connectivity(mode: str) -> str:
    """lockstep_zenoh's connectivity that matches a secure agent mode of the runtime."""
    return "direct" if mode == "peer" else "router"

# The paper's four agents (sys:agent), agent 3 corrected to C = [0, 0, 1].
PLANTS = [
    {"A": [[1.0]], "B": [[1.0]], "C": [[1.0]]},
    {"A": [[0.0, 1.0], [-1.0, 0.0]], "B": [[0.0], [1.0]], "C": [[1.0, 0.0]]},
    {"A": [[0.0, 1.0, 0.0], [-1.0, 0.0, 1.0], [2.0, 0.0, 1.0]], "B": [[0.0], [1.0], [1.0]],
     "C": [[0.0, 0.0, 1.0]]},
    {"A": [[0.0, 1.0], [0.0, 0.0]], "B": [[0.0], [1.0]], "C": [[1.0, 0.0]]},
]


# --------------------------------------------------------------------------
# scenario files
# --------------------------------------------------------------------------

def _toml_value(v) -> str:
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    return str(v)


def _x0(agent_id: int, n: int) -> list[float]:
    import random
    rng = random.Random(X0_SEED * 1000 + agent_id)
    return [round(rng.uniform(-1.0, 1.0), 6) for _ in range(n)]


def scenario_toml(topology: str, n: int, t_final: float = T_FINAL) -> str:
    """A ring or random balanced digraph of n heterogeneous SISO agents on a fixed graph,
    h = H, t_final (default 1000 steps)."""
    name = f"{topology}-{n}"
    lines = [
        "# generated by benchmarks/runtime_steps.py",
        f"name = {_toml_value(name)}",
        f"description = {_toml_value(f'benchmark: {n} paper plants (cycled) on a {topology} graph')}",
        f"h = {H!r}",
        f"t_final = {float(t_final)!r}",
        "seed = 1",
        'controller = "state"',
        "telemetry_every = 50",
        "",
        "[defaults.k]",
        'method = "lqr"',
        "q = 1.0",
        "r = 1.0",
    ]
    for i in range(1, n + 1):
        p = PLANTS[(i - 1) % len(PLANTS)]
        lines += ["", "[[agents]]", f"id = {i}"]
        for key in ("A", "B", "C"):
            lines.append(f"{key} = {_toml_value(p[key])}")
        lines.append(f"x0 = {_toml_value(_x0(i, len(p['A'])))}")
    lines += ["", "[topology]", 'schedule = "fixed"', "", "[topology.graphs.G]"]
    if topology == "ring":
        lines.append('preset = "ring"')
    elif topology == "random":
        lines += ['preset = "random_balanced"', f"seed = {GRAPH_SEED}"]
    else:
        raise ValueError(topology)
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------
# worker: the in-process reference
# --------------------------------------------------------------------------

def reference_worker(cfg: dict) -> None:
    """Design (untimed) and simulate each scenario in process; one result for all of them."""
    common.worker_setup(cfg["deadline_s"])
    sys.path.insert(0, str(ROOT))
    from agent_runtime.contract import protocol
    from agent_runtime.core.agent_designs import design_network
    from agent_runtime.core.network import simulate
    from agent_runtime.core.scenario import load_scenario

    out = {}
    for key, path in cfg["scenarios"].items():
        spec = load_scenario(path)
        union = spec.schedule.union()
        in_deg = [len(union.in_neighbours(i)) for i in spec.ids]
        t0 = time.perf_counter()
        dyn = {i: d for i, (d, _) in design_network(spec).items()}
        t_design = time.perf_counter() - t0
        best = math.inf
        for _ in range(cfg["repeat"] if len(spec.ids) <= 16 else 1):
            t0 = time.perf_counter()
            ref = simulate(spec, dyn)
            best = min(best, time.perf_counter() - t0)
        fast = _time_fast_reference(spec, dyn, ref, cfg["repeat"] if len(spec.ids) <= 16 else 1)
        writer = protocol.Writer(protocol.Envelope(cfg["run_id"] + f"-00-{key}-off-client", spec.digest),
                                 protocol.Origin.new(max(spec.ids)))
        msg = writer.stage(spec.n_steps, 3, [0.123456789] * spec.agents[0].plant.m)
        out[key] = {
            "n_agents": len(spec.ids), "n_steps": spec.n_steps,
            "union_edges": sum(in_deg), "union_in_degree_max": max(in_deg),
            "union_in_degree_mean": sum(in_deg) / len(in_deg),
            # edges of each graph of the schedule (the paper switches between two)
            "edges_per_mode": [sum(len(m.in_neighbours(i)) for i in spec.ids) for m in spec.schedule.modes],
            "ref_elapsed_s": best, "ref_steps_per_s": spec.n_steps / best, "design_s": t_design,
            "stage_message_bytes": len(msg), **fast,
        }
        sys.stderr.write(f"reference {key}: {out[key]['ref_steps_per_s']:.1f} steps/s\n")
    common.emit_result({"references": out, **common.rss_kb()})


def _time_fast_reference(spec, dyn, ref, repeat: int) -> dict:
    """``agent_runtime.core.fast_reference.simulate_fast(spec, dynamics)`` timed like ``simulate``, if the module
    exists (it may not, in this revision), with its largest final-state deviation from ``simulate``."""
    import importlib.util

    if importlib.util.find_spec("agent_runtime.core.fast_reference") is None:
        return {"fast_available": False}
    try:
        from agent_runtime.core.fast_reference import simulate_fast

        best = math.inf
        for _ in range(repeat):
            t0 = time.perf_counter()
            res = simulate_fast(spec, dyn)
            best = min(best, time.perf_counter() - t0)
        dev = None
        states = getattr(res, "states", None)
        if states is not None:
            dev = max(float(abs(states[i][-1] - ref.states[i][-1]).max()) for i in spec.ids)
        return {"fast_available": True, "fast_elapsed_s": best, "fast_steps_per_s": spec.n_steps / best,
                "fast_max_final_state_dev": dev}
    except Exception as exc:  # another helper's module: a failure is reported, not fatal
        return {"fast_available": True, "fast_error": f"{type(exc).__name__}: {exc}"[:500]}


# --------------------------------------------------------------------------
# driver pieces
# --------------------------------------------------------------------------

def run_references(files: dict[str, Path], tag: str, repeat: int, timeout: float) -> dict:
    with common.WorkerPool() as pool:
        w = pool.spawn_worker(__file__, {"role": "reference", "scenarios": {k: str(v) for k, v in files.items()},
                                         "run_id": tag, "repeat": repeat, "deadline_s": timeout + 5},
                              name="reference")
        (res,) = pool.wait([w], timeout=timeout)
    return res["references"]


def run_bounds(n: int, n_steps: int) -> tuple[float, float]:
    """(--barrier-timeout, the driver's timeout) of one ``consensus run --no-check`` of n agents:
    start-up grows with N on 2 cores (ring-64: about a minute to the first step)."""
    barrier = 60.0 + 2.0 * n
    return barrier, barrier + 30.0 + n_steps * max(0.004, 0.0015 * n)


def _agent_pids(launcher_pid: int, known: dict[int, int]) -> None:
    """Add {agent id: pid} for the launcher's agent children not yet in ``known`` (their argv: ``agent ... --id I``)."""
    for pid in common.children(launcher_pid):
        if pid in known.values():
            continue
        try:
            argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"agent_runtime.cli" in argv and b"agent" in argv and b"--id" in argv:
            k = argv.index(b"--id")
            if k + 1 < len(argv) and argv[k + 1].isdigit():
                known.setdefault(int(argv[k + 1]), pid)


def _stepping(result_file: Path) -> bool:
    """The agent has passed the start barrier: it writes status "running" just before its first step."""
    try:
        return json.loads(result_file.read_text()).get("status") in ("running", "done")
    except (OSError, ValueError):
        return False


def run_runtime(path: Path, run_id: str, n: int, n_steps: int, telemetry: bool, mode: str,
                runs_dir: Path, extra_args: tuple[str, ...] = (), check: bool = False,
                sample_cpu: bool = False) -> dict:
    """One ``consensus run``; returns the measured row (status != 'ok' on failure).

    extra_args  more flags for ``consensus run`` (e.g. --insecure, --express, --zenoh-cfg K=V)
    check       keep the launcher's comparison with the in-process reference (default: --no-check)
    sample_cpu  sample every agent process's CPU from /proc/<pid>/stat over its stepping (from the
                tick it is seen "running" in its result file to its last tick alive), and the
                launcher's (the router lives in it) over the same span; also the launcher's wall
                time from the spawn to the last agent seen stepping
    """
    barrier, timeout = run_bounds(n, n_steps)
    if check:
        timeout += 30.0 + 0.5 * n  # the launcher designs and simulates the whole network afterwards
    argv = common.consensus_argv() + ["run", str(path), "--runs-dir", str(runs_dir), "--run-id", run_id,
                                      "--barrier-timeout", repr(barrier)]
    if not check:
        argv.append("--no-check")
    if mode != "default":
        argv += ["--agent-mode", mode]
    if not telemetry:
        argv.append("--no-telemetry")
    argv += list(extra_args)
    row = {"run_id": run_id, "telemetry": telemetry, "agent_mode": mode,
           "effective_mode": effective_mode(n, mode),
           "loadavg_before": os.getloadavg()[0], "argv": argv, "timeout_s": timeout}
    from agent_runtime.contract.run_folder import RunFolder

    error = None
    folder = RunFolder(runs_dir, run_id)
    pids: dict[int, int] = {}
    cpu = common.CpuWindows()
    seen_stepping: dict[int, float] = {}
    with common.WorkerPool() as pool:
        t0 = time.monotonic()
        proc = pool.spawn(argv, name=f"consensus run {run_id}", cwd=str(ROOT))

        def tick() -> None:
            if len(pids) < n:
                _agent_pids(proc.pid, pids)
            for i, pid in pids.items():
                if i not in seen_stepping and _stepping(folder.agent_result(i)):
                    seen_stepping[i] = time.monotonic()
                cpu.sample(i, pid, i in seen_stepping)
            cpu.sample("launcher", proc.pid, bool(seen_stepping))

        try:
            pool.wait([proc], timeout=timeout, require_result=False, tick=tick if sample_cpu else None,
                      tick_every=cpu_tick(n))
        except common.WorkerError as e:
            error = str(e)
        wall = time.monotonic() - t0
        launcher_out = proc.stdout_text()
        row["exit_code"] = proc.popen.returncode if wall <= timeout else None  # None: timed out, killed
        row["timed_out"] = wall > timeout
    left = common.reap_leftovers(run_id)
    if left:
        row["leftover_pids_killed"] = left
    row["wall_s"] = wall
    results = []
    for i in range(1, n + 1):
        try:
            results.append(json.loads(folder.agent_result(i).read_text()))
        except (OSError, ValueError):
            results.append(None)
    done = [r for r in results if r and r.get("status") == "done" and r.get("steps_per_second")]
    row["agents_done"] = len(done)
    if sample_cpu:
        # CPU rate over each window (a tick after the agent is seen running, to its last tick alive, which
        # takes in its final done-token wait) times its own time per round (n_steps / steps/s / rounds):
        # windows cut at tick resolution do not bias the figure
        win = cpu.result()
        per_round: dict = {}
        for k, r in enumerate(results, 1):
            if k in win and r and r.get("rounds") and r.get("steps_per_second"):
                per_round[k] = (win[k]["cpu_s"] / win[k]["window_s"]) * (n_steps / r["steps_per_second"]) / r["rounds"]
        paces = [r["steps_per_second"] for r in results if r and r.get("steps_per_second")]
        most = max(((r or {}).get("rounds") or 0 for r in results), default=0)
        row["cpu_proc"] = {
            "per_agent_s_per_round": [per_round.get(i) for i in range(1, n + 1)],
            "per_agent_window_s": [win[i]["window_s"] if i in win else None for i in range(1, n + 1)],
            "launcher_s_per_round": ((win["launcher"]["cpu_s"] / win["launcher"]["window_s"])
                                     * (n_steps / min(paces)) / most if "launcher" in win and paces and most else None),
            "agents_sampled": len(win) - ("launcher" in win), "tick_s": cpu_tick(n),
        }
        if len(seen_stepping) == n:
            row["launch_wall_to_stepping_s"] = max(seen_stepping.values()) - t0
    if done and (len(done) < n or error is not None):  # what the finished agents measured: a record, not a result
        row["partial"] = {"steps_per_s_min_done": min(r["steps_per_second"] for r in done),
                          "rss_mb_max_done": max((r["rss_mb"] or 0) for r in done)}
    if error is not None or len(done) != n:
        statuses = sorted({(r or {}).get("status", "no result") for r in results})
        row["status"] = "failed"
        row["error"] = (error or f"agents done {len(done)}/{n}; statuses {statuses}")[-3000:]
        row["launcher_tail"] = launcher_out[-1500:]
        for i, r in enumerate(results, 1):  # the first agent error, if any
            if r and r.get("error"):
                row["first_agent_error"] = f"agent {i}: {r['error']}"[:1500]
                break
        return row
    sps = [r["steps_per_second"] for r in done]
    rss = [r["rss_mb"] for r in done if r.get("rss_mb")]
    l2f = [r["launch_to_first_step"] for r in done if r.get("launch_to_first_step") is not None]
    cpr = [r["cpu_seconds"] / r["rounds"] for r in done if r.get("cpu_seconds") is not None and r.get("rounds")]
    row.update({
        "status": "ok",
        "steps_per_s": min(sps), "steps_per_s_max": max(sps),
        "rounds_per_s": 4.0 * min(sps),
        "rss_mb_max": max(rss) if rss else None, "rss_mb_median": common.median(rss) if rss else None,
        "launch_to_first_step_max_s": max(l2f) if l2f else None,
        "rejected_total": sum(sum((r.get("rejected") or {}).values()) for r in done),
        # AgentResult.cpu_seconds / rounds: user + sys of each agent process over its stepping, per round
        "cpu_s_per_round_per_agent": cpr or None,
    })
    if telemetry:
        try:
            mon = json.loads(folder.monitor_summary.read_text())
            row["recording_complete"] = bool(mon.get("complete"))
        except (OSError, ValueError):
            row["recording_complete"] = None
    shutil.rmtree(folder.path, ignore_errors=True)
    try:
        folder.recording.unlink()
    except OSError:
        pass
    return row


def measure_latency(payload: int, quick: bool) -> dict:
    import zenoh_latency
    n = 2000 if quick else 5000
    warm = max(100, n // 20)
    v = zenoh_latency.run_variant(payload, False, "recv", n, warm, 30 + (n + warm) * 0.005)
    v["loadavg_before"] = os.getloadavg()[0]
    return v


def measure_lockstep(n: int, connectivity: str, quick: bool, payload: int) -> dict:
    import lockstep_zenoh
    rounds = lockstep_zenoh.default_rounds(n, True)  # quick rounds: a few seconds per case
    if not quick:
        rounds *= 2
    # like with like: the runtime's security, links and zenoh threads (its router keeps zenoh's pools, as here)
    c = lockstep_zenoh.run_case(n, "ring", connectivity, rounds, False, 2, 1, None, secure=True,
                                payload=payload, zenoh_runtime=lockstep_zenoh.agent_zenoh_runtime())
    c["loadavg_before"] = os.getloadavg()[0]
    return c


def measure_helics(n: int, quick: bool) -> dict:
    """HELICS ring lockstep; full: 3 trials, the median kept (with every trial's rate)."""
    return _measure_peer("lockstep_helics", n, quick)


def helics_available() -> str | None:
    try:
        import helics  # noqa: F401
    except Exception as e:  # ImportError, or a broken native library
        return f"helics not importable ({type(e).__name__}: {e}); HELICS comparison skipped"
    return None


def _measure_peer(module: str, n: int, quick: bool) -> dict:
    """A peer's ring lockstep (``<module>.run_case``) with the HELICS rounds; full: 3 trials, the median kept."""
    import importlib
    mod = importlib.import_module(module)
    rounds = mod.default_rounds(n, True)
    if not quick:
        rounds *= 2
    load = os.getloadavg()[0]
    return common.median_trial([mod.run_case(n, "ring", rounds, 2, 1, None) for _ in range(1 if quick else 3)],
                               load)


def measure_mosaik(n: int, quick: bool) -> dict:
    """mosaik 3 ring lockstep (one simulator process per agent, time-shifted connections)."""
    return _measure_peer("lockstep_mosaik", n, quick)


def measure_dora(n: int, quick: bool) -> dict:
    """dora-rs ring lockstep (``dora run``, one Python node per agent, lossless input queues)."""
    return _measure_peer("lockstep_dora", n, quick)


def mosaik_available() -> str | None:
    try:
        import mosaik  # noqa: F401
        import mosaik_api_v3  # noqa: F401
    except Exception as e:
        return f"mosaik not importable ({type(e).__name__}: {e}); mosaik comparison skipped"
    return None


def dora_available() -> str | None:
    try:
        import dora  # noqa: F401
    except Exception as e:
        return f"dora-rs not importable ({type(e).__name__}: {e}); dora comparison skipped"
    import lockstep_dora
    if lockstep_dora.dora_command() is None:
        return "the dora command (dora-rs-cli) was not found; dora comparison skipped"
    return None


#: the peers runtime_steps compares with: name -> (label, measure, available, result key)
PEERS = {
    "helics": ("HELICS", measure_helics, helics_available, "lockstep_helics"),
    "mosaik": ("mosaik", measure_mosaik, mosaik_available, "lockstep_mosaik"),
    "dora": ("dora", measure_dora, dora_available, "lockstep_dora"),
}


def loglog_slope(xs: list[float], ys: list[float]) -> float | None:
    pts = [(math.log(x), math.log(y)) for x, y in zip(xs, ys) if x > 0 and y and y > 0]
    if len(pts) < 2:
        return None
    mx = sum(p[0] for p in pts) / len(pts)
    my = sum(p[1] for p in pts) / len(pts)
    sxx = sum((p[0] - mx) ** 2 for p in pts)
    return sum((p[0] - mx) * (p[1] - my) for p in pts) / sxx if sxx > 0 else None


# --------------------------------------------------------------------------
# profile: the paper's agents started by hand, one of them under a profiler
# --------------------------------------------------------------------------

CATEGORIES = (
    ("recv: blocked waiting for in-neighbours' stage values", "recv"),
    ("publisher put (z and telemetry)", "put"),
    ("msgpack pack/unpack (C)", "msgpack"),
    ("protocol.py: message building and checks (Python)", "wire"),
    ("zenoh other (try_recv, payload to_bytes, sample access)", "zenoh"),
    ("numpy + control law + RK4 + lockstep kernel (compute)", "compute"),
    ("telemetry buffer and stream (rows, tolist, resend)", "telemetry"),
    ("agent loop itself (exchange, waiting, receive, slots)", "loop"),
)

#: which of the agent's Python files are which category (by file name; builtins go by their caller's file)
_FILE_CATEGORY = {
    "protocol.py": "wire", "inbox.py": "wire", "async_wire.py": "wire",
    "control_law.py": "compute", "rk4.py": "compute", "lockstep.py": "compute",
    "telemetry.py": "telemetry",
    "agent.py": "loop", "exchange.py": "loop", "departure.py": "loop", "receive.py": "loop", "slots.py": "loop",
    "link.py": "loop",
}
_BLOCKING_CALLERS = {"block_on"}  # the ring's blocking recv: the stepping thread waits for its in-neighbours
_PUT_CALLERS = {"exchange", "put_telemetry", "put_z", "put_event", "row", "_resend", "send"}


def _file_category(filename: str) -> str | None:
    if "/numpy/" in filename:
        return "compute"
    if "msgpack" in filename:
        return "msgpack"
    if "/agent_runtime/" not in filename:
        return None
    return _FILE_CATEGORY.get(os.path.basename(filename))


def _category(func: tuple, stat) -> str | None:
    """The category of one profiled function, for the code as it is laid out now (agent/, core/, contract/)."""
    filename, _line, name = func
    if filename != "~":
        return _file_category(filename)
    callers = stat[4]
    caller_names = {c[2] for c in callers}
    if name.startswith("<method 'recv'") and caller_names & _BLOCKING_CALLERS:
        return "recv"
    if name.startswith("<method 'put'") and caller_names & _PUT_CALLERS:
        return "put"
    if "packb" in name or "unpackb" in name or "msgpack" in name:
        return "msgpack"
    if "try_recv" in name or "to_bytes" in name or "payload" in name:
        return "zenoh"
    # other builtins (len, dict.get, list.extend, struct.unpack_from, ...) count where their callers are
    cats = {c for c in (_file_category(f) for f, _, _ in callers) if c is not None}
    for cat in ("wire", "telemetry", "compute", "loop"):
        if cat in cats:
            return cat
    return None


def profiled_agent_worker(cfg: dict) -> None:
    """``consensus agent ARGS`` in this process under cProfile or pyinstrument.

    ``python -m cProfile -m agent_runtime.cli agent ...`` writes nothing, because ``consensus
    agent`` leaves through ``os._exit`` (to skip a slow interpreter teardown): so this wrapper
    runs the same ``agent_runtime.cli.main`` and dumps the profile from a patched ``os._exit``.
    """
    common.worker_setup(cfg["deadline_s"])
    sys.path.insert(0, str(ROOT))
    from agent_runtime import cli

    real_exit = os._exit
    done = []

    if cfg["profiler"] == "cprofile":
        import cProfile
        prof = cProfile.Profile()

        def finish() -> None:
            prof.disable()
            prof.dump_stats(cfg["out"])
        start = prof.enable
    else:
        from pyinstrument import Profiler
        from pyinstrument.renderers import ConsoleRenderer
        prof = Profiler(interval=0.001, async_mode="disabled")

        def finish() -> None:
            prof.stop()
            Path(cfg["out"]).write_text(prof.output(ConsoleRenderer(show_all=True, unicode=False, color=False)))
        start = prof.start

    def exit_with_profile(code: int = 0) -> None:
        if not done:
            done.append(1)
            finish()
        real_exit(code)

    os._exit = exit_with_profile
    start()
    code = 1
    try:
        code = cli.main(cfg["argv"])
    finally:
        exit_with_profile(code or 0)


def profile_breakdown(prof_path: Path, n_steps: int) -> dict:
    import pstats

    st = pstats.Stats(str(prof_path))
    total = {k: 0.0 for _, k in CATEGORIES}
    detail: dict[str, list] = {k: [] for _, k in CATEGORIES}
    run_steps_ct = None
    for func, stat in st.stats.items():
        if func[2] == "run_steps" and func[0].endswith("agent.py"):
            run_steps_ct = stat[3]
        cat = _category(func, stat)
        if cat is None:
            continue
        tt = stat[2]
        total[cat] += tt
        detail[cat].append((tt, stat[1], f"{os.path.basename(func[0])}:{func[1]}({func[2]})"))
    out = {"n_steps": n_steps, "run_steps_cumtime_s": run_steps_ct,
           "run_steps_us_per_step": (1e6 * run_steps_ct / n_steps) if run_steps_ct else None,
           "categories": []}
    for label, key in CATEGORIES:
        top = sorted(detail[key], reverse=True)[:4]
        out["categories"].append({
            "key": key, "label": label, "seconds": total[key], "us_per_step": 1e6 * total[key] / n_steps,
            "share_of_run_steps": (total[key] / run_steps_ct) if run_steps_ct else None,
            "top": [{"fn": f, "seconds": t, "calls": c} for t, c, f in top]})
    covered = sum(total.values())
    out["unattributed_in_run_steps_s"] = (run_steps_ct - covered) if run_steps_ct else None
    return out


def run_by_hand(scenario: Path, profile_id: int | None, profiler: str, workdir: Path, mode: str = "peer") -> dict:
    """Router + every agent by hand (--no-monitor); agent ``profile_id`` under ``profiler``."""
    sys.path.insert(0, str(ROOT))
    from agent_runtime.core.scenario import load_scenario

    spec = load_scenario(str(scenario))
    (port,) = common.free_ports(1)
    ep = common.zenoh_endpoint(port)
    run_id = f"prof{os.getpid()}x{int(time.time() * 1000) % 10**7}"
    cli = [sys.executable, "-m", "agent_runtime.cli"]
    prof_out = workdir / f"{run_id}.{ 'prof' if profiler == 'cprofile' else 'txt'}"
    with common.WorkerPool() as pool:
        router = pool.spawn(cli + ["router", "--listen", ep], name="router", cwd=str(ROOT))
        common.wait_port(port, timeout=30, proc=router)
        agents = []
        for i in spec.ids:
            args = ["agent", str(scenario), "--id", str(i), "--connect", ep, "--no-monitor", "--run-id", run_id,
                    "--result", str(workdir / f"{run_id}-agent-{i}.json"), "--mode", mode]
            if i == profile_id and profiler in ("cprofile", "pyinstrument"):
                agents.append(pool.spawn_worker(__file__, {
                    "role": "profiled_agent", "profiler": profiler, "out": str(prof_out), "argv": args,
                    "deadline_s": 150 + spec.n_steps * 0.02}, name=f"agent {i}"))
            else:
                agents.append(pool.spawn(cli + args, name=f"agent {i}", cwd=str(ROOT)))
        # CPU per thread of every agent (and the router) over the stepping window only: snapshot when
        # the agent logs that it starts stepping, keep the last snapshot before it exits.
        timeout = 120 + spec.n_steps * 0.02
        end = time.monotonic() + timeout
        first: dict[str, dict] = {}
        last: dict[str, dict] = {}
        router_first = router_last = None
        while any(a.popen.poll() is None for a in agents) and time.monotonic() < end:
            for a in agents:
                if a.popen.poll() is not None:
                    continue
                snap = _thread_cpu(a.pid)
                if not snap:
                    continue
                if a.name not in first:
                    if "stepping" in a.stderr_tail(6000):
                        first[a.name] = snap
                        if router_first is None:
                            router_first = _thread_cpu(router.pid)
                else:  # merge: a thread that has ended keeps its last value
                    last.setdefault(a.name, {}).update(snap)
            if first:
                router_last = {**(router_last or {}), **_thread_cpu(router.pid)}
            time.sleep(0.02)
        pool.wait(agents, timeout=max(1.0, end - time.monotonic()), require_result=False)
    common.reap_leftovers(run_id)
    res = {i: json.loads((workdir / f"{run_id}-agent-{i}.json").read_text()) for i in spec.ids}
    cpu = {}
    for i in spec.ids:
        name = f"agent {i}"
        if name in first and name in last:
            d = _cpu_delta(first[name], last[name])
            cpu[i] = {k: 1e6 * v / spec.n_steps for k, v in d.items()}  # us per step
    if router_first and router_last:
        cpu["router"] = {k: 1e6 * v / spec.n_steps for k, v in _cpu_delta(router_first, router_last).items()}
    return {"run_id": run_id, "profiler": profiler if profile_id else None, "profiled_agent": profile_id,
            "agent_mode": mode,
            "n_steps": spec.n_steps, "steps_per_s": {i: r["steps_per_second"] for i, r in res.items()},
            "rss_mb": {i: r["rss_mb"] for i, r in res.items()}, "profile_file": str(prof_out),
            "cpu_us_per_step": cpu, "loadavg_before": os.getloadavg()[0]}


_CLK = os.sysconf("SC_CLK_TCK")


def _thread_cpu(pid: int) -> dict[str, tuple[str, float]]:
    """{tid: (label, CPU seconds user + system)}; label 'main' for the main thread, else the thread's
    comm (zenoh's runtime threads are named: 'tx-0', 'rx-1', 'net-0', 'acc-0', ...)."""
    out: dict[str, tuple[str, float]] = {}
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return out
    for tid in tids:
        try:
            with open(f"/proc/{pid}/task/{tid}/stat") as f:
                raw = f.read()
        except OSError:
            continue
        comm = raw[raw.index("(") + 1:raw.rindex(")")]
        fields = raw[raw.rindex(")") + 2:].split()
        out[tid] = ("main" if tid == str(pid) else comm, (int(fields[11]) + int(fields[12])) / _CLK)
    return out


def _cpu_delta(a: dict[str, tuple[str, float]], b: dict[str, tuple[str, float]]) -> dict[str, float]:
    """CPU seconds per thread label between two snapshots (b: the last value seen of every thread)."""
    d: dict[str, float] = {}
    for tid, (label, secs) in b.items():
        d[label] = d.get(label, 0.0) + secs - (a[tid][1] if tid in a else 0.0)
    d = {k: v for k, v in d.items() if v > 0}
    d["total"] = sum(d.values())
    return d


def profile_main(agent_id: int, out: Path | None, mode: str = "peer") -> None:
    tmp = Path(tempfile.mkdtemp(prefix="runtime-profile-"))
    doc: dict = {"scenario": str(PAPER), "profiled_agent": agent_id, "agent_mode": mode, "runs": []}
    try:
        print(f"profile: paper scenario by hand (router + 4 {mode} agents, --no-monitor, telemetry published), "
              f"agent {agent_id} profiled; load {os.getloadavg()[0]:.2f}", flush=True)
        base = run_by_hand(PAPER, None, "none", tmp, mode)
        doc["runs"].append(base)
        print(f"  no profiler:  {min(base['steps_per_s'].values()):.1f} steps/s", flush=True)
        prof = run_by_hand(PAPER, agent_id, "cprofile", tmp, mode)
        doc["runs"].append(prof)
        print(f"  cProfile:     {min(prof['steps_per_s'].values()):.1f} steps/s", flush=True)
        bd = profile_breakdown(Path(prof["profile_file"]), prof["n_steps"])
        doc["cprofile_breakdown"] = bd
        import io
        import pstats
        buf = io.StringIO()
        pstats.Stats(prof["profile_file"], stream=buf).sort_stats("tottime").print_stats(30)
        doc["cprofile_top30_tottime"] = buf.getvalue()
        try:
            import pyinstrument  # noqa: F401
            pyi = run_by_hand(PAPER, agent_id, "pyinstrument", tmp, mode)
            doc["runs"].append(pyi)
            print(f"  pyinstrument: {min(pyi['steps_per_s'].values()):.1f} steps/s", flush=True)
            doc["pyinstrument_text"] = Path(pyi["profile_file"]).read_text(errors="replace")[:60000]
        except ImportError:
            doc["notes"] = ["pyinstrument not installed: only cProfile"]
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    for run in doc["runs"]:
        wall_us = 1e6 / min(run["steps_per_s"].values())
        rows, total = [], 0.0
        for who, c in run["cpu_us_per_step"].items():
            other = {k: v for k, v in c.items() if k not in ("main", "total")}
            top = ", ".join(f"{k} {v:.0f}" for k, v in sorted(other.items(), key=lambda kv: -kv[1])[:4])
            rows.append({"process": who, "main thread us/step": c.get("main", 0.0),
                         "other threads us/step": c["total"] - c.get("main", 0.0), "total": c["total"],
                         "busiest other threads": top})
            total += c["total"]
        run["cpu_us_per_step_sum"] = total
        run["wall_us_per_step"] = wall_us
        run["cpu_utilisation_of_2_cores"] = total / (wall_us * (os.cpu_count() or 2))
        print()
        common.print_table(rows, title=f"CPU per RK4 step, {run['profiler'] or 'no profiler'}: wall {wall_us:.0f} "
                                       f"us/step; all processes together {total:.0f} us CPU/step = "
                                       f"{100 * run['cpu_utilisation_of_2_cores']:.0f}% of {os.cpu_count()} cores")
    print(f"\ncProfile of agent {agent_id}: run_steps {bd['run_steps_cumtime_s']:.2f} s for {bd['n_steps']} steps "
          f"= {bd['run_steps_us_per_step']:.0f} us/step (profiled)")
    common.print_table([{"where": c["label"], "us/step": c["us_per_step"],
                         "share": c["share_of_run_steps"]} for c in bd["categories"]])
    print(f"unattributed: {bd['unattributed_in_run_steps_s']:.3f} s")
    path = common.write_results("runtime_profile", doc, out)
    print(f"\nwrote {path}")


# --------------------------------------------------------------------------
# plan and main
# --------------------------------------------------------------------------

def build_plan(quick: bool, ns: list[int]) -> list[dict]:
    """The runtime cases, in order: the paper first, then by N.

    full:  paper on/off (3 trials each, interleaved); ring on/off at every N (ring-4 and ring-16
           with telemetry on: 3 trials); random on at every N, off for N <= 16
           (the largest N first after the paper, when it is >= 32);
           at N = 4 and 16 (ring, telemetry on) also the agent mode that auto does not pick
    quick: paper on/off; ring on/off at every N; random on at the largest N;
           the other agent mode at N = 4 only
    """
    trials = 1 if quick else 3  # the headline cases (paper; ring-4 and ring-16 against HELICS)
    plan = [{"scenario": "paper", "n": 4, "telemetry": tel, "mode": "default"}
            for _ in range(trials) for tel in (True, False)]  # trials interleaved on/off

    def add(topo, n, tel, mode="default"):
        plan.append({"scenario": f"{topo}-{n}", "topology": topo, "n": n, "telemetry": tel, "mode": mode})

    # the largest N right after the paper (a target, and the longest runs: the budget must not cut it)
    big = max(ns)
    for n in ([big] + [x for x in ns if x != big]) if big >= 32 else ns:
        add("ring", n, True)
        add("ring", n, False)
        if n in (4, 16) and (not quick or n == 4):
            for other in MODES["choices"]:
                if other != "auto" and other != effective_mode(n, "default"):
                    add("ring", n, True, other)
        if not quick or n == max(ns):
            add("random", n, True)
            if not quick and n <= 16:
                add("random", n, False)
        if n in (4, 16):
            for _ in range(trials - 1):
                add("ring", n, True)
    return plan


def main() -> None:
    p = common.make_parser(__doc__.split("\n\n")[0])
    p.add_argument("--ns", default=None, help="comma-separated N (default 2,4,16 quick; 2,4,8,16,32,64 full)")
    p.add_argument("--peer-ns", "--helics-ns", dest="peer_ns", default="4,16",
                   help="N of the comparison with the peers (HELICS, mosaik, dora; default 4,16)")
    p.add_argument("--peers", default=",".join(PEERS),
                   help=f"comma-separated peers to compare with, of {','.join(PEERS)} (default all; '' for none)")
    p.add_argument("--budget", type=float, default=None,
                   help="seconds; once passed, remaining cases are skipped (default 150 quick, 1380 full)")
    p.add_argument("--no-baselines", action="store_true", help="runtime cases only (no latency/lockstep/peers)")
    p.add_argument("--only", default=None, metavar="CASES",
                   help="comma-separated scenario names to keep, e.g. paper,ring-64 (development)")
    p.add_argument("--profile", type=int, metavar="AGENT", default=None,
                   help="instead of the benchmark: run the paper's agents by hand (router + 4 agents, "
                        "--no-monitor), agent AGENT under cProfile (and pyinstrument if installed); "
                        "writes benchmarks/results/runtime_profile.json")
    p.add_argument("--profile-mode", choices=("peer", "client"), default="peer",
                   help="zenoh mode of the hand-started agents (default peer: `consensus agent`'s default)")
    args = p.parse_args()
    if args.worker:
        cfg = json.loads(args.worker)
        if cfg["role"] == "reference":
            reference_worker(cfg)
        elif cfg["role"] == "profiled_agent":
            profiled_agent_worker(cfg)
        return
    if args.profile is not None:
        profile_main(args.profile, args.out, args.profile_mode)
        return

    t_begin = time.monotonic()
    MODES.update(runtime_modes())
    budget = args.budget or (150.0 if args.quick else 1380.0)
    ns = [int(x) for x in (args.ns or ("2,4,16" if args.quick else "2,4,8,16,32,64")).split(",")]
    peer_ns = [int(x) for x in args.peer_ns.split(",") if x]
    peers = [x for x in args.peers.split(",") if x]
    unknown = [x for x in peers if x not in PEERS]
    if unknown:
        p.error(f"unknown peers {unknown}; choose from {','.join(PEERS)}")
    tag = f"rtb{os.getpid()}x{int(time.time()) % 100000}"
    tmp = Path(tempfile.mkdtemp(prefix="runtime-steps-"))
    scen_dir, runs_dir = tmp / "scenarios", tmp / "runs"
    scen_dir.mkdir()
    runs_dir.mkdir()
    notes: list[str] = []
    skipped: list[str] = []

    def over_budget(what: str) -> bool:
        if time.monotonic() - t_begin > budget:
            skipped.append(what)
            print(f"  SKIPPED (budget {budget:.0f}s passed): {what}", flush=True)
            return True
        return False

    plan = build_plan(args.quick, ns)
    if args.only:
        keep = set(args.only.split(","))
        plan = [c for c in plan if c["scenario"] in keep]
    files: dict[str, Path] = {"paper": PAPER}
    files_n: dict[str, int] = {"paper": 4}
    for case in plan:
        if case["scenario"] not in files:
            f = scen_dir / f"{case['scenario']}.toml"
            f.write_text(scenario_toml(case["topology"], case["n"]))
            files[case["scenario"]], files_n[case["scenario"]] = f, case["n"]
    print(f"runtime_steps: {len(plan)} runtime cases, N = {ns}, scenarios in {scen_dir}; "
          f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs", flush=True)

    try:
        # ---- references (in-process), one per scenario -------------------------
        refs: dict[str, dict] = {}
        keys = list(dict.fromkeys(c["scenario"] for c in plan))
        t_ref = 60 + sum(2.0 + 0.5 * files_n[k] for k in keys)
        try:
            refs = run_references({k: files[k] for k in keys}, tag, 2, timeout=t_ref)
            for key, ref in refs.items():
                print(f"  reference {key:10s}: {ref['ref_steps_per_s']:8.1f} steps/s in process "
                      f"({ref['union_edges']} edges)", flush=True)
        except common.WorkerError as e:
            notes.append(f"in-process reference failed: {str(e)[:300]}")
            print(f"  in-process reference: FAILED {str(e).splitlines()[0]}", flush=True)
        msg_bytes = max((r["stage_message_bytes"] for r in refs.values()), default=75)

        # ---- baselines --------------------------------------------------------
        latency: list[dict] = []
        lockstep: dict[int, dict] = {}
        measured: dict[str, dict[int, dict]] = {name: {} for name in PEERS}
        peer_notes: dict[str, str | None] = {}
        for name in peers:
            peer_notes[name] = PEERS[name][2]()
            if peer_notes[name]:
                notes.append(peer_notes[name])
                print("  " + peer_notes[name], flush=True)
        if not args.no_baselines:
            try:
                v = measure_latency(msg_bytes, args.quick)
                latency.append(v)
                print(f"  zenoh RTT ({v['payload_bytes']} B, express off): median {v['rtt_us']['median']:.1f} us, "
                      f"one-way {v['one_way_us_median']:.1f} us", flush=True)
            except common.WorkerError as e:
                notes.append(f"zenoh latency failed: {str(e)[:300]}")

        # ---- runtime cases, with each N's lockstep / HELICS next to them -------
        rows: list[dict] = []
        seen_n: set[int] = set()
        seen_lat: set[int] = set()
        for k, case in enumerate(plan):
            n = case["n"]
            if not args.no_baselines and case["scenario"] != "paper" and n not in seen_n:
                seen_n.add(n)
                conn = lockstep_connectivity(effective_mode(n, "default"))
                if not over_budget(f"lockstep_zenoh N={n}"):
                    try:
                        lockstep[n] = measure_lockstep(n, conn, args.quick, msg_bytes)
                        print(f"  lockstep_zenoh N={n:3d} ring {conn}: {lockstep[n]['rounds_per_s']:8.1f} rounds/s",
                              flush=True)
                    except common.WorkerError as e:
                        notes.append(f"lockstep_zenoh N={n} {conn} failed: {str(e)[:300]}")
                        print(f"  lockstep_zenoh N={n}: FAILED {str(e).splitlines()[0]}", flush=True)
                for name in peers:
                    key = PEERS[name][3]
                    if n not in peer_ns or peer_notes[name] or over_budget(f"{name} N={n}"):
                        continue
                    try:
                        measured[name][n] = PEERS[name][1](n, args.quick)
                        print(f"  {key} N={n:3d} ring: {measured[name][n]['rounds_per_s']:8.1f} rounds/s",
                              flush=True)
                    except common.WorkerError as e:
                        notes.append(f"{key} N={n} failed: {str(e)[:300]}")
                        print(f"  {key} N={n}: FAILED {str(e).splitlines()[0]}", flush=True)
            if not args.no_baselines and case["scenario"] != "paper" and n not in seen_lat:
                seen_lat.add(n)
                if not over_budget(f"zenoh latency before N={n}"):
                    try:
                        v = measure_latency(msg_bytes, True)
                        latency.append(v)
                        print(f"  zenoh RTT: median {v['rtt_us']['median']:.1f} us", flush=True)
                    except common.WorkerError as e:
                        notes.append(f"zenoh latency before N={n} failed: {str(e)[:300]}")
            label = (f"{case['scenario']} tel={'on ' if case['telemetry'] else 'off'} mode={case['mode']}")
            if over_budget(label):
                continue
            run_id = f"{tag}-{k:02d}-{case['scenario']}-{'on' if case['telemetry'] else 'off'}-{case['mode']}"
            n_steps = refs.get(case["scenario"], {}).get("n_steps") or (3000 if case["scenario"] == "paper" else 1000)
            row = {"case": case["scenario"], "topology": case.get("topology", "paper"), "n": n,
                   "n_steps": n_steps,
                   **run_runtime(files[case["scenario"]], run_id, n, n_steps, case["telemetry"], case["mode"],
                                 runs_dir)}
            ref = refs.get(case["scenario"])
            if ref:
                row["union_edges"] = ref["union_edges"]
                row["in_degree_mean"] = ref["union_in_degree_mean"]
                row["in_degree_max"] = ref["union_in_degree_max"]
                row["ref_steps_per_s"] = ref["ref_steps_per_s"]
                if row["status"] == "ok":
                    row["runtime_over_reference"] = row["steps_per_s"] / ref["ref_steps_per_s"]
            rows.append(row)
            if row["status"] == "ok":
                print(f"  {label:34s}: {row['steps_per_s']:8.1f} steps/s  rss max {row['rss_mb_max']:.1f} MB  "
                      f"first step {row['launch_to_first_step_max_s']:.1f} s  wall {row['wall_s']:.1f} s", flush=True)
            else:
                print(f"  {label:34s}: FAILED ({row['error'].splitlines()[0][:160]})", flush=True)

        if not args.no_baselines and not over_budget("zenoh latency (end)"):
            try:
                v = measure_latency(msg_bytes, args.quick)
                latency.append(v)
                print(f"  zenoh RTT again: median {v['rtt_us']['median']:.1f} us", flush=True)
            except common.WorkerError as e:
                notes.append(f"zenoh latency (end) failed: {str(e)[:300]}")
    finally:
        left = common.reap_leftovers(str(tmp)) + common.reap_leftovers(tag)  # e.g. a design worker of a killed agent
        if left:
            notes.append(f"killed leftover processes {left}")
        shutil.rmtree(tmp, ignore_errors=True)

    trials = rows
    rows = aggregate(trials)
    helics = measured["helics"]
    doc = analyse(rows, latency, lockstep, helics, args.quick,
                  peers={name: measured[name] for name in PEERS if name != "helics"})
    doc.update({"quick": args.quick, "ns": ns, "agent_modes": dict(MODES), "notes": notes, "skipped": skipped,
                "elapsed_s": time.monotonic() - t_begin, "budget_s": budget,
                "scenario_params": {"h": H, "t_final": T_FINAL, "graph_seed": GRAPH_SEED, "x0_seed": X0_SEED,
                                    "plants": "paper agents 1..4 cycled (agent 3: C = [0, 0, 1])"},
                "cases": rows, "trials": trials, "references": refs, "zenoh_latency": latency,
                "lockstep_zenoh": {str(k): v for k, v in lockstep.items()},
                "peers": peers, "peer_ns": peer_ns,
                **{PEERS[name][3]: {str(k): v for k, v in measured[name].items()} for name in PEERS}})
    print_report(doc)
    path = common.write_results(NAME, doc, args.out)
    print(f"\nwrote {path}  ({doc['elapsed_s']:.0f} s)")


# --------------------------------------------------------------------------
# analysis and report
# --------------------------------------------------------------------------

def aggregate(trials: list[dict]) -> list[dict]:
    """One row per (case, telemetry, mode): the median trial by steps/s (the lower one of two).

    A case is 'ok' only if every trial was; a failed case keeps its first failure and the
    steps/s of its successful trials (for the record, not as a result)."""
    groups: dict[tuple, list[dict]] = {}
    for t in trials:
        groups.setdefault((t["case"], t["telemetry"], t["agent_mode"]), []).append(t)
    rows = []
    for ts in groups.values():
        ok = [t for t in ts if t["status"] == "ok"]
        if len(ok) == len(ts):
            row = dict(sorted(ok, key=lambda t: t["steps_per_s"])[(len(ok) - 1) // 2])
        else:
            row = dict(next(t for t in ts if t["status"] != "ok"))
            row["trials_ok_steps_per_s"] = [t["steps_per_s"] for t in ok]
        row["trials"] = len(ts)
        row["trials_steps_per_s"] = [t.get("steps_per_s") for t in ts]
        rows.append(row)
    return rows


def _find(rows, case, telemetry=True, mode="default"):
    for r in rows:
        if r["case"] == case and r["telemetry"] == telemetry and r["agent_mode"] == mode and r["status"] == "ok":
            return r
    return None


def _vs_peer(rows: list[dict], peer: dict[int, dict], key: str) -> list[dict]:
    """runtime rounds/s (4 x steps/s) / the peer's rounds/s on ring-N, telemetry on and off."""
    out = []
    for n, pc in sorted(peer.items()):
        for tel in (True, False):
            r = _find(rows, f"ring-{n}", tel)
            if r:
                out.append({"n": n, "telemetry": tel, "runtime_rounds_per_s": r["rounds_per_s"],
                            f"{key}_rounds_per_s": pc["rounds_per_s"],
                            "ratio": r["rounds_per_s"] / pc["rounds_per_s"]})
    return out


def analyse(rows, latency, lockstep, helics, quick, peers: dict[str, dict[int, dict]] | None = None) -> dict:
    """The ratios and targets; ``peers`` = {"mosaik": {n: case}, "dora": {...}} adds ``vs_<peer>`` lists."""
    one_way = [v["one_way_us_median"] for v in latency]
    ow = common.median(one_way) if one_way else None
    for r in rows:
        if r["status"] != "ok":
            continue
        if ow:
            r["step_time_us"] = 1e6 / r["steps_per_s"]
            r["step_over_4_one_way"] = r["step_time_us"] / (4 * ow)
        ls = lockstep.get(r["n"]) if r["topology"] == "ring" else None
        if ls and r["effective_mode"] == effective_mode(r["n"], "default"):
            r["lockstep_rounds_per_s"] = ls["rounds_per_s"]
            r["runtime_over_lockstep"] = r["rounds_per_s"] / ls["rounds_per_s"]
    ratios = {"one_way_us": ow, "one_way_us_samples": one_way,
              "rk4_steps_per_s_latency_ceiling": (1e6 / ow / 4) if ow else None}
    vs_helics = _vs_peer(rows, helics, "helics")
    ratios["vs_helics"] = vs_helics
    for name, measured in (peers or {}).items():
        ratios[f"vs_{name}"] = _vs_peer(rows, measured, name)
    scaling = {}
    for topo in ("ring", "random"):
        for tel in (True, False):
            pts = sorted((r["union_edges"], r["steps_per_s"], r["n"]) for r in rows
                         if r["topology"] == topo and r["telemetry"] == tel and r["agent_mode"] == "default"
                         and r["status"] == "ok" and r.get("union_edges") and r["n"] >= 4)
            if len(pts) >= 2:
                scaling[f"{topo}-{'on' if tel else 'off'}"] = {
                    "points": [{"n": n, "edges": e, "steps_per_s": s} for e, s, n in pts],
                    "slope_steps_per_s_vs_edges": loglog_slope([p[0] for p in pts], [p[1] for p in pts]),
                    "local_slopes": [math.log(b[1] / a[1]) / math.log(b[0] / a[0])
                                     for a, b in zip(pts, pts[1:]) if b[0] != a[0]],
                }
    ratios["scaling"] = scaling

    # targets
    targets = {}
    paper = _find(rows, "paper", True)
    targets["paper_1000_steps_per_s_telemetry_on"] = {
        "value": paper["steps_per_s"] if paper else None, "target": 1000.0,
        "met": bool(paper and paper["steps_per_s"] >= 1000.0)}
    for n in (4, 16):
        x = next((v for v in vs_helics if v["n"] == n and v["telemetry"]), None)
        targets[f"helics_3x_at_{n}"] = {"value": x["ratio"] if x else None, "target": 3.0,
                                        "met": bool(x and x["ratio"] >= 3.0),
                                        "note": None if x else "not measured"}
    big = [r for r in rows if r["n"] == 64 and r["agent_mode"] == "default"]
    if big:
        ok = [r for r in big if r["status"] == "ok"]
        worst = max((r["rss_mb_max"] for r in ok if r.get("rss_mb_max")), default=None)
        targets["n64_completes_rss_60mb"] = {
            "cases": len(big), "completed": len(ok), "rss_mb_max": worst, "target_mb": 60.0,
            "met": bool(ok and len(ok) == len(big) and worst is not None and worst <= 60.0)}
    else:
        targets["n64_completes_rss_60mb"] = {"met": None, "note": "N = 64 not run (quick mode)"}
    slopes = {k: v["slope_steps_per_s_vs_edges"] for k, v in scaling.items()}
    targets["cost_no_worse_than_linear"] = {
        "slopes": slopes, "target": ">= -1 (steps/s vs edges = N x degree, log-log)",
        "met": (all(s is not None and s >= -1.0 for s in slopes.values()) if slopes else None)}
    return {"ratios": ratios, "targets": targets}


def print_report(doc: dict) -> None:
    rows = doc["cases"]
    table = []
    for r in rows:
        ok = r["status"] == "ok"
        table.append({
            "case": r["case"], "N": r["n"], "edges": r.get("union_edges"), "tel": "on" if r["telemetry"] else "off",
            "mode": r["effective_mode"] + ("*" if r["agent_mode"] == "default" else ""),
            "steps/s": r["steps_per_s"] if ok else "FAILED",
            "trials": (" ".join(f"{x:.0f}" for x in r["trials_steps_per_s"] if x) if r.get("trials", 1) > 1 else ""),
            "rounds/s": r.get("rounds_per_s"),
            "ref steps/s": r.get("ref_steps_per_s"),
            "rt/ref": r.get("runtime_over_reference"),
            "step/4ow": r.get("step_over_4_one_way"),
            "rt/lockstep": r.get("runtime_over_lockstep"),
            "rss max MB": r.get("rss_mb_max"), "rss med MB": r.get("rss_mb_median"),
            "1st step s": r.get("launch_to_first_step_max_s"), "wall s": r.get("wall_s"),
            "load": r.get("loadavg_before"),
        })
    print()
    common.print_table(table, title="consensus run: RK4 steps/s (min over agents); mode * = the launcher's default; "
                                    "step/4ow = step time / (4 x Zenoh one-way latency)")
    rat = doc["ratios"]
    if rat["one_way_us"]:
        print(f"\nZenoh one-way latency {rat['one_way_us']:.1f} us (median of {len(rat['one_way_us_samples'])}"
              f" measurements: {', '.join(f'{x:.1f}' for x in rat['one_way_us_samples'])}) -> ceiling "
              f"{rat['rk4_steps_per_s_latency_ceiling']:.0f} RK4 steps/s")
    if rat["vs_helics"]:
        print()
        common.print_table([{"N": v["n"], "tel": "on" if v["telemetry"] else "off",
                             "runtime rounds/s": v["runtime_rounds_per_s"],
                             "HELICS rounds/s": v["helics_rounds_per_s"], "ratio": v["ratio"]}
                            for v in rat["vs_helics"]], title="runtime exchange rounds/s (4 x steps/s) vs HELICS (ring)")
    for name, label in (("mosaik", "mosaik"), ("dora", "dora")):
        if rat.get(f"vs_{name}"):
            print()
            common.print_table([{"N": v["n"], "tel": "on" if v["telemetry"] else "off",
                                 "runtime rounds/s": v["runtime_rounds_per_s"],
                                 f"{label} rounds/s": v[f"{name}_rounds_per_s"], "ratio": v["ratio"]}
                                for v in rat[f"vs_{name}"]],
                               title=f"runtime exchange rounds/s (4 x steps/s) vs {label} (ring)")
    for k, v in rat["scaling"].items():
        s = v["slope_steps_per_s_vs_edges"]
        print(f"scaling {k}: log-log slope of steps/s vs edges = {s:.2f}" if s is not None else f"scaling {k}: n/a")
    print("\ntargets:")
    for k, v in doc["targets"].items():
        print(f"  {k}: {'MET' if v.get('met') else ('n/a' if v.get('met') is None else 'NOT MET')}  "
              + json.dumps({a: b for a, b in v.items() if a != 'met'}, default=str))
    for n in doc["notes"]:
        print("note: " + n)
    if doc["skipped"]:
        print(f"skipped (budget): {doc['skipped']}")


if __name__ == "__main__":
    common.run_main(main)
