"""A stepping agent process must stay light: no scipy, python-control, cvxpy or rerun resident."""
from __future__ import annotations

import subprocess
import sys

import numpy as np

from agent_runtime import wire
from agent_runtime.scenario import load_scenario
from tests.procs import SCENARIOS
from viewer.monitor import Assembly


def test_the_agent_command_imports_no_heavy_library():
    code = ("import sys, agent_runtime.cli as c; c.build_parser(); import agent_runtime.agent, zenoh; "
            "from agent_runtime.scenario import load_scenario; load_scenario(sys.argv[1]); "
            "print(sorted({m.split('.')[0] for m in sys.modules} & {'scipy', 'control', 'cvxpy', 'rerun', "
            "'pyarrow', 'matplotlib'}))")
    out = subprocess.run([sys.executable, "-c", code, str(SCENARIOS / "paper.toml")], capture_output=True,
                         text=True, check=True).stdout.strip()
    assert out == "[]", f"heavy modules loaded by an agent process: {out}"


def _batch(sender, k0, y, z):
    n = len(y)
    return wire.TelemetryBatch(sender, k0, [0.01 * (k0 + r) for r in range(n)], list(y), list(z), [0.0] * n,
                               None, None)


def test_monitor_assembly_learns_the_target_and_completes_steps_in_order():
    spec = load_scenario(SCENARIOS / "weighted.toml", t_final=0.05)  # 6 step points, weights 1..4
    asm = Assembly(spec, 1)
    y0 = [1.0, -0.5, 0.6, 2.0]
    for i in (1, 2, 3):
        asm.add(_batch(i, 0, [y0[i - 1]] * 3, [y0[i - 1]] * 3), 1)
    assert not asm.step0_known()
    asm.add(_batch(4, 0, [2.0, 2.0], [2.0, 2.0]), 1)  # agent 4 only sent steps 0, 1
    assert asm.step0_known()
    target = asm.learn_target()
    w = np.array(spec.weights)
    assert target[0] == np.dot(w, y0) / w.sum()
    t, err, drift = asm.complete_rows()
    assert list(t) == [0.0, 0.01]  # step 2 waits for agent 4
    assert err[0] == max(abs(v - target[0]) for v in y0)
    assert drift.max() == 0.0
    assert asm.complete_rows() is None
    asm.add(_batch(4, 2, [2.0], [2.5]), 1)
    t, err, drift = asm.complete_rows()
    assert list(t) == [0.02] and drift[0] == 4 * 0.5
    assert asm.rows_per_agent() == {1: 3, 2: 3, 3: 3, 4: 3}
