"""Tests of agent_runtime.core.design (lem:ab:integrator, ctr:state, ctr:output, thm:static-output)."""
from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as sla
from scipy import signal
from scipy.integrate import solve_ivp

from agent_runtime.core.design import (Design, DesignOptions, GainSpec, design_agent, design_report, observer_gain,
                                       optimal_R, regulator_equations, state_gain, static_output_certificate)
from agent_runtime.core.errors import AssumptionError, DesignError, ShapeError
from agent_runtime.core.plant import Plant, make_plant

A3 = [[0, 1, 0], [-1, 0, 1], [2, 0, 1]]
PAPER = {
    "1": (1, 1, 1),
    "2": ([[0, 1], [-1, 0]], [0, 1], [1, 0]),
    "3": (A3, [0, 1, 1], [0, 0, 1]),
    "4": ([[0, 1], [0, 0]], [0, 1], [1, 0]),
}
# (s + 1)(s + 2) / ((s - 1)(s^2 + s + 1.25)) in controllable companion form:
# minimum phase, relative degree one, c b = 1, unstable open loop.
_DEN = np.real(np.poly([1.0, -0.5 + 1j, -0.5 - 1j]))
_NUM = np.poly([-1.0, -2.0])
MP3 = (
    [[0, 1, 0], [0, 0, 1], list(-_DEN[::-1][:3])],
    [0, 0, 1],
    list(_NUM[::-1]),
)


def paper_plant(i: str) -> Plant:
    return make_plant(i, *PAPER[i])


def hurwitz(M: np.ndarray) -> bool:
    return bool(np.max(np.linalg.eigvals(M).real) < 0)


ALL = ["1", "2", "3", "4"]


# --------------------------------------------------------------------------- regulator equations


@pytest.mark.parametrize("i", ALL)
def test_regulator_equations(i: str) -> None:
    p = paper_plant(i)
    X, U = regulator_equations(p)
    assert X.shape == (p.n, 1) and U.shape == (1, 1)
    assert np.max(np.abs(p.A @ X + p.B @ U)) < 1e-12
    assert np.max(np.abs(p.C @ X - 1.0)) < 1e-12


def test_regulator_equations_against_dc_gain() -> None:
    # With A invertible: X = -A^-1 B U and C X = 1 give U = 1 / G(0), G(0) = -C A^-1 B.
    p = paper_plant("2")
    g0 = float(-(p.C @ np.linalg.solve(p.A, p.B))[0, 0])
    X, U = regulator_equations(p)
    assert U[0, 0] == pytest.approx(1.0 / g0, abs=1e-12)
    np.testing.assert_allclose(X, -np.linalg.solve(p.A, p.B) * U[0, 0], atol=1e-12)


def test_printed_agent_3_is_refused_by_design() -> None:
    p = make_plant("3", A3, [0, 1, 1], [0, 1, 0])
    with pytest.raises(AssumptionError, match="regulator equations") as info:
        design_agent(p)
    assert "agent 3" in str(info.value)
    with pytest.raises(AssumptionError, match="A X \\+ B U = 0"):
        regulator_equations(p)


def test_non_minimal_plant_is_refused_by_design() -> None:
    p = make_plant("u", [[1, 0], [0, 2]], [1, 0], [1, 1])
    with pytest.raises(AssumptionError, match="not controllable"):
        design_agent(p)


# --------------------------------------------------------------------------- gains


@pytest.mark.parametrize("i", ALL)
@pytest.mark.parametrize("controller", ["state", "output"])
def test_closed_loops_are_hurwitz(i: str, controller: str) -> None:
    p = paper_plant(i)
    d = design_agent(p, DesignOptions(controller=controller))
    assert d.K.shape == (1, p.n)
    assert hurwitz(p.A + p.B @ d.K)
    np.testing.assert_allclose(np.sort_complex(d.closed_loop_poles),
                               np.sort_complex(np.linalg.eigvals(p.A + p.B @ d.K)), atol=1e-9)
    if controller == "output":
        assert d.L is not None and d.L.shape == (p.n, 1)
        assert hurwitz(p.A + d.L @ p.C)
        assert d.observer_poles is not None
    else:
        assert d.L is None and d.observer_poles is None
        assert d.nu is None and d.lmi_kappa is None


