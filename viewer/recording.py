"""Write side of the viewer: one run of the consensus network as a Rerun recording.

This is the only module on the write side that imports ``rerun``.  The monitor
process (``agent_runtime/monitor/process.py``) feeds it telemetry; it writes everything on a
single ``sim_time`` timeline (a *duration*, seconds) so the Rerun viewer can
scrub the simulation.

The entity paths, the timeline and the log-scale convention are the recording
schema, documented in :mod:`viewer.entities`.
"""
from __future__ import annotations

import colorsys
import contextlib
import math
import threading
import time
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr

from agent_runtime.core.errors import ConsensusError, GraphError, ShapeError, ViewerError, raise_if
from viewer.blueprint import build_blueprint
# The schema lives in viewer.entities; its names stay importable from here.
from viewer.entities import (ABSTRACTION, AVERAGE, CONTROLLERS, ERROR, EVENTS, GRAPH,  # noqa: F401  (re-exported)
                             GRAPH_CAPTION_NODE, GRAPH_INFO, INPUT, LOG10_ERROR, LOG10_FLOOR, LOG10_SIMULATION,
                             NET_IN_FLIGHT, NET_LOG10_IN_FLIGHT, NET_LOG10_MAX_ERROR, NET_LOG10_SUM_DRIFT,
                             NET_MAX_ERROR, NET_SUM_DRIFT, NETWORK, OUTPUTS, REPORTS, RUN, SIMULATION, SWITCH_ON_ERROR,
                             SWITCH_ON_LOG10_ERROR, SWITCH_ON_OUTPUTS, SWITCHES, TARGET, TIMELINE, TRACKING, AgentInfo,
                             agent_entity, caption_position, circle_positions, graph_radius)
from viewer.server import spawn_native_viewer, spawned_viewer_failure
from viewer.sinks import (DEFAULT_CONNECT_URL, NATIVE_VIEWER_PORT, VIEWER_MODES,  # noqa: F401  (re-exported)
                          WEB_VIEWER_PORT, ViewerSinks, add_viewer_arguments, check_sinks, sinks_from_args)

#: Scalar rows are coalesced per entity and sent as one chunk once this many
#: rows are pending or this much wall time has passed: the monitor's ~50-step
#: batches would otherwise become tens of thousands of tiny chunks, which the
#: viewer loads slowly.
FLUSH_ROWS = 4096
FLUSH_SECONDS = 0.5
WRITE_FOOTER = True
CLOSE_TIMEOUT = 10.0  # seconds close() waits for slow live sinks
LIVE_CHECK_TIMEOUT = 20.0  # seconds a live viewer may take to accept the recording's first data

# Hand-picked so that every colour reads on the viewer's dark background and on
# the white background of the matplotlib figure; grey is kept for the average.
_PALETTE: tuple[tuple[int, int, int], ...] = (
    (61, 157, 243),   # blue
    (245, 130, 48),   # orange
    (76, 175, 80),    # green
    (171, 104, 232),  # purple
    (232, 64, 87),    # red
    (31, 199, 193),   # teal
    (212, 160, 23),   # gold
    (240, 110, 190),  # pink
    (150, 110, 90),   # brown
    (130, 185, 60),   # olive
)
AVERAGE_COLOR = (170, 170, 170)
NETWORK_COLOR = (235, 235, 235)
SWITCH_COLOR = (255, 214, 90, 150)  # translucent yellow: not an agent's colour, does not hide the lines
SWITCH_MARKS = (SWITCH_ON_OUTPUTS, SWITCH_ON_ERROR, SWITCH_ON_LOG10_ERROR)


def agent_color(agent_id: int) -> tuple[int, int, int]:
    """The fixed colour of agent ``agent_id`` (1-based), the same in every view."""
    if 1 <= agent_id <= len(_PALETTE):
        return _PALETTE[agent_id - 1]
    # Beyond the palette: golden-angle hues keep neighbours apart.
    hue = ((agent_id - 1) * 0.618033988749895) % 1.0
    r, g, b = colorsys.hsv_to_rgb(hue, 0.65, 0.95)
    return (round(r * 255), round(g * 255), round(b * 255))


