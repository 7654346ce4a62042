"""Lockstep rounds over Zenoh, one OS process per agent, no math.

The communication pattern of the runtime without the dynamics, on the
runtime's key layout (``agent_runtime.contract.keys``; agents are numbered 1..N as in a
scenario): every round, agent i puts one msgpack message {step, stage, value}
(padded to ``--payload`` bytes, e.g. the runtime's stage message size) on its
own key ``consensus/<run>/z/<i>`` and blocks (``recv()`` on a ``FifoChannel``)
until it holds the current round's message from each in-neighbour -- one
subscription per neighbour, never a wildcard. Round r is (step, stage) =
divmod(r, 4): four rounds make one RK4 step. The publisher is the runtime's:
``CongestionControl.BLOCK``, express off unless ``--express``.

Start barrier: each agent declares its subscribers and publisher, one
liveliness subscriber on ``consensus/<run>/**`` (with history, as the runtime's
agents), then a liveliness token ``consensus/<run>/ready/<i>``, and waits until
it sees the ready tokens of every agent (``--barrier all``) or only of its in-
and out-neighbours (``--barrier neighbours``; the default for ``--connectivity
neighbors``, where no other agent is reachable). A token travels after the
declarations that preceded it, so no round-0 message can be lost. After a few
warm-up rounds each agent stamps CLOCK_MONOTONIC (shared by all processes); at
the end it stamps again, then declares ``consensus/<run>/done/<i>`` and waits
for the ``done`` token of each out-neighbour before closing (so its last
message is not cut off).

``--secure`` (connectivity ``router`` or ``direct``): the runtime's secure mode, made
by ``agent_runtime.transport.security.create_bundle`` for this run and graph -- mutual
TLS on every link (``tls/`` endpoints, a fresh CA, one certificate per
process) and the router's default-deny access-control policy, exactly what
``consensus run`` sets up by default.

rounds/s = measured rounds / (latest end - earliest start), over all agents;
each case runs --repeat times (fresh processes) and the median trial is kept.

Topologies: ``ring`` (bidirectional: i hears i-1 and i+1) and ``random``
(union of ``--degree`` random directed Hamiltonian cycles: balanced, strongly
connected, in-degree = out-degree = degree, neighbours far apart).

Connectivity (zenoh >= 1.9 peers do not relay for other peers):
  mesh       peers; each listens on 127.0.0.1 and connects to every agent with
             a lower index (one TCP link per pair; N(N-1)/2 links)
  neighbors  peers; links only between graph neighbours (O(N) links)
  router     one router process; agents are clients (every message: 2 hops):
             what ``consensus run`` does by default
  gossip     one router; agents are peers with gossip scouting on, so they
             discover each other through the router and link directly
  direct     what ``consensus run`` does by default: each agent a client of the
             router for its tokens, plus a peer session of its own linked to its
             graph neighbours only for the stage values (with ``--secure``: mutual
             TLS and that session's own default-deny policy); before the ready token an
             agent puts hellos (step -1) until each in-neighbour's came, as the
             runtime's barrier does, so no round-0 message meets a link still opening

    python benchmarks/lockstep_zenoh.py --quick
    python benchmarks/lockstep_zenoh.py                       # N = 2..64
    python benchmarks/lockstep_zenoh.py --ns 64 --connectivity mesh,neighbors,router,gossip
    python benchmarks/lockstep_zenoh.py --ns 4,16 --topologies ring --connectivity router --secure
"""

from __future__ import annotations

import json
import os
import random
import shutil
import sys
import tempfile
import time
import uuid
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

NAME = "lockstep_zenoh"
CONNECTIVITIES = ("mesh", "neighbors", "router", "gossip", "direct")
SECURE_CONNECTIVITIES = ("router", "direct")
HELLO_PERIOD = 0.01  # s between a direct agent's start hellos
CPU_TICK = 0.1  # s between /proc samples of the workers' CPU (run_case(sample_cpu=True)), N <= 16; 0.25 above
PREFIX = "consensus"  # agent_runtime.contract.keys.PREFIX: the runtime's layout, consensus/<run>/<kind>/<id>