def test_lqr_sign_convention_against_riccati() -> None:
    p = paper_plant("3")
    q, r = 3.0, 0.5
    K = state_gain(p, GainSpec(method="lqr", q=q, r=r))
    S = sla.solve_continuous_are(p.A, p.B, q * np.eye(3), r * np.eye(1))
    np.testing.assert_allclose(K, -(p.B.T @ S) / r, rtol=1e-8, atol=1e-10)
    L = observer_gain(p, GainSpec(method="lqr", q=q, r=r))
    Sd = sla.solve_continuous_are(p.A.T, p.C.T, q * np.eye(3), r * np.eye(1))
    np.testing.assert_allclose(L, -(Sd @ p.C.T) / r, rtol=1e-8, atol=1e-10)


def test_pole_placement() -> None:
    p = paper_plant("3")
    poles = (-1.0, -2.0 + 1j, -2.0 - 1j)
    d = design_agent(p, DesignOptions(controller="output",
                                      k=GainSpec(method="place", poles=poles),
                                      l=GainSpec(method="place", poles=(-3, -4, -5))))
    np.testing.assert_allclose(np.sort_complex(np.linalg.eigvals(p.A + p.B @ d.K)),
                               np.sort_complex(np.array(poles)), atol=1e-8)
    np.testing.assert_allclose(np.sort(np.linalg.eigvals(p.A + d.L @ p.C).real), [-5, -4, -3],
                               atol=1e-8)


def test_bad_pole_requests_listed_together() -> None:
    p = paper_plant("3")
    with pytest.raises(DesignError) as info:
        state_gain(p, GainSpec(method="place", poles=(1.0, -1 + 1j)))
    probs = info.value.problems
    assert len(probs) == 3  # count, sign, conjugation
    assert all("agent 3" in q for q in probs)


def test_given_k_is_used_and_checked() -> None:
    p = paper_plant("4")
    K = np.array([[-2.0, -3.0]])  # s^2 + 3 s + 2
    d = design_agent(p, DesignOptions(k=GainSpec(method="given", value=K)))
    np.testing.assert_array_equal(d.K, K)
    with pytest.raises(DesignError) as info:
        design_agent(p, DesignOptions(k=GainSpec(method="given", value=np.array([[1.0, -1.0]]))))
    msg = str(info.value)
    assert "agent 4" in msg and "given k" in msg and "not stabilizing" in msg
    # eigenvalues of [[0, 1], [1, -1]]: (-1 +- sqrt 5) / 2, the positive one listed
    assert f"{(np.sqrt(5) - 1) / 2:.4g}" in msg


def test_given_l_is_checked() -> None:
    p = paper_plant("2")
    with pytest.raises(DesignError, match="given l is not stabilizing"):
        design_agent(p, DesignOptions(controller="output",
                                      l=GainSpec(method="given", value=np.array([[1.0], [0.0]]))))
    good = np.array([[-3.0], [-1.0]])  # A + l c = [[-3, 1], [-2, 0]]: s^2 + 3 s + 2
    d = design_agent(p, DesignOptions(controller="output", l=GainSpec(method="given", value=good)))
    np.testing.assert_array_equal(d.L, good)


def test_given_gain_shapes_all_reported() -> None:
    p = paper_plant("3")
    opts = DesignOptions(controller="output",
                         k=GainSpec(method="given", value=np.ones((3, 1))),
                         l=GainSpec(method="given", value=np.ones((1, 3))),
                         R=np.ones((2, 2)))
    with pytest.raises(ShapeError) as info:
        design_agent(p, opts)
    probs = info.value.problems
    assert len(probs) == 3
    text = str(info.value)
    assert "given k must have shape (1, 3)" in text
    assert "given l must have shape (3, 1)" in text
    assert "R must have shape (1, 1)" in text


