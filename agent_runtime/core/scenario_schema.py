"""The scenario file format, as data: every table, its keys, their types and bounds.

One specification read by two consumers:

* the loader (``agent_runtime/core/scenario.py``) takes from it the keys each
  table may hold (an unknown key is an error with a "did you mean"), the type
  and bounds of each scalar key, and which keys a method, schedule or preset
  uses;
* :func:`json_schema` turns it into a JSON Schema (draft 2020-12) for
  editors, written to ``scenarios/scenario.schema.json`` by
  ``python -m agent_runtime.core.scenario_schema > scenarios/scenario.schema.json``.

The loader still checks what a schema cannot say (matrix shapes, the plant's
assumptions, the graph conditions, the RK4 step) and words every problem
itself, naming the file and the key, all problems at once.

The bounds (also in ``scenarios/README.md``):

* every number: ``|x| <= MAX_ABS = 1e100``, so that a product of three numbers
  of the scenario, the longest a step forms from them (``(a_ij / w_i) z_j``,
  ``h A x``), stays below 1e300, a factor 1e8 under the largest double (1.8e308)
  left for the sums;
* every quantity that must be positive (``h``, ``dwell``, ``weights``, edge
  weights): ``MIN_POSITIVE = 1e-100 <= x <= 1e100``, so that its reciprocal
  (``1 / w_i``, ``t / h``) obeys the same bound;
* agent ids: ``1 <= id <= MAX_ID = 2**31 - 1``: an id travels in every message
  (the wire's ``from`` field, the key ``z/<id>``) and lands in the recording's
  integer columns; a signed 32-bit integer is the widest that every consumer
  (msgpack's fixed-width ints, numpy and Arrow int32/int64 columns, other
  language bindings) holds without overflow;
* other integers (``seed``, ``telemetry_every``, a preset's ``seed``):
  ``<= MAX_INT = 2**63 - 1``, the range of a TOML integer.

Pure data and pure functions; no I/O except the ``__main__`` entry point.
"""
from __future__ import annotations

import difflib
import json
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from agent_runtime.core.control_law import CONTROLLERS
from agent_runtime.core.design_options import DesignOptions

MAX_ABS = 1e100
MIN_POSITIVE = 1e-100
MAX_ID = 2**31 - 1
MAX_INT = 2**63 - 1

GAIN_METHODS = ("lqr", "place", "given")
SCHEDULE_KINDS = ("fixed", "periodic", "times")
PRESETS = ("path", "ring", "directed_ring", "complete", "star", "random_balanced")
GRAPH_FORMS = ("edges", "undirected", "preset")
DEPARTURE_POLICIES = ("stop", "continue")
TIMINGS = ("lockstep", "async")

#: the keys of a gain table that each method uses (``method`` itself aside)
METHOD_KEYS: Mapping[str, tuple[str, ...]] = {"lqr": ("q", "r"), "place": ("poles",), "given": ("value",)}
#: the keys of [topology] that each schedule uses (``schedule``, ``sequence``, ``graphs`` aside)
SCHEDULE_KEYS: Mapping[str, tuple[str, ...]] = {"fixed": (), "periodic": ("dwell",), "times": ("times",)}
#: the extra keys of a graph table that each preset takes (``preset`` itself aside)
PRESET_KEYS: Mapping[str, tuple[str, ...]] = {
    "path": ("weight",), "ring": (), "directed_ring": (), "complete": (), "star": ("center",),
    "random_balanced": ("seed",),
}


# --------------------------------------------------------------------------- value types (JSON Schema)


def _number(lo: float = -MAX_ABS, hi: float = MAX_ABS) -> dict[str, Any]:
    return {"type": "number", "minimum": lo, "maximum": hi}


def _integer(lo: int, hi: int) -> dict[str, Any]:
    return {"type": "integer", "minimum": lo, "maximum": hi}


def _ref(name: str) -> dict[str, Any]:
    return {"$ref": f"#/$defs/{name}"}


