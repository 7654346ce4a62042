"""Lockstep rounds over Zenoh, one OS process per agent, no math.

The communication pattern of the runtime without the dynamics: every round,
agent i puts one msgpack message {step, stage, value} on its own key
``bench/<run>/z/<i>`` and blocks (``recv()`` on a ``FifoChannel``) until it
holds the current round's message from each in-neighbour -- one subscription
per neighbour, never a wildcard. Round r is (step, stage) = divmod(r, 4): four
rounds make one RK4 step.

Start barrier: each agent declares its subscribers and publisher, then a
liveliness token ``bench/<run>/ready/<i>``, and waits until it sees the ready
tokens of every agent (``--barrier all``) or only of its in- and out-neighbours
(``--barrier neighbours``; the default for ``--connectivity neighbors``, where
no other agent is reachable). A token travels after the declarations that
preceded it, so no round-0 message can be lost. After a few warm-up rounds
each agent stamps CLOCK_MONOTONIC (shared by all processes); at the end it
stamps again, then waits for a ``done`` token from each out-neighbour before
closing (so its last message is not cut off).

rounds/s = measured rounds / (latest end - earliest start), over all agents;
each case runs --repeat times (fresh processes) and the median trial is kept.

Topologies: ``ring`` (bidirectional: i hears i-1 and i+1) and ``random``
(union of ``--degree`` random directed Hamiltonian cycles: balanced, strongly
connected, in-degree = out-degree = degree, neighbours far apart).

Connectivity (zenoh >= 1.9 peers do not relay for other peers):
  mesh       peers; each listens on 127.0.0.1 and connects to every agent with
             a lower index (one TCP link per pair; N(N-1)/2 links)
  neighbors  peers; links only between graph neighbours (O(N) links)
  router     one router process; agents are clients (every message: 2 hops)
  gossip     one router; agents are peers with gossip scouting on, so they
             discover each other through the router and link directly

    python benchmarks/lockstep_zenoh.py --quick
    python benchmarks/lockstep_zenoh.py                       # N = 2..64
    python benchmarks/lockstep_zenoh.py --ns 64 --connectivity mesh,neighbors,router,gossip
"""

from __future__ import annotations

import json
import os
import random
import sys
import time
import uuid
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

NAME = "lockstep_zenoh"
CONNECTIVITIES = ("mesh", "neighbors", "router", "gossip")


# --------------------------------------------------------------------------
# graphs: in_nbrs[i] = agents i hears from (edge j -> i)
# --------------------------------------------------------------------------

def ring_graph(n: int) -> list[list[int]]:
    if n < 2:
        raise ValueError("a ring needs n >= 2")
    return [sorted({(i - 1) % n, (i + 1) % n}) for i in range(n)]


def random_balanced_graph(n: int, degree: int = 2, seed: int = 1) -> list[list[int]]:
    """Union of `degree` random directed Hamiltonian cycles with no shared edge.

    Each cycle gives every node in- and out-degree one, so the union is
    balanced; it is strongly connected because it contains a Hamiltonian cycle.
    """
    degree = max(1, min(degree, n - 1))
    rng = random.Random(seed)
    for _ in range(1000):
        edges: set[tuple[int, int]] = set()
        ok = True
        for _c in range(degree):
            order = list(range(n))
            rng.shuffle(order)
            cyc = {(order[k], order[(k + 1) % n]) for k in range(n)}
            if cyc & edges:
                ok = False
                break
            edges |= cyc
        if ok:
            ins: list[list[int]] = [[] for _ in range(n)]
            for j, i in edges:
                ins[i].append(j)
            return [sorted(x) for x in ins]
    raise RuntimeError(f"no edge-disjoint union of {degree} cycles found for n={n}")


def make_graph(topology: str, n: int, degree: int, seed: int) -> list[list[int]]:
    if topology == "ring":
        return ring_graph(n)
    if topology == "random":
        return random_balanced_graph(n, degree, seed)
    raise ValueError(f"unknown topology {topology!r}")


def out_neighbours(in_nbrs: list[list[int]]) -> list[list[int]]:
    outs: list[list[int]] = [[] for _ in in_nbrs]
    for i, js in enumerate(in_nbrs):
        for j in js:
            outs[j].append(i)
    return [sorted(x) for x in outs]


# --------------------------------------------------------------------------
# workers
# --------------------------------------------------------------------------