def _shade(rgb: tuple[int, int, int], f: float) -> tuple[int, int, int]:
    """Blend towards white (f > 0) or black (f < 0)."""
    tgt = 255 if f > 0 else 0
    f = abs(f)
    return tuple(round(c + (tgt - c) * f) for c in rgb)  # type: ignore[return-value]


def channel_colors(agent_id: int, m: int) -> list[tuple[int, int, int]]:
    """One colour per output channel: the agent's colour, shaded for MIMO channels."""
    base = agent_color(agent_id)
    if m == 1:
        return [base]
    return [_shade(base, f) for f in np.linspace(-0.35, 0.45, m)]


#: the legend name of every agent's target line: one name, so the legend holds one entry for all of them
#: (the viewer merges series of the same name), not one per agent covering the curves
TARGET_NAME = "target: the average of its component"


def channel_names(name: str, symbol: str, m: int) -> list[str]:
    """Legend names: ``agent 1`` for SISO, ``agent 1 · y2`` for channel 2 of a MIMO agent."""
    if m == 1:
        return [name]
    return [f"{name} · {symbol}{k + 1}" for k in range(m)]


# --------------------------------------------------------------------------- recording


def _strict_scope(strict: bool) -> contextlib.AbstractContextManager[Any]:
    """Raise rerun misuse as exceptions, for this thread and these calls only.

    ``rr.set_strict_mode`` is process-wide; rerun's own exception context takes a
    thread-local ``strict`` override, which keeps other recordings in the process
    untouched.
    """
    if not strict:
        return contextlib.nullcontext()
    try:
        from rerun.error_utils import catch_and_log_exceptions

        return catch_and_log_exceptions(context="viewer.Recording", strict=True)
    except (ImportError, TypeError):  # pragma: no cover - older/newer rerun
        rr.set_strict_mode(True)
        return contextlib.nullcontext()


def _slug(text: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in text) or "run"


