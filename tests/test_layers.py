"""The folders are the layers: read from the source with ``ast``, no folder imports a higher floor, no cycle.

    floor  folder                      what it holds
    0      topology/                   graphs, schedules (imports nothing of ours)
    0      agent_runtime/system/       processes, ports, atomic files (imports nothing of ours)
    1      agent_runtime/core/         the pure math: plant, design, control law, RK4, kernel, reference, scenario
    2      agent_runtime/contract/     what crosses a process boundary: messages, keys, options, run folder, results
    3      agent_runtime/transport/    Zenoh sessions, the security bundle, the inbox
    4      viewer/                     recording, blueprint, readback, plots (no Zenoh)
    5      agent_runtime/agent/        the agent process, in small parts
    5      agent_runtime/monitor/      the monitor process (its ledger is pure)
    6      agent_runtime/launch/       the launcher: processes, progress, the verdict
    7      agent_runtime/cli/          one module per command
    7      agent_runtime/              the Python API (api.py)

A module may import its own folder and any lower floor, never its own floor's other folders or a
higher one.  Every folder that holds a module must be on a floor (a new folder fails this test
until it is placed).
"""
from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("agent_runtime", "topology", "viewer")

FLOORS = {
    "topology": 0,
    "agent_runtime/system": 0,
    "agent_runtime/core": 1,
    "agent_runtime/contract": 2,
    "agent_runtime/transport": 3,
    "viewer": 4,
    "agent_runtime/agent": 5,
    "agent_runtime/monitor": 5,
    "agent_runtime/launch": 6,
    "agent_runtime/cli": 7,
    "agent_runtime": 7,
}
#: what may never be imported below a floor, whatever the folders say
FORBIDDEN = {"zenoh": ("agent_runtime/core", "agent_runtime/contract", "viewer", "topology", "agent_runtime/system"),
             "rerun": ("agent_runtime/core", "agent_runtime/contract", "agent_runtime/transport", "topology",
                       "agent_runtime/agent", "agent_runtime/system")}


def modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for f in (ROOT / pkg).rglob("*.py"):
            name = ".".join(f.relative_to(ROOT).with_suffix("").parts)
            out[name.removesuffix(".__init__")] = f
    return out


def folder(path: Path) -> str:
    return path.parent.relative_to(ROOT).as_posix()


def imported_names(mod: str, path: Path) -> set[str]:
    """Every module name an import statement of ``mod`` names (relative imports resolved)."""
    pkg = mod if path.name == "__init__.py" else mod.rsplit(".", 1)[0]
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = pkg.split(".")[: len(pkg.split(".")) - (node.level - 1)]
                base = ".".join(parts + ([base] if base else []))
            names |= {base} | {f"{base}.{a.name}" for a in node.names}
    return names


def imports(mods: dict[str, Path]) -> dict[str, set[str]]:
    return {m: {n for n in imported_names(m, f) if n in mods and n != m} for m, f in mods.items()}


def test_every_folder_is_on_a_floor():
    unplaced = sorted({folder(f) for f in modules().values()} - set(FLOORS))
    assert not unplaced, f"folders on no floor (add them to FLOORS in tests/test_layers.py): {unplaced}"


def test_no_folder_imports_its_own_floor_or_a_higher_one():
    mods = modules()
    bad = []
    for m, targets in imports(mods).items():
        here = folder(mods[m])
        for t in targets:
            there = folder(mods[t])
            if there == here or (mods[m].name == "__init__.py" and there.startswith(here + "/")):
                continue
            if FLOORS[there] >= FLOORS[here]:
                bad.append(f"{m} ({here}, floor {FLOORS[here]}) imports {t} ({there}, floor {FLOORS[there]})")
    assert not bad, "\n".join(sorted(bad))


def test_zenoh_and_rerun_stay_at_the_edges():
    mods = modules()
    bad = [f"{m} imports {lib}" for m, f in mods.items() for lib, below in FORBIDDEN.items()
           if folder(f) in below and any(n == lib or n.startswith(lib + ".") for n in imported_names(m, f))]
    assert not bad, "\n".join(sorted(bad))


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


def test_the_checker_sees_what_it_checks():
    """Not vacuous: the kernel is imported by the reference and the agent, and the floors are ordered."""
    mods = modules()
    graph = imports(mods)
    assert "agent_runtime.core.lockstep" in graph["agent_runtime.core.network"]
    assert any(t == "agent_runtime.core.lockstep" for m, ts in graph.items() if m.startswith("agent_runtime.agent.")
               for t in ts)
    assert FLOORS["agent_runtime/launch"] > FLOORS["viewer"] > FLOORS["agent_runtime/contract"] > FLOORS["topology"]
    assert "zenoh" in imported_names("agent_runtime.transport.zenoh_session",
                                     mods["agent_runtime.transport.zenoh_session"])
