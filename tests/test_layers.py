"""The package layers, read from the source with ``ast``: no cycles, and no layer imports a higher one.

    0  topology              graphs, schedules: imports nothing of ours
    1  the math core         plant, design, control law, RK4, the lockstep kernel, the reference, scenarios
    2  the contract          what crosses a process boundary, key expressions, shared options, transport
    3  the viewer            monitor, recording, readback: the protocol and the core, never the launcher
    4  the runtime           agent process, design worker, launcher, CLI
"""
from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("agent_runtime", "topology", "viewer")

CORE = {"errors", "options", "plant", "design", "control_law", "rk4", "lockstep", "network", "scenario", "budget",
        "fast_reference",
        "invariant", "designs", "scenario_schema", "membership"}
CONTRACT = {"protocol", "keys", "run_options", "zenoh_session", "inbox", "ports", "security", "design_cache"}
RUNTIME = {"agent", "design_worker", "launch", "cli", "api"}


def layer(module: str) -> int:
    pkg, _, rest = module.partition(".")
    name = rest.split(".")[0] if rest else ""
    if pkg == "topology":
        return 0
    if pkg == "viewer":
        return 3
    for number, names in ((1, CORE), (2, CONTRACT), (4, RUNTIME)):
        if name in names:
            return number
    if name == "":
        return 0  # the package itself
    raise AssertionError(f"{module} is in no layer: add it to tests/test_layers.py")


def modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for f in (ROOT / pkg).rglob("*.py"):
            name = ".".join(f.relative_to(ROOT).with_suffix("").parts)
            out[name.removesuffix(".__init__")] = f
    return out


def imports(mods: dict[str, Path]) -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {m: set() for m in mods}
    for m, f in mods.items():
        pkg = m if f.name == "__init__.py" else m.rsplit(".", 1)[0]
        for node in ast.walk(ast.parse(f.read_text(), str(f))):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    parts = pkg.split(".")[: len(pkg.split(".")) - (node.level - 1)]
                    base = ".".join(parts + ([base] if base else []))
                names = [base] + [f"{base}.{a.name}" for a in node.names]
            graph[m] |= {n for n in names if n in mods and n != m}
    return graph


def test_every_module_has_a_layer_and_imports_only_its_own_or_lower_layers():
    graph = imports(modules())
    upward = [f"{m} (layer {layer(m)}) imports {t} (layer {layer(t)})"
              for m, targets in graph.items() for t in targets if layer(t) > layer(m)]
    assert not upward, "\n".join(upward)


def test_the_import_graph_has_no_cycle():
    graph = imports(modules())
    # a package's __init__ re-exporting its own modules is not a dependency between modules
    graph = {m: {t for t in ts if not t.startswith(m + ".")} for m, ts in graph.items()}
    state: dict[str, int] = {}
    cycle: list[str] = []

    def visit(m: str, path: list[str]) -> bool:
        state[m] = 1
        for t in sorted(graph[m]):
            if state.get(t) == 1:
                cycle.extend(path[path.index(t):] + [m, t] if t in path else [m, t])
                return True
            if t not in state and visit(t, path + [m]):
                return True
        state[m] = 2
        return False

    for m in sorted(graph):
        if m not in state and visit(m, []):
            break
    assert not cycle, "import cycle: " + " -> ".join(cycle)


def test_the_checker_sees_a_violation():
    """The layer map is not vacuous: the launcher is above the viewer, topology below everything."""
    assert layer("agent_runtime.launch") > layer("viewer.monitor") > layer("agent_runtime.protocol")
    assert layer("agent_runtime.protocol") > layer("agent_runtime.lockstep") > layer("topology.graph")
    graph = imports(modules())
    assert "agent_runtime.lockstep" in graph["agent_runtime.network"]
    assert "agent_runtime.lockstep" in graph["agent_runtime.agent"]
