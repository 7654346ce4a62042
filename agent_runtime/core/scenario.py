"""Scenario files (TOML) -> frozen specs, every problem reported at once.

The format is documented in ``scenarios/README.md``; the keys of every table,
their types and their bounds come from one specification,
``agent_runtime/core/scenario_schema.py``, which also generates the JSON Schema
for editors.  Loading a scenario is the boundary of the system: unknown keys
(with a "did you mean"), types, bounds, shapes, finiteness, the paper's plant
assumptions (sys:agent), the graph conditions (cor:state, rem:switch), the
step size and the RK4 stability of the consensus dynamics are all checked
here, once, and every problem found is listed in one ``ScenarioError``
naming the file and the key.

Only numpy is needed (no scipy, no python-control): an agent process loads
its scenario with this module and must stay light.
"""
from __future__ import annotations

import copy
import hashlib
import json
import math
import re
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from agent_runtime.core import invariant
from agent_runtime.core.control_law import CONTROLLERS
from agent_runtime.core.design_options import DesignOptions, GainSpec
from agent_runtime.core.errors import ConsensusError, ScenarioError
from agent_runtime.core.plant import Plant, check_assumptions, make_plant
from agent_runtime.core.scenario_schema import (AGENT, DEFAULTS, DEPARTURE_POLICIES, GAIN, GAIN_METHODS, GRAPH,
                                                GRAPH_FORMS, MAX_ABS, MAX_ID, MAX_INT, METHOD_KEYS, MIN_POSITIVE,
                                                PRESET_KEYS, PRESETS, SCHEDULE_KEYS, SCHEDULE_KINDS, TIMINGS, TOP,
                                                TOPOLOGY, Key, Table, unknown_key_problems)
from topology import presets
from topology.graph import Digraph, balance_problems, check_graph, digraph, left_null_vector, undirected
from topology.schedule import Schedule, at_times, check_schedule, fixed, periodic

TOP_LEVEL_KEYS = frozenset(TOP.names)
AGENT_KEYS = frozenset(AGENT.names)

#: RK4 is stable on z' = -W^-1 L z when h * max_i (in-weight_i / w_i) <= RK4_DISC: the Gershgorin
#: discs of W^-1 L lie in the disc of centre c and radius c, c = max_i in-weight_i / w_i, and the
#: RK4 stability region holds the disc of centre -rho and radius rho for rho <= 1.3926 (half its
#: real-axis limit 2.7853, where the bound is tight: bipartite regular undirected graphs).
RK4_DISC = 1.39

WHY_MAX = (f"every number of a scenario is at most {MAX_ABS:g} in magnitude, so that a product of "
           "three of them stays below 1e300 and a run cannot overflow")
WHY_MIN = (f"a positive quantity is at least {MIN_POSITIVE:g}, so that its reciprocal obeys "
           f"the {MAX_ABS:g} bound too")
WHY_ID = ("agent ids must fit a signed 32-bit integer, the widest that every consumer of an id "
          "(the wire format, the recording's integer columns) holds")
WHY_INT = "the range of a TOML integer"


@dataclass(frozen=True)
class AgentSpec:
    """One agent as the scenario describes it: its plant, design choices, initial state."""

    id: int
    name: str
    plant: Plant
    options: DesignOptions
    x0: np.ndarray
    xi0: np.ndarray
    leave_at: float | None = None  # open membership: the time this agent leaves (docs/membership.md)
    join_at: float | None = None  # open membership: the time this agent joins, with z = y(join_at)
    h: float | None = None  # timing "async": this agent's own RK4 step (None: the scenario's h)

    @property
    def controller(self) -> str:
        return self.options.controller


