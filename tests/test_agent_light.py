"""A stepping agent process must stay light: no scipy, python-control, cvxpy or rerun resident."""
from __future__ import annotations

import subprocess
import sys

from tests.procs import SCENARIOS


def test_the_agent_command_imports_no_heavy_library():
    code = ("import sys, agent_runtime.cli as c; c.build_parser(); import agent_runtime.agent.agent, zenoh; "
            "from agent_runtime.core.scenario import load_scenario; load_scenario(sys.argv[1]); "
            "print(sorted({m.split('.')[0] for m in sys.modules} & {'scipy', 'control', 'cvxpy', 'rerun', "
            "'pyarrow', 'matplotlib'}))")
    out = subprocess.run([sys.executable, "-c", code, str(SCENARIOS / "paper.toml")], capture_output=True,
                         text=True, check=True).stdout.strip()
    assert out == "[]", f"heavy modules loaded by an agent process: {out}"
