"""A design process loads only the libraries its agent's design needs, and the numbers do not change for it.

python-control (which loads scipy.signal and matplotlib) only for pole
placement, cvxpy only for the static certificate; LQR through scipy's CARE
is python-control's own ``lqr`` to the bit (python-control is the oracle).
"""
from __future__ import annotations

import os
import subprocess
import sys

import control
import numpy as np
import pytest

from agent_runtime.core.design import lqr_gain
from agent_runtime.core.scenario import load_scenario
from tests.procs import ROOT, SCENARIOS

HEAVY = ("control", "cvxpy", "matplotlib", "scipy.signal", "scipy.linalg")


def loaded_by_design(scenario: str, agent_id: int, controller: str | None) -> set[str]:
    """The heavy modules in a fresh process after it designed one agent (as the design worker does)."""
    code = ("import sys; from agent_runtime.core.agent_designs import design_one; from agent_runtime.core.scenario import "
            "load_scenario; a = load_scenario(sys.argv[1], controller=sys.argv[3] or None).agent(int(sys.argv[2])); "
            "design_one(a); print(' '.join(m for m in sys.argv[4:] if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code, scenario, str(agent_id), controller or "", *HEAVY],
                         capture_output=True, text=True, check=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
    return set(out.stdout.split())


@pytest.mark.parametrize("scenario, agent_id, controller, expected", [
    ("paper.toml", 1, "state", {"scipy.linalg"}),
    ("paper.toml", 3, "output", {"scipy.linalg"}),
    ("paper.toml", 1, "static", {"scipy.linalg", "cvxpy"}),
    ("output-feedback.toml", 2, None, {"scipy.linalg", "scipy.signal", "control", "matplotlib"}),  # l by place
])
def test_a_design_imports_only_what_it_uses(scenario, agent_id, controller, expected):
    assert loaded_by_design(str(SCENARIOS / scenario), agent_id, controller) == expected


def plants():
    for name in ("paper.toml", "mimo.toml", "output-feedback.toml", "random16.toml"):
        for a in load_scenario(SCENARIOS / name).agents:
            yield f"{name}:{a.id}", a.plant


@pytest.mark.parametrize("label, plant", list(plants()))
@pytest.mark.parametrize("q, r", [(1.0, 1.0), (10.0, 1.0), (0.5, 3.0)])
def test_lqr_is_python_controls_lqr_to_the_bit(label, plant, q, r):
    A, B, C = plant.A, plant.B, plant.C
    for a, b in ((A, B), (A.T, C.T)):  # the state gain and the observer's dual
        Q, R = q * np.eye(a.shape[0]), r * np.eye(b.shape[1])
        expected, _, _ = control.lqr(a, b, Q, R, method="scipy")  # what it does without slycot
        np.testing.assert_array_equal(lqr_gain(a, b, Q, R), np.asarray(expected), err_msg=label)