NUMBER = _number()
POSITIVE = _number(MIN_POSITIVE)
STRING = {"type": "string"}
BOOLEAN = {"type": "boolean"}
AGENT_ID = _integer(1, MAX_ID)
VECTOR = {"anyOf": [NUMBER, {"type": "array", "items": NUMBER}]}
MATRIX = {"anyOf": [NUMBER, {"type": "array", "minItems": 1, "items": NUMBER},
                    {"type": "array", "minItems": 1,
                     "items": {"type": "array", "minItems": 1, "items": NUMBER}}]}
POLE = {"anyOf": [NUMBER, {"type": "array", "minItems": 2, "maxItems": 2, "items": NUMBER}]}
# [from, to] or [from, to, weight]; maxItems rather than "items": false, which older drafts misread
EDGE = {"type": "array", "minItems": 2, "maxItems": 3, "prefixItems": [AGENT_ID, AGENT_ID, POSITIVE]}


# --------------------------------------------------------------------------- the tables


@dataclass(frozen=True)
class Key:
    """One key of a table: its JSON Schema (type and bounds), what it means, and its default.

    ``default`` is the value the loader takes when the key is absent, stated
    here once: the loader reads it from here, and the description (the JSON
    Schema's, the editors') names it.  None: no constant default (the key is
    required, or ``doc`` says how its default is found).
    """

    name: str
    schema: Mapping[str, Any]
    doc: str
    required: bool = False
    default: Any = None

    @property
    def description(self) -> str:
        """``doc``, with the default when there is one."""
        return self.doc if self.default is None else f"{self.doc} (default {json.dumps(self.default)})."


@dataclass(frozen=True)
class Table:
    """One TOML table of the format. ``title`` is how messages name it."""

    name: str
    title: str
    doc: str
    keys: tuple[Key, ...]

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(k.name for k in self.keys)

    def __getitem__(self, name: str) -> Key:
        for k in self.keys:
            if k.name == name:
                return k
        raise KeyError(name)


TOP = Table("scenario", "the top level", "A scenario: agents, graphs and how they switch, step and horizon.", (
    Key("name", STRING, "Shown in reports and run ids; default: the file name without .toml."),
    Key("description", STRING, "Free text."),
    Key("h", POSITIVE, "The fixed RK4 step; it must divide t_final, the dwell and every switching time",
        default=0.01),
    Key("t_final", POSITIVE, "The horizon: t_final / h steps are taken.", required=True),
    Key("seed", _integer(0, MAX_INT), "Draws the initial state of every agent without x0", default=0),
    Key("controller", {"enum": list(CONTROLLERS)}, "The interface of every agent that names none: "
        "ctr:state, ctr:output or thm:static-output", default=DesignOptions.controller),
    Key("telemetry_every", _integer(1, MAX_INT), "Steps per telemetry message", default=50),
    Key("allow_unbalanced", BOOLEAN, "Accept a fixed unbalanced strongly connected digraph", default=False),
    Key("on_departure", {"enum": list(DEPARTURE_POLICIES)}, "What a departed agent does to the run: \"stop\" "
        "it or \"continue\" among the survivors, who re-average (undirected graphs only; docs/membership.md)",
        default="stop"),
    Key("timing", {"enum": list(TIMINGS)}, "\"lockstep\": every RK4 stage a barrier, bit-identical to "
        "the in-process reference; \"async\": each agent steps on its own clock with its own h and never waits, "
        "the exact average kept by cumulative flows (a fixed undirected graph; docs/async.md)", default="lockstep"),
    Key("weights", {"type": "array", "minItems": 1, "items": POSITIVE},
        "rem:weighted: one weight per agent, in increasing agent id."),
    Key("defaults", _ref("defaults"), "The gain tables of agents that give none."),
    Key("agents", {"type": "array", "minItems": 1, "items": _ref("agent")}, "The agents.", required=True),
    Key("topology", _ref("topology"), "The graphs and the schedule.", required=True),
))

DEFAULTS = Table("defaults", "[defaults]", "The gain tables of agents that give none.", (
    Key("k", _ref("gain"), "The state-feedback gain k (lem:ab:integrator)."),
    Key("l", _ref("gain"), "The observer gain l (controller \"output\" only)."),
))

