"""Property tests (hypothesis) of agent_runtime.core.design on random plants.

Random minimal plants with no zero at the origin (n in 1..4, m in 1..2,
m <= n) always get a state and an output design with ``A + B K`` and
``A + L C`` Hurwitz and X, U solving the regulator equations
(lem:ab:integrator); for SISO plants with relative degree one, the static
design of thm:static-output exists exactly when every zero is in the open
left half-plane.
"""
from __future__ import annotations

import numpy as np
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from scipy import signal

from agent_runtime.core.design import DesignOptions, design_agent
from agent_runtime.core.errors import DesignError
from agent_runtime.core.plant import Plant, check_assumptions, make_plant

# Entries on a 0.1 grid in [-3, 3]: exact zeros are common (sparse structure), and
# hypothesis cannot produce absurdly scaled plants (B = 1e-28) whose LQR poles sit
# numerically on the imaginary axis.
entry = st.integers(-30, 30).map(lambda k: k / 10)


@st.composite
def plants(draw: st.DrawFn, max_n: int = 4, max_m: int = 2, siso: bool = False) -> Plant:
    n = draw(st.integers(1, max_n))
    m = 1 if siso else draw(st.integers(1, min(max_m, n)))
    A = np.array(draw(st.lists(entry, min_size=n * n, max_size=n * n))).reshape(n, n)
    B = np.array(draw(st.lists(entry, min_size=n * m, max_size=n * m))).reshape(n, m)
    C = np.array(draw(st.lists(entry, min_size=m * n, max_size=m * n))).reshape(m, n)
    return make_plant("h", A, B, C)


def _well_posed(p: Plant) -> bool:
    # a margin over the default tolerance, so that nearly non-minimal plants are skipped
    if check_assumptions(p, tol=1e-4):
        return False
    M0 = np.block([[p.A, p.B], [p.C, np.zeros((p.m, p.m))]])
    return bool(np.linalg.cond(M0) < 1e6)


@settings(max_examples=30, deadline=None)
@given(plants())
def test_state_and_output_designs(p: Plant) -> None:
    assume(_well_posed(p))
    for controller in ("state", "output"):
        d = design_agent(p, DesignOptions(controller=controller))
        scale = max(1.0, np.linalg.norm(p.A), np.linalg.norm(p.B)) * max(1.0, np.linalg.norm(d.X),
                                                                      np.linalg.norm(d.U))
        assert np.linalg.norm(p.A @ d.X + p.B @ d.U) <= 1e-10 * scale
        assert np.linalg.norm(p.C @ d.X - np.eye(p.m)) <= 1e-10 * scale
        assert d.K.shape == (p.m, p.n) and d.X.shape == (p.n, p.m) and d.U.shape == (p.m, p.m)
        assert np.max(np.linalg.eigvals(p.A + p.B @ d.K).real) < 0
        Acl = p.A + p.B @ d.K
        assert np.allclose(Acl.T @ d.P + d.P @ Acl, -np.eye(p.n),
                           atol=1e-8 * max(1.0, np.linalg.norm(d.P)))
        if controller == "output":
            assert d.L is not None and d.L.shape == (p.n, p.m)
            assert np.max(np.linalg.eigvals(p.A + d.L @ p.C).real) < 0


@settings(max_examples=30, deadline=None)
@given(plants(max_n=4, siso=True))
def test_static_design_exists_iff_minimum_phase(p: Plant) -> None:
    assume(_well_posed(p))
    cb = float((p.C @ p.B)[0, 0])
    assume(abs(cb) > 0.1)
    num, _ = signal.ss2tf(p.A, p.B, p.C, np.zeros((1, 1)))
    coeffs = np.trim_zeros(np.where(np.abs(num[0]) < 1e-12, 0.0, num[0]), "f")
    zeros = np.roots(coeffs) if coeffs.size > 1 else np.array([])
    # stay away from the boundary, where the answer is numerically fragile
    assume(zeros.size == 0 or np.min(np.abs(zeros.real)) > 0.05)
    minimum_phase = zeros.size == 0 or bool(np.max(zeros.real) < 0)
    try:
        d = design_agent(p, DesignOptions(controller="static"))
    except DesignError as exc:
        assert not minimum_phase, str(exc)
        assert "thm:static-output" in str(exc)
        return
    assert minimum_phase
    assert np.max(np.linalg.eigvals(p.A + p.B @ d.K @ p.C).real) < 0
    P = d.P_static
    assert np.allclose(p.B.T @ P, d.nu @ p.C, atol=1e-6 * max(1.0, np.linalg.norm(P)))
    M = p.A.T @ P + P @ p.A - 2 * P @ p.B @ p.B.T @ P
    assert np.max(np.linalg.eigvalsh((M + M.T) / 2)) < 0
