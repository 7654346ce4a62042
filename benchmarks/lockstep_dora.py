"""Lockstep rounds over dora-rs 1.x (a dataflow runtime), one Python node process per agent.

The same ring lockstep as ``lockstep_helics.py``, done the dora way: a
dataflow YAML written into a temporary folder, one node ``a<i>`` per agent
(this script again, ``--dora-node CFG``, each its own process), with an output
``out`` and, for each in-neighbour j (``lockstep_zenoh.make_graph``), an input
``in<j>`` fed by ``a<j>/out``. ``dora run <yaml>`` runs it: dora 1.1's local
mode, the daemon inside the CLI process, no separate coordinator or daemon
to start. A round r is

    send_output("out", float64 i * CODE + r)  ->  next() until every input holds one
    value  ->  take each input's oldest value and check it is exactly j * CODE + r

The payload is one float64 per message (a pyarrow array of length 1). Each
input is a FIFO on our side as well: the k-th value on input j must be (j, k),
so a lost, stale, duplicated or reordered value fails the check (or, when a
value never comes, the receive timeout fails the node); it is never a fast run.

Cycles: a ring is a cycle in the dataflow graph, and dora 1.1 accepts it (no
validation error; its startup handshake is built so that ``a -> b -> a``
resolves rather than deadlocks). What it did not give us with its *default*
input settings (``queue_size: 10``, ``queue_policy: drop_oldest``) is lossless
delivery around the loop: on a directed ring (one in-neighbour each:
``--topologies random --degree 1``) values went missing mid-run in every trial
of 3000 rounds at N = 4 (e.g. node 1, waiting for round 527 of node 2, got
round 529), although a lockstep ring never has more than N - 1 values
outstanding on an input; the bidirectional ring passed. With
``queue_policy: backpressure`` (dora's lossless setting: it buffers up to
10 x queue_size and only then drops, with an ERROR log) both passed every
trial, so the benchmark declares every input that way; ``--queue-policy
drop_oldest`` measures dora's default instead, and a trial that loses a value
fails with the node's message (``--keep-going`` records it and goes on).

Measured, like HELICS: each node stamps CLOCK_MONOTONIC and os.times at the
start of round ``warm-up`` and after its last round; rounds/s = rounds /
(latest end - earliest start). CPU per round of all node processes (their own
os.times) and, separately, of the ``dora run`` process (daemon + CLI; sampled
by the driver from /proc over the measured span: the rate times the span over
the rounds); per-node RSS (VmRSS at the end) and the ``dora run`` process's
own peak RSS (sampled); startup = spawn of ``dora run`` to the last node's
return from ``Node()`` (which waits for every node and dora's startup
handshake). Each node writes its figures as JSON into the temporary folder.
Key names follow ``lockstep_helics`` ("federate" = node process).

Robustness: ``dora run`` runs in its own process group with ``--stop-after``
as a last resort; its nodes die with it (PR_SET_PDEATHSIG) and have a hard
deadline (SIGALRM); on failure, timeout or Ctrl-C the group is killed, and any
process still naming the temporary folder is killed by pid. Zenoh multicast
scouting is off (``DORA_ZENOH_MULTICAST=off``): the run sees nobody else's
sessions on the machine.

    pip install dora-rs dora-rs-cli   # optional extra `bench`: the `dora` command comes with dora-rs-cli
    python benchmarks/lockstep_dora.py --quick      # N = 4, 16
    python benchmarks/lockstep_dora.py --ns 4,16,32 --queue-policy drop_oldest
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

NAME = "lockstep_dora"
CODE = 1_000_000.0  # value = sender * CODE + round: exact in a double for our sizes
NODE_FLAG = "--dora-node"
CPU_TICK = 0.1  # s between /proc samples of the dora run process's CPU and RSS
QUEUE_POLICIES = ("backpressure", "drop_oldest")


def dora_command() -> str | None:
    """The ``dora`` CLI of this interpreter's environment (from dora-rs-cli), else the one on PATH."""
    exe = Path(sys.executable).with_name("dora")
    return str(exe) if exe.exists() else shutil.which("dora")