def _agent_config(cfg: dict):
    i, conn, ports = cfg["i"], cfg["connectivity"], cfg["ports"]
    ep = common.zenoh_endpoint
    if conn == "mesh":
        return common.zenoh_config("peer", listen=[ep(ports[i])],
                                   connect=[ep(ports[j]) for j in range(i)])
    if conn == "neighbors":
        nb = set(cfg["in"]) | set(cfg["out"])
        return common.zenoh_config("peer", listen=[ep(ports[i])],
                                   connect=[ep(ports[j]) for j in sorted(nb) if j < i])
    if conn == "router":
        return common.zenoh_config("client", connect=[ep(cfg["router_port"])])
    if conn == "gossip":
        return common.zenoh_config("peer", listen=[ep(ports[i])],
                                   connect=[ep(cfg["router_port"])], gossip=True)
    raise ValueError(conn)


def _wait_tokens(lsub, prefix: str, need: set[int], seen: set[int], timeout: float, what: str) -> None:
    """Collect liveliness PUTs ``<prefix><id>`` until ``need`` <= ``seen``."""
    import zenoh

    end = time.monotonic() + timeout
    while not need <= seen:
        s = lsub.try_recv()
        if s is None:
            if time.monotonic() > end:
                missing = sorted(need - seen)
                raise SystemExit(f"{what}: saw {len(seen & need)}/{len(need)} tokens after "
                                 f"{timeout:.0f}s; missing {missing[:10]}")
            time.sleep(0.001)
            continue
        if s.kind == zenoh.SampleKind.PUT:
            seen.add(int(str(s.key_expr).rsplit("/", 1)[1]))


def router_worker(cfg: dict) -> None:
    common.worker_setup(cfg["deadline_s"])
    import zenoh

    conf = common.zenoh_config("router", listen=[common.zenoh_endpoint(cfg["router_port"])],
                               gossip=cfg["connectivity"] == "gossip")
    session = zenoh.open(conf)
    sys.stderr.write("router up\n")
    while True:  # until the driver's SIGTERM (or the deadline's SIGALRM)
        time.sleep(1.0)
        _ = session


def agent_worker(cfg: dict) -> None:
    common.worker_setup(cfg["deadline_s"])
    t_launch = time.monotonic()
    import msgpack
    import zenoh

    run, i, n = cfg["run"], cfg["i"], cfg["n"]
    in_nbrs, out_nbrs = cfg["in"], cfg["out"]
    session = zenoh.open(_agent_config(cfg))
    t_open = time.monotonic()

    subs = [session.declare_subscriber(f"bench/{run}/z/{j}", zenoh.handlers.FifoChannel(cfg["fifo"]))
            for j in in_nbrs]
    pub = session.declare_publisher(f"bench/{run}/z/{i}", express=cfg["express"],
                                    congestion_control=zenoh.CongestionControl.BLOCK)
    liv = session.liveliness()
    done_sub = liv.declare_subscriber(f"bench/{run}/done/*", zenoh.handlers.FifoChannel(4 * n + 16),
                                      history=True)
    ready_sub = liv.declare_subscriber(f"bench/{run}/ready/*", zenoh.handlers.FifoChannel(4 * n + 16),
                                       history=True)
    ready_token = liv.declare_token(f"bench/{run}/ready/{i}")
    if cfg["barrier"] == "all":
        need = set(range(n))
    else:
        need = set(in_nbrs) | set(out_nbrs) | {i}
    _wait_tokens(ready_sub, f"bench/{run}/ready/", need, set(), cfg["barrier_timeout"], f"agent {i} start")
    ready_sub.undeclare()
    t_ready = time.monotonic()

    packb, unpackb = msgpack.packb, msgpack.unpackb
    warm, rounds = cfg["warmup"], cfg["rounds"]
    value = float(i)
    inv = 1.0 / len(in_nbrs)
    t0 = cpu0 = None
    for r in range(warm + rounds):
        if r == warm:
            t0 = time.monotonic()
            cpu0 = os.times()
        step, stage = divmod(r, 4)
        pub.put(packb({"step": step, "stage": stage, "value": value}))
        acc = 0.0
        for sub in subs:
            m = unpackb(sub.recv().payload.to_bytes())
            if m["stage"] != stage or m["step"] != step:
                raise SystemExit(f"agent {i}: round {r} expected ({step},{stage}), got {m}")
            acc += m["value"]
        value = 0.5 * value + 0.5 * inv * acc  # keep the payload a changing float
    t1 = time.monotonic()
    cpu1 = os.times()
    rss = common.rss_kb()

    done_token = liv.declare_token(f"bench/{run}/done/{i}")
    _wait_tokens(done_sub, f"bench/{run}/done/", set(out_nbrs), set(), cfg["barrier_timeout"],
                 f"agent {i} done")
    res = {
        "i": i, "t0": t0, "t1": t1, "rounds": rounds,
        "cpu_s": (cpu1.user - cpu0.user) + (cpu1.system - cpu0.system),
        "startup_s": {"import_open": t_open - t_launch, "barrier": t_ready - t_open},
        "t_ready": t_ready, "value": value, **rss,
    }
    done_token.undeclare()
    ready_token.undeclare()
    session.close()
    common.emit_result(res)