GAIN = Table("gain", "a gain table", "How to obtain a gain k or l.", (
    Key("method", {"enum": list(GAIN_METHODS)}, "lqr, place or given; default: given if value is present, "
        "else place if poles is, else the default table's method."),
    Key("q", MATRIX, "LQR state weight: a number (q I) or an n x n positive semidefinite matrix."),
    Key("r", MATRIX, "LQR input weight: a number or an m x m positive definite matrix."),
    Key("poles", {"type": "array", "minItems": 1, "items": POLE},
        "For place: n closed-loop poles; a complex pole is [re, im]."),
    Key("value", MATRIX, "For given: the gain itself."),
))

AGENT = Table("agent", "an [[agents]] table", "One agent: x' = A x + B u, y = C x (sys:agent).", (
    Key("id", AGENT_ID, "The agent id used by the graphs; default: the position in the file, from 1."),
    Key("name", STRING, "Used in messages; default \"agent <id>\"."),
    Key("A", MATRIX, "n x n.", required=True),
    Key("B", MATRIX, "n x m; a flat list is a column.", required=True),
    Key("C", MATRIX, "m x n; a flat list is a row.", required=True),
    Key("x0", VECTOR, "The plant's initial state (n numbers); default: drawn from seed."),
    Key("xi0", VECTOR, "The observer's initial state (n numbers, ctr:output); default: zeros."),
    Key("controller", {"enum": list(CONTROLLERS)}, "This agent's interface; default: the top-level one."),
    Key("k", _ref("gain"), "The gain k; default: [defaults.k]."),
    Key("l", _ref("gain"), "The observer gain l; default: [defaults.l]."),
    Key("R", MATRIX, "m x m free gain of lem:ab:integrator; default: the R minimising ||P (B R - X)||."),
    Key("static_lambda", {"type": "number", "exclusiveMinimum": 1, "maximum": MAX_ABS},
        "lambda_hat > 1 of thm:static-output", default=DesignOptions.static_lambda),
    Key("leave_at", POSITIVE, "on_departure = \"continue\": the agent leaves the run at this time (a "
        "multiple of h; at or after t_final: never)."),
    Key("join_at", POSITIVE, "on_departure = \"continue\": the agent joins the run at this time (a "
        "multiple of h; at or after t_final: never), with z = y(join_at)."),
    Key("h", POSITIVE, "timing = \"async\" only: this agent's own RK4 step (default: the top-level h); it "
        "must divide t_final."),
))

TOPOLOGY = Table("topology", "[topology]", "The graphs and how they switch (ctr:abs, rem:switch).", (
    Key("schedule", {"enum": list(SCHEDULE_KINDS)}, "fixed, periodic or times; default: fixed with one "
        "graph, else periodic."),
    Key("sequence", {"type": "array", "minItems": 1, "items": STRING},
        "Graph names in the order they are active; default: every graph, in file order."),
    Key("dwell", POSITIVE, "periodic only: how long each graph of sequence is held."),
    Key("times", {"type": "array", "minItems": 1, "items": _number(0.0)},
        "times only: one start time per entry of sequence, the first 0, increasing."),
    Key("graphs", {"type": "object", "minProperties": 1, "additionalProperties": _ref("graph")},
        "The graphs, [topology.graphs.NAME].", required=True),
))

GRAPH = Table("graph", "a [topology.graphs.NAME] table", "One graph: exactly one of edges, undirected, preset.", (
    Key("edges", {"type": "array", "items": EDGE}, "Directed edges [j, i] or [j, i, w]: agent i hears agent j "
        "with weight a_ij = w (default 1)."),
    Key("undirected", {"type": "array", "items": EDGE}, "Pairs [i, j] or [i, j, w]: the edges i -> j and "
        "j -> i, weight w (default 1)."),
    Key("preset", {"enum": list(PRESETS)}, "A ready-made graph on the agents 1..N."),
    Key("weight", POSITIVE, "preset \"path\" only: the weight of every edge", default=1.0),
    Key("center", AGENT_ID, "preset \"star\" only: the centre", default=1),
    Key("seed", _integer(0, MAX_INT), "preset \"random_balanced\" only: the graph's own seed", default=0),
))

TABLES = (TOP, DEFAULTS, GAIN, AGENT, TOPOLOGY, GRAPH)


# --------------------------------------------------------------------------- unknown keys


