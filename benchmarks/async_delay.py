"""Wall time to the exact average over links with a real delay: async against lockstep (issue 18, goal row 4).

One scenario, run both ways in the same command, trials interleaved: ``scenarios/async.toml`` (16
agents, weighted, undirected random graph) with one step h = 0.01 for every agent, since the lockstep
needs a common step.  Every process is real: ``consensus router``, one ``consensus agent`` per agent,
each a client of the router, secure (mutual TLS and the default-deny policies of ``consensus secure
init``), telemetry off in both timings.

The delay is real too.  This kernel has no netem, so every agent reaches the router through a TCP
relay in this process (``DelayRelay``) that holds each byte ``--link-ms`` / 2 in each direction
before it passes it on: every message from one agent to another (agent -> router -> agent) then
spends ``--link-ms`` one way in the relay, on top of the loopback.  The relay's real delay is
measured by an echo through it before the runs and reported.

What is compared, per trial: the wall time from starting the agents to the last one's exit (the
same design cache, the same barrier in both), and the stepping time (steps / steps per second,
the slowest agent).  Both must reach the bound: lockstep bit-identical to the in-process reference
and max |y_i(T) - target| <= 1e-6; async with its FLOWS and REPLAY checks passed
(``launch/async_checks``) and max |y_i(T) - target| <= 1e-6.  The lockstep reaches 1e-6 at the
reference's t*, printed; both run to the same T.

    python benchmarks/async_delay.py                      # 3 trials, factors 1, 2, 4 (~10 min)
    python benchmarks/async_delay.py --quick              # 1 trial, factor 4 (~2 min)
"""
from __future__ import annotations

import math
import os
import queue
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common import (WorkerPool, consensus_argv, free_ports, make_parser, median, print_table, run_main,  # noqa: E402
                    wait_for_load, wait_port, write_results)

from agent_runtime.contract.protocol import AgentResult  # noqa: E402
from agent_runtime.contract.run_folder import RunFolder  # noqa: E402
from agent_runtime.contract.run_options import RunOptions, agent_argv  # noqa: E402
from agent_runtime.contract.zenoh_options import ZenohOptions  # noqa: E402
from agent_runtime.core.agent_designs import dynamics_of  # noqa: E402
from agent_runtime.core.network import simulate  # noqa: E402
from agent_runtime.core.scenario import load_scenario  # noqa: E402
from agent_runtime.launch.async_checks import async_checks, async_targets  # noqa: E402

NAME = "async_delay"
ROOT = Path(__file__).resolve().parents[1]
SOURCE = ROOT / "scenarios" / "async.toml"
H = 0.01
ERROR_GOAL = 1e-6


def uniform_h_scenario(path: Path) -> Path:
    """``scenarios/async.toml`` with every agent's own ``h`` dropped (all step 0.01) and timing lockstep."""
    lines, in_agents = [], False
    for line in SOURCE.read_text().splitlines():
        in_agents = in_agents or line.startswith("[[agents]]")
        key = line.split("=", 1)[0].strip()
        if in_agents and key == "h":
            continue
        if key == "timing":
            line = 'timing = "lockstep"'
        elif key == "name":
            line = 'name = "async-uniform-h"'
        lines.append(line)
    path.write_text("\n".join(lines) + "\n")
    return path