def dora_version() -> str | None:
    try:
        from importlib.metadata import version
        return version("dora-rs")
    except Exception:
        return None


# --------------------------------------------------------------------------
# node (started by dora: ``python lockstep_dora.py --dora-node CFG``)
# --------------------------------------------------------------------------

def node_main(cfg_path: str) -> None:
    t_launch = time.monotonic()
    cfg = json.loads(Path(cfg_path).read_text())
    common.worker_setup(cfg["deadline_s"])
    from collections import deque

    import pyarrow as pa
    from dora import Node

    i, warm, rounds, wait = cfg["i"], cfg["warmup"], cfg["rounds"], cfg["recv_timeout_s"]
    ids = {f"in{j}": j for j in cfg["in"]}
    queues = {j: deque() for j in cfg["in"]}
    t_import = time.monotonic()
    node = Node()
    t_ready = time.monotonic()
    t0 = cpu0 = None
    for r in range(warm + rounds):
        if r == warm:
            t0, cpu0 = time.monotonic(), os.times()
            Path(cfg["mark_dir"], f"{i}.start").touch()
        node.send_output("out", pa.array([i * CODE + r], type=pa.float64()))
        while not all(queues.values()):
            ev = node.next(timeout=wait)
            kind = ev["type"] if ev is not None else None
            if kind == "INPUT":
                j = ids[ev["id"]]
                vals = ev["value"].to_pylist()
                if len(vals) != 1:
                    raise SystemExit(f"node {i} round {r}: {len(vals)} values in one message from {j}")
                queues[j].append(vals[0])
                continue
            missing = [j for j, q in queues.items() if not q]
            detail = (ev.get("error") or "")[:300] if ev is not None else "event stream ended"
            raise SystemExit(f"node {i} round {r}: no value from {missing} ({kind}: {detail}); "
                             f"waited up to {wait:.0f} s: lost, or a neighbour failed")
        for j, q in queues.items():
            v = q.popleft()
            if v != j * CODE + r:
                got = divmod(v, CODE)
                raise SystemExit(f"node {i} round {r}: from {j} got {v!r} = (sender {got[0]:.0f}, round "
                                 f"{got[1]:.0f}), expected round {r}: a value was lost, stale or reordered")
    t1, cpu1 = time.monotonic(), os.times()
    Path(cfg["mark_dir"], f"{i}.end").touch()
    res = {"i": i, "t0": t0, "t1": t1, "rounds": rounds, "t_ready": t_ready,
           "cpu_s": (cpu1.user - cpu0.user) + (cpu1.system - cpu0.system),
           "startup_s": {"import": t_import - t_launch, "node_init": t_ready - t_import},
           "early_values_left": sum(len(q) for q in queues.values()), **common.rss_kb()}
    path = Path(cfg["out_dir"], f"{i}.json")
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(res))
    tmp.replace(path)


# --------------------------------------------------------------------------
# driver
# --------------------------------------------------------------------------

def dataflow_yaml(n: int, in_nbrs: list[list[int]], node_cfgs: list[Path], queue_policy: str,
                  queue_size: int = 10) -> str:
    """The dataflow: node a<i> runs this script on its cfg; input in<j> <- a<j>/out (strings JSON-quoted)."""
    script = str(Path(__file__).resolve())
    q = json.dumps
    lines = ["# generated by benchmarks/lockstep_dora.py", "nodes:"]
    for i in range(n):
        lines += [f"  - id: a{i}",
                  f"    path: {q(sys.executable)}",
                  f"    args: {q(f'{script} {NODE_FLAG} {node_cfgs[i]}')}",
                  "    inputs:"]
        for j in in_nbrs[i]:
            lines.append(f"      in{j}: {{source: a{j}/out, queue_size: {queue_size}, "
                         f"queue_policy: {queue_policy}}}")
        lines += ["    outputs:", "      - out"]
    return "\n".join(lines) + "\n"


