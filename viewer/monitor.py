"""The monitor: subscribes to a run's telemetry and assembles it step by step.

No rerun import here: the monitor hands complete batches to a ``sink`` (the
Rerun ``Recording`` in ``recording.py``), so the assembly logic can be read
and tested apart from the viewer.

The monitor is only an observer.  It joins the start barrier from the other
side: it declares its liveliness token ``monitor/<digest>`` only after a
telemetry hello arrived from every agent, and agents do not step before they
see that token, so the recording holds every step of every agent.  It learns
the target Ave(y(0)) (or the weighted average) from step 0 of every agent.
"""
from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from agent_runtime import keys, wire
from agent_runtime.errors import AgentFault, WireError
from agent_runtime.scenario import ScenarioSpec
from agent_runtime.zenoh_session import ZenohOptions, open_session

log = logging.getLogger("consensus.monitor")


class Sink(Protocol):
    def log_graph(self, t: float, nodes, edges, label: str) -> None: ...
    def log_steps(self, agent_id: int, t, y, z, u, V, gamma_v) -> None: ...
    def log_network(self, t, max_abs_error, sum_drift) -> None: ...
    def log_event(self, t: float, level: str, text: str) -> None: ...
    def close(self) -> None: ...


#: builds the sink once the target is known: (target, reports by agent id) -> Sink
SinkFactory = Callable[[np.ndarray, dict[int, str]], Sink]


@dataclass
class MonitorSummary:
    run: str
    complete: bool = False
    rows: dict[str, int] = field(default_factory=dict)
    expected_rows: int = 0
    target: list[float] = field(default_factory=list)
    max_abs_error_final: float | None = None
    sum_drift_max: float | None = None
    events: list[str] = field(default_factory=list)
    rejected: int = 0
    status: str = "running"

    def write(self, path: str | None) -> None:
        if path:
            Path(path).write_text(json.dumps(self.__dict__, indent=1))