def test_bad_options_all_reported() -> None:
    p = paper_plant("1")
    opts = DesignOptions(controller="static", k=GainSpec(method="place", poles=(-1,)),
                         static_lambda=0.5)
    with pytest.raises(DesignError) as info:
        design_agent(p, opts)
    assert len(info.value.problems) == 2
    with pytest.raises(DesignError, match="controller must be one of"):
        design_agent(p, DesignOptions(controller="magic"))
    with pytest.raises(DesignError, match="method of k"):
        design_agent(p, DesignOptions(k=GainSpec(method="hinf")))


def test_bad_lqr_weights() -> None:
    p = paper_plant("2")
    with pytest.raises(DesignError) as info:
        state_gain(p, GainSpec(q=-1.0, r=np.array([[0.0]])))
    assert len(info.value.problems) == 2


# --------------------------------------------------------------------------- P, R, c_hat, gamma, alpha


@pytest.mark.parametrize("i", ALL)
def test_lyapunov_and_constants(i: str) -> None:
    p = paper_plant(i)
    d = design_agent(p, DesignOptions(controller="output"))
    Acl = p.A + p.B @ d.K
    np.testing.assert_allclose(Acl.T @ d.P + d.P @ Acl, -np.eye(p.n), atol=1e-10)
    eig = np.linalg.eigvalsh(d.P)
    assert eig[0] > 0
    assert d.c_hat == pytest.approx(np.linalg.norm(p.C, 2) ** 2 / eig[0], rel=1e-12)
    assert d.alpha == pytest.approx(1 / (2 * eig[-1]), rel=1e-12)
    E = d.P @ (p.B @ d.R - d.X)
    assert d.gamma == pytest.approx(16 * d.c_hat * eig[-1] * np.linalg.norm(E) ** 2, rel=1e-10)
    assert d.gamma_of(0.5) == pytest.approx(d.gamma * 0.25)


@pytest.mark.parametrize("i", ALL)
def test_R_is_optimal(i: str) -> None:
    p = paper_plant(i)
    d = design_agent(p)
    f = lambda R: np.linalg.norm(d.P @ (p.B @ R - d.X))  # noqa: E731
    base = f(d.R)
    rng = np.random.default_rng(int(i))
    for scale in (1e-6, 1e-3, 1.0, 100.0):
        for _ in range(25):
            assert f(d.R + scale * rng.standard_normal(d.R.shape)) >= base - 1e-12


def test_R_optimal_mimo_both_norms() -> None:
    rng = np.random.default_rng(5)
    A = rng.standard_normal((4, 4))
    B = rng.standard_normal((4, 2))
    C = rng.standard_normal((2, 4))
    p = make_plant("m", A, B, C)
    d = design_agent(p)
    R0 = optimal_R(p, d.P, d.X)
    np.testing.assert_allclose(R0, d.R)
    for ord_ in ("fro", 2):
        f = lambda R: np.linalg.norm(d.P @ (p.B @ R - d.X), ord_)  # noqa: E731
        base = f(d.R)
        for _ in range(50):
            assert f(d.R + rng.standard_normal((2, 2))) >= base - 1e-12


def test_given_R_is_used() -> None:
    p = paper_plant("2")
    d = design_agent(p, DesignOptions(R=np.array([[0.0]])))
    np.testing.assert_array_equal(d.R, [[0.0]])
    d_opt = design_agent(p)
    assert d.gamma > d_opt.gamma


def test_design_arrays_read_only() -> None:
    d = design_agent(paper_plant("3"), DesignOptions(controller="output"))
    for name in ("X", "U", "K", "L", "R", "P"):
        with pytest.raises(ValueError):
            getattr(d, name)[0, 0] = 1.0


# --------------------------------------------------------------------------- the lemma's inequalities


@pytest.mark.parametrize("i", ALL)
def test_V_bounds_output_error(i: str) -> None:
    p = paper_plant(i)
    d = design_agent(p)
    rng = np.random.default_rng(10 + int(i))
    for _ in range(200):
        x = 3 * rng.standard_normal(p.n)
        z = 3 * rng.standard_normal()
        y = float((p.C @ x)[0])
        assert d.simulation_function(x, z) >= (y - z) ** 2 * (1 - 1e-12)


