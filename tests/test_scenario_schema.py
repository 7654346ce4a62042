"""The JSON Schema of scenario files: up to date, generated from the loader's own specification.

``scenarios/scenario.schema.json`` is written by
``python -m agent_runtime.core.scenario_schema``; editors use it (scenarios/README.md).
Both it and the loader read the tables of ``agent_runtime/core/scenario_schema.py``,
so they must agree: every bundled scenario passes both, and a typo key or an
absurd value fails both.
"""
from __future__ import annotations

import copy
import json
import subprocess
import sys
import tomllib
from pathlib import Path
from typing import Any

import jsonschema
import pytest

from agent_runtime.core.errors import ScenarioError
from agent_runtime.core.scenario import scenario_from_dict
from agent_runtime.core.scenario_schema import TABLES, json_schema, schema_text

ROOT = Path(__file__).resolve().parents[1]
SCHEMA_FILE = ROOT / "scenarios" / "scenario.schema.json"
BUNDLED = sorted((ROOT / "scenarios").glob("*.toml"))
PAPER = ROOT / "scenarios" / "paper.toml"


@pytest.fixture(scope="module")
def validator() -> jsonschema.Draft202012Validator:
    schema = json.loads(SCHEMA_FILE.read_text())
    jsonschema.Draft202012Validator.check_schema(schema)
    return jsonschema.Draft202012Validator(schema)


def test_the_committed_schema_is_up_to_date() -> None:
    assert SCHEMA_FILE.read_text() == schema_text(), (
        "scenarios/scenario.schema.json is stale: run "
        "`python -m agent_runtime.core.scenario_schema > scenarios/scenario.schema.json`")


def test_the_command_prints_the_schema() -> None:
    out = subprocess.run([sys.executable, "-m", "agent_runtime.core.scenario_schema"], cwd=ROOT, check=True,
                         capture_output=True, text=True).stdout
    assert json.loads(out) == json_schema()
    assert json.loads(out)["$schema"] == "https://json-schema.org/draft/2020-12/schema"


def test_every_table_of_the_specification_is_in_the_schema() -> None:
    schema = json_schema()
    objects = {"scenario": schema, **schema["$defs"]}
    for table in TABLES:
        obj = objects[table.name]
        assert list(obj["properties"]) == list(table.names), table.name
        assert obj["additionalProperties"] is False
        assert all(obj["properties"][k.name]["description"] == k.description for k in table.keys)


@pytest.mark.parametrize("path", BUNDLED, ids=[p.stem for p in BUNDLED])
def test_every_bundled_scenario_validates(validator: jsonschema.Draft202012Validator, path: Path) -> None:
    errors = [e.message for e in validator.iter_errors(tomllib.loads(path.read_text()))]
    assert errors == []


def _paper() -> dict[str, Any]:
    return tomllib.loads(PAPER.read_text())


def _both_refuse(validator: jsonschema.Draft202012Validator, raw: dict[str, Any]) -> tuple[list[str], ScenarioError]:
    schema_errors = [e.message for e in validator.iter_errors(raw)]
    with pytest.raises(ScenarioError) as info:
        scenario_from_dict(copy.deepcopy(raw), source="paper.toml")
    assert schema_errors, "the schema accepts what the loader refuses"
    return schema_errors, info.value


# where to put a typo: (how to reach the table, the key the loader names)
TABLE_PLACES = [
    (lambda r: r, "(top level)"),
    (lambda r: r["defaults"], "defaults"),
    (lambda r: r["defaults"]["k"], "defaults.k"),
    (lambda r: r["agents"][0], "agents[0] (agent 1)"),
    (lambda r: r["topology"], "topology"),
    (lambda r: r["topology"]["graphs"]["G2"], "topology.graphs.G2"),
]


@pytest.mark.parametrize("reach, key", TABLE_PLACES, ids=[k for _, k in TABLE_PLACES])
def test_a_typo_key_fails_the_schema_and_the_loader(validator: jsonschema.Draft202012Validator,
                                                    reach, key: str) -> None:
    raw = _paper()
    reach(raw)["zzz_typo"] = 1
    schema_errors, err = _both_refuse(validator, raw)
    assert any("'zzz_typo' was unexpected" in m or "'zzz_typo' is not one of" in m for m in schema_errors)
    assert [p for p in err.problems if p.startswith(f"{key}: unknown key 'zzz_typo'")], str(err)


def test_the_weights_typo_of_a_graph_fails_both(validator: jsonschema.Draft202012Validator) -> None:
    raw = _paper()
    raw["topology"]["graphs"]["G2"]["weights"] = 2
    schema_errors, err = _both_refuse(validator, raw)
    assert "Additional properties are not allowed ('weights' was unexpected)" in schema_errors
    assert err.problems[0].startswith("topology.graphs.G2: unknown key 'weights'; did you mean 'weight'?")


def _set_x0(r: dict[str, Any]) -> None:
    r["agents"][0]["x0"] = [1e300]


def _set_id(r: dict[str, Any]) -> None:
    r["agents"][0]["id"] = 2**31


def _set_edge(r: dict[str, Any]) -> None:
    r["topology"]["graphs"]["G2"]["edges"][0] = [1, 4, 1e300]


def _set_weights(r: dict[str, Any]) -> None:
    r["weights"] = [1.0, 1e-300, 1.0, 1.0]


def _set_unused(r: dict[str, Any]) -> None:
    r["topology"]["schedule"] = "fixed"
    r["topology"]["sequence"] = ["G1"]  # dwell stays: a fixed schedule does not use it


def _set_preset_extra(r: dict[str, Any]) -> None:
    r["topology"]["graphs"]["G2"] = {"preset": "ring", "weight": 2.0}


@pytest.mark.parametrize("change", [_set_x0, _set_id, _set_edge, _set_weights, _set_unused, _set_preset_extra],
                         ids=lambda f: f.__name__[5:])
def test_an_absurd_or_unused_value_fails_both(validator: jsonschema.Draft202012Validator, change) -> None:
    raw = _paper()
    change(raw)
    _both_refuse(validator, raw)


def test_a_default_is_stated_once_the_loader_takes_it_and_the_schema_names_it() -> None:
    """A scenario that leaves every optional key out gets the specification's defaults, and no other."""
    from agent_runtime.core.design_options import DesignOptions
    from agent_runtime.core.scenario_schema import AGENT, GRAPH, TOP

    raw = tomllib.loads(PAPER.read_text())
    for key in ("h", "seed", "controller", "telemetry_every", "allow_unbalanced", "on_departure"):
        raw.pop(key, None)
    for a in raw["agents"]:
        a.pop("controller", None)
        a.pop("static_lambda", None)
    spec = scenario_from_dict(raw, source="defaults")
    assert (spec.h, spec.seed, spec.telemetry_every, spec.allow_unbalanced, spec.on_departure) == tuple(
        TOP[k].default for k in ("h", "seed", "telemetry_every", "allow_unbalanced", "on_departure"))
    assert {a.controller for a in spec.agents} == {TOP["controller"].default}
    assert {a.options.static_lambda for a in spec.agents} == {AGENT["static_lambda"].default}
    assert AGENT["static_lambda"].default == DesignOptions.static_lambda  # the design's own default
    schema = json_schema()
    for table, obj in ((TOP, schema), (AGENT, schema["$defs"]["agent"]), (GRAPH, schema["$defs"]["graph"])):
        for k in table.keys:
            prop = obj["properties"][k.name]
            assert prop.get("default") == k.default
            assert k.default is None or prop["description"].endswith(f"(default {json.dumps(k.default)}).")
