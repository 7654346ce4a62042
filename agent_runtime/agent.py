"""One agent as its own OS process: start barrier, lockstep RK4 over Zenoh, telemetry.

The agent knows its own plant and design, its in-neighbours and their
weights, and the step h.  Per RK4 step it runs four exchange rounds: publish
the stage value of z_i on ``z/<i>``, receive the same stage of every
in-neighbour of the union graph (one FIFO subscription each), form v_i from
the neighbours active in this step's graph, evaluate its right-hand side.
The arithmetic is the in-process reference's (``network.py``), operation for
operation, so the two agree to the last bit.

Start barrier (so no message of step 0 is lost, whatever the start order):
  1. subscribe to every in-neighbour, then declare the token ``alive/<i>/<digest>``;
  2. publish hellos (step -1) on ``z/<i>`` and ``telemetry/<i>`` until
     every agent and the monitor are ready;
  3. once a hello arrived from every in-neighbour, declare ``ready/<i>``:
     the routes into this agent work;
  4. start when every agent is ready (and the monitor, which declares its
     token after a telemetry hello from every agent).
An agent whose neighbour's token carries another scenario digest refuses.

Faults: a neighbour whose token disappears before it sent its last message,
or a stage not received within ``stage_timeout``, stops the agent with an
``AgentFault`` naming the neighbour, the step and the time.  A watchdog
thread detects both and wakes the blocked ``recv()`` with a session-local
message carrying a random nonce (``recv()`` has no timeout).
"""
from __future__ import annotations

import json
import logging
import os
import secrets
import signal
import subprocess
import sys
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from pathlib import Path

import msgpack
import numpy as np

from agent_runtime import keys, wire
from agent_runtime.control_law import LocalDynamics, consensus_input
from agent_runtime.errors import AgentFault, ConsensusError, WireError
from agent_runtime.rk4 import N_STAGES, combine, stage_point
from agent_runtime.scenario import ScenarioSpec, load_scenario
from agent_runtime.zenoh_session import ZenohOptions, open_session

log = logging.getLogger("consensus.agent")

_LAUNCH_TIME = time.monotonic()  # about the process start: the module is imported first thing
HELLO_PERIOD = 0.02
DEATH_GRACE = 0.5  # s blocked on a neighbour whose token is gone before it counts as dead


@dataclass(frozen=True)
class AgentConfig:
    scenario: str
    agent_id: int
    run_id: str
    zenoh: ZenohOptions = ZenohOptions()
    controller: str | None = None
    t_final: float | None = None
    stage_timeout: float = 5.0
    barrier_timeout: float = 60.0
    realtime: float | None = None
    telemetry: bool = True
    wait_for_monitor: bool = True
    result: str | None = None
    express: bool = False


@dataclass
class AgentResult:
    agent: int
    status: str = "starting"
    step: int = 0
    t: float = 0.0
    error: str | None = None
    final_state: list[float] = field(default_factory=list)
    final_y: list[float] = field(default_factory=list)
    final_z: list[float] = field(default_factory=list)
    rejected: dict[str, int] = field(default_factory=dict)
    steps_per_second: float | None = None
    launch_to_first_step: float | None = None
    rss_mb: float | None = None

    def write(self, path: str | None) -> None:
        if path:
            tmp = Path(path).with_suffix(".tmp")
            tmp.write_text(json.dumps(self.__dict__, indent=1))
            os.replace(tmp, path)


def compute_design(cfg: AgentConfig) -> tuple[LocalDynamics, str]:
    """Run the design in a child process (see ``design_worker``), keep only its numbers."""
    cmd = [sys.executable, "-m", "agent_runtime.design_worker", cfg.scenario, "--id", str(cfg.agent_id)]
    if cfg.controller:
        cmd += ["--controller", cfg.controller]
    if cfg.t_final is not None:
        cmd += ["--t-final", repr(cfg.t_final)]
    proc = subprocess.run(cmd, capture_output=True, timeout=300)
    if proc.returncode != 0:
        raise ConsensusError(f"agent {cfg.agent_id}: design failed:\n{proc.stderr.decode(errors='replace').strip()}")
    payload = msgpack.unpackb(proc.stdout)
    return LocalDynamics.from_dict(payload["dynamics"]), payload["report"]