class DelayRelay:
    """A TCP relay that holds every chunk it forwards for ``hold_s`` in each direction, order kept.

    The stand-in for netem, which this kernel lacks: each connection to ``listen_port`` gets its own
    connection to ``upstream_port``; bytes pass unchanged (TLS runs end to end through it).  Threads
    and ``time.sleep``, not asyncio: asyncio's timers round up to whole milliseconds.
    """

    def __init__(self, upstream_port: int, listen_port: int, hold_s: float) -> None:
        self.upstream_port, self.hold_s = upstream_port, hold_s
        self.connections = 0
        self.bytes = 0
        self._sockets: list[socket.socket] = []
        self._server = socket.create_server(("127.0.0.1", listen_port))
        self._closed = False

    def __enter__(self) -> "DelayRelay":
        threading.Thread(target=self._accept, name="relay-accept", daemon=True).start()
        return self

    def __exit__(self, *exc) -> None:
        self._closed = True
        for sock in [self._server, *self._sockets]:
            try:
                sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            sock.close()

    def _accept(self) -> None:
        while not self._closed:
            try:
                down, _ = self._server.accept()
                up = socket.create_connection(("127.0.0.1", self.upstream_port))
            except OSError:
                continue
            self.connections += 1
            for sock in (down, up):
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                self._sockets.append(sock)
            self._pipe(down, up)
            self._pipe(up, down)

    def _pipe(self, src: socket.socket, dst: socket.socket) -> None:
        held: queue.SimpleQueue = queue.SimpleQueue()

        def read() -> None:
            try:
                while data := src.recv(1 << 16):
                    self.bytes += len(data)
                    held.put((time.monotonic() + self.hold_s, data))
            except OSError:
                pass
            held.put((0.0, b""))

        def release() -> None:
            while data := (item := held.get())[1]:
                if (wait := item[0] - time.monotonic()) > 0:
                    time.sleep(wait)
                try:
                    dst.sendall(data)
                except OSError:
                    return
            try:
                dst.shutdown(socket.SHUT_WR)
            except OSError:
                pass

        threading.Thread(target=read, daemon=True).start()
        threading.Thread(target=release, daemon=True).start()


def calibrated_hold(link_ms: float, tries: int = 5) -> tuple[float, dict[str, float]]:
    """The hold per crossing that makes an agent -> router -> agent message spend ``link_ms`` in the relays.

    A sleeping thread wakes late and each crossing adds a loopback hop and the relay's own Python,
    so the nominal half is corrected by what an echo measures, a few times; the closest is kept."""
    hold, best = link_ms / 2e3, None
    for _ in range(tries):
        got = measured_one_way_ms(hold)
        miss = got["agent_to_agent_one_way_ms_median"] - link_ms
        if best is None or abs(miss) < abs(best[2]):
            best = (hold, got, miss)
        hold = max(0.0, hold - miss / 2e3)
    return best[0], {**best[1], "hold_ms": 1e3 * best[0], "target_ms": link_ms}