@dataclass(frozen=True)
class ScenarioSpec:
    """A whole run: agents, the graph schedule, weights, step and horizon."""

    name: str
    description: str
    source: str
    h: float
    t_final: float
    n_steps: int
    seed: int
    agents: tuple[AgentSpec, ...]
    schedule: Schedule
    weights: tuple[float, ...] | None
    allow_unbalanced: bool
    telemetry_every: int
    digest: str
    schedule_report: tuple[str, ...] = field(default=())
    #: the tables it was built from (after overrides): what ``save_scenario`` writes back
    raw: Mapping[str, Any] = field(default_factory=dict, repr=False, compare=False)
    #: "stop" (a departure stops the run) or "continue" (the survivors re-average: docs/membership.md)
    on_departure: str = TOP["on_departure"].default
    #: "lockstep" (every stage a barrier) or "async" (own clocks, own steps, cumulative flows: docs/async.md)
    timing: str = TOP["timing"].default

    @property
    def open_membership(self) -> bool:
        return self.on_departure == "continue"

    @property
    def is_async(self) -> bool:
        return self.timing == "async"

    def h_of(self, agent_id: int) -> float:
        """The RK4 step agent ``agent_id`` takes: its own h (async only) or the scenario's."""
        own = self.agent(agent_id).h
        return self.h if own is None else own

    def n_steps_of(self, agent_id: int) -> int:
        """How many steps agent ``agent_id`` takes to reach t_final with its own step."""
        return self.n_steps if self.agent(agent_id).h is None else round(self.t_final / self.h_of(agent_id))

    @property
    def most_steps(self) -> int:
        """The largest number of steps an agent takes (the lockstep: ``n_steps``)."""
        return max([self.n_steps] + [self.n_steps_of(a.id) for a in self.agents if a.h is not None])

    def async_window(self, agent_id: int) -> tuple[int, int]:
        """Timing async: the steps (first, last) of agent ``agent_id``'s own clock whose states it publishes.

        It enters at its own time ``join_at`` (step first, z = y there, its plant from x0) and publishes
        its state after steps first + 1 .. last; a ``leave_at`` makes last its own step at that time (it
        leaves once it has published it), else its last step before t_final (docs/async.md, membership).
        """
        a, h, n = self.agent(agent_id), self.h_of(agent_id), self.n_steps_of(agent_id)
        first = 0 if a.join_at is None else min(n, round(a.join_at / h))
        last = n if a.leave_at is None else min(n, round(a.leave_at / h))
        return first, last

    def window(self, agent_id: int) -> tuple[int, int]:
        """The steps (first, last) agent ``agent_id`` computes by the scenario: its join and leave."""
        a = self.agent(agent_id)
        first = 0 if a.join_at is None else round(a.join_at / self.h)  # past the horizon: it never joins
        last = self.n_steps if a.leave_at is None else min(self.n_steps, round(a.leave_at / self.h) - 1)
        return first, last

    @property
    def ids(self) -> tuple[int, ...]:
        return tuple(a.id for a in self.agents)

    def agent(self, agent_id: int) -> AgentSpec:
        for a in self.agents:
            if a.id == agent_id:
                return a
        raise ScenarioError(f"{self.source}: no agent with id {agent_id}; the agents are {list(self.ids)}")

    def weight(self, agent_id: int) -> float:
        if self.weights is None:
            return 1.0
        return self.weights[self.ids.index(agent_id)]

    @property
    def weighted(self) -> bool:
        return self.weights is not None

    def initial_outputs(self) -> np.ndarray:
        """y_i(0) = C_i x_i(0), one row per agent."""
        return np.array([a.plant.C @ a.x0 for a in self.agents])

    @property
    def unbalanced(self) -> bool:
        return self.allow_unbalanced and not check_graph(self.schedule.modes[0]).balanced

    def consensus_weights(self) -> np.ndarray:
        """q with sum_i q_i z_i invariant, so that z reaches sum q_i z_i(0) / sum q_i.

        q = w (rem:weighted; all ones without weights) on balanced graphs; on an
        unbalanced strongly connected digraph (allowed explicitly, a fixed graph)
        q = W p with p the left null vector of its Laplacian (cor:state).
        """
        w = np.ones(len(self.agents)) if self.weights is None else np.asarray(self.weights)
        if self.unbalanced:
            return w * left_null_vector(self.schedule.modes[0])
        return w

    def target(self) -> np.ndarray:
        """The value every output should reach: Ave(y(0)), the weighted average of
        rem:weighted, or on an allowed unbalanced digraph the predicted limit."""
        return invariant.target(self.consensus_weights(), self.initial_outputs())

    @property
    def target_label(self) -> str:
        if self.unbalanced:
            return "predicted limit (unbalanced graph)"
        return "weighted average" if self.weighted else "Ave(y(0))"


class _Problems:
    """Collects problems with the key they are about."""

    def __init__(self) -> None:
        self.items: list[str] = []

    def add(self, key: str, text: str) -> None:
        self.items.append(f"{key}: {text}")

    def extend_from(self, key: str, err: ConsensusError) -> None:
        for p in err.problems:
            self.add(key, p)

    def unknown(self, key: str, raw: Mapping[str, Any], table: Table) -> None:
        for text in unknown_key_problems(table, raw):
            self.add(key, text)


