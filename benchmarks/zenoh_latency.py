"""Zenoh round-trip latency between two Python processes on loopback.

The floor under every lockstep round of the runtime: process A (ping) puts a
msgpack message on ``bench/<run>/lat/ping``; process B (pong) receives it with
a blocking ``recv()`` on a ``FifoChannel`` subscriber, unpacks it, packs a
reply and puts it on ``bench/<run>/lat/pong``; A waits for it the same way.
Both are zenoh peers with a loopback listen endpoint; A connects to B.

Variants: payload 32 B and 64 B (msgpack [step, stage, value, pad]),
publisher ``express`` off/on. Optional ``--spin`` adds a ``try_recv`` busy
loop (burns a core per process: a reference point, not for the runtime).

Reported per variant: RTT median / p10 / p90 / p99 in microseconds, one-way
= RTT/2, and the derived ceilings: lockstep rounds/s <= 1 / one-way latency
(every agent publishes, then waits one one-way hop for its neighbours), RK4
steps/s <= that / 4 (four rounds per step).

    python benchmarks/zenoh_latency.py --quick       # ~2000 round trips per variant
    python benchmarks/zenoh_latency.py               # ~20000
"""

from __future__ import annotations

import json
import sys
import time
import uuid
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

NAME = "zenoh_latency"


def make_message(step: int, stage: int, value: float, size: int, msgpack) -> bytes:
    """msgpack array [step, stage, value, pad] of exactly ``size`` bytes (size >= 16).

    An array, not the runtime's {step, stage, value} map: the map alone is
    29-33 bytes depending on the step, so it cannot be padded to exactly 32.
    The pad is recomputed per message because the step's encoding grows.
    """
    n0 = len(msgpack.packb([step, stage, value, b""]))
    return msgpack.packb([step, stage, value, b"x" * max(0, size - n0)])


# --------------------------------------------------------------------------
# workers
# --------------------------------------------------------------------------

