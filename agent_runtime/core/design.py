"""Local (per-agent) design of the lower level of the paper's two-level scheme.

Where each equation of the paper lives in this module:

* Lemma ``lem:ab:integrator`` -- the integrator abstraction ``z' = v, w = z``
  with the interface ``u = k (x - X z) + U z + R v``:

  - regulator equations ``A X + B U = 0, C X = I``: :func:`regulator_equations`;
  - ``A + B k`` Hurwitz: :func:`state_gain`;
  - Lyapunov matrix ``(A + B k)^T P + P (A + B k) = -I``, simulation function
    ``V = c_hat (x - X z)^T P (x - X z)`` with ``c_hat = ||C||^2 / lambda_min(P)``,
    ``alpha(s) = s / (2 lambda_max(P))`` and
    ``gamma(s) = 16 c_hat lambda_max(P) ||P (B R - X)||^2 s^2``:
    :func:`simulation_data` and :meth:`Design.simulation_function`.

* ``ctr:state`` -- ``u = k (x - X z) + U z + R v``: controller ``"state"``.
* ``ctr:output`` -- the same interface driven by an observer
  ``xi' = A xi + B u - l (y - C xi)`` with ``A + l C`` Hurwitz:
  controller ``"output"``, :func:`observer_gain`.
* Theorem ``thm:static-output`` -- ``u = k (y - z) + U z + R v`` with
  ``k = -lambda_hat nu`` where ``b^T P = nu c`` (eq:static:eq1) and
  ``A^T P + P A < 2 P b b^T P`` (eq:static:eq2): controller ``"static"``,
  :func:`static_output_certificate`.
* Remark ``rem:weighted`` changes only ``v`` (the upper level); nothing here.

Sign conventions (shared by the whole project):

* ``K`` (the paper's ``k``) is used as ``u = K (x - X z) + ...``: the
  closed loop is ``A + B K`` (**plus** sign).  python-control's ``lqr`` and
  ``place`` return ``K_c`` for ``u = -K_c x``; we negate.
* ``L`` (the paper's ``l``) enters the observer as ``- L (y - C xi)``: the
  error dynamics are ``A + L C`` (**plus** sign).
* For ``"static"``, ``K`` is m x m and the closed loop is ``A + B K C``.

On ``gamma``: the paper prints ``gamma(s) = 16 lambda_max(P) ||P(bR - X)||^2
s^2``, but the last line of its proof carries the factor ``c_hat``
(``... - 4 c ||P(bR - X)||^2 v^2``), and the dissipation inequality
``V > gamma(|v|)  =>  dV/dt < -alpha(V)`` needs it:
we use ``gamma(s) = g s^2`` with ``g = 16 c_hat lambda_max(P) ||P (B R - X)||_2^2``
(spectral norm; for SISO this is the Euclidean norm of a vector).

Imports: each library is imported by the function that needs it, so a design
process loads only what its agent's design uses (importing python-control
alone, which loads scipy.signal and matplotlib, costs more CPU than a whole
state-feedback design): ``scipy.linalg`` for the Lyapunov and Riccati
equations, python-control for pole placement (``place``), cvxpy for the
static certificate.  LQR is solved as python-control 0.10 solves it without
slycot: ``X = scipy.linalg.solve_continuous_are(A, B, Q, R)``,
``K_c = solve(R, B^T X)`` (the same calls, so the same bits; tested).
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np

from agent_runtime.core.control_law import CONTROLLERS, iss_gain, simulation_value
from agent_runtime.core.design_options import DesignOptions, GainSpec
from agent_runtime.core.errors import AssumptionError, DesignError, ShapeError, raise_if
from agent_runtime.core.plant import (AssumptionKind, Plant, assumption_problems, check_assumptions, regulator_matrix,
                                      require_assumptions, shape_problem, transfer_zeros)

__all__ = [
    "GainSpec",
    "DesignOptions",
    "Design",
    "StaticCertificate",
    "regulator_equations",
    "state_gain",
    "observer_gain",
    "optimal_R",
    "lyapunov_P",
    "simulation_data",
    "static_output_certificate",
    "design_agent",
    "design_report",
    "lqr_gain",
    "report_body",
    "report_header",
    "titled_report",
]

METHODS = ("lqr", "place", "given")


def _ro(a: Any) -> np.ndarray:
    out = np.array(a, dtype=np.result_type(np.asarray(a).dtype, np.float64), copy=True)
    out.flags.writeable = False
    return out


def _fmt_eigs(eigs: np.ndarray) -> str:
    parts = []
    for x in eigs:
        x = complex(x)
        if abs(x.imag) <= 1e-12 * max(1.0, abs(x)):
            parts.append(f"{x.real:.4g}")
        else:
            parts.append(f"{x.real:.4g}{x.imag:+.4g}j")
    return "[" + ", ".join(parts) + "]"


def _unstable(eigs: np.ndarray) -> np.ndarray:
    """Eigenvalues that are not in the open left half-plane (small margin)."""
    scale = max(1.0, float(np.max(np.abs(eigs)))) if eigs.size else 1.0
    return eigs[np.real(eigs) >= -1e-10 * scale]


# ---------------------------------------------------------------------------
# Options and result


@dataclass(frozen=True, eq=False)
class Design:
    """Everything one agent needs to run its interface (arrays are read-only).

    * ``X`` (n x m), ``U`` (m x m): solve ``A X + B U = 0, C X = I``.
    * ``K``: m x n for ``"state"``/``"output"`` (``A + B K`` Hurwitz, used as
      ``u = K (x - X z) + U z + R v``, with ``x`` replaced by the observer
      state ``xi`` for ``"output"``); m x m for ``"static"``
      (``u = K (y - z) + U z + R v``, ``A + B K C`` Hurwitz).
    * ``L``: n x m with ``A + L C`` Hurwitz (observer
      ``xi' = A xi + B u - L (y - C xi)``), only for ``"output"``, else None.
    * ``R``: m x m.
    * ``P``: ``Acl^T P + P Acl = -I`` with ``Acl = A + B K`` (or ``A + B K C``).
    * ``c_hat = ||C||_2^2 / lambda_min(P)``, ``alpha = 1 / (2 lambda_max(P))``,
      ``gamma = 16 c_hat lambda_max(P) ||P (B R - X)||_2^2`` (coefficients of
      ``alpha(s) = alpha s`` and ``gamma(s) = gamma s^2``).
    * ``closed_loop_poles``: eigenvalues of ``Acl``; ``observer_poles``:
      eigenvalues of ``A + L C`` or None.
    * ``nu`` (m x m; the paper's scalar ``nu`` is ``nu[0, 0]``),
      ``lmi_kappa`` and ``P_static`` (the paper's ``P_i`` of
      eq:static:eq1/eq2): only for ``"static"`` designed by the certificate,
      else None.
    """

    controller: str
    X: np.ndarray
    U: np.ndarray
    K: np.ndarray
    L: np.ndarray | None
    R: np.ndarray
    P: np.ndarray
    c_hat: float
    gamma: float
    alpha: float
    closed_loop_poles: np.ndarray
    observer_poles: np.ndarray | None
    nu: np.ndarray | None = None
    lmi_kappa: float | None = None
    P_static: np.ndarray | None = None

    def __post_init__(self) -> None:
        for name in ("X", "U", "K", "L", "R", "P", "closed_loop_poles",
                     "observer_poles", "nu", "P_static"):
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, _ro(value))

    def simulation_function(self, x: Any, z: Any) -> float:
        """``V(x, z) = c_hat (x - X z)^T P (x - X z)`` (lem:ab:integrator; ``control_law.simulation_value``).

        ``x``: the plant state (n,), ``z``: the abstraction state (scalar or (m,)).
        ``V >= |y - z|^2`` with ``y = C x``.
        """
        return simulation_value(self.c_hat, self.P, self.X, np.asarray(x, dtype=float).reshape(-1),
                                np.asarray(z, dtype=float).reshape(-1))

    def gamma_of(self, v: Any) -> float:
        """``gamma(|v|) = gamma |v|^2`` (Euclidean norm of v; ``control_law.iss_gain``)."""
        return iss_gain(self.gamma, np.asarray(v, dtype=float).reshape(-1))


@dataclass(frozen=True, eq=False)
class StaticCertificate:
    """The paper's certificate for thm:static-output, verified numerically.

    ``P`` (n x n, > 0) and ``nu`` (m x m) satisfy ``B^T P = nu C``
    (eq:static:eq1) and ``A^T P + P A < 2 P B B^T P`` (eq:static:eq2);
    ``K = -lambda_hat nu`` makes ``A + B K C`` Hurwitz.  ``kappa`` is the
    scalar of the LMI actually solved (see :func:`static_output_certificate`);
    ``eq1_residual`` is ``||B^T P - nu C||_2`` and ``eq2_max_eig`` the largest
    eigenvalue of ``A^T P + P A - 2 P B B^T P`` (negative).
    """

    P: np.ndarray
    nu: np.ndarray
    kappa: float
    K: np.ndarray
    eq1_residual: float
    eq2_max_eig: float
    solver: str


# ---------------------------------------------------------------------------
# lem:ab:integrator -- regulator equations


def _zero_at_origin(plant: Plant) -> list[str]:
    """The plant's zero-at-the-origin problem, if any (chosen by kind, not by wording)."""
    return [p.text for p in assumption_problems(plant) if p.kind is AssumptionKind.ZERO_AT_ORIGIN]


def regulator_equations(plant: Plant) -> tuple[np.ndarray, np.ndarray]:
    """Solve ``A X + B U = 0, C X = I`` (lem:ab:integrator).

    One linear solve of ``[[A, B], [C, 0]] [X; U] = [0; I]``.  Returns
    ``X`` (n x m) and ``U`` (m x m).  Raises
    :class:`~agent_runtime.core.errors.AssumptionError` (via
    :func:`~agent_runtime.core.plant.require_assumptions`) if the plant has a zero
    at the origin, and :class:`DesignError` if the residual is not tiny.
    """
    n, m = plant.n, plant.m
    M0 = regulator_matrix(plant)
    rhs = np.vstack([np.zeros((n, m)), np.eye(m)])
    try:
        sol = np.linalg.solve(M0, rhs)
    except np.linalg.LinAlgError:
        zero_problems = _zero_at_origin(plant)
        raise_if(zero_problems or [f"{plant.label}: [[A, B], [C, 0]] is singular; the "
                                   "regulator equations A X + B U = 0, C X = I have no solution"],
                 AssumptionError)
        raise  # pragma: no cover
    X, U = sol[:n], sol[n:]
    scale = max(1.0, float(np.linalg.norm(M0, 2))) * max(1.0, float(np.linalg.norm(sol, 2)))
    res = max(float(np.linalg.norm(plant.A @ X + plant.B @ U, 2)),
              float(np.linalg.norm(plant.C @ X - np.eye(m), 2)))
    if not np.isfinite(res) or res > 1e-9 * scale:
        zero_problems = _zero_at_origin(plant)
        raise_if(zero_problems, AssumptionError)
        raise DesignError(f"{plant.label}: the regulator equations A X + B U = 0, C X = I "
                          f"were solved with residual {res:.3g} (too large: the matrix "
                          "[[A, B], [C, 0]] is ill-conditioned)")
    return X, U


# ---------------------------------------------------------------------------
# Gains


def _weight(who: str, label: str, value: Any, size: int, definite: bool) -> tuple[np.ndarray | None, list[str]]:
    """A weight matrix from None / a positive scalar / a (size x size) matrix."""
    if value is None:
        return np.eye(size), []
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0:
        if not np.isfinite(arr) or arr <= 0:
            return None, [f"{who}: {label} must be a positive number, found {float(arr):g}"]
        return float(arr) * np.eye(size), []
    p = shape_problem(who, label, arr, (size, size))
    if p:
        return None, [p]
    if not np.all(np.isfinite(arr)):
        return None, [f"{who}: {label} must be finite"]
    if not np.allclose(arr, arr.T, rtol=1e-10, atol=1e-12):
        return None, [f"{who}: {label} must be symmetric"]
    low = float(np.min(np.linalg.eigvalsh((arr + arr.T) / 2)))
    if (definite and low <= 0) or (not definite and low < -1e-12 * max(1.0, float(np.abs(arr).max()))):
        kind = "positive definite" if definite else "positive semidefinite"
        return None, [f"{who}: {label} must be {kind}, found smallest eigenvalue {low:.3g}"]
    return (arr + arr.T) / 2, []


def lqr_gain(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """The LQR gain ``K_c`` of ``u = -K_c x`` (python-control's convention): ``K_c = R^-1 B^T X``.

    ``X`` is the stabilizing solution of ``A^T X + X A - X B R^-1 B^T X + Q = 0``.
    These are the calls python-control 0.10's ``lqr`` makes without slycot
    (``care(..., method='scipy')``), so the gain is the same to the bit.
    """
    import scipy.linalg as sla

    A, B, Q, R = (np.array(M, ndmin=2, dtype=float) for M in (A, B, Q, R))
    X = sla.solve_continuous_are(A, B, Q, R)
    return np.linalg.solve(R, B.T @ X)


def _stabilizing_gain(who: str, gain: str, closed: str, A: np.ndarray, B: np.ndarray,
                      spec: GainSpec) -> np.ndarray:
    """``K`` (B.cols x A.rows) with ``A + B K`` Hurwitz by LQR or pole placement."""
    n, m = A.shape[0], B.shape[1]
    if spec.method == "lqr":
        Q, p1 = _weight(who, f"the LQR state weight q of {gain}", spec.q, n, definite=False)
        Rw, p2 = _weight(who, f"the LQR input weight r of {gain}", spec.r, m, definite=True)
        raise_if(p1 + p2, DesignError)
        try:
            Kc = lqr_gain(A, B, Q, Rw)
        except Exception as exc:  # scipy raises ValueError / LinAlgError
            raise DesignError(f"{who}: LQR for {gain} failed ({exc}); with this q the "
                              "weighted pair may not be detectable") from exc
        K = -Kc
    elif spec.method == "place":
        poles = np.asarray(spec.poles if spec.poles is not None else [], dtype=complex).reshape(-1)
        problems = []
        if poles.size != n:
            problems.append(f"{who}: pole placement for {gain} needs n = {n} poles, "
                            f"found {poles.size}")
        if poles.size and _unstable(poles).size:
            problems.append(f"{who}: the poles asked for {gain} must have negative real parts, "
                            f"found {_fmt_eigs(_unstable(poles))}")
        if poles.size and not np.allclose(np.sort_complex(poles), np.sort_complex(poles.conj()),
                                          rtol=1e-9, atol=1e-12):
            problems.append(f"{who}: the poles asked for {gain} must be closed under complex "
                            f"conjugation, found {_fmt_eigs(poles)}")
        raise_if(problems, DesignError)
        import control  # slow to import (scipy.signal, matplotlib): only for pole placement

        try:
            Kc = control.place(A, B, poles)
        except Exception as exc:
            raise DesignError(f"{who}: pole placement for {gain} at {_fmt_eigs(poles)} "
                              f"failed ({exc})") from exc
        K = -np.asarray(Kc, dtype=float)
    else:  # pragma: no cover - validated before
        raise DesignError(f"{who}: unknown method {spec.method!r} for {gain}")
    eigs = np.linalg.eigvals(A + B @ K)
    bad = _unstable(eigs)
    if bad.size:
        raise DesignError(f"{who}: the {spec.method} design of {gain} does not make {closed} "
                          f"Hurwitz: eigenvalues not safely in the open left half-plane "
                          f"(real part >= -1e-10 x max(1, |eig|)) {_fmt_eigs(bad)}; "
                          "the plant may be badly scaled")
    return K


def _check_given(who: str, gain: str, closed: str, Acl: np.ndarray) -> None:
    eigs = np.linalg.eigvals(Acl)
    bad = _unstable(eigs)
    if bad.size:
        raise DesignError(f"{who}: the given {gain} is not stabilizing: {closed} has "
                          f"eigenvalues with nonnegative real part {_fmt_eigs(bad)} "
                          f"(all eigenvalues {_fmt_eigs(eigs)})")


def state_gain(plant: Plant, spec: GainSpec = GainSpec()) -> np.ndarray:
    """``k`` (m x n) with ``A + B k`` Hurwitz (lem:ab:integrator, ctr:state).

    Convention ``u = k x``: python-control's ``u = -K x`` gain is negated.
    """
    who = plant.label
    if spec.method == "given":
        K = np.asarray(spec.value, dtype=float)
        raise_if([p for p in [shape_problem(who, "the given k", K, (plant.m, plant.n))] if p],
                 ShapeError)
        _check_given(who, "k", "A + B k", plant.A + plant.B @ K)
        return K
    return _stabilizing_gain(who, "k", "A + B k", plant.A, plant.B, spec)


def observer_gain(plant: Plant, spec: GainSpec = GainSpec()) -> np.ndarray:
    """``l`` (n x m) with ``A + l C`` Hurwitz (ctr:output), by duality.

    The gain is designed as ``k_d`` on ``(A^T, C^T)`` with ``A^T + C^T k_d``
    Hurwitz and ``l = k_d^T``.
    """
    who = plant.label
    if spec.method == "given":
        L = np.asarray(spec.value, dtype=float)
        raise_if([p for p in [shape_problem(who, "the given l", L, (plant.n, plant.m))] if p],
                 ShapeError)
        _check_given(who, "l", "A + l C", plant.A + L @ plant.C)
        return L
    Kd = _stabilizing_gain(who, "l", "A + l C", plant.A.T, plant.C.T, spec)
    return Kd.T


def lyapunov_P(Acl: np.ndarray) -> np.ndarray:
    """The P > 0 of ``Acl^T P + P Acl = -I`` (lem:ab:integrator); Acl Hurwitz."""
    import scipy.linalg as sla

    n = Acl.shape[0]
    P = sla.solve_continuous_lyapunov(Acl.T, -np.eye(n))
    return (P + P.T) / 2


def optimal_R(plant: Plant, P: np.ndarray, X: np.ndarray) -> np.ndarray:
    """The R minimizing ``||P (B R - X)||`` (least squares ``(P B) R ~ P X``).

    P depends only on the gain k, so this R makes the lemma's ``gamma`` as
    small as this k allows: the least-squares residual ``(I - Pi) P X``
    (``Pi`` the projector on range(P B)) is the smallest both in Frobenius and
    in spectral norm, since for any R, ``E(R)^T E(R) = E(R*)^T E(R*) +
    (P B (R - R*))^T (P B (R - R*))``.
    """
    R, *_ = np.linalg.lstsq(P @ plant.B, P @ X, rcond=None)
    return R


def simulation_data(plant: Plant, P: np.ndarray, X: np.ndarray, R: np.ndarray) -> tuple[float, float, float]:
    """``(c_hat, gamma, alpha)`` of the lemma's simulation function (lem:ab:integrator).

    ``c_hat = ||C||_2^2 / lambda_min(P)`` (the lemma allows >=; equality here),
    ``alpha = 1 / (2 lambda_max(P))``,
    ``gamma = 16 c_hat lambda_max(P) ||P (B R - X)||_2^2``.
    """
    eig = np.linalg.eigvalsh(P)
    lmin, lmax = float(eig[0]), float(eig[-1])
    c_hat = float(np.linalg.norm(plant.C, 2) ** 2 / lmin)
    E = P @ (plant.B @ R - X)
    gamma = float(16.0 * c_hat * lmax * np.linalg.norm(E, 2) ** 2)
    alpha = 1.0 / (2.0 * lmax)
    return c_hat, gamma, alpha


# ---------------------------------------------------------------------------
# thm:static-output


def static_output_certificate(plant: Plant, static_lambda: float = DesignOptions.static_lambda) -> StaticCertificate:
    """Decide the conditions of thm:static-output by an SDP and build ``k``.

    The paper asks for ``P > 0`` and ``nu != 0`` with ``b^T P = nu c``
    (eq:static:eq1) and ``A^T P + P A < 2 P b b^T P`` (eq:static:eq2).  For a
    square MIMO plant the same reads ``B^T P = N C`` with N m x m.  Since
    ``2 P B B^T P = 2 C^T N^T N C``, the conditions are homogeneous: if
    ``(P, N)`` works so does ``(s P, s N)`` with the right side scaled by ``s``.
    We therefore solve the LMI (convex; N free, normalized by a unit margin)::

        P >= I,   P B = C^T N^T,   A^T P + P A - kappa C^T C <= -I,
        minimize trace(P) + |kappa|

    and set ``s = max(kappa, 1) / (2 sigma_min(N)^2)``, ``P_paper = s P``,
    ``nu = s N``.  Then ``2 nu^T nu = 2 s^2 N^T N >= s kappa I`` and
    ``A^T P_paper + P_paper A <= s (kappa C^T C - I) < 2 C^T nu^T nu C
    = 2 P_paper B B^T P_paper``, which is eq:static:eq2 with margin ``s I``.
    (For SISO with N = sign(c b) this is the notes' ``s = kappa / 2``.)
    ``N`` is automatically nonsingular because ``N C B = B^T P B > 0``, which
    also shows that ``C B`` must be nonsingular (relative degree one).
    Finally ``k = -lambda_hat nu`` gives
    ``(A + B k C)^T P + P (A + B k C) = A^T P + P A - 2 lambda_hat P B B^T P < 0``.

    Everything is verified numerically before returning.  Raises
    :class:`DesignError` if ``C B`` is singular, if ``static_lambda <= 1`` or
    if the LMI is infeasible (e.g. a zero in the closed right half-plane).
    Uses Clarabel, falling back to SCS.
    """
    import cvxpy as cp  # slow to import: only here

    who = plant.label
    A, B, C, n, m = plant.A, plant.B, plant.C, plant.n, plant.m
    if not (np.isfinite(static_lambda) and static_lambda > 1):
        raise DesignError(f"{who}: static_lambda (the paper's lambda_hat) must be > 1, "
                          f"found {static_lambda}")
    CB = C @ B
    sv = np.linalg.svd(CB, compute_uv=False)
    if sv[-1] <= 1e-9 * max(1.0, float(np.linalg.norm(C, 2) * np.linalg.norm(B, 2))):
        what = f"c b = {float(CB[0, 0]):.3g}" if m == 1 else f"C B is singular (smallest singular value {sv[-1]:.3g})"
        raise DesignError(f"{who}: static output feedback (thm:static-output) needs relative "
                          f"degree one (C B nonsingular), found {what}: relative degree above "
                          "one; b^T P = nu c cannot hold with P > 0. Use controller 'output'")

    Pv = cp.Variable((n, n), symmetric=True)
    Nv = cp.Variable((m, m))
    kv = cp.Variable()
    lyap = A.T @ Pv + Pv @ A - kv * (C.T @ C)
    constraints = [
        Pv >> np.eye(n),
        Pv @ B == C.T @ Nv.T,
        (lyap + lyap.T) / 2 << -np.eye(n),
    ]
    problem = cp.Problem(cp.Minimize(cp.trace(Pv) + cp.abs(kv)), constraints)

    def infeasible(reason: str) -> DesignError:
        zeros = transfer_zeros(plant)
        closed_rhp = zeros[np.real(zeros) >= -1e-9 * np.maximum(1.0, np.abs(zeros))]
        if closed_rhp.size:
            hint = (f"; invariant zeros in the closed right half-plane or on the imaginary "
                    f"axis: {_fmt_eigs(closed_rhp)}")
        else:
            hint = ("; no zero in the closed right half-plane was found"
                    + (" (for MIMO the condition B^T P = N C is restrictive)" if m > 1 else ""))
        return DesignError(
            f"{who}: the conditions of thm:static-output do not hold: there is no P > 0, nu "
            f"with b^T P = nu c and A^T P + P A < 2 P b b^T P ({reason}){hint}. "
            "Static output feedback u = k (y - z) + ... cannot stabilize this plant; "
            "use controller 'output'")

    # Clarabel first; SCS when Clarabel fails, is inaccurate, or its point does not verify.
    # An accurate "infeasible" is final.  Solver warnings are silenced: every
    # returned point is verified below on the paper's own inequalities.
    outcomes: list[str] = []
    for solver in ("CLARABEL", "SCS"):
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                problem.solve(solver=solver)
        except (cp.error.SolverError, ValueError, ArithmeticError) as exc:
            outcomes.append(f"{solver} failed: {exc}")
            continue
        status = str(problem.status)
        if status in ("optimal", "optimal_inaccurate") and Pv.value is not None:
            cert, failures = _verify_static(A, B, C, Pv.value, Nv.value, kv.value,
                                            static_lambda, solver)
            if cert is not None:
                return cert
            outcomes.append(f"{solver} status {status!r}, but its point did not verify: "
                            + "; ".join(failures))
            continue
        outcomes.append(f"{solver} status {status!r}")
        if status == "infeasible":
            break
    raise infeasible("LMI: " + "; ".join(outcomes))


def _verify_static(A: np.ndarray, B: np.ndarray, C: np.ndarray, P0: np.ndarray, N0: Any,
                   kappa: Any, static_lambda: float, solver: str
                   ) -> tuple[StaticCertificate | None, list[str]]:
    """Scale the LMI point to the paper's (P, nu) and check eq:static:eq1/eq2 numerically."""
    m = B.shape[1]
    P0 = (np.asarray(P0, dtype=float) + np.asarray(P0, dtype=float).T) / 2
    N0 = np.asarray(N0, dtype=float).reshape(m, m)
    kappa = float(kappa)
    smin = float(np.linalg.svd(N0, compute_uv=False)[-1])
    if not smin > 1e-12:
        return None, [f"N is singular (smallest singular value {smin:.3g})"]
    s = max(kappa, 1.0) / (2.0 * smin ** 2)
    P = s * P0
    nu = s * N0
    K = -static_lambda * nu
    eq1 = float(np.linalg.norm(B.T @ P - nu @ C, 2))
    eq1_tol = 1e-6 * max(1.0, float(np.linalg.norm(P, 2) * np.linalg.norm(B, 2)))
    M2 = A.T @ P + P @ A - 2.0 * P @ B @ B.T @ P
    eq2 = float(np.max(np.linalg.eigvalsh((M2 + M2.T) / 2)))
    pmin = float(np.min(np.linalg.eigvalsh(P)))
    cl = np.linalg.eigvals(A + B @ K @ C)
    failures = []
    if not eq1 <= eq1_tol:
        failures.append(f"b^T P = nu c holds only to {eq1:.3g}")
    if not eq2 < 0:
        failures.append(f"A^T P + P A - 2 P b b^T P has eigenvalue {eq2:.3g} >= 0")
    if not pmin > 0:
        failures.append(f"P has eigenvalue {pmin:.3g} <= 0")
    if _unstable(cl).size:
        failures.append(f"A + b k c has eigenvalues {_fmt_eigs(_unstable(cl))}")
    if failures:
        return None, failures
    return StaticCertificate(P=_ro(P), nu=_ro(nu), kappa=kappa, K=_ro(K),
                             eq1_residual=eq1, eq2_max_eig=eq2, solver=solver), []


# ---------------------------------------------------------------------------
# Whole design


def _validate(plant: Plant, options: DesignOptions) -> None:
    who = plant.label
    n, m = plant.n, plant.m
    design_problems: list[str] = []
    shape_problems: list[str] = []
    ctl = options.controller
    if ctl not in CONTROLLERS:
        design_problems.append(f"{who}: controller must be one of {CONTROLLERS}, found {ctl!r}")
    specs = [("k", options.k)] + ([("l", options.l)] if ctl == "output" else [])
    for gain, spec in specs:
        if spec.method not in METHODS:
            design_problems.append(f"{who}: the method of {gain} must be one of {METHODS}, "
                                   f"found {spec.method!r}")
            continue
        if ctl == "static" and gain == "k" and spec.method == "place":
            design_problems.append(f"{who}: static output feedback cannot place poles; use "
                                   "method 'lqr' (the thm:static-output certificate) or 'given'")
        if spec.method == "place" and spec.poles is None:
            design_problems.append(f"{who}: method 'place' for {gain} needs poles (n = {n} values)")
        if spec.method == "given":
            if spec.value is None:
                design_problems.append(f"{who}: method 'given' for {gain} needs a value")
                continue
            try:
                val = np.atleast_2d(np.asarray(spec.value, dtype=float))
            except (TypeError, ValueError):
                shape_problems.append(f"{who}: the given {gain} could not be read as a real matrix")
                continue
            expected = (m, m) if (ctl == "static") else ((m, n) if gain == "k" else (n, m))
            p = shape_problem(who, f"the given {gain}", val, expected)
            if p:
                shape_problems.append(p)
            elif not np.all(np.isfinite(val)):
                shape_problems.append(f"{who}: the given {gain} must be finite")
    if ctl == "static" and not (np.isfinite(options.static_lambda) and options.static_lambda > 1):
        design_problems.append(f"{who}: static_lambda (the paper's lambda_hat) must be > 1, "
                               f"found {options.static_lambda}")
    if options.R is not None:
        try:
            Rm = np.atleast_2d(np.asarray(options.R, dtype=float))
            p = shape_problem(who, "R", Rm, (m, m))
            if p:
                shape_problems.append(p)
            elif not np.all(np.isfinite(Rm)):
                shape_problems.append(f"{who}: R must be finite")
        except (TypeError, ValueError):
            shape_problems.append(f"{who}: R could not be read as a real matrix")
    problems = design_problems + shape_problems
    raise_if(problems, DesignError if design_problems else ShapeError,
             f"{who}: unusable design options")


def design_agent(plant: Plant, options: DesignOptions = DesignOptions()) -> Design:
    """Design one agent's interface: X, U, k (and l), R, and the lemma's data.

    Checks the paper's assumptions first (AssumptionError), then the options
    (ShapeError/DesignError), then designs:

    * ``"state"`` (ctr:state) and ``"output"`` (ctr:output): k with
      ``A + B k`` Hurwitz; for ``"output"`` also l with ``A + l C`` Hurwitz;
    * ``"static"`` (thm:static-output): ``k = -lambda_hat nu`` from
      :func:`static_output_certificate`, or a given m x m k with
      ``A + B k C`` Hurwitz (then nu, lmi_kappa, P_static are None).
    """
    require_assumptions(plant)
    _validate(plant, options)
    A, B, C = plant.A, plant.B, plant.C
    X, U = regulator_equations(plant)
    nu = kappa = P_static = None
    L = observer = None
    if options.controller == "static":
        if options.k.method == "given":
            K = np.atleast_2d(np.asarray(options.k.value, dtype=float))
            _check_given(plant.label, "static k", "A + B k C", A + B @ K @ C)
        else:
            cert = static_output_certificate(plant, options.static_lambda)
            K, nu, kappa, P_static = cert.K, cert.nu, cert.kappa, cert.P
        Acl = A + B @ K @ C
    else:
        if options.k.method == "given":
            spec = GainSpec(method="given", value=np.atleast_2d(np.asarray(options.k.value, dtype=float)))
        else:
            spec = options.k
        K = state_gain(plant, spec)
        Acl = A + B @ K
        if options.controller == "output":
            lspec = options.l
            if lspec.method == "given":
                lspec = GainSpec(method="given", value=np.atleast_2d(np.asarray(lspec.value, dtype=float)))
            L = observer_gain(plant, lspec)
            observer = np.linalg.eigvals(A + L @ C)
    P = lyapunov_P(Acl)
    if options.R is None:
        R = optimal_R(plant, P, X)
    else:
        R = np.atleast_2d(np.asarray(options.R, dtype=float))
    c_hat, gamma, alpha = simulation_data(plant, P, X, R)
    return Design(controller=options.controller, X=X, U=U, K=K, L=L, R=R, P=P,
                  c_hat=c_hat, gamma=gamma, alpha=alpha,
                  closed_loop_poles=np.linalg.eigvals(Acl), observer_poles=observer,
                  nu=nu, lmi_kappa=kappa, P_static=P_static)


# ---------------------------------------------------------------------------
# Report


def _mat(prefix: str, M: np.ndarray | None, suffix: str = "") -> str:
    """``prefix`` followed by the matrix, continuation lines aligned under it."""
    text = np.array2string(np.asarray(M), precision=4, suppress_small=True,
                           max_line_width=100)
    return prefix + text.replace("\n", "\n" + " " * len(prefix)) + suffix


_TITLES = {"state": "state feedback (ctr:state)", "output": "observer-based output feedback (ctr:output)",
           "static": "static output feedback (thm:static-output)"}


def report_header(label: str, controller: str) -> str:
    """The first line of :func:`design_report`: the only line that names the agent."""
    return f"{label}: {_TITLES.get(controller, controller)}"


def titled_report(label: str, controller: str, body: str) -> str:
    """A design report for agent ``label``: its header, then ``body`` (:func:`report_body`).

    The body is computed from the matrices alone (a successful design has no
    failed check to name the agent), so agents with the same plant and design
    options share it, each under its own header (``agent/design_cache.py``).
    """
    return report_header(label, controller) + "\n" + body


def design_report(plant: Plant, design: Design) -> str:
    """A readable multi-line report of one agent's checks and design."""
    return titled_report(plant.label, design.controller, report_body(plant, design))


def report_body(plant: Plant, design: Design) -> str:
    """The report's lines after its header: the checks and the design, which name no agent."""
    A, B, C = plant.A, plant.B, plant.C
    zeros = transfer_zeros(plant)
    problems = check_assumptions(plant)
    M0 = regulator_matrix(plant)
    s0 = np.linalg.svd(M0, compute_uv=False)
    res = max(float(np.linalg.norm(A @ design.X + B @ design.U)),
              float(np.linalg.norm(C @ design.X - np.eye(plant.m))))
    lines = [
        f"  plant: n = {plant.n}, m = {plant.m}",
        "  checks: " + ("minimal (controllable and observable), no transmission zero at s = 0"
                        if not problems else "FAILED: " + "; ".join(problems)),
        f"  invariant zeros: {_fmt_eigs(zeros) if zeros.size else 'none'}",
        f"  [[A, B], [C, 0]]: smallest singular value {s0[-1]:.4g}, condition {s0[0] / s0[-1]:.4g}",
        f"  regulator equations A X + B U = 0, C X = I: residual {res:.2g}",
        _mat("    X = ", design.X),
        _mat("    U = ", design.U),
    ]
    if design.controller == "static":
        lines.append(_mat("    k (u = k (y - z) + U z + R v) = ", design.K))
        lines.append(f"    closed-loop poles eig(A + B k C) = {_fmt_eigs(design.closed_loop_poles)}")
        if design.nu is not None:
            lines.append(_mat("    nu = ", design.nu, f", LMI kappa = {design.lmi_kappa:.4g}"))
            lines.append(_mat("    P (b^T P = nu c) = ", design.P_static))
    else:
        lines.append(_mat("    k (u = k (x - X z) + U z + R v) = ", design.K))
        lines.append(f"    closed-loop poles eig(A + B k) = {_fmt_eigs(design.closed_loop_poles)}")
    if design.L is not None:
        lines.append(_mat("    l (xi' = A xi + B u - l (y - C xi)) = ", design.L))
        lines.append(f"    observer poles eig(A + l C) = {_fmt_eigs(design.observer_poles)}")
    E = design.P @ (B @ design.R - design.X)
    lines += [
        _mat("    R = ", design.R, f"   (||P (B R - X)|| = {np.linalg.norm(E, 2):.4g})"),
        f"  simulation function V = c_hat (x - X z)^T P (x - X z): eig(P) = "
        f"{_fmt_eigs(np.linalg.eigvalsh(design.P))}",
        f"    c_hat = {design.c_hat:.4g}, gamma(s) = {design.gamma:.4g} s^2, "
        f"alpha(s) = {design.alpha:.4g} s",
    ]
    return "\n".join(lines)