class Recording:
    """A Rerun recording of one run: the convergence story, ready to open.

    The monitor creates it before the start barrier (a live viewer shows the
    layout and the run summary at once), calls ``log_report`` as each agent's
    design report arrives, ``log_graph`` for every graph of the schedule,
    ``log_switch`` when the active graph changes, ``log_steps`` and
    ``log_network`` per telemetry batch, ``log_event`` for run events, then
    ``close``.  With a live sink (spawn, connect, serve) the constructor waits
    until the viewer has taken the first data and raises ``ViewerError`` if it
    does not.

    Thread-safe: every public method takes one lock, since the monitor may call
    from subscriber threads.
    """

    def __init__(
        self,
        *,
        run_id: str,
        scenario_name: str,
        agents: Sequence[AgentInfo],
        average: np.ndarray,
        average_label: str,
        sinks: ViewerSinks,
        strict: bool = False,
        t_final: float | None = None,
        asynchronous: bool = False,
    ) -> None:
        """``t_final`` (seconds), when known, fixes the plots' time axis to the whole run; ``asynchronous``:
        timing async (each agent's rows at its own times, and a panel of the mass in flight)."""
        self._validate_agents(agents)
        avg = np.atleast_1d(np.asarray(average, dtype=float))
        ms = sorted({a.m for a in agents})
        problems = []
        if len(ms) != 1:  # consensus compares outputs, so they must be the same size
            problems.append(f"all agents must have the same number of outputs, got m = {ms}")
        elif avg.shape != (ms[0],):
            problems.append(f"average has shape {avg.shape}, expected ({ms[0]},)")
        raise_if(problems, ShapeError)
        if not sinks.any():
            raise ConsensusError("no viewer sink selected: choose at least one of save, spawn, connect, serve")

        self.run_id = run_id
        self.scenario_name = scenario_name
        self.agents: dict[int, AgentInfo] = {a.id: a for a in agents}
        self.average = avg
        self.average_label = average_label
        self.sinks = sinks
        self.strict = strict
        #: where a live viewer can be reached ("grpc", "web"), filled by serve/spawn.
        self.urls: dict[str, str] = {}
        self._lock = threading.Lock()
        self._closed = False
        self._pending: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
        self._pending_rows: dict[str, int] = {}
        self._last_flush = time.monotonic()
        self._t_first: float | None = None
        self._target_styled: set[int] = set()  # agents whose target line has its style
        self._t_last: float | None = None
        self._order = sorted(self.agents)  # circle order of graph nodes, fixed for the run
        # What each plot with switch marks shows so far, [low, high]: a mark spans it.
        self._extent: dict[str, list[float]] = {}
        self._switches: list[float] = []
        self._max_abs_drift: float | None = None

        has_v = any(a.controller == "state" for a in agents)
        self.asynchronous = asynchronous
        self.blueprint = build_blueprint(list(agents), has_simulation_function=has_v, t_final=t_final,
                                         asynchronous=asynchronous)

        self._rec = rr.RecordingStream(f"output_consensus_{_slug(scenario_name)}", recording_id=run_id)
        # Only sim_time: a wall-clock log_time timeline would be offered to users too.
        self._rec.set_log_time_enabled(False)
        with _strict_scope(strict):
            self._attach_sinks(sinks)
            self._rec.send_recording_name(f"{scenario_name} · {run_id}")
            self._log_static()
        self._check_live()

    # ----------------------------------------------------------------- setup

    @staticmethod
    def _validate_agents(agents: Sequence[AgentInfo]) -> None:
        problems: list[str] = []
        if not agents:
            problems.append("no agents given")
        ids = [a.id for a in agents]
        if len(set(ids)) != len(ids):
            problems.append(f"duplicate agent ids: {ids}")
        for a in agents:
            if a.id < 1:
                problems.append(f"agent id {a.id} must be >= 1")
            if a.m < 1:
                problems.append(f"agent {a.id}: m = {a.m} must be >= 1")
            if a.controller not in CONTROLLERS:
                problems.append(f"agent {a.id}: controller {a.controller!r} not one of {CONTROLLERS}")
        raise_if(problems, ShapeError, header="agents")

    def _attach_sinks(self, s: ViewerSinks) -> None:
        if s.serve and not s.serve_url:
            # The server is a process of its own that outlives the recording (viewer/server.py).
            raise ConsensusError("--viewer serve: the recording streams to a running server: start a "
                                 "viewer.server.WebViewerServer and pass its grpc_url as ViewerSinks.serve_url")
        check_sinks(s)  # a display for spawn, something listening for connect and serve
        sinks: list[Any] = []
        grpc_urls: set[str] = set()
        if s.save:
            Path(s.save).parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(s.save, write_footer=WRITE_FOOTER))
        if s.spawn:
            # Only starts the viewer (or finds the one already on its port), like rr.spawn(connect=False),
            # but says why when it cannot; the GrpcSink below feeds it, next to a file and a server.
            self.urls["spawn"] = spawn_native_viewer(NATIVE_VIEWER_PORT)
        if s.connect:
            self.urls["connect"] = s.connect
        if s.serve:
            self.urls["serve"] = s.serve_url
        for url in self.urls.values():
            if url not in grpc_urls:  # set_sinks refuses duplicates
                sinks.append(rr.GrpcSink(url))
                grpc_urls.add(url)
        self._rec.set_sinks(*sinks, default_blueprint=self.blueprint)

    def _check_live(self) -> None:
        """A live viewer must take the first data (layout, run summary) now, before any agent starts."""
        if not self.urls:
            return
        try:
            self._rec.flush(timeout_sec=LIVE_CHECK_TIMEOUT)
        except Exception as exc:  # gRPC sinks raise RuntimeError when unreachable
            self._closed = True
            self._rec.disconnect()
            if "spawn" in self.urls and (failed := spawned_viewer_failure()) is not None:
                raise failed from None
            raise ViewerError(f"the live viewer ({', '.join(sorted(set(self.urls.values())))}) does not take "
                              f"the recording: {exc}") from None

    def _run_document(self) -> rr.TextDocument:
        """The run summary; once the run is over it also states the drift of sum z."""
        n = len(self.agents)
        m = int(self.average.shape[0])
        avg_txt = ", ".join(f"{v:.6g}" for v in self.average)
        kinds = sorted({a.controller for a in self.agents.values()})
        text = (
            f"# {self.scenario_name}\n\n"
            f"- run id: `{self.run_id}`\n- agents: {n}, outputs per agent: {m}\n"
            f"- controllers: {', '.join(kinds)}\n- {self.average_label} = ({avg_txt})\n"
            f"- log-scale plots show log10 |x| (clamped at 1e{LOG10_FLOOR:.0f})\n"
        )
        if self._max_abs_drift is not None and self.asynchronous:
            # the sum differs from its entry value by the mass in flight until the flush: not round-off
            text += (f"- timing async: Σ w_i z_i differed from its entry value by the mass in flight, at most "
                     f"{self._max_abs_drift:.2e} (relative) during the run; after the flush it is exact (the run's "
                     "summary)\n")
        elif self._max_abs_drift is not None:
            # Round-off by design: one line here instead of a panel of noise (the series stay in the file).
            text += f"- drift of the invariant Σ w_i z_i: at most {self._max_abs_drift:.2e}\n"
        return rr.TextDocument(text, media_type="text/markdown")

    def _log_static(self) -> None:
        rec = self._rec
        n = len(self.agents)
        m = int(self.average.shape[0])
        rec.log(
            RUN,
            self._run_document(),
            rr.AnyValues(
                run_id=self.run_id,
                scenario=self.scenario_name,
                average=self.average,
                average_label=self.average_label,
                n_agents=n,
            ),
            static=True,
        )
        avg_names = channel_names(f"{self.average_label}", "y", m)
        avg_names = [f"{nm} = {v:.4g}" for nm, v in zip(avg_names, self.average)]
        rec.log(AVERAGE, rr.SeriesLines(colors=[AVERAGE_COLOR] * m, widths=2.5, names=avg_names), static=True)

        for a in self.agents.values():
            cols = channel_colors(a.id, a.m)
            self._log_report(a)
            for base, sym, w in (
                (OUTPUTS, "y", 2.0),
                (ABSTRACTION, "z", 1.5),
                (ERROR, "e", 1.5),
                (LOG10_ERROR, "e", 1.5),
                (TRACKING, "ch", 1.5),
                (INPUT, "u", 1.5),
            ):
                rec.log(
                    agent_entity(base, a.id),
                    rr.SeriesLines(colors=cols, widths=w, names=channel_names(a.name, sym, a.m)),
                    static=True,
                )
            if a.controller == "state":
                for base, pre in ((SIMULATION, ""), (LOG10_SIMULATION, "log10 ")):
                    path = agent_entity(base, a.id)
                    rec.log(f"{path}/V", rr.SeriesLines(colors=cols[0], widths=1.5, names=f"{a.name} {pre}V"),
                            static=True)
                    rec.log(
                        f"{path}/gamma",
                        rr.SeriesLines(colors=_shade(cols[0], 0.55), widths=1.0, names=f"{a.name} {pre}γ(|v|)"),
                        static=True,
                    )
        rec.log(NET_MAX_ERROR, rr.SeriesLines(colors=NETWORK_COLOR, widths=2.5, names="max_i |e_i|"), static=True)
        rec.log(
            NET_LOG10_MAX_ERROR,
            rr.SeriesLines(colors=NETWORK_COLOR, widths=3.0, names="log10 max_i |e_i|"),
            static=True,
        )
        for path in SWITCH_MARKS:
            # Aggregation off: the rows of one mark share a time and must not be averaged into one point.
            rec.log(path, rr.SeriesLines(colors=SWITCH_COLOR, widths=1.0, names="graph switch",
                                         aggregation_policy="Off"), static=True)
        rec.log(NET_SUM_DRIFT, rr.SeriesLines(colors=NETWORK_COLOR, widths=1.5, names="sum drift"), static=True)
        rec.log(
            NET_LOG10_SUM_DRIFT,
            rr.SeriesLines(colors=NETWORK_COLOR, widths=1.5, names="log10 |sum drift|"),
            static=True,
        )
        if self.asynchronous:
            rec.log(NET_IN_FLIGHT, rr.SeriesLines(colors=NETWORK_COLOR, widths=2.0, names="mass in flight"),
                    static=True)
            rec.log(NET_LOG10_IN_FLIGHT, rr.SeriesLines(colors=NETWORK_COLOR, widths=2.0,
                                                        names="log10 |mass in flight|"), static=True)

    def _log_report(self, a: AgentInfo) -> None:
        self._rec.log(
            agent_entity(REPORTS, a.id),
            rr.TextDocument(
                f"# {a.name}\n\ncontroller: **{a.controller}**, outputs m = {a.m}\n\n```\n{a.report}\n```\n",
                media_type="text/markdown",
            ),
            rr.AnyValues(agent_id=a.id, name=a.name, m=a.m, controller=a.controller, report=a.report),
            static=True,
        )

    # ----------------------------------------------------------------- helpers

    @contextlib.contextmanager
    def _op(self) -> Iterator[None]:
        with self._lock:
            if self._closed:
                raise ConsensusError(f"recording {self.run_id} is closed")
            with _strict_scope(self.strict):
                yield

    def _send(self, entity: str, t_ns: np.ndarray, values: np.ndarray) -> None:
        """Queue scalar rows for ``entity``; big or old queues go out as one chunk."""
        self._pending.setdefault(entity, []).append((t_ns, values))
        self._pending_rows[entity] = self._pending_rows.get(entity, 0) + len(t_ns)
        if self._pending_rows[entity] >= FLUSH_ROWS:
            self._flush_entity(entity)

    def _flush_entity(self, entity: str) -> None:
        parts = self._pending.pop(entity, [])
        self._pending_rows.pop(entity, None)
        if not parts:
            return
        t_ns = np.concatenate([p[0] for p in parts])
        values = np.concatenate([p[1] for p in parts])
        self._rec.send_columns(
            entity,
            indexes=[rr.TimeColumn(TIMELINE, duration=t_ns.astype("timedelta64[ns]"))],
            columns=rr.Scalars.columns(scalars=values),
        )

    def _flush_all(self) -> None:
        for entity in list(self._pending):
            self._flush_entity(entity)
        self._last_flush = time.monotonic()

    def _maybe_flush(self) -> None:
        # Live viewers should not lag more than FLUSH_SECONDS behind the run.
        if time.monotonic() - self._last_flush >= FLUSH_SECONDS:
            self._flush_all()

    def _advance_average(self, t: np.ndarray) -> None:
        """Extend the constant average line to cover every time seen so far."""
        lo, hi = float(np.min(t)), float(np.max(t))
        times = []
        if self._t_first is None or lo < self._t_first:
            self._t_first = lo
            times.append(lo)
        if self._t_last is None or hi > self._t_last:
            self._t_last = hi
            times.append(hi)
        if times:
            tt = np.asarray(times)
            self._send(AVERAGE, _to_ns(tt), np.tile(self.average, (len(tt), 1)))

    def _widen(self, plot: str, values: np.ndarray) -> None:
        """Grow the [low, high] extent of ``plot`` by the finite ``values``."""
        v = np.asarray(values, dtype=float)
        v = v[np.isfinite(v)]
        if v.size == 0:
            return
        ext = self._extent.setdefault(plot, [math.inf, -math.inf])
        ext[0] = min(ext[0], float(v.min()))
        ext[1] = max(ext[1], float(v.max()))

    def _send_marks(self, times: Sequence[float]) -> None:
        """Vertical marks at ``times`` on every plot that has data: (t, low), (t, high), (t, NaN) each."""
        if not times:
            return
        tt = np.repeat(np.asarray(times, dtype=float), 3)
        for plot in SWITCH_MARKS:
            if plot not in self._extent:
                continue  # nothing drawn there yet; close() marks it
            lo, hi = self._extent[plot]
            values = np.tile([lo, hi, math.nan], len(times))
            self._rec.send_columns(
                plot,
                indexes=[rr.TimeColumn(TIMELINE, duration=_to_ns(tt).astype("timedelta64[ns]"))],
                columns=rr.Scalars.columns(scalars=values),
            )

    @staticmethod
    def _times(t: Any, what: str) -> np.ndarray:
        arr = np.asarray(t, dtype=float)
        raise_if([f"{what}: t must be a 1-D array, got shape {arr.shape}"] if arr.ndim != 1 else [], ShapeError)
        raise_if([f"{what}: t holds non-finite times"] if not np.all(np.isfinite(arr)) else [], ShapeError)
        return arr

    @staticmethod
    def _matrix(x: Any, k: int, m: int, name: str) -> np.ndarray:
        arr = np.asarray(x, dtype=float)
        if arr.ndim == 1 and m == 1:
            arr = arr[:, None]  # SISO convenience: (K,) is (K, 1)
        raise_if([f"{name} has shape {arr.shape}, expected ({k}, {m})"] if arr.shape != (k, m) else [], ShapeError)
        return arr

    # ----------------------------------------------------------------- public

    def log_graph(self, t: float, nodes: Sequence[int], edges: Sequence[tuple[int, int, float]], label: str) -> None:
        """Log the communication graph active from time ``t`` on.

        ``edges`` are ``(j, i, a_ij)``: agent i hears agent j, drawn as an arrow j -> i.
        """
        node_list = [int(n) for n in nodes]
        problems = [f"node {n} is not a declared agent" for n in node_list if n not in self.agents]
        known = set(node_list)
        for j, i, w in edges:
            if int(j) not in known or int(i) not in known:
                problems.append(f"edge ({j}, {i}) uses a node outside {sorted(known)}")
            if not math.isfinite(float(w)):
                problems.append(f"edge ({j}, {i}) has weight {w}")
        raise_if(problems, GraphError, header=f"graph {label!r}")
        t = float(t)

        pos_all = circle_positions(len(self._order))
        index = {aid: k for k, aid in enumerate(self._order)}
        positions = np.array([pos_all[index[n]] for n in node_list]).reshape(-1, 2)
        src = [int(j) for j, _, _ in edges]
        dst = [int(i) for _, i, _ in edges]
        wts = [float(w) for _, _, w in edges]
        rows = "\n".join(f"| {j} | {i} | {w:g} |" for j, i, w in zip(src, dst, wts)) or "| – | – | – |"
        caption = f"{label} · active from t = {t:g} s"
        with self._op():
            self._rec.set_time(TIMELINE, duration=t)
            self._rec.log(
                GRAPH,
                # One entity (the view frames each entity it shows): the agents as their
                # numbers in their colours, plus a caption node naming the active graph.
                # show_labels holds for every node of an entity, so all are text boxes.
                rr.GraphNodes(
                    [str(n) for n in node_list] + [GRAPH_CAPTION_NODE],
                    positions=np.vstack([positions, [caption_position(len(self._order))]]),
                    colors=[agent_color(n) for n in node_list] + [NETWORK_COLOR],
                    labels=[str(n) for n in node_list] + [caption],
                    show_labels=True,
                ),
                rr.GraphEdges([(str(j), str(i)) for j, i in zip(src, dst)], graph_type="directed"),
                # GraphEdges carries no labels in 0.41: the weights ride along as plain
                # values here and as a table in /graph_info.
                rr.AnyValues(
                    graph_label=label,
                    edge_src=np.asarray(src, dtype=np.int64),
                    edge_dst=np.asarray(dst, dtype=np.int64),
                    edge_weight=np.asarray(wts, dtype=np.float64),
                ),
            )
            self._rec.log(
                GRAPH_INFO,
                rr.TextDocument(
                    f"### graph {label}, active from t = {t:g} s\n\n"
                    f"arrow j → i: agent i hears agent j with weight a_ij\n\n"
                    f"| j | i | a_ij |\n|---|---|---|\n{rows}\n",
                    media_type="text/markdown",
                ),
            )

    def log_steps(
        self,
        agent_id: int,
        t: np.ndarray,
        y: np.ndarray,
        z: np.ndarray,
        u: np.ndarray,
        V: np.ndarray | None,
        gamma_v: np.ndarray | None,
        target: np.ndarray | None = None,
    ) -> None:
        """Log a batch of K steps of one agent (columns, one ``send_columns`` per series).

        ``target`` (K x m): the value each row's error e = y - target is taken from; default the
        run's average.  With open membership it is the average of the agent's component then.
        """
        if agent_id not in self.agents:
            raise ShapeError(f"agent id {agent_id} is not among the declared agents {sorted(self.agents)}")
        a = self.agents[agent_id]
        tt = self._times(t, f"agent {agent_id}")
        k = tt.shape[0]
        if k == 0:
            return
        Y = self._matrix(y, k, a.m, "y")
        Z = self._matrix(z, k, a.m, "z")
        U = self._matrix(u, k, a.m, "u")
        Vv = None if V is None else self._matrix(V, k, 1, "V")
        G = None if gamma_v is None else self._matrix(gamma_v, k, 1, "gamma_v")
        T = None if target is None else self._matrix(target, k, a.m, "target")
        E = Y - (self.average[None, :] if T is None else T)
        logE = _log10_abs(E)
        t_ns = _to_ns(tt)
        with self._op():
            self._send(agent_entity(OUTPUTS, agent_id), t_ns, Y)
            self._send(agent_entity(ABSTRACTION, agent_id), t_ns, Z)
            self._send(agent_entity(ERROR, agent_id), t_ns, E)
            self._send(agent_entity(LOG10_ERROR, agent_id), t_ns, logE)
            self._send(agent_entity(TRACKING, agent_id), t_ns, np.abs(Y - Z))
            self._send(agent_entity(INPUT, agent_id), t_ns, U)
            if T is not None:  # the grey line each agent's output goes to: its component's average
                if agent_id not in self._target_styled:
                    self._target_styled.add(agent_id)
                    self._rec.log(agent_entity(TARGET, agent_id), rr.SeriesLines(
                        colors=[AVERAGE_COLOR] * a.m, widths=1.5, names=channel_names(TARGET_NAME, "y", a.m)),
                        static=True)
                self._send(agent_entity(TARGET, agent_id), t_ns, T)
            if Vv is not None:
                self._send(f"{agent_entity(SIMULATION, agent_id)}/V", t_ns, Vv)
                self._send(f"{agent_entity(LOG10_SIMULATION, agent_id)}/V", t_ns, _log10_abs(Vv))
            if G is not None:
                self._send(f"{agent_entity(SIMULATION, agent_id)}/gamma", t_ns, G)
                self._send(f"{agent_entity(LOG10_SIMULATION, agent_id)}/gamma", t_ns, _log10_abs(G))
            self._widen(SWITCH_ON_OUTPUTS, Y)
            self._widen(SWITCH_ON_OUTPUTS, self.average)
            self._widen(SWITCH_ON_ERROR, E)
            self._widen(SWITCH_ON_LOG10_ERROR, logE)
            self._advance_average(tt)
            self._maybe_flush()

    def log_network(self, t: np.ndarray, max_abs_error: np.ndarray, sum_drift: np.ndarray) -> None:
        """Log network-wide series: max_i |e_i| (and its log10) and the sum drift."""
        tt = self._times(t, "network")
        k = tt.shape[0]
        if k == 0:
            return
        mx = self._matrix(max_abs_error, k, 1, "max_abs_error")
        dr = self._matrix(sum_drift, k, 1, "sum_drift")
        t_ns = _to_ns(tt)
        with self._op():
            self._widen(SWITCH_ON_ERROR, mx)
            self._widen(SWITCH_ON_LOG10_ERROR, _log10_abs(mx))
            finite = np.abs(dr[np.isfinite(dr)])
            if finite.size:
                self._max_abs_drift = max(self._max_abs_drift or 0.0, float(finite.max()))
            self._send(NET_MAX_ERROR, t_ns, mx)
            self._send(NET_LOG10_MAX_ERROR, t_ns, _log10_abs(mx))
            self._send(NET_SUM_DRIFT, t_ns, dr)
            self._send(NET_LOG10_SUM_DRIFT, t_ns, _log10_abs(dr))
            self._advance_average(tt)
            self._maybe_flush()

    def log_in_flight(self, t: np.ndarray, in_flight: np.ndarray) -> None:
        """Timing async: the mass sent and not yet taken in, relative to sum w_i |z_i(0)|, at the network's times."""
        tt = self._times(t, "network")
        k = tt.shape[0]
        if k == 0:
            return
        fl = self._matrix(in_flight, k, 1, "in_flight")
        t_ns = _to_ns(tt)
        with self._op():
            self._send(NET_IN_FLIGHT, t_ns, fl)
            self._send(NET_LOG10_IN_FLIGHT, t_ns, _log10_abs(fl))
            self._maybe_flush()

    def log_switch(self, t: float, name: str) -> None:
        """Mark a switch of the communication graph to ``name`` at time ``t``.

        The monitor calls this when the switch happens (``log_graph`` logs the graph
        itself).  A vertical mark goes on the outputs plot and on both error plots,
        spanning what each shows so far; ``close()`` redraws every mark across the
        final range, so marks reach from the top of a plot to its bottom.  The name
        is kept as ``/switches`` ``to_graph`` at ``t``.
        """
        t = float(t)
        raise_if([f"switch to {name!r}: t = {t} is not finite"] if not math.isfinite(t) else [], ShapeError)
        with self._op():
            self._switches.append(t)
            self._rec.set_time(TIMELINE, duration=t)
            self._rec.log(SWITCHES, rr.AnyValues(to_graph=str(name)))
            self._send_marks([t])

    def log_report(self, agent_id: int, report: str) -> None:
        """The design report of ``agent_id``, when it arrives (static: it replaces the placeholder).

        The recording starts before the agents have reported, so that a live
        viewer shows the run from its start; each report follows when it comes.
        """
        if agent_id not in self.agents:
            raise ShapeError(f"agent id {agent_id} is not among the declared agents {sorted(self.agents)}")
        with self._op():
            self.agents[agent_id] = replace(self.agents[agent_id], report=str(report))
            self._log_report(self.agents[agent_id])

    def flush(self) -> None:
        """Send every queued row now (close() does this too)."""
        with self._op():
            self._flush_all()
            self._rec.flush()

    _LEVELS = {
        "trace": "TRACE",
        "debug": "DEBUG",
        "info": "INFO",
        "warn": "WARN",
        "warning": "WARN",
        "error": "ERROR",
        "critical": "CRITICAL",
        "fatal": "CRITICAL",
    }

    def log_event(self, t: float, level: str, text: str) -> None:
        """Log a run event (start, switch, fault, end) at time ``t``."""
        lvl = self._LEVELS.get(level.strip().lower(), level.strip().upper() or "INFO")
        with self._op():
            self._rec.set_time(TIMELINE, duration=float(t))
            self._rec.log(EVENTS, rr.TextLog(text, level=lvl))

    def close(self) -> str | None:
        """Flush every sink and finalize the .rrd (footer included); return what failed, or None. Idempotent.

        A live viewer that went away must not cost the file its footer: a
        flush error is returned (and warned about) after every sink has been
        closed; the monitor puts it in its summary as ``viewer_error``.
        """
        with self._lock:
            if self._closed:
                return None
            self._closed = True
            problem: Exception | None = None
            with _strict_scope(self.strict):
                try:
                    self._flush_all()
                    self._log_summary()
                    self._rec.flush(timeout_sec=CLOSE_TIMEOUT)
                except Exception as exc:  # gRPC sinks raise RuntimeError when unreachable
                    problem = exc
                # disconnect() finalizes file sinks; a served run lives on in its
                # own server process (viewer/server.py).
                self._rec.disconnect()
            if problem is None:
                return None
            where = ", ".join(sorted(set(self.urls.values())))
            text = (f"the live viewer ({where}) failed during the run: {problem}" if where
                    else f"a sink failed at close: {problem}")
            warnings.warn(f"recording {self.run_id}: {text}", stacklevel=2)
            return text

    def _log_summary(self) -> None:
        """At close: every switch mark across the final range; the run summary with the drift of sum z."""
        self._send_marks(self._switches)
        if self._max_abs_drift is not None:
            self._rec.log(RUN, self._run_document(), static=True)

    def __enter__(self) -> Recording:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _log10_abs(x: np.ndarray) -> np.ndarray:
    """log10 |x|, clamped below at LOG10_FLOOR (so 0 gives the floor, NaN stays NaN)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.log10(np.abs(x))
    return np.where(np.isnan(out), out, np.maximum(out, LOG10_FLOOR))


def _to_ns(t: np.ndarray) -> np.ndarray:
    """Seconds -> integer nanoseconds (rounded, so 0.1 s is exactly 100 000 000 ns)."""
    return np.rint(np.asarray(t, dtype=float) * 1e9).astype(np.int64)