# --------------------------------------------------------------------------
# driver
# --------------------------------------------------------------------------

def default_rounds(n: int, quick: bool) -> int:
    r = max(200, 4000 // n) if quick else max(400, 40000 // n)
    return (r + 3) // 4 * 4


def barrier_kind(barrier: str, connectivity: str) -> str:
    """'all' (every agent's ready token) or 'neighbours' (in- and out-neighbours only)."""
    if barrier == "auto":
        return "neighbours" if connectivity == "neighbors" else "all"
    return barrier


def run_case(n: int, topology: str, connectivity: str, rounds: int, express: bool, degree: int,
             seed: int, timeout: float | None, barrier: str = "auto") -> dict:
    in_nbrs = make_graph(topology, n, degree, seed)
    outs = out_neighbours(in_nbrs)
    run = uuid.uuid4().hex[:8]
    ports = common.free_ports(n + 1)
    router_port = ports.pop()
    warmup = 20
    if timeout is None:
        timeout = 60 + 1.5 * n + (rounds + warmup) * 0.002 * n
    base = {"run": run, "n": n, "connectivity": connectivity, "ports": ports,
            "router_port": router_port, "rounds": rounds, "warmup": warmup,
            "express": express, "fifo": 256,
            "barrier": barrier_kind(barrier, connectivity),
            "barrier_timeout": 30 + 1.5 * n, "deadline_s": timeout + 10}
    with common.WorkerPool() as pool:
        router = None
        if connectivity in ("router", "gossip"):
            router = pool.spawn_worker(__file__, {**base, "role": "router"}, name="router")
            common.wait_port(router_port, timeout=30, proc=router)  # clients fail fast otherwise
        t_spawn = time.monotonic()
        agents = [pool.spawn_worker(__file__, {**base, "role": "agent", "i": i,
                                               "in": in_nbrs[i], "out": outs[i]}, name=f"agent{i}")
                  for i in range(n)]
        results = pool.wait(agents, timeout=timeout, sample_rss_every=0.5 if router else 0.0)
        router_rss = router.peak_rss_kb if router else None
    t_first = min(r["t0"] for r in results)
    t_last = max(r["t1"] for r in results)
    wall = t_last - t_first
    per_agent = [r["rounds"] / (r["t1"] - r["t0"]) for r in results]
    rss = [r["vmrss_kb"] for r in results]
    cpu = sum(r["cpu_s"] for r in results)
    return {
        "run": run, "n": n, "topology": topology, "connectivity": connectivity, "express": express,
        "barrier": base["barrier"],
        "degree": max(len(x) for x in in_nbrs), "rounds": rounds, "warmup_rounds": warmup,
        "wall_s": wall,
        "rounds_per_s": rounds / wall,
        "rk4_steps_per_s": rounds / wall / 4.0,
        "rounds_per_s_per_agent": common.summarize(per_agent),
        "rss_kb_per_agent": common.summarize(rss),
        "vmhwm_kb_max": max(r["vmhwm_kb"] for r in results),
        "router_peak_rss_kb": router_rss,
        "cpu_s_total": cpu,
        "cpu_s_per_round": cpu / rounds,
        "messages_per_s": rounds * sum(len(x) for x in in_nbrs) / wall,
        "startup_s_max": max(r["t_ready"] for r in results) - t_spawn,
        "graph_in_neighbours": in_nbrs if n <= 16 else None,
    }


def pick_median_trial(trials: list[dict]) -> dict:
    """The trial with the median rounds/s, annotated with every trial's rate."""
    ordered = sorted(trials, key=lambda t: t["rounds_per_s"])
    best = dict(ordered[(len(ordered) - 1) // 2])
    best["rounds_per_s_repeats"] = [t["rounds_per_s"] for t in trials]
    best["trials"] = len(trials)
    return best


def main() -> None:
    p = common.make_parser(__doc__.split("\n\n")[0])
    p.add_argument("--ns", default=None, help="comma-separated N (default 2,4,16 quick; 2..64 full)")
    p.add_argument("--topologies", default="ring,random")
    p.add_argument("--connectivity", default="mesh",
                   help=f"comma-separated subset of {','.join(CONNECTIVITIES)}")
    p.add_argument("--express", choices=("off", "on", "both"), default="off")
    p.add_argument("--rounds", type=int, default=None, help="measured rounds per case")
    p.add_argument("--degree", type=int, default=2, help="in-degree of the random topology")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--timeout", type=float, default=None, help="per-case timeout in seconds")
    p.add_argument("--barrier", choices=("auto", "all", "neighbours"), default="auto",
                   help="start barrier: every agent's token, or only the graph neighbours' "
                        "(auto: neighbours for --connectivity neighbors, else all)")
    p.add_argument("--repeat", type=int, default=None,
                   help="trials per case, the median is reported (default 1 quick, 3 full)")
    p.add_argument("--keep-going", action="store_true", help="record a failed case and continue")
    args = p.parse_args()
    if args.worker:
        cfg = json.loads(args.worker)
        (router_worker if cfg["role"] == "router" else agent_worker)(cfg)
        return

    ns = [int(x) for x in (args.ns or ("2,4,16" if args.quick else "2,4,8,16,32,64")).split(",")]
    conns = [c for c in args.connectivity.split(",") if c]
    for c in conns:
        if c not in CONNECTIVITIES:
            p.error(f"unknown connectivity {c!r}")
    repeat = args.repeat or (1 if args.quick else 3)
    expresses = {"off": [False], "on": [True], "both": [False, True]}[args.express]
    cases, rows = [], []
    for n in ns:
        for topo in args.topologies.split(","):
            if topo == "random" and n < 3:
                continue  # the only balanced digraph on 2 nodes is the ring
            for conn in conns:
                for ex in expresses:
                    rounds = args.rounds or default_rounds(n, args.quick)
                    label = f"N={n:3d} {topo:6s} {conn:9s} express={ex!s:5s}"
                    try:
                        trials = [run_case(n, topo, conn, rounds, ex, args.degree, args.seed,
                                           args.timeout, args.barrier) for _ in range(repeat)]
                        c = pick_median_trial(trials)
                    except common.WorkerError as e:
                        if not args.keep_going:
                            raise
                        print(f"  {label}: FAILED {str(e).splitlines()[0]}", flush=True)
                        cases.append({"n": n, "topology": topo, "connectivity": conn,
                                      "express": ex, "error": str(e)[:4000]})
                        rows.append({"N": n, "topology": topo, "connect": conn, "express": ex,
                                     "rounds/s": "FAILED"})
                        continue
                    cases.append(c)
                    reps = " ".join(f"{x:.0f}" for x in c["rounds_per_s_repeats"])
                    print(f"  {label}: {c['rounds_per_s']:8.1f} rounds/s "
                          f"({rounds} rounds; trials {reps}; startup {c['startup_s_max']:.1f}s)",
                          flush=True)
                    rows.append({
                        "N": n, "topology": topo, "connect": conn, "express": ex,
                        "rounds": rounds, "rounds/s": c["rounds_per_s"],
                        "rk4_steps/s": c["rk4_steps_per_s"],
                        "msgs/s": c["messages_per_s"],
                        "cpu_ms/round": 1000 * c["cpu_s_per_round"],
                        "rss_MB_med": c["rss_kb_per_agent"]["median"] / 1024,
                        "rss_MB_max": c["rss_kb_per_agent"]["max"] / 1024,
                        "startup_s": c["startup_s_max"],
                    })
    print()
    common.print_table(rows, title="Zenoh lockstep rounds, one process per agent (loopback)")
    path = common.write_results(NAME, {"quick": args.quick, "cases": cases}, args.out)
    print(f"\nwrote {path}")


if __name__ == "__main__":
    common.run_main(main)