def suggestion(table: Table, key: str) -> str | None:
    """The key of ``table`` closest to ``key`` (a likely typo), or None."""
    by_lower = {n.lower(): n for n in table.names}
    close = difflib.get_close_matches(str(key).lower(), list(by_lower), n=1, cutoff=0.6)
    return by_lower[close[0]] if close else None


def unknown_key_problems(table: Table, raw: Mapping[str, Any]) -> list[str]:
    """One message per key of ``raw`` that ``table`` does not have, with a "did you mean"."""
    out = []
    for key in raw:
        if key in table.names:
            continue
        close = suggestion(table, key)
        hint = f"; did you mean {close!r}?" if close else ""
        if not close:  # a key written in the wrong table: say where it belongs
            elsewhere = [(t, s) for t in TABLES if t is not table for s in [suggestion(t, key)] if s]
            if elsewhere:
                t, s = elsewhere[0]
                hint = f"; {s!r} is a key of {t.title}"
        out.append(f"unknown key {key!r}{hint} (the keys of {table.title} are {', '.join(table.names)})")
    return out


# --------------------------------------------------------------------------- JSON Schema


def _object(table: Table) -> dict[str, Any]:
    out: dict[str, Any] = {
        "type": "object",
        "description": table.doc,
        "properties": {k.name: {**k.schema, "description": k.description,
                                **({} if k.default is None else {"default": k.default})} for k in table.keys},
        "additionalProperties": False,
    }
    required = [k.name for k in table.keys if k.required]
    if required:
        out["required"] = required
    return out


def _only(allowed: tuple[str, ...]) -> dict[str, Any]:
    return {"propertyNames": {"enum": list(allowed)}}


def _forbid(keys: tuple[str, ...]) -> dict[str, Any]:
    return {"properties": {k: False for k in keys}}


def _when(key: str, value: str) -> dict[str, Any]:
    return {"properties": {key: {"enum": [value]}}, "required": [key]}


def _gain_schema() -> dict[str, Any]:
    out = _object(GAIN)
    used = {k for keys in METHOD_KEYS.values() for k in keys}
    rules = [{"if": _when("method", m), "then": _forbid(tuple(sorted(used - set(keys))))}
             for m, keys in METHOD_KEYS.items()]
    rules.append({"not": {"required": ["poles", "value"]}})  # value means "given": poles would be unused
    out["allOf"] = rules
    return out


def _topology_schema() -> dict[str, Any]:
    out = _object(TOPOLOGY)
    used = {k for keys in SCHEDULE_KEYS.values() for k in keys}
    rules = []
    for kind, keys in SCHEDULE_KEYS.items():
        then: dict[str, Any] = _forbid(tuple(sorted(used - set(keys))))
        if keys:
            then["required"] = list(keys)
        rules.append({"if": _when("schedule", kind), "then": then})
    out["allOf"] = rules
    return out


def _graph_schema() -> dict[str, Any]:
    out = _object(GRAPH)
    out["oneOf"] = [{"required": [form]} for form in GRAPH_FORMS]
    rules = [{"if": {"required": [form]}, "then": _only((form,))} for form in ("edges", "undirected")]
    rules += [{"if": _when("preset", name), "then": _only(("preset", *extra))}
              for name, extra in PRESET_KEYS.items()]
    out["allOf"] = rules
    return out


def json_schema() -> dict[str, Any]:
    """The JSON Schema (draft 2020-12) of a scenario file, from the tables above."""
    top = _object(TOP)
    # an agent's own h is for timing "async" only
    top["allOf"] = [{"if": {"not": _when("timing", "async")},
                     "then": {"properties": {"agents": {"items": _forbid(("h",))}}}}]
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": "consensus-runtime scenario",
        **{k: v for k, v in top.items()},
        "description": TOP.doc + " Generated by `python -m agent_runtime.core.scenario_schema`; "
                       "the format is documented in scenarios/README.md.",
        "$defs": {
            "defaults": _object(DEFAULTS),
            "gain": _gain_schema(),
            "agent": _object(AGENT),
            "topology": _topology_schema(),
            "graph": _graph_schema(),
        },
    }


def schema_text() -> str:
    """The schema as the committed file holds it (stable key order, trailing newline)."""
    return json.dumps(json_schema(), indent=2) + "\n"


if __name__ == "__main__":
    sys.stdout.write(schema_text())
