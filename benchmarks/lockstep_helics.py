"""Lockstep rounds over HELICS (the co-simulation peer), one process per federate.

The same ring lockstep as ``lockstep_zenoh.py``, done the HELICS way: one
``helics_broker`` (zmq core) on a free loopback port plus N value federates,
each in its own process. Federate i registers a global publication ``p<i>``
(double) and subscribes to ``p<j>`` of each in-neighbour j. A round is

    publish(value at time r)  ->  requestTime(r + 1)  ->  read the inputs

with time period 1, so a grant at r + 1 means every neighbour's round-r value
has arrived. The published double encodes (sender, round) and every receiver
checks it, so a stale or skipped value is an error, not a fast run.

Start barrier = enterExecutingMode (collective); after a few warm-up rounds
each federate stamps CLOCK_MONOTONIC; rounds/s = measured rounds / (latest
end - earliest start). Per-federate RSS (VmRSS at the end) and the broker's
peak RSS (sampled) are reported.

Robustness: the broker and the federates run in their own process groups and
are killed on any failure, timeout or Ctrl-C; every federate has a hard
deadline (SIGALRM) and dies with the driver; the broker gets
``--maxcosimduration`` as a last resort.

    pip install helics            # optional extra: the benchmark peer
    python benchmarks/lockstep_helics.py --quick      # N = 4, 16
    python benchmarks/lockstep_helics.py --ns 4,16,32
"""

from __future__ import annotations

import json
import os
import sys
import time
import uuid
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402
from lockstep_zenoh import make_graph  # noqa: E402  (pure python graphs)

NAME = "lockstep_helics"
CODE = 1_000_000.0  # value = sender * CODE + round: exact in a double for our sizes


def broker_command(n: int, port: int, max_s: float) -> list[str]:
    """argv of the helics_broker binary (not the Python wrapper, which forks it)."""
    try:
        from helics.bin import BIN_DIR  # type: ignore
        exe = os.path.join(BIN_DIR, "helics_broker")
        if not os.path.exists(exe):
            raise ImportError(exe)
    except ImportError:
        import shutil
        exe = shutil.which("helics_broker")
        if exe is None:
            raise SystemExit("helics_broker not found: pip install helics")
    return [exe, "--coretype=zmq", f"--federates={n}", "--local",
            f"--port={port}", "--loglevel=warning", "--timeout=30s",
            f"--maxcosimduration={int(max_s)}s"]


# --------------------------------------------------------------------------
# worker
# --------------------------------------------------------------------------

def federate_worker(cfg: dict) -> None:
    common.worker_setup(cfg["deadline_s"])
    t_launch = time.monotonic()
    import helics as h

    i, run = cfg["i"], cfg["run"]
    fi = h.helicsCreateFederateInfo()
    h.helicsFederateInfoSetCoreTypeFromString(fi, "zmq")
    h.helicsFederateInfoSetCoreInitString(
        fi, f"--federates=1 --broker_address=127.0.0.1 --brokerport={cfg['broker_port']} "
            f"--local --timeout=30s --loglevel=warning")
    h.helicsFederateInfoSetTimeProperty(fi, h.HELICS_PROPERTY_TIME_PERIOD, 1.0)
    h.helicsFederateInfoSetIntegerProperty(fi, h.HELICS_PROPERTY_INT_LOG_LEVEL,
                                           h.HELICS_LOG_LEVEL_WARNING)
    fed = h.helicsCreateValueFederate(f"{run}_f{i}", fi)
    try:
        pub = h.helicsFederateRegisterGlobalTypePublication(fed, f"{run}_p{i}", "double", "")
        subs = []
        for j in cfg["in"]:
            subs.append((j, h.helicsFederateRegisterSubscription(fed, f"{run}_p{j}", "")))
        t_reg = time.monotonic()
        h.helicsFederateEnterExecutingMode(fed)
        t_ready = time.monotonic()

        warm, rounds = cfg["warmup"], cfg["rounds"]
        t0 = cpu0 = None
        for r in range(warm + rounds):
            if r == warm:
                t0, cpu0 = time.monotonic(), os.times()
            h.helicsPublicationPublishDouble(pub, i * CODE + r)
            granted = h.helicsFederateRequestTime(fed, float(r + 1))
            if granted != float(r + 1):
                raise SystemExit(f"federate {i}: asked for {r + 1}, granted {granted}")
            for j, sub in subs:
                v = h.helicsInputGetDouble(sub)
                if v != j * CODE + r:
                    raise SystemExit(f"federate {i}: round {r} from {j}: got {v}")
        t1, cpu1 = time.monotonic(), os.times()
        rss = common.rss_kb()
    finally:
        h.helicsFederateDisconnect(fed)
        h.helicsFederateFree(fed)
        h.helicsCloseLibrary()
    common.emit_result({
        "i": i, "t0": t0, "t1": t1, "rounds": rounds, "t_ready": t_ready,
        "cpu_s": (cpu1.user - cpu0.user) + (cpu1.system - cpu0.system),
        "startup_s": {"import_register": t_reg - t_launch, "enter_exec": t_ready - t_reg},
        **rss,
    })