def _dV(p: Plant, d: Design, xbar: np.ndarray, v: float) -> float:
    Acl = p.A + p.B @ d.K
    E = (p.B @ d.R - d.X)[:, 0]
    return float(2 * d.c_hat * xbar @ d.P @ (Acl @ xbar + E * v))


@pytest.mark.parametrize("i", ALL)
@pytest.mark.parametrize("given_R", [False, True])
def test_dissipation_inequality(i: str, given_R: bool) -> None:
    """dV/dt < -alpha V whenever gamma(|v|) < V (lem:ab:integrator)."""
    p = paper_plant(i)
    opts = DesignOptions(R=np.array([[0.3]])) if given_R else DesignOptions()
    d = design_agent(p, opts)
    rng = np.random.default_rng(100 + int(i))
    checked = 0
    for _ in range(2000):
        xbar = rng.standard_normal(p.n) * 10 ** rng.uniform(-2, 2)
        v = rng.standard_normal() * 10 ** rng.uniform(-3, 1)
        V = d.simulation_function(xbar, 0.0)
        if d.gamma_of(v) < V:
            checked += 1
            assert _dV(p, d, xbar, v) < -d.alpha * V
    assert checked > 100


@pytest.mark.parametrize("decaying", [False, True])
def test_along_a_trajectory(decaying: bool) -> None:
    p = paper_plant("3")
    d = design_agent(p)
    Acl = p.A + p.B @ d.K
    E = (p.B @ d.R - d.X)[:, 0]
    v0 = 0.7
    vfun = (lambda t: v0 * np.exp(-0.5 * t)) if decaying else (lambda t: v0)
    sol = solve_ivp(lambda t, x: Acl @ x + E * vfun(t), (0.0, 30.0), [2.0, -1.0, 3.0],
                    rtol=1e-10, atol=1e-12, dense_output=True)
    assert sol.success
    ts = np.linspace(0, 30, 601)
    V0 = d.simulation_function(sol.sol(0.0), 0.0)
    gamma_sup = d.gamma_of(v0)
    for t in ts:
        xbar = sol.sol(t)
        V = d.simulation_function(xbar, 0.0)
        assert V >= float((p.C @ xbar)[0]) ** 2 * (1 - 1e-12)
        if d.gamma_of(vfun(t)) < V:
            assert _dV(p, d, xbar, vfun(t)) < -d.alpha * V
        # consequence of the lemma (comparison principle)
        assert V <= max(V0 * np.exp(-d.alpha * t), gamma_sup) * (1 + 1e-6) + 1e-12
    if decaying:
        assert abs(float((p.C @ sol.sol(30.0))[0])) < 1e-4


# --------------------------------------------------------------------------- thm:static-output


def _check_paper_certificate(p: Plant, d: Design) -> None:
    assert d.controller == "static" and d.nu is not None and d.P_static is not None
    P, nu = d.P_static, d.nu
    assert np.min(np.linalg.eigvalsh(P)) > 0
    np.testing.assert_allclose(p.B.T @ P, nu @ p.C, atol=1e-6 * max(1, np.linalg.norm(P)))
    M = p.A.T @ P + P @ p.A - 2 * P @ p.B @ p.B.T @ P
    assert np.max(np.linalg.eigvalsh((M + M.T) / 2)) < 0
    np.testing.assert_allclose(d.K, -2.0 * nu)  # default lambda_hat = 2
    assert d.K.shape == (p.m, p.m)
    assert hurwitz(p.A + p.B @ d.K @ p.C)
    Acl = p.A + p.B @ d.K @ p.C
    np.testing.assert_allclose(Acl.T @ d.P + d.P @ Acl, -np.eye(p.n), atol=1e-9)


def test_static_agent_1() -> None:
    p = paper_plant("1")
    d = design_agent(p, DesignOptions(controller="static"))
    _check_paper_certificate(p, d)
    assert d.nu[0, 0] > 0  # sign(c b) = +1