def agent_id(i: int) -> int:
    """Worker index 0..N-1 -> the agent id in keys and certificates (1..N, as in a scenario)."""
    return i + 1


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
    if cfg.get("zenoh_config_file"):  # secure: the bundle's whole config for this role (no agent_runtime import)
        import zenoh

        return zenoh.Config.from_file(cfg["zenoh_config_file"])
    if conn == "direct":  # the session with the router (tokens); the stage values go on _direct_config's
        return common.zenoh_config("client", connect=[ep(cfg["router_port"])])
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


def _direct_config(cfg: dict):
    """The direct session (connectivity ``direct``): the bundle's (secure), or a plain peer linked to the
    graph neighbours (each link dialled by the higher index, as ``neighbors``)."""
    import zenoh

    if cfg.get("direct_config_file"):
        return zenoh.Config.from_file(cfg["direct_config_file"])
    i, ports, ep = cfg["i"], cfg["ports"], common.zenoh_endpoint
    nb = set(cfg["in"]) | set(cfg["out"])
    return common.zenoh_config("peer", listen=[ep(ports[i])], connect=[ep(ports[j]) for j in sorted(nb) if j < i])


def _wait_tokens(lsub, run: str, kind: str, need: set[int], seen: dict[str, set[int]], timeout: float,
                 what: str, keep_saying=None) -> None:
    """Collect liveliness PUTs ``consensus/<run>/<kind>/<id>`` (any kind: one subscriber on
    ``consensus/<run>/**``, sorted into ``seen[kind]``) until ``need`` <= ``seen[kind]``.

    keep_saying  (publisher, payload) put every HELLO_PERIOD meanwhile: a direct agent's hello, which an
                 out-neighbour that has not heard it yet waits for before its ready token
    """
    import zenoh

    head = f"{PREFIX}/{run}/"
    end = time.monotonic() + timeout
    next_hello = 0.0
    while not need <= seen.setdefault(kind, set()):
        if keep_saying is not None and time.monotonic() >= next_hello:
            keep_saying[0].put(keep_saying[1])
            next_hello = time.monotonic() + HELLO_PERIOD
        s = lsub.try_recv()
        if s is None:
            if time.monotonic() > end:
                missing = sorted(need - seen[kind])
                raise SystemExit(f"{what}: saw {len(seen[kind] & need)}/{len(need)} {kind} tokens after "
                                 f"{timeout:.0f}s; missing agents {missing[:10]}")
            time.sleep(0.001)
            continue
        key = str(s.key_expr)
        if s.kind == zenoh.SampleKind.PUT and key.startswith(head):
            parts = key[len(head):].split("/")
            if len(parts) == 2 and parts[1].isdigit():
                seen.setdefault(parts[0], set()).add(int(parts[1]))


def _hellos_until_heard(pub, subs, hello: bytes, in_nbrs: list[int], timeout: float, me: int) -> None:
    """Put ``hello`` every HELLO_PERIOD until one came from each in-neighbour on its direct link (as the
    runtime's barrier): its subscription and its link are up, so its round-0 message cannot be lost."""
    heard = [False] * len(subs)
    end = time.monotonic() + timeout
    while not all(heard):
        if time.monotonic() > end:
            missing = [agent_id(j) for j, h in zip(in_nbrs, heard) if not h]
            raise SystemExit(f"agent {me} start: no hello from in-neighbours {missing} over the direct links "
                             f"after {timeout:.0f}s")
        pub.put(hello)
        t_next = time.monotonic() + HELLO_PERIOD
        for k, sub in enumerate(subs):
            while sub.try_recv() is not None:
                heard[k] = True
        time.sleep(max(0.0, t_next - time.monotonic()))