def rss_mb() -> float | None:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return None


class _Presence:
    """What the liveliness tokens say: who is alive (with which digest), ready, gone."""

    def __init__(self, run: str) -> None:
        import zenoh

        self._PUT = zenoh.SampleKind.PUT
        self.run = run
        self.lock = threading.Lock()
        self.alive: dict[int, str] = {}
        self.digests: dict[int, str] = {}  # every digest ever announced: a refused agent may leave at once
        self.ready: set[int] = set()
        self.gone: dict[int, float] = {}
        self.monitor: set[str] = set()
        self.monitor_lost = False

    def on_token(self, sample) -> None:
        key = str(sample.key_expr)
        put = sample.kind == self._PUT
        log.debug("token %s %s", key, "PUT" if put else "DELETE")
        parts = key.split("/")
        with self.lock:
            if len(parts) >= 4 and parts[2] == "monitor":
                if put:
                    self.monitor.add(parts[3])
                else:
                    self.monitor.discard(parts[3])
                    self.monitor_lost = True
                return
            parsed = keys.parse_alive(key)
            if parsed is not None:
                aid, digest = parsed
                if put:
                    self.alive[aid] = digest
                    self.digests[aid] = digest
                else:
                    self.alive.pop(aid, None)
                    self.gone.setdefault(aid, time.monotonic())
                return
            if len(parts) == 4 and parts[2] == "ready":
                try:
                    aid = int(parts[3])
                except ValueError:
                    return
                if put:
                    self.ready.add(aid)
                else:
                    self.ready.discard(aid)


