"""The run's size is checked before anything is allocated (agent_runtime.core.budget).

h = 1e-8 over the paper's t_final = 30 used to end ``consensus simulate`` in a
bare MemoryError; now it is a ScenarioError with the figures and the flag
that overrides it, raised without allocating the arrays.
"""
from __future__ import annotations

import tomllib
import tracemalloc
from pathlib import Path

import pytest

from agent_runtime.core.agent_designs import design_network
from agent_runtime.core.budget import ALLOW_FLAG, MAX_STEPS, RAM_FRACTION, check_run_budget, physical_memory, run_budget
from agent_runtime.core.errors import ScenarioError
from agent_runtime.core.network import simulate
from agent_runtime.core.scenario import ScenarioSpec, load_scenario, scenario_from_dict
from agent_runtime.monitor.ledger import TelemetryLedger

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"
GIB = 2**30


def _with(path: Path, old: str, new: str) -> ScenarioSpec:
    text = path.read_text()
    assert old in text
    return scenario_from_dict(tomllib.loads(text.replace(old, new, 1)), source=str(path))


def test_h_1e_8_fails_fast_with_the_figures_and_the_flag() -> None:
    spec = _with(SCENARIOS / "paper.toml", "h = 0.01", "h = 1e-8")
    assert spec.n_steps == 3_000_000_000
    tracemalloc.start()
    try:
        with pytest.raises(ScenarioError) as info:
            check_run_budget(spec, allow_large=False, ram_bytes=24 * GIB)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 2**20, f"the check allocated {peak} bytes"  # the arrays would be hundreds of GiB
    err = info.value
    budget = run_budget(spec)
    assert str(err).startswith(f"{spec.source}: the run is too large; pass --allow-large to run it anyway")
    assert err.problems == (
        "h, t_final: t_final / h = 30 / 1e-08 = 3,000,000,000 RK4 steps, more than 1,000,000; "
        "raise h or lower t_final (--t-final T)",
        f"memory: over 3,000,000,001 step points, consensus simulate would hold "
        f"{budget.simulate_bytes / GIB:.1f} GiB of arrays and the monitor of consensus run "
        f"{budget.monitor_bytes / GIB:.1f} GiB, more than 50% of the physical memory (24.0 GiB)",
    )


def test_allow_large_overrides_the_check() -> None:
    spec = _with(SCENARIOS / "paper.toml", "h = 0.01", "h = 1e-8")
    budget = check_run_budget(spec, allow_large=True, ram_bytes=24 * GIB)
    assert budget == run_budget(spec) and budget.n_steps > MAX_STEPS
    assert ALLOW_FLAG == "--allow-large"


def test_steps_alone_or_memory_alone_are_reported() -> None:
    spec = _with(SCENARIOS / "paper.toml", "h = 0.01", "h = 1e-5")   # 3e6 steps, a few hundred MiB
    err = pytest.raises(ScenarioError, check_run_budget, spec, allow_large=False, ram_bytes=1024 * GIB).value
    assert len(err.problems) == 1 and err.problems[0].startswith("h, t_final: t_final / h = 30 / 1e-05")
    small = load_scenario(SCENARIOS / "paper.toml")
    need = run_budget(small).largest_bytes
    err = pytest.raises(ScenarioError, check_run_budget, small, allow_large=False,
                        ram_bytes=int(need / RAM_FRACTION) - 1).value
    assert len(err.problems) == 1 and err.problems[0].startswith("memory: over 3,001 step points")
    assert check_run_budget(small, allow_large=False, ram_bytes=int(need / RAM_FRACTION) + 1) == run_budget(small)


@pytest.mark.parametrize("name, controller", [("paper.toml", None), ("paper.toml", "output"), ("mimo.toml", None)])
def test_the_figures_are_what_simulate_and_the_monitor_allocate(name: str, controller: str | None) -> None:
    spec = load_scenario(SCENARIOS / name, controller=controller, t_final=0.5)
    budget = run_budget(spec)
    res = simulate(spec, {i: d for i, (d, _) in design_network(spec).items()})
    arrays = [res.t, res.y, res.z, res.u, res.v, res.modes, *res.states.values()]
    derived = 2 * res.y.nbytes  # consensus simulate's |y - target| and the weighted sum of z
    assert budget.simulate_bytes == sum(a.nbytes for a in arrays) + derived
    led = TelemetryLedger(spec)
    assert budget.monitor_bytes == (led.y.nbytes + led.z.nbytes + led.u.nbytes + led.V.nbytes + led.gv.nbytes
                                    + led.have.nbytes)
    assert budget.rows == len(res.t) == spec.n_steps + 1


def test_physical_memory_matches_proc_meminfo() -> None:
    ram = physical_memory()
    meminfo = Path("/proc/meminfo")
    if not meminfo.exists():
        pytest.skip("no /proc/meminfo to compare with")
    total = int(next(line for line in meminfo.read_text().splitlines() if line.startswith("MemTotal:")).split()[1])
    # sysconf counts every physical page; MemTotal leaves out what the kernel reserves at boot
    assert ram is not None and total * 1024 <= ram <= total * 1024 * 1.2