def router_worker(cfg: dict) -> None:
    common.worker_setup(cfg["deadline_s"])
    import zenoh

    if cfg.get("zenoh_config_file"):  # secure: the bundle's router config (tls listen endpoint, its ACL)
        conf = zenoh.Config.from_file(cfg["zenoh_config_file"])
    else:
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
    me = agent_id(i)
    in_nbrs, out_nbrs = cfg["in"], cfg["out"]
    session = zenoh.open(_agent_config(cfg))
    # the stage values' session: the direct one (a peer of the neighbours only), or the same
    zsession = zenoh.open(_direct_config(cfg)) if cfg["connectivity"] == "direct" else session
    t_open = time.monotonic()

    base = f"{PREFIX}/{run}"
    subs = [zsession.declare_subscriber(f"{base}/z/{agent_id(j)}", zenoh.handlers.FifoChannel(cfg["fifo"]))
            for j in in_nbrs]
    pub = zsession.declare_publisher(f"{base}/z/{me}", express=cfg["express"],
                                     congestion_control=zenoh.CongestionControl.BLOCK)
    liv = session.liveliness()
    tok_sub = liv.declare_subscriber(f"{base}/**", zenoh.handlers.FifoChannel(8 * n + 16), history=True)
    seen: dict[str, set[int]] = {}
    packb, unpackb = msgpack.packb, msgpack.unpackb
    hello = packb({"step": -1, "stage": 0, "value": 0.0, "pad": b""})
    if zsession is not session:
        _hellos_until_heard(pub, subs, hello, in_nbrs, cfg["barrier_timeout"], me)
    ready_token = liv.declare_token(f"{base}/ready/{me}")
    if cfg["barrier"] == "all":
        need = set(range(n))
    else:
        need = set(in_nbrs) | set(out_nbrs) | {i}
    if zsession is not session:  # hellos until each out-neighbour heard one (its ready token): then no more
        _wait_tokens(tok_sub, run, "ready", {agent_id(k) for k in out_nbrs}, seen, cfg["barrier_timeout"],
                     f"agent {me} start", keep_saying=(pub, hello))
    _wait_tokens(tok_sub, run, "ready", {agent_id(j) for j in need}, seen, cfg["barrier_timeout"],
                 f"agent {me} start")
    t_ready = time.monotonic()

    pad = b"x" * max(0, cfg.get("payload", 0) - len(packb({"step": 0, "stage": 0, "value": 0.5, "pad": b""})))
    warm, rounds = cfg["warmup"], cfg["rounds"]
    value = float(i)
    inv = 1.0 / len(in_nbrs)
    t0 = cpu0 = None
    for r in range(warm + rounds):
        if r == warm:
            t0 = time.monotonic()
            cpu0 = os.times()
            if cfg.get("mark_dir"):  # the driver's /proc sampler opens this worker's window now
                Path(cfg["mark_dir"], str(i)).touch()
        step, stage = divmod(r, 4)
        pub.put(packb({"step": step, "stage": stage, "value": value, "pad": pad}))
        acc = 0.0
        for sub in subs:
            m = unpackb(sub.recv().payload.to_bytes())
            while m["step"] < 0 <= step:  # a start hello still queued (direct): not a round's value
                m = unpackb(sub.recv().payload.to_bytes())
            if m["stage"] != stage or m["step"] != step:
                raise SystemExit(f"agent {me}: round {r} expected ({step},{stage}), got {m}")
            acc += m["value"]
        value = 0.5 * value + 0.5 * inv * acc  # keep the payload a changing float
    t1 = time.monotonic()
    cpu1 = os.times()
    rss = common.rss_kb()

    done_token = liv.declare_token(f"{base}/done/{me}")
    _wait_tokens(tok_sub, run, "done", {agent_id(j) for j in out_nbrs}, seen, cfg["barrier_timeout"],
                 f"agent {me} done")
    res = {
        "i": i, "t0": t0, "t1": t1, "rounds": rounds,
        "cpu_s": (cpu1.user - cpu0.user) + (cpu1.system - cpu0.system),
        "startup_s": {"import_open": t_open - t_launch, "barrier": t_ready - t_open},
        "t_ready": t_ready, "value": value, "message_bytes": len(packb({"step": 0, "stage": 0, "value": value,
                                                                        "pad": pad})), **rss,
    }
    done_token.undeclare()
    ready_token.undeclare()
    if zsession is not session:
        zsession.close()
    session.close()
    common.emit_result(res)


# --------------------------------------------------------------------------
# driver
# --------------------------------------------------------------------------

def agent_zenoh_runtime() -> str:
    """The ``ZENOH_RUNTIME`` the runtime gives its lockstep agents (one zenoh thread)."""
    from agent_runtime.transport.zenoh_session import AGENT_ZENOH_RUNTIME

    return AGENT_ZENOH_RUNTIME