class Agent:
    """The stepping process of agent ``i``: owns its state, its session, its loop."""

    def __init__(self, cfg: AgentConfig, spec: ScenarioSpec, dyn: LocalDynamics, report: str) -> None:
        self.cfg = cfg
        self.spec = spec
        self.dyn = dyn
        self.report = report
        self.i = cfg.agent_id
        self.env = wire.Envelope(cfg.run_id, spec.digest)
        self.union_in = tuple(j for j, _ in spec.schedule.union().in_neighbours(self.i))
        self.union_in_set = frozenset(self.union_in)
        self.active = [dict(mode.in_neighbours(self.i)) for mode in spec.schedule.modes]
        self.switches = dict(spec.schedule.switch_steps(spec.h, spec.n_steps + 1))
        self.weight = spec.weight(self.i)
        self.result = AgentResult(agent=self.i)
        self.rejected: Counter[str] = Counter()
        self._wake = b"\xc1" + secrets.token_bytes(16)  # 0xc1 is never valid msgpack
        self._fault: AgentFault | None = None
        self._waiting_on: int | None = None
        self._wait_since = 0.0
        self._step = 0
        self._last_step_from: dict[int, int] = {j: -2 for j in self.union_in}
        self._early: dict[int, deque[wire.StageMessage]] = {j: deque() for j in self.union_in}
        self._stop = threading.Event()
        self.presence = _Presence(cfg.run_id)

    # --- logging helpers ----------------------------------------------------
    def _t(self, step: int) -> float:
        return step * self.spec.h

    def _event(self, level: str, text: str, step: int | None = None) -> None:
        step = self._step if step is None else step
        try:
            self.event_pub.put(wire.pack_event(self.env, self.i, step, self._t(step), level, text))
        except Exception:  # the event is a courtesy to the monitor; never let it mask the cause
            pass

    def _reject(self, j: int, err: WireError) -> None:
        reason = str(err)
        kind = _reject_kind(reason)
        self.rejected[kind] += 1
        if self.rejected[kind] == 1:
            msg = (f"agent {self.i}: rejected a message on the key of agent {j} at step {self._step}: "
                   f"{reason} (further '{kind}' rejections are only counted)")
            log.warning(msg)
            self._event("warning", msg)

    # --- session ------------------------------------------------------------
    def open(self) -> None:
        import zenoh

        self.zenoh = zenoh
        self.session = open_session(self.cfg.zenoh)
        s = self.session
        block = zenoh.CongestionControl.BLOCK
        self.z_pub = s.declare_publisher(keys.z_key(self.env.run, self.i), congestion_control=block,
                                         express=self.cfg.express)
        self.tel_pub = s.declare_publisher(keys.telemetry_key(self.env.run, self.i), congestion_control=block)
        self.event_pub = s.declare_publisher(keys.event_key(self.env.run, self.i), congestion_control=block)
        # Room for every stage a neighbour can be ahead (bounded by the path length in the union graph).
        depth = 4 * len(self.spec.agents) + 64
        self.subs = {j: s.declare_subscriber(keys.z_key(self.env.run, j), zenoh.handlers.FifoChannel(depth))
                     for j in self.union_in}
        live = s.liveliness()
        self._tok_sub = live.declare_subscriber(f"{keys.PREFIX}/{self.env.run}/**", self.presence.on_token,
                                                history=True)
        self._alive_tok = live.declare_token(keys.alive_key(self.env.run, self.i, self.env.digest))

    def close(self) -> None:
        session = getattr(self, "session", None)
        if session is not None:
            try:
                session.close()
            except Exception:
                pass

    # --- start barrier --------------------------------------------------------
    def barrier(self) -> None:
        n = len(self.spec.agents)
        self._raise_if_stopped()
        heard: set[int] = set()
        ready_tok = None
        deadline = time.monotonic() + self.cfg.barrier_timeout
        hello_z = wire.pack_stage(self.env, self.i, wire.HELLO_STEP, 0, [])
        hello_t = wire.pack_telemetry(self.env, self.i, wire.HELLO_STEP, [], [], [], [], None, None)
        rounds = 0
        while True:
            if rounds % 25 == 24:
                self._refresh_presence()
            rounds += 1
            self._check_digests()
            self.z_pub.put(hello_z)
            if self.cfg.wait_for_monitor and self.cfg.telemetry:
                self.tel_pub.put(hello_t)
            for j, sub in self.subs.items():
                while (sample := sub.try_recv()) is not None:
                    payload = sample.payload.to_bytes()
                    if payload == self._wake:
                        continue  # our own wake-up: the loop checks for a stop below
                    try:
                        msg = wire.unpack_stage(payload, self.env, key_sender=j,
                                                in_neighbours=self.union_in_set, m=self.dyn.m)
                    except WireError as err:
                        if "scenario digest" in str(err):
                            raise AgentFault(f"agent {self.i}: agent {j} runs another scenario: {err}") from None
                        self._reject(j, err)
                        continue
                    if msg.step == wire.HELLO_STEP:
                        heard.add(j)
                    else:  # a neighbour that saw everyone ready first has started: keep it for step 0
                        self._early[j].append(msg)
            if ready_tok is None and heard >= self.union_in_set:
                ready_tok = self.session.liveliness().declare_token(f"{keys.PREFIX}/{self.env.run}/ready/{self.i}")
                self._ready_tok = ready_tok
            with self.presence.lock:
                all_ready = len(self.presence.ready) >= n and set(self.spec.ids) <= self.presence.ready
                monitor_ok = (not self.cfg.wait_for_monitor) or self.env.digest in self.presence.monitor
                missing = sorted(set(self.spec.ids) - set(self.presence.alive))
                not_ready = sorted(set(self.spec.ids) - self.presence.ready)
            if all_ready and monitor_ok:
                return
            self._raise_if_stopped()
            if time.monotonic() > deadline:
                parts = []
                if missing:
                    parts.append(f"agents {missing} are not present")
                if not_ready:
                    parts.append(f"agents {not_ready} are not ready (no hello from all their in-neighbours)")
                if not monitor_ok:
                    parts.append("the monitor is not present (start `consensus monitor`, or pass --no-monitor)")
                raise AgentFault(f"agent {self.i}: start barrier timed out after {self.cfg.barrier_timeout:g} s "
                                 f"in run {self.env.run!r}: " + "; ".join(parts))
            time.sleep(HELLO_PERIOD)

    def _refresh_presence(self) -> None:
        """Ask for the tokens again: a token pushed before a link was up can be missed under load."""
        try:
            replies = self.session.liveliness().get(f"{keys.PREFIX}/{self.env.run}/**", timeout=0.2)
            for reply in replies:
                if reply.ok is not None:
                    self.presence.on_token(reply.ok)
        except Exception as exc:  # best effort: the pushed tokens still count
            log.debug("agent %d: liveliness query failed: %s", self.i, exc)

    def _raise_if_stopped(self) -> None:
        if isinstance(self._fault, Stopped):
            raise self._fault

    def _check_digests(self) -> None:
        with self.presence.lock:
            others = {j: d for j, d in self.presence.digests.items() if d != self.env.digest}
        if others:
            desc = ", ".join(f"agent {j} has {d}" for j, d in sorted(others.items()))
            raise AgentFault(
                f"agent {self.i}: refused at the start barrier: scenario digest mismatch in run "
                f"{self.env.run!r}: this agent has {self.env.digest} ({self.cfg.scenario}), {desc}. "
                "Start every agent with the same scenario file and the same options.")

    # --- watchdog -----------------------------------------------------------
    def _watchdog(self) -> None:
        warned_monitor = False
        while not self._stop.wait(0.05):
            now = time.monotonic()
            with self.presence.lock:
                gone = dict(self.presence.gone)
                monitor_lost = self.presence.monitor_lost
            if monitor_lost and not warned_monitor and self.cfg.wait_for_monitor:
                warned_monitor = True
                log.warning("agent %d: the monitor left at step %d (t = %g): carrying on; the recording "
                            "will be incomplete", self.i, self._step, self._t(self._step))
            if self._fault is not None:
                continue
            waiting = self._waiting_on
            for j, since in gone.items():
                # Only while blocked on j: an agent that finished and left has sent everything, and
                # its last messages may still be queued here when this process is starved of CPU.
                if (j == waiting and now - max(since, self._wait_since) > DEATH_GRACE
                        and self._last_step_from[j] < self.spec.n_steps):
                    self._raise_in_main(AgentFault(
                        f"agent {self.i}: in-neighbour agent {j} died (its liveliness token disappeared) "
                        f"at step {self._step}, t = {self._t(self._step):g}; stopping"))
                    break
            if self._fault is None and waiting is not None and now - self._wait_since > self.cfg.stage_timeout:
                self._raise_in_main(AgentFault(
                    f"agent {self.i}: in-neighbour agent {waiting} went silent: no stage value for step "
                    f"{self._step} (t = {self._t(self._step):g}) within {self.cfg.stage_timeout:g} s; stopping"))

    def stop(self, fault: AgentFault) -> None:
        """Stop from another thread: the main loop raises ``fault`` at its next wake-up."""
        if getattr(self, "session", None) is None:  # not connected yet: nothing to close
            self.result.status, self.result.error = "stopped", str(fault)
            self.result.write(self.cfg.result)
            os._exit(130)
        self._raise_in_main(fault)

    def _raise_in_main(self, fault: AgentFault) -> None:
        self._fault = fault
        # Wake every subscription: the main thread may be about to block on any of them.
        for j in self.union_in:
            self.session.put(keys.z_key(self.env.run, j), self._wake,
                             allowed_destination=self.zenoh.Locality.SESSION_LOCAL)

    # --- the lockstep loop ------------------------------------------------------
    def _await(self, j: int, step: int, stage: int) -> np.ndarray:
        sub = self.subs[j]
        self._wait_since = time.monotonic()
        self._waiting_on = j
        try:
            early = self._early[j]
            while True:
                if self._fault is not None:
                    raise self._fault
                if early:
                    msg = early.popleft()
                else:
                    payload = sub.recv().payload.to_bytes()
                    if payload == self._wake:
                        continue  # loop re-checks self._fault
                    try:
                        msg = wire.unpack_stage(payload, self.env, key_sender=j, in_neighbours=self.union_in_set,
                                                m=self.dyn.m)
                    except WireError as err:
                        self._reject(j, err)
                        continue
                if msg.step == wire.HELLO_STEP:
                    continue  # a late barrier hello, expected
                if (msg.step, msg.stage) != (step, stage):
                    self._reject(j, WireError(f"step {msg.step} stage {msg.stage}, awaited step {step} stage {stage}"))
                    continue
                self._last_step_from[j] = step
                return np.array(msg.z)
        finally:
            self._waiting_on = None

    def run_steps(self) -> None:
        h, dyn, cfg = self.spec.h, self.dyn, self.cfg
        spec = self.spec
        n_steps = spec.n_steps
        s = dyn.initial_state(spec.agent(self.i).x0, spec.agent(self.i).xi0)
        mode = self.switches[0]
        every = spec.telemetry_every
        tel = _TelemetryBuffer(dyn.m, dyn.controller != "output")
        t_start = time.monotonic()
        self.result.status = "running"
        for k in range(n_steps + 1):
            self._step = k
            if k in self.switches:
                mode = self.switches[k]
            active = self.active[mode]
            if cfg.realtime:
                delay = t_start + k * h / cfg.realtime - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            ks: list[np.ndarray] = []
            last = k == n_steps
            for stage in range(N_STAGES):
                point = stage_point(s, ks[-1] if ks else None, stage, h)
                z_own = dyn.abstraction(point)
                self.z_pub.put(wire.pack_stage(self.env, self.i, k, stage, z_own.tolist()))
                received = {j: self._await(j, k, stage) for j in self.union_in}
                v = consensus_input(z_own, [(active[j], received[j]) for j in self.union_in if j in active],
                                    self.weight)
                if stage == 0 and cfg.telemetry:
                    tel.add(k * h, dyn, s, v)
                    if len(tel) >= every or last:
                        self.tel_pub.put(tel.pack(self.env, self.i))
                if last:
                    break  # the final point is exchanged and recorded, not stepped
                ks.append(dyn.rhs(point, v))
            if not last:
                s = combine(s, ks, h)
            if k == 0:
                self.result.launch_to_first_step = time.monotonic() - _LAUNCH_TIME
        elapsed = time.monotonic() - t_start
        self.result.steps_per_second = n_steps / elapsed if elapsed > 0 else None
        self.result.final_state = s.tolist()
        self.result.final_y = dyn.output(s).tolist()
        self.result.final_z = dyn.abstraction(s).tolist()

    def run(self) -> None:
        self.open()
        watchdog = threading.Thread(target=self._watchdog, name="watchdog", daemon=True)
        try:
            log.info("agent %d: run %r, scenario %s (digest %s), in-neighbours %s, waiting at the start barrier",
                     self.i, self.env.run, self.cfg.scenario, self.env.digest, list(self.union_in))
            self.barrier()
            self._event("info", f"agent {self.i} started ({self.dyn.controller} feedback)\n\n{self.report}")
            log.info("agent %d: every agent is ready, stepping %d steps of h = %g", self.i, self.spec.n_steps,
                     self.spec.h)
            watchdog.start()
            self.run_steps()
            self.result.status = "done"
            self.result.step = self.spec.n_steps
            self._event("info", f"agent {self.i} done at step {self.spec.n_steps}")
            if sum(self.rejected.values()):
                log.warning("agent %d: rejected messages: %s", self.i, dict(self.rejected))
            log.info("agent %d: done, %d steps, %.0f steps/s", self.i, self.spec.n_steps,
                     self.result.steps_per_second or 0)
        except AgentFault as fault:
            stopped = isinstance(fault, Stopped)
            self.result.status = "stopped" if stopped else "fault"
            self.result.error = str(fault)
            self._event("warning" if stopped else "error", str(fault))
            raise
        finally:
            self._stop.set()
            self.result.step = self._step
            self.result.t = self._t(self._step)
            self.result.rejected = dict(self.rejected)
            self.result.rss_mb = rss_mb()
            self.result.write(self.cfg.result)
            self.close()