def failure_summary(proc: common.Proc) -> str:
    """The nodes' own failure lines (``node I round R: ...``) and dora's ``Node `aI` failed`` lines."""
    text = proc.stdout_text() + "\n" + proc.stderr_tail(200_000)
    keep, seen = [], set()
    for line in text.splitlines():
        k = max(line.find("node "), line.find("Node `"))
        if k < 0 or not ("round" in line or "failed" in line):
            continue
        msg = line[k:].strip()
        if msg not in seen:
            seen.add(msg)
            keep.append(msg)
    return "\n".join(keep[:12]) or "(no node said why)"


def default_rounds(n: int, quick: bool) -> int:
    return max(200, 2000 // n) if quick else max(400, 20000 // n)


def run_case(n: int, topology: str, rounds: int, degree: int, seed: int,
             timeout: float | None, queue_policy: str = "backpressure") -> dict:
    """One trial: a fresh ``dora run`` of N nodes; the measured figures (WorkerError on any failure)."""
    if queue_policy not in QUEUE_POLICIES:
        raise ValueError(queue_policy)
    dora = dora_command()
    if dora is None:
        raise SystemExit("the dora command was not found: pip install dora-rs-cli")
    in_nbrs = make_graph(topology, n, degree, seed)
    run = "d" + uuid.uuid4().hex[:7]
    warmup = 20
    if timeout is None:
        timeout = 60 + 2.0 * n + (rounds + warmup) * 0.004 * n
    work = Path(tempfile.mkdtemp(prefix=f"lockstep-dora-{run}-"))
    mark_dir, out_dir = work / "marks", work / "out-results"
    mark_dir.mkdir()
    out_dir.mkdir()
    cfgs = []
    for i in range(n):
        f = work / f"a{i}.json"
        f.write_text(json.dumps({"i": i, "in": in_nbrs[i], "rounds": rounds, "warmup": warmup,
                                 "mark_dir": str(mark_dir), "out_dir": str(out_dir),
                                 "recv_timeout_s": min(30.0, 10.0 + 0.5 * n), "deadline_s": timeout + 10}))
        cfgs.append(f)
    yml = work / "dataflow.yml"
    yml.write_text(dataflow_yaml(n, in_nbrs, cfgs, queue_policy))
    cpu = common.CpuWindows()
    daemon_rss = [0]
    argv = [dora, "run", str(yml), "--stop-after", f"{int(timeout + 5)}s"]
    try:
        with common.WorkerPool() as pool:
            t_spawn = time.monotonic()
            proc = pool.spawn(argv, name="dora run", cwd=work,
                              env={"DORA_ZENOH_MULTICAST": "off", "RUST_BACKTRACE": "0"})

            def tick() -> None:  # the dora run process's own RSS, and its CPU over the measured rounds
                if proc.popen.poll() is not None:
                    return
                daemon_rss[0] = max(daemon_rss[0], common.rss_kb(proc.pid)["vmrss_kb"])
                if any(mark_dir.glob("*.start")) and len(list(mark_dir.glob("*.end"))) < n:
                    cpu.sample("daemon", proc.pid, True)

            try:
                pool.wait([proc], timeout=timeout, require_result=False, tick=tick, tick_every=CPU_TICK)
            except common.WorkerError as e:  # say first what the nodes said (dora's own report is long)
                raise common.WorkerError(f"{failure_summary(proc)}\n{str(e)[-1500:]}") from None
            missing = [i for i in range(n) if not (out_dir / f"{i}.json").exists()]
            if missing:
                raise common.WorkerError(f"dora run exited 0 without the results of nodes {missing}:\n"
                                         f"{proc.stderr_tail()}\n{proc.stdout_text()[-1500:]}")
        results = [json.loads((out_dir / f"{i}.json").read_text()) for i in range(n)]
    finally:
        common.reap_leftovers(str(work))  # a node still naming the folder (its cfg path is in its argv)
        shutil.rmtree(work, ignore_errors=True)
    t_first = min(r["t0"] for r in results)
    wall = max(r["t1"] for r in results) - t_first
    cpu_nodes = sum(r["cpu_s"] for r in results)
    win = cpu.result().get("daemon")
    daemon_cpu = (win["cpu_s"] / win["window_s"]) * wall / rounds if win else None
    return {
        "run": run, "n": n, "topology": topology, "tool": "dora", "dora_version": dora_version(),
        "mode": "dora run (local, daemon in the CLI process)", "queue_policy": queue_policy, "queue_size": 10,
        "payload": "one float64 (pyarrow array of length 1)", "federate": "dora node process (Python)",
        "degree": max(len(x) for x in in_nbrs), "rounds": rounds, "warmup_rounds": warmup,
        "wall_s": wall, "rounds_per_s": rounds / wall,
        "rounds_per_s_per_agent": common.summarize(r["rounds"] / (r["t1"] - r["t0"]) for r in results),
        "rss_kb_per_federate": common.summarize(r["vmrss_kb"] for r in results),
        "vmhwm_kb_max": max(r["vmhwm_kb"] for r in results),
        "daemon_peak_rss_kb": daemon_rss[0] or None,
        "cpu_s_total_federates": cpu_nodes, "cpu_s_per_round_federates": cpu_nodes / rounds,
        "cpu_s_per_round_daemon": daemon_cpu,
        "cpu_s_per_round_total": cpu_nodes / rounds + (daemon_cpu or 0.0),
        "daemon_cpu_window_s": win["window_s"] if win else None, "cpu_tick_s": CPU_TICK,
        "startup_s_max": max(r["t_ready"] for r in results) - t_spawn,
        "startup_s_phases": {"node_import_max": max(r["startup_s"]["import"] for r in results),
                             "node_init_max": max(r["startup_s"]["node_init"] for r in results)},
        "messages_per_s": rounds * sum(len(x) for x in in_nbrs) / wall,
    }


def main() -> None:
    if len(sys.argv) == 3 and sys.argv[1] == NODE_FLAG:  # started by dora from the dataflow
        node_main(sys.argv[2])
        return
    p = common.make_parser(__doc__.split("\n\n")[0])
    common.add_peer_options(p)
    p.add_argument("--queue-policy", choices=QUEUE_POLICIES, default="backpressure",
                   help="dora input queue policy (default backpressure: lossless; drop_oldest is dora's default)")
    p.add_argument("--keep-going", action="store_true", help="record a failed trial and continue")
    args = p.parse_args()
    try:
        import dora  # noqa: F401
    except ImportError:
        raise SystemExit("dora-rs is not installed (pip install dora-rs dora-rs-cli); this benchmark is optional")
    if dora_command() is None:
        raise SystemExit("the dora command was not found (pip install dora-rs-cli)")

    failures: list[dict] = []
    cases, rows = common.run_peer_cases(
        args, lambda n, topo, rounds: run_case(n, topo, rounds, args.degree, args.seed, args.timeout,
                                               args.queue_policy),
        default_rounds, lambda c: {
            "node_cpu_ms/round": 1000 * c["cpu_s_per_round_federates"],
            "daemon_cpu_ms/round": (1000 * c["cpu_s_per_round_daemon"]
                                    if c["cpu_s_per_round_daemon"] is not None else None),
            "node_rss_MB_med": c["rss_kb_per_federate"]["median"] / 1024,
            "daemon_rss_MB": (c["daemon_peak_rss_kb"] or 0) / 1024,
            "startup_s": c["startup_s_max"]},
        keep_going=args.keep_going, failures=failures)
    print()
    common.print_table(rows, title=f"dora lockstep rounds (dora run, Python nodes, one process per node, "
                                   f"queue_policy {args.queue_policy})")
    path = common.write_results(NAME, {"quick": args.quick, "queue_policy": args.queue_policy, "cases": cases,
                                       "failures": failures, "dora_version": dora_version()}, args.out)
    print(f"\nwrote {path}")
    if failures:
        raise SystemExit(1)


if __name__ == "__main__":
    common.run_main(main)