def default_rounds(n: int, quick: bool) -> int:
    r = max(200, 4000 // n) if quick else max(400, 40000 // n)
    return (r + 3) // 4 * 4


def barrier_kind(barrier: str, connectivity: str) -> str:
    """'all' (every agent's ready token) or 'neighbours' (in- and out-neighbours only)."""
    if barrier == "auto":
        return "neighbours" if connectivity == "neighbors" else "all"
    return barrier


def run_case(n: int, topology: str, connectivity: str, rounds: int, express: bool, degree: int,
             seed: int, timeout: float | None, barrier: str = "auto", secure: bool = False,
             payload: int = 0, sample_cpu: bool = False, zenoh_runtime: str | None = None) -> dict:
    """One trial: fresh router (for router/gossip/direct) and N agent processes; the measured figures.

    secure         the runtime's secure mode (connectivity "router" or "direct"): mutual TLS + default-deny ACL
    payload        pad every message to about this many bytes (0: the bare {step, stage, value})
    sample_cpu     also sample each worker's CPU from /proc/<pid>/stat over its measured rounds
                   (and the router's over the same span): ``cpu_proc``
    zenoh_runtime  ``ZENOH_RUNTIME`` for the agent workers only (the runtime gives its lockstep agents one
                   zenoh thread, ``transport.zenoh_session.AGENT_ZENOH_RUNTIME``; its router keeps zenoh's
                   pools, and so does this router); None: inherited
    """
    if secure and connectivity not in SECURE_CONNECTIVITIES:
        raise ValueError(f"secure mode is the runtime's: connectivity {' or '.join(SECURE_CONNECTIVITIES)}")
    in_nbrs = make_graph(topology, n, degree, seed)
    outs = out_neighbours(in_nbrs)
    run = uuid.uuid4().hex[:8]
    ports = common.free_ports(n + 1)
    router_port = ports.pop()
    warmup = 20
    if timeout is None:
        timeout = 60 + 1.5 * n + (rounds + warmup) * 0.002 * n
    tmp = Path(tempfile.mkdtemp(prefix="lockstep-"))
    mark_dir = tmp / "marks"
    mark_dir.mkdir()
    conf_files: dict = {}
    if secure:  # the bundle consensus run makes: a CA, one certificate + zenoh config per role, the router's ACL
        from agent_runtime.transport.security import ROUTER, agent_role, create_bundle

        direct = ({agent_id(i): f"tls/127.0.0.1:{ports[i]}" for i in range(n)} if connectivity == "direct"
                  else None)
        bundle = create_bundle(tmp / "secure", run, {agent_id(i): [agent_id(j) for j in js]
                                                     for i, js in enumerate(in_nbrs)},
                               router_endpoints=(f"tls/127.0.0.1:{router_port}",), direct=direct,
                               direct_port=None)
        conf_files = {"router": str(bundle.config_file(ROUTER)),
                      **{i: str(bundle.config_file(agent_role(agent_id(i)))) for i in range(n)}}
        if direct:
            conf_files |= {("direct", i): str(bundle.direct_config_file(agent_role(agent_id(i))))
                           for i in range(n)}
    base = {"run": run, "n": n, "connectivity": connectivity, "ports": ports,
            "router_port": router_port, "rounds": rounds, "warmup": warmup,
            "express": express, "fifo": 256, "payload": payload, "mark_dir": str(mark_dir),
            "barrier": barrier_kind(barrier, connectivity),
            "barrier_timeout": 30 + 1.5 * n, "deadline_s": timeout + 10}
    cpu = common.CpuWindows()
    try:
        with common.WorkerPool() as pool:
            router = None
            if connectivity in ("router", "gossip", "direct"):
                router = pool.spawn_worker(__file__, {**base, "role": "router",
                                                      "zenoh_config_file": conf_files.get("router")}, name="router")
                common.wait_port(router_port, timeout=30, proc=router)  # clients fail fast otherwise
            t_spawn = time.monotonic()
            agent_env = None if zenoh_runtime is None else {"ZENOH_RUNTIME": zenoh_runtime}
            agents = [pool.spawn_worker(__file__, {**base, "role": "agent", "i": i, "in": in_nbrs[i], "out": outs[i],
                                                   "zenoh_config_file": conf_files.get(i),
                                                   "direct_config_file": conf_files.get(("direct", i))},
                                        name=f"agent{i}", env=agent_env)
                      for i in range(n)]

            def tick() -> None:
                any_started = False
                for i, a in enumerate(agents):
                    started = (mark_dir / str(i)).exists()
                    any_started |= started
                    if a.popen.poll() is None:
                        cpu.sample(i, a.pid, started)
                if router is not None and router.popen.poll() is None:
                    cpu.sample("router", router.pid, any_started)

            results = pool.wait(agents, timeout=timeout, sample_rss_every=0.5 if router else 0.0,
                                tick=tick if sample_cpu else None,
                                tick_every=CPU_TICK if n <= 16 else 0.25)
            router_rss = router.peak_rss_kb if router else None
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    t_first = min(r["t0"] for r in results)
    t_last = max(r["t1"] for r in results)
    wall = t_last - t_first
    per_agent = [r["rounds"] / (r["t1"] - r["t0"]) for r in results]
    rss = [r["vmrss_kb"] for r in results]
    cpu_total = sum(r["cpu_s"] for r in results)
    out = {
        "run": run, "n": n, "topology": topology, "connectivity": connectivity, "express": express,
        "secure": secure, "zenoh_runtime": zenoh_runtime, "barrier": base["barrier"], "message_bytes": results[0].get("message_bytes"),
        "degree": max(len(x) for x in in_nbrs), "rounds": rounds, "warmup_rounds": warmup,
        "wall_s": wall,
        "rounds_per_s": rounds / wall,
        "rk4_steps_per_s": rounds / wall / 4.0,
        "rounds_per_s_per_agent": common.summarize(per_agent),
        "rss_kb_per_agent": common.summarize(rss),
        "vmhwm_kb_max": max(r["vmhwm_kb"] for r in results),
        "router_peak_rss_kb": router_rss,
        "cpu_s_total": cpu_total,
        "cpu_s_per_round": cpu_total / rounds,
        # what each worker measured itself (os.times over its measured rounds): per round, per process
        "cpu_s_per_round_per_agent": [r["cpu_s"] / r["rounds"] for r in results],
        "messages_per_s": rounds * sum(len(x) for x in in_nbrs) / wall,
        "startup_s_max": max(r["t_ready"] for r in results) - t_spawn,
        "graph_in_neighbours": in_nbrs if n <= 16 else None,
    }
    if sample_cpu:
        # CPU rate over each window (a tick after the mark to the last tick alive, which takes in the
        # done-token wait) times the worker's own time per round: tick-cut windows do not bias it
        win = cpu.result()
        per_round = [(win[i]["cpu_s"] / win[i]["window_s"]) * (r["t1"] - r["t0"]) / r["rounds"] if i in win else None
                     for i, r in enumerate(results)]
        out["cpu_proc"] = {
            "per_agent_s_per_round": per_round,
            "per_agent_window_s": [win[i]["window_s"] if i in win else None for i in range(n)],
            "router_s_per_round": ((win["router"]["cpu_s"] / win["router"]["window_s"]) * wall / rounds
                                   if "router" in win else None),
            "measured_span_s": wall, "tick_s": CPU_TICK if n <= 16 else 0.25,
        }
    return out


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
    p.add_argument("--secure", action="store_true",
                   help="the runtime's secure mode: mutual TLS + default-deny ACL (connectivity router or direct)")
    p.add_argument("--agent-threads", choices=("pools", "runtime"), default="pools",
                   help="zenoh's threads in the agent workers: its default pools, or the runtime's lockstep "
                        "agents' one thread (ZENOH_RUNTIME = AGENT_ZENOH_RUNTIME): like with like")
    p.add_argument("--payload", type=int, default=0, metavar="BYTES",
                   help="pad each message to about BYTES (the runtime's stage message is about 95 B)")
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
    if args.secure and not set(conns) <= set(SECURE_CONNECTIVITIES):
        p.error(f"--secure needs --connectivity among {','.join(SECURE_CONNECTIVITIES)} (the runtime's secure modes)")
    zenoh_runtime = agent_zenoh_runtime() if args.agent_threads == "runtime" else None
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
                                           args.timeout, args.barrier, args.secure, args.payload,
                                           zenoh_runtime=zenoh_runtime)
                                  for _ in range(repeat)]
                        c = common.median_trial(trials)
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
    path = common.write_results(NAME, {"quick": args.quick, "secure": args.secure, "cases": cases}, args.out)
    print(f"\nwrote {path}")


if __name__ == "__main__":
    common.run_main(main)