def _reject_kind(reason: str) -> str:
    for kind in ("malformed", "schema version", "run id", "scenario digest", "not an in-neighbour",
                 "does not match the key", "non-finite", "awaited", "out of range"):
        if kind in reason:
            return kind
    return "invalid"


class _TelemetryBuffer:
    """Rows of (t, y, z, u, V, gamma(|v|)) waiting to be published as one batch."""

    def __init__(self, m: int, with_v: bool) -> None:
        self.m = m
        self.with_v = with_v
        self._k0 = 0  # the step of the first row of the next batch
        self.clear()

    def clear(self) -> None:
        self.t: list[float] = []
        self.y: list[float] = []
        self.z: list[float] = []
        self.u: list[float] = []
        self.V: list[float] = []
        self.gv: list[float] = []

    def __len__(self) -> int:
        return len(self.t)

    def add(self, t: float, dyn: LocalDynamics, s: np.ndarray, v: np.ndarray) -> None:
        self.t.append(t)
        self.y.extend(dyn.output(s).tolist())
        self.z.extend(dyn.abstraction(s).tolist())
        self.u.extend(dyn.control(s, v).tolist())
        if self.with_v:
            self.V.append(dyn.simulation_value(s))
            self.gv.append(dyn.gain_of(v))

    def pack(self, env: wire.Envelope, sender: int) -> bytes:
        payload = wire.pack_telemetry(env, sender, self._k0, self.t, self.y, self.z, self.u,
                                      self.V if self.with_v else None, self.gv if self.with_v else None)
        self._k0 += len(self.t)
        self.clear()
        return payload