# --------------------------------------------------------------------------
# driver
# --------------------------------------------------------------------------

def default_rounds(n: int, quick: bool) -> int:
    return max(200, 2000 // n) if quick else max(400, 20000 // n)


def run_case(n: int, topology: str, rounds: int, degree: int, seed: int,
             timeout: float | None) -> dict:
    in_nbrs = make_graph(topology, n, degree, seed)
    run = "b" + uuid.uuid4().hex[:7]
    (port,) = common.free_ports(1)
    warmup = 20
    if timeout is None:
        timeout = 60 + 2.0 * n + (rounds + warmup) * 0.002 * n
    base = {"run": run, "n": n, "broker_port": port, "rounds": rounds, "warmup": warmup,
            "deadline_s": timeout + 10}
    with common.WorkerPool() as pool:
        broker = pool.spawn(broker_command(n, port, timeout + 20), name="helics_broker")
        common.wait_port(port, timeout=30, proc=broker)
        t_spawn = time.monotonic()
        feds = [pool.spawn_worker(__file__, {**base, "i": i, "in": in_nbrs[i]}, name=f"federate{i}")
                for i in range(n)]
        results = pool.wait(feds, timeout=timeout, sample_rss_every=0.5)
        pool.wait([broker], timeout=15, require_result=False)  # exits once all disconnect
        broker_rss = broker.peak_rss_kb
    t_first = min(r["t0"] for r in results)
    wall = max(r["t1"] for r in results) - t_first
    cpu = sum(r["cpu_s"] for r in results)
    return {
        "run": run, "n": n, "topology": topology, "core": "zmq",
        "degree": max(len(x) for x in in_nbrs), "rounds": rounds, "warmup_rounds": warmup,
        "wall_s": wall, "rounds_per_s": rounds / wall,
        "rounds_per_s_per_agent": common.summarize(r["rounds"] / (r["t1"] - r["t0"]) for r in results),
        "rss_kb_per_federate": common.summarize(r["vmrss_kb"] for r in results),
        "vmhwm_kb_max": max(r["vmhwm_kb"] for r in results),
        "broker_peak_rss_kb": broker_rss,
        "cpu_s_total_federates": cpu, "cpu_s_per_round_federates": cpu / rounds,
        "startup_s_max": max(r["t_ready"] for r in results) - t_spawn,
    }


def main() -> None:
    p = common.make_parser(__doc__.split("\n\n")[0])
    common.add_peer_options(p)
    args = p.parse_args()
    if args.worker:
        federate_worker(json.loads(args.worker))
        return
    try:
        import helics  # noqa: F401
    except ImportError:
        raise SystemExit("helics is not installed (pip install helics); this benchmark is optional")

    cases, rows = common.run_peer_cases(
        args, lambda n, topo, rounds: run_case(n, topo, rounds, args.degree, args.seed, args.timeout),
        default_rounds, lambda c: {"cpu_ms/round": 1000 * c["cpu_s_per_round_federates"],
                                   "fed_rss_MB_med": c["rss_kb_per_federate"]["median"] / 1024,
                                   "broker_rss_MB": (c["broker_peak_rss_kb"] or 0) / 1024,
                                   "startup_s": c["startup_s_max"]})
    print()
    common.print_table(rows, title="HELICS lockstep rounds (zmq core, helics_broker, one process per federate)")
    path = common.write_results(NAME, {"quick": args.quick, "cases": cases}, args.out)
    print(f"\nwrote {path}")


if __name__ == "__main__":
    common.run_main(main)