def digest_of(raw: Mapping[str, Any]) -> str:
    """A digest of the scenario's content (not its bytes: comments and layout don't count)."""
    canon = json.dumps(raw, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(canon.encode()).hexdigest()[:16]


def save_scenario(spec: ScenarioSpec, path: str | Path) -> Path:
    """Write ``spec``'s tables as a JSON scenario file that loads back to the same digest."""
    path = Path(path)
    path.write_text(json.dumps(spec.raw, indent=1, default=str), encoding="utf-8")
    return path


#: Specs checked before a fork (``preload_scenario``), by (path, the file's whole text, overrides): a child reads
#: the file again and gets the spec only if it is still exactly that text.  Checking the 256 plants of a 256-agent
#: scenario costs about 0.3 s of CPU, which every agent paid again: O(N^2) for the run.
_PRELOADED: dict[tuple, ScenarioSpec] = {}


def preload_scenario(path: str | Path, *, controller: str | None = None, t_final: float | None = None,
                     timing: str | None = None) -> ScenarioSpec:
    """Load a scenario and keep it for later ``load_scenario`` calls with the same file text (in forked children)."""
    spec = load_scenario(path, controller=controller, t_final=t_final, timing=timing)
    text = Path(path).read_text(encoding="utf-8")
    _PRELOADED[(str(Path(path)), text, controller, t_final, timing)] = spec
    return spec


def load_scenario(path: str | Path, *, controller: str | None = None,
                  t_final: float | None = None, timing: str | None = None) -> ScenarioSpec:
    """Read and check a scenario file; ``controller``/``t_final``/``timing`` override the file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
        if _PRELOADED:
            kept = _PRELOADED.get((str(path), text, controller, t_final, timing))
            if kept is not None:
                return kept
    except OSError as exc:
        from agent_runtime.core.bundled import missing_hint

        hint = missing_hint(str(path)) if isinstance(exc, FileNotFoundError) else ""
        raise ScenarioError(f"{path}: cannot read the scenario file ({exc.strerror or exc}){hint}") from None
    except UnicodeDecodeError as exc:
        raise ScenarioError(f"{path}: not a UTF-8 text file, as TOML requires ({exc})") from None
    if path.suffix.lower() == ".json":  # the same tables as JSON (what the Python API writes)
        try:
            raw = json.loads(text)
        except ValueError as exc:
            raise ScenarioError(f"{path}: not valid JSON: {exc}") from None
        if not isinstance(raw, dict):
            raise ScenarioError(f"{path}: expected a JSON object at the top level, found {type(raw).__name__}")
    else:
        try:
            raw = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ScenarioError(f"{path}: not valid TOML: {exc}") from None
    if controller is not None:
        raw["controller"] = controller
        for a in raw.get("agents", []) if isinstance(raw.get("agents"), list) else []:
            if isinstance(a, dict):
                a.pop("controller", None)
    if t_final is not None:
        raw["t_final"] = t_final
    if timing is not None:
        raw["timing"] = timing
    return scenario_from_dict(raw, source=str(path))


def _fmt(x: float | int) -> str:
    return str(x) if isinstance(x, int) else f"{x:g}"


def _range_problem(val: float | int, lo: float | int, hi: float | int, kind: str,
                   open_low: bool = False) -> str | None:
    """The bound problem of a finite number against [lo, hi] ((lo, hi] if open_low), or None."""
    if (lo < val if open_low else lo <= val) and val <= hi:
        return None
    if kind == "an integer":
        why = WHY_ID if hi == MAX_ID else WHY_INT
    else:
        why = WHY_MAX if abs(val) > MAX_ABS else WHY_MIN
    return f"expected {kind} in {'(' if open_low else '['}{_fmt(lo)}, {_fmt(hi)}], found {val!r} ({why})"


def _number(p: _Problems, raw: Mapping[str, Any], spec: Key, *, where: str = "", low_text: str | None = None) -> Any:
    """A scalar key, checked against its type and bounds in the specification; its default when absent or refused."""
    key, default = spec.name, spec.default
    if key not in raw:
        if spec.required:
            p.add(where + key, "is required")
        return default
    val = raw[key]
    integer = spec.schema["type"] == "integer"
    kind = "an integer" if integer else "a number"
    if isinstance(val, bool) or not isinstance(val, int if integer else (int, float)):
        p.add(where + key, f"expected {kind}, found {val!r}")
        return default
    if not math.isfinite(val):
        p.add(where + key, f"expected a finite number, found {val!r}")
        return default
    lo = spec.schema.get("minimum", -math.inf)
    above = spec.schema.get("exclusiveMinimum")
    hi = spec.schema.get("maximum", math.inf)
    if above is not None and val <= above:
        p.add(where + key, low_text or f"expected {kind} > {_fmt(above)}, found {val!r}")
        return default
    if val <= 0 < lo:
        p.add(where + key, f"expected {kind} > 0, found {val!r}")
        return default
    problem = _range_problem(val, lo if above is None else above, hi, kind, open_low=above is not None)
    if problem:
        p.add(where + key, problem)
        return default
    return val


def _too_large(M: np.ndarray) -> str | None:
    """Where a finite array breaks |x| <= MAX_ABS, as a problem text, or None."""
    bad = np.argwhere(np.abs(M) > MAX_ABS)
    if bad.size == 0:
        return None
    at = ", ".join(f"{float(M[tuple(i)])!r} at {tuple(int(j) for j in i) if M.ndim > 1 else [int(i[0])]}"
                   for i in bad[:3])
    more = f" and {len(bad) - 3} more" if len(bad) > 3 else ""
    return f"expected numbers with |x| <= {MAX_ABS:g}, found {at}{more} ({WHY_MAX})"


def _matrix(p: _Problems, key: str, raw: Any) -> np.ndarray | None:
    """A number or a (nested) list of numbers, finite and within the bound; shapes are checked later."""
    if isinstance(raw, bool) or not isinstance(raw, (int, float, list)):
        p.add(key, f"expected a number or a matrix of numbers, found {raw!r}")
        return None
    try:
        arr = np.atleast_2d(np.array(raw, dtype=float))
    except (TypeError, ValueError):
        p.add(key, f"expected a number or a matrix of numbers, found {raw!r}")
        return None
    if arr.ndim > 2:
        p.add(key, f"expected a number or a matrix of numbers, found an array of shape {arr.shape}")
        return None
    if not np.all(np.isfinite(arr)):
        p.add(key, f"expected finite numbers, found {arr.tolist()}")
        return None
    problem = _too_large(arr)
    if problem:
        p.add(key, problem)
        return None
    return arr


def _gain(p: _Problems, key: str, raw: Any, default: GainSpec) -> GainSpec:
    if raw is None:
        return default
    if not isinstance(raw, Mapping):
        p.add(key, f"expected a table such as {{ method = \"lqr\" }}, found {raw!r}")
        return default
    p.unknown(key, raw, GAIN)
    method = raw.get("method", "given" if "value" in raw else "place" if "poles" in raw else default.method)
    if method not in GAIN_METHODS:
        p.add(key + ".method", f"expected one of {list(GAIN_METHODS)}, found {method!r}")
        return default
    for other, keys in METHOD_KEYS.items():
        for k in keys:
            if k in raw and other != method:
                p.add(f"{key}.{k}", f"is used by method {other!r} only; this table's method is {method!r}")
    poles = raw.get("poles")
    if method == "place" and not poles:
        p.add(key + ".poles", "method \"place\" needs a list of poles, e.g. poles = [-1, -2]")
    if method == "given" and "value" not in raw:
        p.add(key + ".value", "method \"given\" needs value = [[...]]")
    parsed_poles: tuple[complex, ...] | None = None
    if poles is not None:
        try:
            parsed_poles = tuple(complex(*q) if isinstance(q, list) else complex(q) for q in poles)
        except (TypeError, ValueError):
            p.add(key + ".poles", f"expected numbers (or [re, im] pairs), found {poles!r}")
        else:
            parts = np.array([[z.real, z.imag] for z in parsed_poles]).reshape(-1, 2)
            problem = _too_large(parts[np.isfinite(parts).all(axis=1)])
            if not np.all(np.isfinite(parts)):
                p.add(key + ".poles", f"expected finite numbers, found {poles!r}")
                parsed_poles = None
            elif problem:
                p.add(key + ".poles", problem)
                parsed_poles = None
    value = _matrix(p, key + ".value", raw["value"]) if "value" in raw else None
    weights = {}
    for name in ("q", "r"):
        weights[name] = getattr(default, name)
        if name in raw:
            if _matrix(p, f"{key}.{name}", raw[name]) is not None:
                weights[name] = raw[name]  # as written: design reads a number as q I, a matrix as is
    return GainSpec(method=method, q=weights["q"], r=weights["r"], poles=parsed_poles, value=value)


def _vector(p: _Problems, key: str, raw: Any, n: int | None) -> np.ndarray | None:
    try:
        vec = np.array(raw, dtype=float)
    except (TypeError, ValueError):
        p.add(key, f"expected a list of numbers, found {raw!r}")
        return None
    if vec.ndim > 1:
        p.add(key, f"expected a flat list of numbers, found an array of shape {vec.shape}")
        return None
    vec = vec.reshape(-1)
    if n is not None and vec.shape != (n,):
        p.add(key, f"expected {n} numbers (the plant has n = {n} states), found {vec.size}")
        return None
    if not np.all(np.isfinite(vec)):
        p.add(key, f"expected finite numbers, found {vec.tolist()}")
        return None
    problem = _too_large(vec)
    if problem:
        p.add(key, problem)
        return None
    vec.flags.writeable = False
    return vec


def _string(p: _Problems, raw: Mapping[str, Any], key: str, default: str, where: str = "") -> str:
    val = raw.get(key, default)
    if not isinstance(val, str):
        p.add(where + key, f"expected a string, found {val!r}")
        return default
    return val


def _agents(p: _Problems, raw: Mapping[str, Any], seed: int) -> tuple[list[AgentSpec], list[int]]:
    entries = raw.get("agents")
    if not isinstance(entries, list) or not entries:
        p.add("agents", "expected at least one [[agents]] table")
        return [], []
    default_ctrl = raw.get("controller", TOP["controller"].default)
    if default_ctrl not in CONTROLLERS:
        p.add("controller", f"expected one of {list(CONTROLLERS)}, found {default_ctrl!r}")
        default_ctrl = TOP["controller"].default
    defaults = raw.get("defaults", {}) or {}
    if not isinstance(defaults, Mapping):
        p.add("defaults", f"expected a table, found {defaults!r}")
        defaults = {}
    p.unknown("defaults", defaults, DEFAULTS)
    dk = _gain(p, "defaults.k", defaults.get("k"), GainSpec())
    dl = _gain(p, "defaults.l", defaults.get("l"), GainSpec())
    specs: list[AgentSpec] = []
    declared: list[int] = []
    seen: set[int] = set()
    for pos, a in enumerate(entries):
        where = f"agents[{pos}]"
        if not isinstance(a, Mapping):
            p.add(where, f"expected a table, found {a!r}")
            continue
        aid = a.get("id", pos + 1)
        if isinstance(aid, bool) or not isinstance(aid, int) or aid < 1:
            p.add(where + ".id", f"expected a positive integer, found {aid!r}")
            continue
        if aid in seen:
            p.add(where + ".id", f"agent id {aid} appears twice")
            continue
        seen.add(aid)
        declared.append(aid)  # even when refused below: the graphs naming it are checked against it
        too_big = _range_problem(aid, 1, MAX_ID, "an integer")
        if too_big:
            p.add(where + ".id", too_big)
            continue
        name = _string(p, a, "name", f"agent {aid}", where + ".")
        where = f"agents[{pos}] ({name})"
        p.unknown(where, a, AGENT)
        missing = [k for k in ("A", "B", "C") if k not in a]
        if missing:
            p.add(where, f"missing {', '.join(missing)} (every agent needs A, B and C)")
            continue
        try:
            plant = make_plant(name, a["A"], a["B"], a["C"])
        except ConsensusError as err:
            p.extend_from(where, err)
            continue
        huge = [(k, _too_large(getattr(plant, k))) for k in ("A", "B", "C")]
        for k, text in huge:
            if text:
                p.add(f"{where}.{k}", text)
        if any(text for _, text in huge):
            continue
        for text in check_assumptions(plant):
            p.add(where, text)
        ctrl = a.get("controller", default_ctrl)
        if ctrl not in CONTROLLERS:
            p.add(where + ".controller", f"expected one of {list(CONTROLLERS)}, found {ctrl!r}")
            ctrl = default_ctrl
        R = _matrix(p, where + ".R", a["R"]) if "R" in a else None
        lam = _number(p, a, AGENT["static_lambda"], where=where + ".",
                      low_text=f"thm:static-output needs lambda > 1, found {a.get('static_lambda')!r}")
        options = DesignOptions(controller=ctrl, k=_gain(p, where + ".k", a.get("k"), dk),
                                l=_gain(p, where + ".l", a.get("l"), dl), R=R, static_lambda=float(lam))
        if "x0" in a:
            x0 = _vector(p, where + ".x0", a["x0"], plant.n)
        else:  # the paper gives no initial conditions: draw them reproducibly from the seed
            x0 = np.random.default_rng([seed, aid]).uniform(-1.0, 1.0, plant.n)
            x0.flags.writeable = False
        xi0 = _vector(p, where + ".xi0", a.get("xi0", [0.0] * plant.n), plant.n)
        if x0 is None or xi0 is None:
            continue
        leave_at = _number(p, a, AGENT["leave_at"], where=where + ".")
        join_at = _number(p, a, AGENT["join_at"], where=where + ".")
        own_h = _number(p, a, AGENT["h"], where=where + ".")
        specs.append(AgentSpec(id=aid, name=name, plant=plant, options=options, x0=x0, xi0=xi0,
                               leave_at=None if leave_at is None else float(leave_at),
                               join_at=None if join_at is None else float(join_at),
                               h=None if own_h is None else float(own_h)))
    return specs, declared


def _graph(p: _Problems, key: str, raw: Any, ids: Sequence[int], gname: str) -> Digraph | None:
    if not isinstance(raw, Mapping):
        p.add(key, f"expected a table with edges, undirected or preset, found {raw!r}")
        return None
    p.unknown(key, raw, GRAPH)
    given = [k for k in GRAPH_FORMS if k in raw]
    if len(given) != 1:
        p.add(key, f"expected exactly one of edges, undirected, preset; found {given or 'none'}")
        return None
    form = given[0]
    if form == "preset":
        return _preset(p, key, raw, ids, gname)
    extras = [k for k in raw if k in GRAPH.names and k != form]
    for k in extras:
        users = [name for name, keys in PRESET_KEYS.items() if k in keys]
        note = "; an edge's weight is its third entry, [from, to, weight]" if k == "weight" else ""
        p.add(f"{key}.{k}", f"is used by preset {users[0]!r} only, not by a graph given by {form}{note}")
    pairs = raw[form]
    if not isinstance(pairs, list) or not all(isinstance(e, list) and len(e) in (2, 3) for e in pairs):
        p.add(key + "." + form, "expected a list of [from, to] or [from, to, weight]")
        return None
    bounded = True
    for pos, e in enumerate(pairs):
        w = e[2] if len(e) == 3 else 1.0
        # <= 0, inf, nan and non-numbers are the graph module's to report; here only the bounds
        if isinstance(w, (int, float)) and not isinstance(w, bool) and math.isfinite(w) and w > 0:
            problem = _range_problem(w, MIN_POSITIVE, MAX_ABS, "a weight")
            if problem:
                p.add(f"{key}.{form}[{pos}]", f"{e}: {problem}")
                bounded = False
    if extras or not bounded:
        return None
    try:
        if form == "edges":
            return digraph(tuple(ids), [tuple(e) for e in pairs], name=gname)
        return undirected(tuple(ids), [tuple(e) for e in pairs], name=gname)
    except ConsensusError as err:
        p.extend_from(key, err)
    except (TypeError, ValueError) as exc:
        p.add(key, str(exc))
    return None


def _preset(p: _Problems, key: str, raw: Mapping[str, Any], ids: Sequence[int], gname: str) -> Digraph | None:
    name = raw["preset"]
    if name not in PRESETS:
        p.add(key + ".preset", f"expected one of {list(PRESETS)}, found {name!r}")
        return None
    unused = [k for k in raw if k in GRAPH.names and k != "preset" and k not in PRESET_KEYS[name]]
    for k in unused:
        users = [n for n, keys in PRESET_KEYS.items() if k in keys]
        users_text = f"by preset {users[0]!r} only" if users else "by a graph given by edges or undirected"
        p.add(f"{key}.{k}", f"is used {users_text}, not by preset {name!r}")
    n = len(ids)
    if tuple(ids) != tuple(range(1, n + 1)):
        p.add(key + ".preset", f"presets number agents 1..{n}; the agent ids are {list(ids)}")
        return None
    where, before = key + ".", len(p.items)
    w = _number(p, raw, GRAPH["weight"], where=where)
    center = _number(p, raw, GRAPH["center"], where=where)
    seed = _number(p, raw, GRAPH["seed"], where=where)
    if unused or len(p.items) > before:
        return None
    try:
        if name == "path":
            g = presets.path(n, weight=float(w))
        elif name == "ring":
            g = presets.ring(n, directed=False)
        elif name == "directed_ring":
            g = presets.ring(n, directed=True)
        elif name == "complete":
            g = presets.complete(n)
        elif name == "star":
            g = presets.star(n, center=center)
        else:
            g = presets.random_balanced(n, seed=seed)
    except ConsensusError as err:
        p.extend_from(key, err)
        return None
    return Digraph(nodes=g.nodes, edges=g.edges, name=gname)


def _rk4_problems(p: _Problems, schedule: Schedule, h: float, weights: Mapping[int, float]) -> None:
    """RK4 must be stable on the consensus dynamics z' = -W^-1 L z of every graph the run uses.

    z_i' = v_i = (1 / w_i) sum_j a_ij (z_j - z_i) (ctr:abs, rem:weighted) does not depend on the
    plants, so RK4 steps it exactly as the linear system with matrix -W^-1 L; see RK4_DISC.
    """
    for m in schedule.used_modes:
        g = schedule.modes[m]
        rate = {i: sum(a for _, a in g.in_neighbours(i)) / weights[i] for i in g.nodes}
        worst = max(rate, key=lambda i: rate[i])
        c = rate[worst]
        if h * c > RK4_DISC:
            d = rate[worst] * weights[worst]
            p.add(f"topology.graphs.{g.name}",
                  f"h = {h:g} is too large for this graph's consensus dynamics z' = -W^-1 L z: "
                  f"h * max_i (in-weight_i / w_i) = {h * c:.4g} (agent {worst}: in-weight {d:g}, "
                  f"w = {weights[worst]:g}) is above {RK4_DISC}, the bound under which RK4 is stable "
                  f"on every graph (the Gershgorin disc of -h W^-1 L then lies in the RK4 stability "
                  f"region); use h <= {RK4_DISC / c:.4g}, smaller edge weights or larger weights")


def _topology(p: _Problems, raw: Mapping[str, Any], ids: Sequence[int], h: float | None,
              allow_unbalanced: bool, weights: Mapping[int, float]) -> tuple[Schedule | None, tuple[str, ...]]:
    topo = raw.get("topology")
    if not isinstance(topo, Mapping):
        p.add("topology", "expected a [topology] table with graphs")
        return None, ()
    p.unknown("topology", topo, TOPOLOGY)
    graphs_raw = topo.get("graphs")
    if not isinstance(graphs_raw, Mapping) or not graphs_raw:
        p.add("topology.graphs", "expected at least one [topology.graphs.NAME] table")
        return None, ()
    graphs: dict[str, Digraph] = {}
    for gname, graw in graphs_raw.items():
        g = _graph(p, f"topology.graphs.{gname}", graw, ids, gname)
        if g is not None:
            graphs[gname] = g
    kind = topo.get("schedule", "fixed" if len(graphs_raw) == 1 else "periodic")
    if kind not in SCHEDULE_KINDS:
        p.add("topology.schedule", f"expected one of {list(SCHEDULE_KINDS)}, found {kind!r}")
        return None, ()
    misplaced = False
    for owner, keys in SCHEDULE_KEYS.items():
        for k in keys:
            if k in topo and owner != kind:
                why = "" if "schedule" in topo else f" (the default with {len(graphs_raw)} graph(s))"
                p.add(f"topology.{k}", f"is used by schedule {owner!r} only; this schedule is {kind!r}{why}")
                misplaced = True
    sequence = topo.get("sequence", list(graphs_raw))
    if not isinstance(sequence, list) or not sequence:
        p.add("topology.sequence", f"expected a list of graph names, found {sequence!r}")
        return None, ()
    unknown = [s for s in sequence if s not in graphs_raw]
    if unknown:
        p.add("topology.sequence", f"names {unknown} are not graphs; the graphs are {list(graphs_raw)}")
        return None, ()
    if len(graphs) != len(graphs_raw):
        if not allow_unbalanced:  # the other graphs' problems already reported; still check these
            for gname in dict.fromkeys(sequence):
                if gname in graphs:
                    p_lines = balance_problems(check_graph(graphs[gname]), f"mode {gname}")
                    for text in p_lines:
                        p.add("topology", text)
        return None, ()
    names = list(graphs)
    modes = tuple(graphs[n] for n in names)
    seq = tuple(names.index(s) for s in sequence)
    try:
        if kind == "fixed":
            if len(sequence) != 1:
                p.add("topology.sequence", f"a fixed schedule uses one graph, found {sequence}")
                return None, ()
            schedule = fixed(graphs[sequence[0]])
        elif kind == "periodic":
            if "dwell" not in topo:
                p.add("topology.dwell", "is required (schedule \"periodic\")")
                return None, ()
            dwell = _number(p, topo, TOPOLOGY["dwell"], where="topology.")
            if dwell is None:
                return None, ()
            schedule = periodic(modes, float(dwell), sequence=seq)
        else:
            times = topo.get("times")
            if isinstance(times, list) and not all(isinstance(t, (int, float)) and not isinstance(t, bool)
                                                   for t in times):
                p.add("topology.times", f"expected numbers (start times), found {times!r}")
                return None, ()
            if not isinstance(times, list) or len(times) != len(sequence):
                p.add("topology.times", f"expected one switching time per entry of sequence "
                      f"({len(sequence)}), found {times!r}")
                return None, ()
            huge = [(k, t) for k, t in enumerate(times) if math.isfinite(t) and abs(t) > MAX_ABS]
            for k, t in huge:
                p.add(f"topology.times[{k}]", _range_problem(t, 0, MAX_ABS, "a number"))
            if huge:
                return None, ()
            schedule = at_times(modes, tuple(float(t) for t in times), seq)
        if allow_unbalanced and len(schedule.used_modes) > 1:
            p.add("allow_unbalanced", "unbalanced graphs are allowed with a fixed graph only: the limit of a "
                  "switching schedule of unbalanced graphs is not predicted (rem:switch needs balanced modes)")
        report = check_schedule(schedule, allow_unbalanced=allow_unbalanced)
        for text in report.problems:
            p.add("topology", text)
        if h is not None:
            try:
                schedule.switch_steps(h, 1)
            except ConsensusError as err:
                p.extend_from("topology", err)
            _rk4_problems(p, schedule, h, weights)
        if misplaced:
            return None, ()
        return schedule, tuple(report.lines())
    except ConsensusError as err:
        p.extend_from("topology", err)
    return None, ()


# ids are only compared, never turned into floats: their own check (1 <= id <= MAX_ID) reports them
_ID_PATH = re.compile(r"agents\[\d+\]\.id|topology\.graphs\..+\.(edges|undirected)\[\d+\]\[[01]\]")


def _unreadable_numbers(value: Any, path: str = "", in_list: bool = False) -> list[str]:
    """Integers outside TOML's 64-bit range, and booleans inside lists, by key path.

    tomllib accepts integers of any size; such an integer cannot become a float
    (OverflowError), so the checks below could not even look at it.  Agent ids
    (in [[agents]] and in the edges) are only compared, and left to their own,
    narrower check.  No list of the format holds booleans, and numpy would
    silently read ``true`` in a matrix as 1.
    """
    if isinstance(value, Mapping):
        return [q for k, v in value.items() for q in _unreadable_numbers(v, f"{path}.{k}" if path else str(k))]
    if isinstance(value, list):
        return [q for i, v in enumerate(value) for q in _unreadable_numbers(v, f"{path}[{i}]", True)]
    if isinstance(value, bool):
        return [f"{path}: expected a number, found {str(value).lower()}"] if in_list else []
    if isinstance(value, int) and not -2**63 <= value <= MAX_INT and not _ID_PATH.fullmatch(path):
        digits = len(str(abs(value)))
        shown = str(value) if digits <= 30 else f"an integer of {digits} digits"
        return [f"{path}: expected an integer in [-2**63, 2**63 - 1], found {shown} ({WHY_INT}, 64-bit)"]
    return []


def scenario_from_dict(raw: Mapping[str, Any], *, source: str = "<scenario>") -> ScenarioSpec:
    """Build a ``ScenarioSpec`` from parsed TOML, listing every problem in one error."""
    unreadable = _unreadable_numbers(raw)
    if unreadable:  # the checks below cannot read these numbers: report them alone
        raise ScenarioError(unreadable, header=f"{source}: {len(unreadable)} problem(s) in the scenario")
    p = _Problems()
    p.unknown("(top level)", raw, TOP)
    name = _string(p, raw, "name", Path(source).stem)
    description = _string(p, raw, "description", "")
    h = _number(p, raw, TOP["h"])
    t_final = _number(p, raw, TOP["t_final"])
    seed = _number(p, raw, TOP["seed"])
    every = _number(p, raw, TOP["telemetry_every"])
    allow_unbalanced = raw.get("allow_unbalanced", TOP["allow_unbalanced"].default)
    if not isinstance(allow_unbalanced, bool):
        p.add("allow_unbalanced", f"expected true or false, found {allow_unbalanced!r}")
        allow_unbalanced = TOP["allow_unbalanced"].default
    n_steps = 0
    if h and t_final:
        ratio = t_final / h
        n_steps = round(ratio)
        if abs(ratio - n_steps) > 1e-9 * max(1.0, ratio):
            p.add("t_final", f"must be a whole number of steps h = {h}; t_final / h = {ratio}")
    agents, ids = _agents(p, raw, seed or 0)
    weights = None
    if "weights" in raw:
        w = raw["weights"]
        if (not isinstance(w, list) or len(w) != len(raw.get("agents", []))
                or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and x > 0
                           and math.isfinite(x) for x in w)):
            p.add("weights", f"expected one positive number per agent "
                  f"({len(raw.get('agents', []))}), found {w!r}")
        else:
            bounds = [(k, _range_problem(x, MIN_POSITIVE, MAX_ABS, "a number")) for k, x in enumerate(w)]
            for k, problem in bounds:
                if problem:
                    p.add(f"weights[{k}]", problem)
            if not any(problem for _, problem in bounds):
                weights = tuple(float(x) for x in w)
    schedule, report = (None, ())
    if ids:
        by_id = dict(zip(sorted(ids), weights)) if weights and len(weights) == len(ids) else {}
        schedule, report = _topology(p, raw, sorted(ids), h, allow_unbalanced,
                                     {i: by_id.get(i, 1.0) for i in ids})
    on_departure = raw.get("on_departure", TOP["on_departure"].default)
    if on_departure not in DEPARTURE_POLICIES:
        p.add("on_departure", f"expected one of {list(DEPARTURE_POLICIES)}, found {on_departure!r}")
        on_departure = TOP["on_departure"].default
    _membership_problems(p, agents, schedule, on_departure, h, t_final)
    timing = raw.get("timing", TOP["timing"].default)
    if timing not in TIMINGS:
        p.add("timing", f"expected one of {list(TIMINGS)}, found {timing!r}")
        timing = TOP["timing"].default
    _timing_problems(p, agents, schedule, timing, t_final, allow_unbalanced, weights)
    if p.items:
        raise ScenarioError(p.items, header=f"{source}: {len(p.items)} problem(s) in the scenario")
    agents.sort(key=lambda a: a.id)
    return ScenarioSpec(
        name=name, description=description, source=source, h=float(h),
        t_final=float(t_final), n_steps=n_steps, seed=int(seed), agents=tuple(agents),
        schedule=schedule, weights=weights, allow_unbalanced=allow_unbalanced,
        telemetry_every=int(every), digest=digest_of(raw), schedule_report=report, raw=copy.deepcopy(dict(raw)),
        on_departure=on_departure, timing=timing,
    )


def _membership_problems(p: _Problems, agents: Sequence[AgentSpec], schedule: Schedule | None, policy: str,
                         h: float | None, t_final: float | None) -> None:
    """Open membership is valid only where its bookkeeping is exact (docs/membership.md)."""
    timed = [(a, key, getattr(a, key)) for a in agents for key in ("leave_at", "join_at")
             if getattr(a, key) is not None]
    if policy != "continue":
        for a, key, _ in timed:
            p.add(f"agents ({a.name}).{key}", 'needs on_departure = "continue" (with "stop" a departure stops '
                  "the run)")
        return
    if schedule is not None:
        for n in sorted(set(schedule.used_modes)):
            g = schedule.modes[n]
            weight = {(e.src, e.dst): e.weight for e in g.edges}
            one_way = sorted((j, i) for (j, i), a in weight.items() if weight.get((i, j)) != a)
            if one_way:
                p.add("on_departure", f'"continue" needs undirected graphs (a_ij = a_ji): graph '
                      f"{g.name or n} has one-way or unequal edges {one_way[:6]}; after a departure the "
                      "flow bookkeeping needs f_ij = -f_ji, and a digraph left unbalanced would not reach "
                      "the survivors' average")
    if not h or not t_final:
        return
    for a, key, t in timed:
        step = a.h or h  # an async agent's own step, if it has one
        ratio = t / step
        if abs(ratio - round(ratio)) > 1e-9 * max(1.0, ratio):
            p.add(f"agents ({a.name}).{key}", f"must be a whole number of steps h = {step}; {key} / h = {ratio}")
        elif not t > 0:
            p.add(f"agents ({a.name}).{key}", f"must be after the start, found {t}")
    for a in agents:
        if a.leave_at is not None and a.join_at is not None and a.join_at >= a.leave_at:
            p.add(f"agents ({a.name})", f"join_at = {a.join_at} must come before leave_at = {a.leave_at}")


def _timing_problems(p: _Problems, agents: Sequence[AgentSpec], schedule: Schedule | None, timing: str,
                     t_final: float | None, allow_unbalanced: bool, weights: tuple[float, ...] | None) -> None:
    """Timing "async" only where its flow bookkeeping is exact and its steps are sound (docs/async.md)."""
    own = [a for a in agents if a.h is not None]
    if timing != "async":
        for a in own:
            p.add(f"agents ({a.name}).h", "an agent's own step needs timing = \"async\" (in the lockstep every "
                  "agent takes the scenario's h)")
        return
    why = ("each flow P_ij is integrated by i alone and must be matched by the -P_ij that j's bookkeeping "
           "adds, which needs a_ij = a_ji on every edge (docs/async.md)")
    if allow_unbalanced:
        p.add("allow_unbalanced", f'timing = "async" cannot keep the predicted limit of an unbalanced digraph: {why}')
    if schedule is not None:
        if len(set(schedule.used_modes)) > 1:
            p.add("topology", 'timing = "async" needs one fixed graph: each agent would switch graphs at its '
                  "own clock, and the convergence argument of docs/async.md is for a fixed graph")
        for n in sorted(set(schedule.used_modes)):
            g = schedule.modes[n]
            weight = {(e.src, e.dst): e.weight for e in g.edges}
            one_way = sorted((j, i) for (j, i), a in weight.items() if weight.get((i, j)) != a)
            if one_way:
                p.add("timing", f'"async" needs an undirected graph (a_ij = a_ji): graph {g.name or n} has '
                      f"one-way or unequal edges {one_way[:6]}; {why}")
    for a in own:
        ratio = t_final / a.h if t_final else 0.0
        if t_final and abs(ratio - round(ratio)) > 1e-9 * max(1.0, ratio):
            p.add(f"agents ({a.name}).h", f"must divide t_final = {t_final:g}; t_final / h = {ratio}")
    if schedule is not None:
        g = schedule.modes[schedule.used_modes[0]]
        by_id = dict(zip(sorted(a.id for a in agents), weights)) if weights else {}
        for a in own:
            rate = sum(w for _, w in g.in_neighbours(a.id)) / by_id.get(a.id, 1.0) if a.id in g.nodes else 0.0
            if a.h * rate > RK4_DISC:
                p.add(f"agents ({a.name}).h", f"h = {a.h:g} is too large for its consensus dynamics: "
                      f"h * in-weight / w = {a.h * rate:.4g} is above {RK4_DISC} (see the scenario's h); "
                      f"use h <= {RK4_DISC / rate:.4g}")