def worker(cfg: dict) -> None:
    common.worker_setup(cfg["deadline_s"])
    import msgpack
    import zenoh

    run, role = cfg["run"], cfg["role"]
    if role == "pong":
        conf = common.zenoh_config("peer", listen=[common.zenoh_endpoint(cfg["port"])])
    else:
        conf = common.zenoh_config("peer", listen=[common.zenoh_endpoint(cfg["port"])],
                                   connect=[common.zenoh_endpoint(cfg["peer_port"])])
    session = zenoh.open(conf)
    key_ping, key_pong = f"bench/{run}/lat/ping", f"bench/{run}/lat/pong"
    express = bool(cfg["express"])
    cc = zenoh.CongestionControl.BLOCK

    if role == "pong":
        pub = session.declare_publisher(key_pong, express=express, congestion_control=cc)
        # Declare our ping subscriber only once ping's pong subscriber is known
        # here: when ping then sees us matching, our first reply cannot be lost.
        t_end = time.monotonic() + 20
        while not pub.matching_status.matching:
            if time.monotonic() > t_end:
                raise SystemExit("pong: ping's subscriber never matched")
            time.sleep(0.002)
        sub = session.declare_subscriber(key_ping, zenoh.handlers.FifoChannel(64))
        count = 0
        while True:
            sample = sub.recv()
            msg = msgpack.unpackb(sample.payload.to_bytes())
            if msg == "stop":
                break
            pub.put(msgpack.packb(msg))
            count += 1
        res = {"role": role, "echoed": count, **common.rss_kb()}
        session.close()
        common.emit_result(res)
        return

    # ping
    sub = session.declare_subscriber(key_pong, zenoh.handlers.FifoChannel(64))
    pub = session.declare_publisher(key_ping, express=express, congestion_control=cc)
    t_end = time.monotonic() + 20
    while not pub.matching_status.matching:
        if time.monotonic() > t_end:
            raise SystemExit("ping: pong's subscriber never matched")
        time.sleep(0.002)
    size, spin = cfg["payload"], cfg["style"] == "spin"
    n_warm, n = cfg["warmup"], cfg["round_trips"]
    payload_len = len(make_message(0, 0, 0.5, size, msgpack))
    rtts_us = []
    clock = time.perf_counter_ns
    for k in range(n_warm + n):
        data = make_message(k // 4, k % 4, 0.5 + k, size, msgpack)
        t0 = clock()
        pub.put(data)
        if spin:
            sample = sub.try_recv()
            while sample is None:
                sample = sub.try_recv()
        else:
            sample = sub.recv()
        t1 = clock()
        reply = msgpack.unpackb(sample.payload.to_bytes())
        if reply[0] != k // 4 or reply[1] != k % 4:
            raise SystemExit(f"ping: out-of-order reply {reply} at {k}")
        if k >= n_warm:
            rtts_us.append((t1 - t0) / 1000.0)
    pub.put(msgpack.packb("stop"))
    time.sleep(0.05)  # let the stop message leave before the session closes
    res = {"role": role, "payload_bytes": payload_len, "rtt_us": common.summarize(rtts_us),
           **common.rss_kb()}
    session.close()
    common.emit_result(res)


# --------------------------------------------------------------------------
# driver
# --------------------------------------------------------------------------

def run_variant(payload: int, express: bool, style: str, round_trips: int, warmup: int,
                timeout: float) -> dict:
    run = uuid.uuid4().hex[:8]
    p_pong, p_ping = common.free_ports(2)
    base = {"run": run, "payload": payload, "express": express, "style": style,
            "round_trips": round_trips, "warmup": warmup, "deadline_s": timeout + 5}
    with common.WorkerPool() as pool:
        pong = pool.spawn_worker(__file__, {**base, "role": "pong", "port": p_pong}, name="pong")
        ping = pool.spawn_worker(__file__, {**base, "role": "ping", "port": p_ping,
                                            "peer_port": p_pong}, name="ping")
        r_pong, r_ping = pool.wait([pong, ping], timeout=timeout)
    rtt = r_ping["rtt_us"]
    one_way = rtt["median"] / 2.0
    return {
        "payload_target": payload,
        "payload_bytes": r_ping["payload_bytes"],
        "express": express,
        "style": style,
        "round_trips": rtt["n"],
        "rtt_us": rtt,
        "one_way_us_median": one_way,
        "rounds_per_s_ceiling": 1e6 / one_way,
        "rk4_steps_per_s_ceiling": 1e6 / one_way / 4.0,
        "rss_kb": {"ping": r_ping["vmrss_kb"], "pong": r_pong["vmrss_kb"]},
    }


def main() -> None:
    p = common.make_parser(__doc__.split("\n\n")[0])
    p.add_argument("--round-trips", type=int, default=None,
                   help="measured round trips per variant (default 2000 quick / 20000 full)")
    p.add_argument("--payloads", default="32,64", help="comma-separated target sizes in bytes")
    p.add_argument("--spin", action="store_true",
                   help="also measure a try_recv busy loop (uses a full core per process)")
    args = p.parse_args()
    if args.worker:
        worker(json.loads(args.worker))
        return

    n = args.round_trips or (2000 if args.quick else 20000)
    warmup = max(100, n // 20)
    styles = ["recv"] + (["spin"] if args.spin else [])
    payloads = [int(x) for x in args.payloads.split(",") if x]
    timeout = 30 + (n + warmup) * 0.005  # 5 ms per round trip is ~25x the expected
    variants = []
    for style in styles:
        for payload in payloads:
            for express in (False, True):
                v = run_variant(payload, express, style, n, warmup, timeout)
                variants.append(v)
                print(f"  {style:4s} {v['payload_bytes']:3d} B express={express!s:5s}: "
                      f"RTT median {v['rtt_us']['median']:.1f} us", flush=True)
    rows = [{
        "style": v["style"], "bytes": v["payload_bytes"], "express": v["express"],
        "rtt_med_us": v["rtt_us"]["median"], "p10_us": v["rtt_us"]["p10"],
        "p90_us": v["rtt_us"]["p90"], "p99_us": v["rtt_us"]["p99"],
        "one_way_us": v["one_way_us_median"], "rounds/s_max": v["rounds_per_s_ceiling"],
        "rk4_steps/s_max": v["rk4_steps_per_s_ceiling"],
        "rss_MB": v["rss_kb"]["ping"] / 1024.0,
    } for v in variants]
    print()
    common.print_table(rows, title=f"Zenoh round trip, 2 processes on loopback ({n} round trips each)")
    path = common.write_results(NAME, {"quick": args.quick, "round_trips": n, "warmup": warmup,
                                       "variants": variants}, args.out)
    print(f"\nwrote {path}")


if __name__ == "__main__":
    common.run_main(main)