class Assembly:
    """Per-step arrays for all agents; yields the network-wide rows once a step is complete.

    Pure: no I/O.  ``add`` takes one batch; ``complete_rows`` returns the
    steps that every agent has now reported, with max_i |e_i| and the drift
    of sum_i w_i z_i.
    """

    def __init__(self, spec: ScenarioSpec, m: int) -> None:
        self.spec = spec
        self.ids = spec.ids
        self.index = {i: n for n, i in enumerate(self.ids)}
        n = spec.n_steps + 1
        self.y = np.full((n, len(self.ids), m), np.nan)
        self.z = np.full_like(self.y, np.nan)
        self.have = np.zeros((n, len(self.ids)), dtype=bool)
        self.w = spec.consensus_weights()  # sum w_i z_i is the invariant; its average the target
        self.done_upto = 0  # steps [0, done_upto) are complete and handed out
        self.target: np.ndarray | None = None

    def add(self, batch: wire.TelemetryBatch, m: int) -> None:
        rows = len(batch.t)
        k0 = batch.k0
        if k0 < 0 or k0 + rows > self.y.shape[0]:
            raise WireError(f"telemetry rows {k0}..{k0 + rows - 1} outside steps 0..{self.y.shape[0] - 1}")
        a = self.index[batch.sender]
        self.y[k0:k0 + rows, a] = np.asarray(batch.y).reshape(rows, m)
        self.z[k0:k0 + rows, a] = np.asarray(batch.z).reshape(rows, m)
        self.have[k0:k0 + rows, a] = True

    def step0_known(self) -> bool:
        return bool(self.have[0].all())

    def learn_target(self) -> np.ndarray:
        """sum q_i y_i(0) / sum q_i from what the agents reported at step 0 (q: ``consensus_weights``)."""
        self.target = (self.w[:, None] * self.y[0]).sum(axis=0) / self.w.sum()
        return self.target

    def complete_rows(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        if self.target is None:
            return None
        upto = self.done_upto
        while upto < self.have.shape[0] and self.have[upto].all():
            upto += 1
        if upto == self.done_upto:
            return None
        rows = slice(self.done_upto, upto)
        self.done_upto = upto
        err = np.abs(self.y[rows] - self.target).max(axis=(1, 2))
        wsum = (self.w[None, :, None] * self.z[rows]).sum(axis=1)
        wsum0 = (self.w[:, None] * self.z[0]).sum(axis=0)
        drift = np.abs(wsum - wsum0).max(axis=1)
        t = np.arange(rows.start, rows.stop) * self.spec.h
        return t, err, drift

    def rows_per_agent(self) -> dict[int, int]:
        return {i: int(self.have[:, n].sum()) for i, n in self.index.items()}


class Monitor:
    def __init__(self, spec: ScenarioSpec, run_id: str, zenoh_opts: ZenohOptions, sink_factory: SinkFactory,
                 *, barrier_timeout: float = 60.0, summary_path: str | None = None) -> None:
        self.spec = spec
        self.env = wire.Envelope(run_id, spec.digest)
        self.zopts = zenoh_opts
        self.sink_factory = sink_factory
        self.barrier_timeout = barrier_timeout
        self.summary = MonitorSummary(run=run_id, expected_rows=spec.n_steps + 1)
        self.summary_path = summary_path
        self.m_of = {a.id: a.plant.m for a in spec.agents}
        self.m = spec.agents[0].plant.m
        self.assembly = Assembly(spec, self.m)
        self.pending: list[wire.TelemetryBatch] = []
        self.reports: dict[int, str] = {}
        self.finished: set[int] = set()
        self.gone: set[int] = set()
        self.sink: Sink | None = None
        self.events_before_sink: list[tuple[float, str, str]] = []
        self.rejected = 0

    def _open(self):
        import zenoh

        self._DELETE = zenoh.SampleKind.DELETE
        self.session = open_session(self.zopts)
        s = self.session
        run = self.env.run
        self.tel_sub = s.declare_subscriber(keys.telemetry_all(run), zenoh.handlers.FifoChannel(100_000))
        self.ev_sub = s.declare_subscriber(keys.event_all(run), zenoh.handlers.FifoChannel(10_000))
        self.tok_sub = s.liveliness().declare_subscriber(keys.alive_all(run), zenoh.handlers.FifoChannel(10_000),
                                                         history=True)

    def _barrier(self) -> None:
        heard: set[int] = set()
        deadline = time.monotonic() + self.barrier_timeout
        while heard != set(self.spec.ids):
            sample = self.tel_sub.try_recv()
            if sample is None:
                self._drain_events()
                if time.monotonic() > deadline:
                    raise AgentFault(f"monitor: start barrier timed out after {self.barrier_timeout:g} s in run "
                                     f"{self.env.run!r}: no telemetry hello from agents "
                                     f"{sorted(set(self.spec.ids) - heard)}")
                time.sleep(0.005)
                continue
            batch = self._decode(sample)
            if batch is None:
                continue
            if batch.k0 == wire.HELLO_STEP:
                heard.add(batch.sender)
            else:
                self.pending.append(batch)
        self.token = self.session.liveliness().declare_token(keys.monitor_key(self.env.run, self.env.digest))
        log.info("monitor: every agent reaches the monitor; declared %s", keys.monitor_key(self.env.run, self.env.digest))

    def _decode(self, sample) -> wire.TelemetryBatch | None:
        key_sender = keys.parse_last_id(str(sample.key_expr))
        try:
            return wire.unpack_telemetry(sample.payload.to_bytes(), self.env, key_sender=key_sender,
                                         m_of=self.m_of)
        except WireError as err:
            self.rejected += 1
            if self.rejected <= 5:
                log.warning("monitor: rejected telemetry on %s: %s", sample.key_expr, err)
            return None

    def _event(self, t: float, level: str, text: str) -> None:
        self.summary.events.append(f"t={t:g} {level}: {text.splitlines()[0]}")
        if self.sink is None:
            self.events_before_sink.append((t, level, text))
        else:
            self.sink.log_event(t, level, text)

    def _drain_events(self) -> None:
        while (sample := self.ev_sub.try_recv()) is not None:
            try:
                msg = wire.unpack_event(sample.payload.to_bytes(), self.env)
            except WireError as err:
                self.rejected += 1
                log.warning("monitor: rejected event on %s: %s", sample.key_expr, err)
                continue
            sender = msg.get("from")
            text = msg["text"]
            if msg["level"] == "info" and "started" in text.split("\n")[0]:
                head, _, report = text.partition("\n\n")
                self.reports[sender] = report
                text = head
            if msg["level"] == "info" and text.endswith(f"done at step {self.spec.n_steps}"):
                self.finished.add(sender)
            if msg["level"] == "error":
                self.finished.add(sender)
            self._event(float(msg.get("t", 0.0)), msg["level"], text)
        while (sample := self.tok_sub.try_recv()) is not None:
            parsed = keys.parse_alive(str(sample.key_expr))
            if parsed and sample.kind == self._DELETE:
                self.gone.add(parsed[0])

    def _make_sink(self) -> None:
        target = self.assembly.learn_target()
        self.summary.target = target.tolist()
        self.sink = self.sink_factory(target, dict(self.reports))
        for t, level, text in self.events_before_sink:
            self.sink.log_event(t, level, text)
        previous = None
        for k, mode in self.spec.schedule.switch_steps(self.spec.h, self.spec.n_steps + 1):
            g = self.spec.schedule.modes[mode]
            name = g.name or f"mode {mode}"
            self.sink.log_graph(k * self.spec.h, g.nodes, [(e.src, e.dst, e.weight) for e in g.edges], name)
            if previous is not None:
                self.sink.log_event(k * self.spec.h, "info", f"switch at step {k}: {previous} -> {name}")
            previous = name
        for batch in self.pending:
            self._log_batch(batch)
        self.pending.clear()

    def _log_batch(self, batch: wire.TelemetryBatch) -> None:
        m = self.m_of[batch.sender]
        rows = len(batch.t)
        self.sink.log_steps(batch.sender, np.asarray(batch.t), np.asarray(batch.y).reshape(rows, m),
                            np.asarray(batch.z).reshape(rows, m), np.asarray(batch.u).reshape(rows, m),
                            None if batch.V is None else np.asarray(batch.V),
                            None if batch.gv is None else np.asarray(batch.gv))

    def _take(self, batch: wire.TelemetryBatch) -> None:
        if batch.k0 == wire.HELLO_STEP:
            return
        try:
            self.assembly.add(batch, self.m_of[batch.sender])
        except WireError as err:
            self.rejected += 1
            log.warning("monitor: rejected telemetry of agent %d: %s", batch.sender, err)
            return
        if self.sink is None:
            self.pending.append(batch)
            if self.assembly.step0_known():
                self._make_sink()
        else:
            self._log_batch(batch)
        rows = self.assembly.complete_rows()
        if rows is not None:
            t, err, drift = rows
            self.sink.log_network(t, err, drift)
            self.summary.max_abs_error_final = float(err[-1])
            self.summary.sum_drift_max = max(float(drift.max()), self.summary.sum_drift_max or 0.0)

    def run(self) -> MonitorSummary:
        self._open()
        try:
            self._barrier()
            for batch in self.pending[:]:
                self.pending.remove(batch)
                self._take(batch)
            quiet_since: float | None = None
            while True:
                sample = self.tel_sub.try_recv()
                if sample is not None:
                    batch = self._decode(sample)
                    if batch is not None:
                        self._take(batch)
                    continue
                self._drain_events()
                over = self.finished | self.gone
                if over >= set(self.spec.ids):
                    # every agent finished or left: give stragglers in flight a moment, then stop
                    quiet_since = quiet_since or time.monotonic()
                    if time.monotonic() - quiet_since > 0.5:
                        break
                time.sleep(0.002)
        finally:
            self._finish()
        return self.summary

    def _finish(self) -> None:
        rows = self.assembly.rows_per_agent()
        self.summary.rows = {str(i): n for i, n in rows.items()}
        self.summary.complete = all(n == self.spec.n_steps + 1 for n in rows.values())
        self.summary.rejected = self.rejected
        self.summary.status = "complete" if self.summary.complete else "incomplete"
        if self.sink is not None:
            t_end = self.spec.n_steps * self.spec.h
            if self.summary.complete:
                self.sink.log_event(t_end, "info", "run complete: every step of every agent recorded")
            else:
                self.sink.log_event(t_end, "warning", f"recording incomplete: rows per agent {rows}")
            self.sink.close()
        self.summary.write(self.summary_path)
        try:
            self.session.close()
        except Exception:
            pass