class Stopped(AgentFault):
    """SIGTERM or SIGINT: the launcher (or the user) stops the run."""


STOP_SIGNALS = {signal.SIGTERM, signal.SIGINT}


def _stop_on_signals(agent: "Agent") -> None:
    """Deliver SIGTERM/SIGINT to a thread of their own, which wakes the stepping loop.

    A Python signal handler runs only when the main thread returns to the
    interpreter, and a blocked ``recv()`` may never return when every agent
    stops at once; so the signals are blocked in every thread (``cmd_agent``
    blocks them before any thread exists) and taken with ``sigwait`` here.
    """
    signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)  # in case the caller did not

    def wait() -> None:
        signum = signal.sigwait(STOP_SIGNALS)
        agent.stop(Stopped(f"agent {agent.i}: stopped by {signal.Signals(signum).name} at step {agent._step}"))

    threading.Thread(target=wait, name="signals", daemon=True).start()


def run_agent(cfg: AgentConfig) -> int:
    """Entry point of ``consensus agent``: returns the process exit code."""
    result = AgentResult(agent=cfg.agent_id)
    try:
        spec = load_scenario(cfg.scenario, controller=cfg.controller, t_final=cfg.t_final)
        spec.agent(cfg.agent_id)
        dyn, report = compute_design(cfg)
    except ConsensusError as err:
        log.error("%s", err)
        result.status, result.error = "invalid", str(err)
        result.write(cfg.result)
        return 2
    agent = Agent(cfg, spec, dyn, report)
    _stop_on_signals(agent)
    try:
        agent.run()
        return 0
    except Stopped as stopped:
        log.warning("%s", stopped)
        return 130
    except AgentFault as fault:
        log.error("%s", fault)
        return 3
    except ConnectionError as err:
        log.error("agent %d: %s", cfg.agent_id, err)
        agent.result.status, agent.result.error = "fault", str(err)
        agent.result.write(cfg.result)
        return 4
    except (KeyboardInterrupt, SystemExit):
        log.warning("agent %d: interrupted at step %d", cfg.agent_id, agent._step)
        return 130