def measured_one_way_ms(hold_s: float, rounds: int = 200) -> dict[str, float]:
    """The relay's real round trip, through an echo server: what one agent -> router -> agent hop costs."""
    echo_port, relay_port = free_ports(2)
    server = socket.create_server(("127.0.0.1", echo_port))

    def echo() -> None:
        conn, _ = server.accept()
        with conn:
            while data := conn.recv(64):
                conn.sendall(data)

    threading.Thread(target=echo, daemon=True).start()
    rtts = []
    with DelayRelay(echo_port, relay_port, hold_s):
        with socket.create_connection(("127.0.0.1", relay_port)) as c:
            c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            for _ in range(rounds):
                t = time.perf_counter()
                c.sendall(b"x" * 32)
                got = 0
                while got < 32:
                    got += len(c.recv(64))
                rtts.append(time.perf_counter() - t)
    server.close()
    rtts.sort()
    # an echo crosses the relay twice (there and back): one relay crossing is half of it, and an
    # agent-to-agent message crosses the relay twice (sender's link up, receiver's link down)
    return {"relay_rtt_ms_median": 1e3 * rtts[len(rtts) // 2], "relay_rtt_ms_p90": 1e3 * rtts[int(0.9 * len(rtts))],
            "agent_to_agent_one_way_ms_median": 1e3 * rtts[len(rtts) // 2]}


def run_one(scenario: Path, timing: str, factor: float | None, t_final: float, workdir: Path, tag: str,
            design_cache: Path, hold_s: float, timeout: float) -> dict[str, Any]:
    """One secure run over the delayed links; its wall times and whether it reached the bound."""
    folder = workdir / tag
    folder.mkdir()
    run_id = f"delay-{tag}-{os.getpid()}"
    bundle = folder / "bundle"
    made = subprocess.run(consensus_argv() + ["secure", "init", str(scenario), str(bundle), "--run-id", run_id,
                                              "--host", "127.0.0.1"], capture_output=True, text=True, timeout=120)
    if made.returncode != 0:
        raise RuntimeError(f"consensus secure init failed: {made.stderr.strip()}")
    router_port, relay_port = free_ports(2)
    spec = load_scenario(scenario, t_final=t_final, timing=timing)
    opts = RunOptions(scenario=str(scenario), run_id=run_id, t_final=t_final, timing=timing, telemetry=False,
                      monitor=False, realtime=factor, secure=str(bundle), design_cache=str(design_cache),
                      zenoh=ZenohOptions(mode="client", connect=(f"tls/127.0.0.1:{relay_port}",)))
    run = RunFolder.at(folder)
    load_before = os.getloadavg()
    with DelayRelay(router_port, relay_port, hold_s) as relay, WorkerPool() as pool:
        router = pool.spawn(consensus_argv() + ["router", "--listen", f"tls/127.0.0.1:{router_port}",
                                                "--secure", str(bundle)], name="router")
        wait_port(router_port, 30, proc=router)
        t0 = time.monotonic()
        agents = [pool.spawn(agent_argv(opts, i, result=str(run.agent_result(i)),
                                        steps_log=str(run.async_log(i)) if timing == "async" else None),
                             name=f"agent-{i}") for i in spec.ids]
        deadline = t0 + timeout
        while any(a.popen.poll() is None for a in agents) and time.monotonic() < deadline:
            time.sleep(0.05)
        wall = time.monotonic() - t0
        codes = {i: a.popen.poll() for i, a in zip(spec.ids, agents)}
        tails = {i: a.stderr_tail(600) for i, a in zip(spec.ids, agents) if codes[i] != 0}
        relay_connections, relay_bytes = relay.connections, relay.bytes
    results = {}
    for i in spec.ids:
        try:
            results[i] = AgentResult.read(run.agent_result(i))
        except Exception as exc:  # noqa: BLE001 - reported as the run's failure
            results[i] = str(exc)
    done = {i: r for i, r in results.items() if isinstance(r, AgentResult) and r.status.value == "done"}
    out: dict[str, Any] = {"timing": timing, "factor": factor, "t_final": t_final, "wall_s": wall,
                           "exit_codes": codes, "done": len(done), "n": len(spec.ids), "load_before": load_before,
                           "relay_connections": relay_connections, "relay_mb": relay_bytes / 1e6,
                           "failed": tails}
    if len(done) != len(spec.ids):
        out["ok"] = False
        return out
    out["stepping_s"] = max(r.step / r.steps_per_second for r in done.values() if r.steps_per_second)
    out["launch_to_first_step_max_s"] = max(r.launch_to_first_step or 0.0 for r in done.values())
    w = np.array([spec.weight(i) for i in spec.ids])
    y0 = np.array([float(np.asarray(spec.agent(i).plant.C @ spec.agent(i).x0).item()) for i in spec.ids])
    target = math.fsum(w * y0) / math.fsum(w)  # from the initial outputs alone
    out["target"] = target
    out["max_abs_error"] = max(abs(r.final_y[0] - target) for r in done.values())
    if timing == "lockstep":
        ref = simulate(spec, dynamics_of(spec))
        out["identical_to_reference"] = all(np.array_equal(np.array(done[i].final_state), ref.states[i][-1])
                                            for i in spec.ids)
        out["ok"] = out["identical_to_reference"] and out["max_abs_error"] <= ERROR_GOAL
    else:
        checks = async_checks(spec, run, results, async_targets(spec, results))
        out["checks"] = {c.kind: c.passed for c in checks}
        out["latest_step_s"] = max((r.asynchronous or {}).get("late_s", 0.0) or 0.0 for r in done.values())
        out["ok"] = all(c.passed for c in checks) and out["max_abs_error"] <= ERROR_GOAL
    return out


def first_time_within(spec, bound: float) -> float | None:
    """The reference's first time after which max_i |y_i - target| stays <= bound (the lockstep's t*)."""
    ref = simulate(spec, dynamics_of(spec))
    err = np.max(np.abs(ref.error()), axis=(1, 2))
    above = np.nonzero(err > bound)[0]
    k = 0 if above.size == 0 else int(above[-1]) + 1
    return None if k >= err.size else float(ref.t[k])


def main() -> None:
    p = make_parser(__doc__.split("\n\n")[0])
    p.add_argument("--link-ms", type=float, default=5.0,
                   help="one-way delay of a message between two agents, in ms, held half on each agent's link")
    p.add_argument("--trials", type=int, default=3)
    p.add_argument("--factors", default="1,2,4", help="async realtime factors, comma-separated")
    p.add_argument("--t-final", type=float, default=20.0)
    p.add_argument("--timeout", type=float, default=600.0, help="per run")
    args = p.parse_args()
    if args.quick:
        args.trials, args.factors = 1, "4"
    factors = [float(f) for f in args.factors.split(",")]
    hold_s, relay = calibrated_hold(args.link_ms)
    print(f"relay: hold {1e3 * hold_s:.2f} ms per crossing, round trip {relay['relay_rtt_ms_median']:.2f} ms median (p90 {relay['relay_rtt_ms_p90']:.2f}); "
          f"agent -> router -> agent one way: {relay['agent_to_agent_one_way_ms_median']:.2f} ms")
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="async-delay-") as tmp:
        workdir = Path(tmp)
        scenario = uniform_h_scenario(workdir / "async-uniform-h.toml")
        spec = load_scenario(scenario, t_final=args.t_final)
        t_star = first_time_within(spec, ERROR_GOAL)
        print(f"scenario: {SOURCE.name} with h = {H} for all {len(spec.ids)} agents, T = {args.t_final}; "
              f"the lockstep reference is within {ERROR_GOAL:g} from t* = {t_star}")
        cache = workdir / "designs"
        cache.mkdir()
        cases = [("lockstep", None)] + [("async", f) for f in factors]
        for trial in range(args.trials):
            for timing, factor in cases:
                gate = wait_for_load(1.5, 60)
                tag = f"{timing}-{factor or ''}-{trial}"
                r = run_one(scenario, timing, factor, args.t_final, workdir, tag, cache, hold_s, args.timeout)
                r.update(trial=trial, load=gate)
                rows.append(r)
                print(f"trial {trial} {timing:8s} factor {factor or '-':>3}: exit {sorted(set(r['exit_codes'].values()))}"
                      f" ok {r['ok']} wall {r['wall_s']:.1f} s stepping {r.get('stepping_s', float('nan')):.1f} s"
                      f" max|e| {r.get('max_abs_error', float('nan')):.2e} load {gate['load_start']:.2f}", flush=True)
    summary = []
    for timing, factor in cases:
        mine = [r for r in rows if r["timing"] == timing and r["factor"] == factor]
        ok = [r for r in mine if r["ok"]]
        summary.append({"case": f"{timing}" + (f" x{factor:g}" if factor else ""), "ok": f"{len(ok)}/{len(mine)}",
                        "wall_s": median(r["wall_s"] for r in ok) if ok else None,
                        "stepping_s": median(r["stepping_s"] for r in ok) if ok else None,
                        "max_abs_error": max((r["max_abs_error"] for r in ok), default=None)})
    base = next(s for s in summary if s["case"] == "lockstep")
    for s in summary:
        if base["wall_s"] and s["wall_s"]:
            s["lockstep_wall / this"] = base["wall_s"] / s["wall_s"]
            s["lockstep_stepping / this"] = base["stepping_s"] / s["stepping_s"]
    print_table(summary)
    path = write_results(NAME, {"link_ms": args.link_ms, "relay": relay, "t_final": args.t_final, "t_star": t_star,
                                "scenario": f"{SOURCE.name}, h = {H} for every agent", "rows": rows,
                                "summary": summary}, args.out)
    print(f"-> {path}")
    if not all(r["ok"] for r in rows):
        raise SystemExit(1)


if __name__ == "__main__":
    run_main(main)
