"""How large a run is, before anything is allocated: its steps and the memory of its arrays.

A scenario can be valid and still too large to run: ``h = 1e-8`` over the
paper's ``t_final = 30`` is 3e9 RK4 steps, and ``consensus simulate`` then
died with a bare ``MemoryError`` asking for 44.7 GiB for its first array.
:func:`run_budget` computes the figures from the spec alone (pure);
:func:`check_run_budget` compares them with the bounds below and raises a
``ScenarioError`` that gives the figures and the flag that overrides the
check, ``--allow-large``.

The bounds:

* ``MAX_STEPS = 10**6`` RK4 steps.  The distributed runtime steps the paper's
  scenario at about 275 steps/s on the benchmark machine (BENCHMARKS.md) and
  the in-process reference at about 2600 steps/s: 1e6 steps are about an hour
  of a run, minutes of ``consensus simulate``; more is almost always a wrong
  ``h`` or ``t_final``.
* ``RAM_FRACTION = 0.5`` of the physical memory for the arrays of one process
  (``consensus simulate``, or the monitor of ``consensus run``): the other
  half is left to the agent processes, the viewer and the rest of the machine.
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from agent_runtime.core.errors import ScenarioError
from agent_runtime.core.scenario import ScenarioSpec

MAX_STEPS = 10**6
RAM_FRACTION = 0.5
ALLOW_FLAG = "--allow-large"

_FLOAT = np.dtype(np.float64).itemsize
_INT = np.dtype(int).itemsize  # network.simulate's modes array
_BOOL = np.dtype(bool).itemsize


@dataclass(frozen=True)
class RunBudget:
    """The size of a run: step points, and the bytes of the arrays two processes hold.

    ``simulate_bytes``: what ``agent_runtime.core.network.simulate`` allocates (t,
    every agent's state trajectory, y, z, u, v, the mode per step) plus the two
    arrays of y's size that ``consensus simulate`` derives from them at once
    (``|y - target|`` and the weighted sum of z).  ``monitor_bytes``: what the
    monitor's ``TelemetryLedger`` holds (y, z and u of every agent, V and
    gamma(|v|) per agent, one flag per row and agent).
    """

    n_steps: int
    n_agents: int
    m: int
    simulate_bytes: int
    monitor_bytes: int

    @property
    def rows(self) -> int:
        """Step points recorded: k = 0..n_steps."""
        return self.n_steps + 1

    @property
    def largest_bytes(self) -> int:
        return max(self.simulate_bytes, self.monitor_bytes)


def run_budget(spec: ScenarioSpec) -> RunBudget:
    """The figures of ``spec``'s run, from its sizes alone (nothing is allocated)."""
    rows = spec.most_steps + 1  # timing "async": the agent with the smallest own h takes the most
    n_agents = len(spec.agents)
    m = spec.agents[0].plant.m
    # LocalDynamics state: x (n), the observer xi (n) under ctr:output, z (m)
    state = sum(a.plant.n * (2 if a.controller == "output" else 1) + a.plant.m for a in spec.agents)
    per_y = rows * n_agents * m * _FLOAT
    simulate = rows * (_FLOAT + state * _FLOAT + _INT) + 4 * per_y + 2 * per_y
    monitor = 3 * per_y + 2 * rows * n_agents * _FLOAT + rows * n_agents * _BOOL
    return RunBudget(n_steps=spec.most_steps, n_agents=n_agents, m=m, simulate_bytes=simulate,
                     monitor_bytes=monitor)


def physical_memory() -> int | None:
    """Bytes of physical memory, from sysconf or /proc/meminfo; None if neither tells."""
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        pass
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemTotal:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def _size(n: int) -> str:
    return f"{n / 2**30:.1f} GiB" if n >= 2**30 else f"{n / 2**20:.1f} MiB"


def budget_problems(spec: ScenarioSpec, budget: RunBudget, ram_bytes: int | None) -> list[str]:
    """Every bound ``budget`` breaks, with its figures (pure; ``ram_bytes`` None skips memory)."""
    problems = []
    if budget.n_steps > MAX_STEPS:
        h = spec.t_final / budget.n_steps
        problems.append(f"h, t_final: t_final / h = {spec.t_final:g} / {h:g} = {budget.n_steps:,} RK4 "
                        f"steps, more than {MAX_STEPS:,}; raise h or lower t_final (--t-final T)")
    if ram_bytes is not None and budget.largest_bytes > RAM_FRACTION * ram_bytes:
        problems.append(f"memory: over {budget.rows:,} step points, consensus simulate would hold "
                        f"{_size(budget.simulate_bytes)} of arrays and the monitor of consensus run "
                        f"{_size(budget.monitor_bytes)}, more than {RAM_FRACTION:.0%} of the physical "
                        f"memory ({_size(ram_bytes)})")
    return problems


def check_run_budget(spec: ScenarioSpec, *, allow_large: bool, ram_bytes: int | None = None) -> RunBudget:
    """``run_budget(spec)``, after checking it against MAX_STEPS and RAM_FRACTION of ``ram_bytes``.

    ``ram_bytes`` defaults to :func:`physical_memory`.  Raises ``ScenarioError``
    listing every bound broken and naming ``--allow-large``, unless
    ``allow_large``.
    """
    budget = run_budget(spec)
    if allow_large:
        return budget
    problems = budget_problems(spec, budget, physical_memory() if ram_bytes is None else ram_bytes)
    if problems:
        raise ScenarioError(problems, header=f"{spec.source}: the run is too large; "
                                             f"pass {ALLOW_FLAG} to run it anyway")
    return budget