def test_static_corrected_agent_3_infeasible() -> None:
    with pytest.raises(DesignError) as info:
        design_agent(paper_plant("3"), DesignOptions(controller="static"))
    msg = str(info.value)
    assert "agent 3" in msg and "thm:static-output" in msg and "do not hold" in msg
    assert "1.732" in msg  # the imaginary-axis zeros are named


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_static_minimum_phase_third_order(sign: float) -> None:
    A, b, c = MP3
    p = make_plant("mp", A, sign * np.asarray(b, float), c)
    assert float((p.C @ p.B)[0, 0]) == pytest.approx(sign)
    assert np.max(np.linalg.eigvals(p.A).real) > 0  # open loop unstable
    d = design_agent(p, DesignOptions(controller="static", static_lambda=1.5))
    assert np.sign(d.nu[0, 0]) == sign
    np.testing.assert_allclose(d.K, -1.5 * d.nu)
    P = d.P_static
    np.testing.assert_allclose(p.B.T @ P, d.nu @ p.C, atol=1e-6 * np.linalg.norm(P))
    M = p.A.T @ P + P @ p.A - 2 * P @ p.B @ p.B.T @ P
    assert np.max(np.linalg.eigvalsh((M + M.T) / 2)) < 0
    assert hurwitz(p.A + p.B @ d.K @ p.C)


def test_static_non_minimum_phase_infeasible() -> None:
    # (s - 1)(s + 2) / ((s + 1)(s + 3)(s + 4)): relative degree one, zero at +1
    den = np.poly([-1.0, -3.0, -4.0])
    num = np.poly([1.0, -2.0])
    A, B, C, _ = signal.tf2ss(num, den)
    p = make_plant("nmp", A, B, C)
    with pytest.raises(DesignError, match="thm:static-output") as info:
        static_output_certificate(p)
    assert "[1]" in str(info.value)


def test_static_relative_degree_two_refused() -> None:
    with pytest.raises(DesignError, match="relative degree above one") as info:
        design_agent(paper_plant("2"), DesignOptions(controller="static"))
    assert "agent 2" in str(info.value)


def test_static_mimo() -> None:
    A = np.array([[1.0, 2.0], [0.0, -1.0]])
    p = make_plant("mimo", A, np.eye(2), np.array([[1.0, 0.5], [0.0, 1.0]]))
    d = design_agent(p, DesignOptions(controller="static"))
    _check_paper_certificate(p, d)


def test_static_given_k() -> None:
    p = paper_plant("1")
    d = design_agent(p, DesignOptions(controller="static", k=GainSpec(method="given", value=[[-4.0]])))
    assert d.K[0, 0] == -4.0 and d.nu is None
    with pytest.raises(DesignError, match="not stabilizing"):
        design_agent(p, DesignOptions(controller="static", k=GainSpec(method="given", value=[[-0.5]])))


# --------------------------------------------------------------------------- report


def test_report() -> None:
    p = paper_plant("3")
    d = design_agent(p, DesignOptions(controller="output"))
    text = design_report(p, d)
    for needle in ("agent 3", "ctr:output", "minimal", "no transmission zero at s = 0",
                   "X =", "U =", "k (", "l (", "R =", "closed-loop poles", "observer poles",
                   "c_hat", "gamma", "alpha", "1.732"):
        assert needle in text, needle
    text = design_report(paper_plant("1"), design_agent(paper_plant("1"),
                                                        DesignOptions(controller="static")))
    assert "thm:static-output" in text and "nu =" in text


def test_printed_gamma_without_c_hat_is_too_small() -> None:
    """Why gamma carries c_hat: the paper's printed 16 lambda_max ||P(bR - X)||^2 fails.

    With g' = gamma / c_hat (c_hat > 1 here) there are points with g' v^2 < V
    but dV/dt >= -alpha V, so the dissipation inequality needs the c_hat factor.
    """
    p = paper_plant("3")
    d = design_agent(p)
    assert d.c_hat > 1
    printed = d.gamma / d.c_hat
    rng = np.random.default_rng(0)
    violations = 0
    for _ in range(20000):
        xbar = rng.standard_normal(p.n)
        v = rng.standard_normal() * rng.uniform(0, 1)
        V = d.simulation_function(xbar, 0.0)
        if printed * v * v < V and _dV(p, d, xbar, v) >= -d.alpha * V:
            violations += 1
    assert violations > 0
