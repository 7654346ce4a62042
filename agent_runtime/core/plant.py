"""One agent's plant, equation ``sys:agent`` of the paper, and its assumptions.

``sys:agent``::

    x_i' = A_i x_i + b_i u_i,     y_i = c_i x_i

with ``x_i`` in R^n and ``u_i``, ``y_i`` in R^m.  The paper takes m = 1 (SISO)
and says the argument extends to MIMO; here any *square* plant is accepted
(as many inputs as outputs, which the regulator equations ``C X = I`` need).

The paper assumes (section "Problem Statement", used by Lemma
``lem:ab:integrator``):

* ``(C, A, B)`` is minimal, i.e. controllable and observable;
* the plant has no transmission zero at the origin, i.e. the Rosenbrock
  matrix at s = 0, ``[[A, B], [C, 0]]``, is nonsingular.  That is exactly the
  condition for the regulator equations ``A X + B U = 0, C X = I`` to have a
  (unique) solution.

The paper's printed agent 3 (``c3 = [0, 1, 0]``) breaks the second
assumption: its transfer function is s^2 / (s^3 - s^2 + s - 3).
:func:`check_assumptions` reports it.  :func:`assumption_problems` gives the
same problems typed (:class:`AssumptionKind`), so that callers choose among
them by kind, never by the wording of a message.

Coercion done by :func:`make_plant` (the paper writes ``A1 = 1`` and
``b2 = col(0, 1)``):

* a scalar becomes a 1 x 1 matrix (for A, B and C);
* a flat list / 1-D array for **B** is a *column* (n x 1): ``[0, 1]`` means
  ``col(0, 1)``;
* a flat list / 1-D array for **C** is a *row* (1 x n): ``[1, 0]`` means
  ``[1, 0]`` as printed;
* a flat list for **A** is accepted only with one entry (1 x 1).

Every message names the agent: ``"agent <name>"`` (if the name already starts
with "agent" it is used as is).

This module imports only numpy (scipy.linalg lazily, for the zeros).
"""
from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Any

import numpy as np

from agent_runtime.core.errors import AssumptionError, ShapeError, raise_if

__all__ = [
    "Plant",
    "make_plant",
    "agent_label",
    "AssumptionKind",
    "AssumptionProblem",
    "assumption_problems",
    "check_assumptions",
    "require_assumptions",
    "regulator_matrix",
    "transfer_zeros",
    "shape_problem",
]

#: Default relative tolerance of the rank decisions (fraction of the largest
#: singular value of the matrix under test).
DEFAULT_TOL = 1e-9


def agent_label(name: str) -> str:
    """How messages name an agent: ``"agent 3"`` for name ``"3"``."""
    name = str(name)
    return name if name.lower().startswith("agent") else f"agent {name}"


def _frozen(a: np.ndarray) -> np.ndarray:
    out = np.array(a, dtype=np.float64, copy=True)
    out.flags.writeable = False
    return out


@dataclass(frozen=True)
class Plant:
    """A square linear plant ``x' = A x + B u, y = C x`` (``sys:agent``).

    Build it with :func:`make_plant`, which checks shapes and finiteness.
    The arrays are read-only float64 copies.
    """

    name: str
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray

    def __post_init__(self) -> None:
        # Store read-only float64 copies even when constructed directly.
        for field in ("A", "B", "C"):
            object.__setattr__(self, field, _frozen(getattr(self, field)))

    @property
    def n(self) -> int:
        """State dimension."""
        return int(self.A.shape[0])

    @property
    def m(self) -> int:
        """Number of inputs (= number of outputs)."""
        return int(self.B.shape[1])

    @property
    def label(self) -> str:
        """``"agent <name>"``, as used in messages."""
        return agent_label(self.name)


# ---------------------------------------------------------------------------
# Construction and shape checks


def _as_matrix(who: str, what: str, value: Any, flat: str) -> tuple[np.ndarray | None, str | None]:
    """Coerce ``value`` to a 2-D float array; ``flat`` is how a 1-D input is read.

    ``flat`` is ``"column"``, ``"row"`` or ``"scalar-only"``.
    Returns ``(matrix, None)`` or ``(None, problem)``.
    """
    try:
        arr = np.asarray(value)
        if np.iscomplexobj(arr):
            if np.any(np.imag(arr) != 0):
                return None, f"{who}: {what} must be real, found complex entries"
            arr = np.real(arr)
        arr = arr.astype(np.float64)
    except (TypeError, ValueError) as exc:
        return None, f"{who}: {what} could not be read as a real matrix ({exc})"
    if arr.ndim == 0:
        arr = arr.reshape(1, 1)
    elif arr.ndim == 1:
        if flat == "column":
            arr = arr.reshape(-1, 1)
        elif flat == "row":
            arr = arr.reshape(1, -1)
        elif arr.size == 1:
            arr = arr.reshape(1, 1)
        else:
            return None, (f"{who}: {what} must be a square 2-D matrix, "
                          f"found a flat list of length {arr.size}")
    elif arr.ndim > 2:
        return None, f"{who}: {what} must be a 2-D matrix, found an array of shape {arr.shape}"
    return arr, None


def shape_problem(who: str, what: str, M: np.ndarray,
                   expected: tuple[int | str | None, ...], note: str = "") -> str | None:
    """Check ``M`` against ``expected``; return a problem string or None.

    An ``int`` entry must match exactly; a ``str`` entry (a symbol such as
    ``"m"``) or ``None`` accepts any size >= 1.  Used for every matrix shape
    check of the project (plant matrices, given gains).
    """
    ok = M.ndim == len(expected) and all(
        (s == e) if isinstance(e, int) else s >= 1 for s, e in zip(M.shape, expected)
    )
    if ok:
        return None
    shown = "(" + ", ".join("?" if e is None else str(e) for e in expected) + ")"
    extra = f" {note}" if note else ""
    return f"{who}: {what} must have shape {shown}{extra}, found {tuple(M.shape)}"


def _finite_problem(who: str, what: str, M: np.ndarray) -> str | None:
    bad = np.argwhere(~np.isfinite(M))
    if bad.size == 0:
        return None
    where = ", ".join(str(tuple(int(i) for i in idx)) for idx in bad[:5])
    more = f" and {len(bad) - 5} more" if len(bad) > 5 else ""
    return f"{who}: {what} must be finite, found NaN/inf at {where}{more}"


def make_plant(name: str, A: Any, B: Any, C: Any) -> Plant:
    """Build a :class:`Plant` from matrices, nested lists or scalars.

    Shapes required: A is n x n, B is n x m, C is m x n (as many outputs as
    inputs).  A flat B is a column, a flat C is a row, a scalar is 1 x 1.
    Every problem found (shape, finiteness, unreadable entries) is reported
    in one :class:`~agent_runtime.core.errors.ShapeError`.
    """
    who = agent_label(name)
    problems: list[str] = []
    mats: dict[str, np.ndarray | None] = {}
    for what, value, flat in (("A", A, "scalar-only"), ("B", B, "column"), ("C", C, "row")):
        mat, problem = _as_matrix(who, what, value, flat)
        mats[what] = mat
        if problem:
            problems.append(problem)

    a, b, c = mats["A"], mats["B"], mats["C"]
    n: int | None = None
    m: int | None = None
    if a is not None:
        n = a.shape[0] if a.shape[0] >= 1 else None
        if a.shape[0] != a.shape[1] or a.shape[0] < 1:
            problems.append(f"{who}: A must be square n x n with n >= 1, found {tuple(a.shape)}")
    if b is not None:
        m = b.shape[1] if b.shape[1] >= 1 else None
        p = shape_problem(who, "B", b, (n if n else "n", "m"),
                           f"(n = {n} from A, m >= 1 inputs)" if n else "(m >= 1 inputs)")
        if p:
            problems.append(p)
    if c is not None:
        note = ("(as many outputs as inputs: m = "
                + (f"{m} from B" if m else "B's columns")
                + (f", n = {n} from A)" if n else ")"))
        p = shape_problem(who, "C", c, (m if m else "m", n if n else "n"), note)
        if p:
            problems.append(p)
    for what, mat in mats.items():
        if mat is not None:
            p = _finite_problem(who, what, mat)
            if p:
                problems.append(p)
    raise_if(problems, ShapeError, f"{who}: the plant matrices are unusable "
                                   f"({len(problems)} problem{'s' if len(problems) != 1 else ''})")
    assert a is not None and b is not None and c is not None
    return Plant(str(name), a, b, c)


# ---------------------------------------------------------------------------
# Assumptions of the paper


def regulator_matrix(plant: Plant) -> np.ndarray:
    """The Rosenbrock system matrix at s = 0: ``[[A, B], [C, 0]]``, (n+m) x (n+m).

    It is nonsingular iff the plant has no transmission zero at the origin,
    iff the regulator equations ``A X + B U = 0, C X = I`` are solvable
    (they are solved in :func:`agent_runtime.core.design.regulator_equations`).
    """
    m = plant.m
    return np.block([[plant.A, plant.B], [plant.C, np.zeros((m, m))]])


def _fmt(x: complex) -> str:
    x = complex(x)
    if abs(x.imag) <= 1e-12 * max(1.0, abs(x)):
        return f"{x.real:.4g}"
    return f"{x.real:.4g}{x.imag:+.4g}j"


def _rank_problem(who: str, adjective: str, matrix_name: str, pair: str, M: np.ndarray,
                  n: int, tol: float, A: np.ndarray, other: np.ndarray, side: str) -> str | None:
    """Rank test of a controllability / observability matrix, plus a PBH hint.

    ``side`` is ``"right"`` for the PBH matrix ``[A - s I, B]`` and
    ``"below"`` for ``[A - s I; C]``.
    """
    s = np.linalg.svd(M, compute_uv=False)
    smax = float(s[0])
    rank = int(np.sum(s > tol * smax)) if smax > 0 else 0
    if rank >= n:
        return None
    # PBH: the eigenvalue of A where the PBH matrix is closest to rank loss.
    worst, worst_s = None, np.inf
    for lam in np.linalg.eigvals(A):
        shifted = A - lam * np.eye(n)
        T = np.hstack([shifted, other]) if side == "right" else np.vstack([shifted, other])
        smallest = float(np.linalg.svd(T, compute_uv=False)[n - 1])
        if smallest < worst_s:
            worst, worst_s = lam, smallest
    hint = f"; the mode s = {_fmt(worst)} is un{adjective} (PBH test)" if worst is not None else ""
    return (f"{who}: the plant is not minimal: {pair} is not {adjective}: "
            f"the {matrix_name} matrix has rank {rank} < n = {n} "
            f"(smallest singular value {s[-1]:.3g}, relative tolerance {tol:g} "
            f"of the largest {smax:.3g}){hint}")


class AssumptionKind(enum.Enum):
    """Which assumption of the paper a plant breaks."""

    NOT_CONTROLLABLE = "not controllable"
    NOT_OBSERVABLE = "not observable"
    ZERO_AT_ORIGIN = "transmission zero at s = 0"


@dataclass(frozen=True)
class AssumptionProblem:
    """One violated assumption: its kind, and the message shown to the user."""

    kind: AssumptionKind
    text: str

    def __str__(self) -> str:
        return self.text


def assumption_problems(plant: Plant, tol: float = DEFAULT_TOL) -> list[AssumptionProblem]:
    """The paper's assumptions on ``sys:agent``; one typed problem per violation.

    * minimality: the controllability matrix ``[B, AB, ..., A^(n-1) B]`` and
      the observability matrix ``[C; CA; ...; C A^(n-1)]`` have rank n, rank
      decided by SVD with singular values counted when above
      ``tol * (largest singular value)``.  The message names the offending mode
      (PBH test).
    * no transmission zero at s = 0: ``[[A, B], [C, 0]]`` is nonsingular, i.e.
      its smallest singular value is above ``tol`` times its largest.

    An empty list means the plant satisfies every assumption.
    """
    who = plant.label
    A, B, C, n = plant.A, plant.B, plant.C, plant.n
    problems: list[AssumptionProblem] = []

    ctrb = np.hstack([np.linalg.matrix_power(A, k) @ B for k in range(n)])
    obsv = np.vstack([C @ np.linalg.matrix_power(A, k) for k in range(n)])
    p = _rank_problem(who, "controllable", "controllability", "(A, B)", ctrb, n, tol, A, B, "right")
    if p:
        problems.append(AssumptionProblem(AssumptionKind.NOT_CONTROLLABLE, p))
    p = _rank_problem(who, "observable", "observability", "(C, A)", obsv, n, tol, A, C, "below")
    if p:
        problems.append(AssumptionProblem(AssumptionKind.NOT_OBSERVABLE, p))

    M0 = regulator_matrix(plant)
    s = np.linalg.svd(M0, compute_uv=False)
    if s[-1] <= tol * s[0]:
        cond = np.inf if s[-1] == 0 else s[0] / s[-1]
        problems.append(AssumptionProblem(
            AssumptionKind.ZERO_AT_ORIGIN,
            f"{who}: the plant has a transmission zero at s = 0: the matrix "
            f"[[A, B], [C, 0]] ({M0.shape[0]} x {M0.shape[1]}) is singular "
            f"(smallest singular value {s[-1]:.3g}, largest {s[0]:.3g}, condition {cond:.3g}, "
            f"relative tolerance {tol:g}); the regulator equations A X + B U = 0, C X = I "
            f"have no solution, so output average consensus is not reachable for {who}"))
    return problems


def check_assumptions(plant: Plant, tol: float = DEFAULT_TOL) -> list[str]:
    """The messages of :func:`assumption_problems`, one per violation (empty: all hold)."""
    return [p.text for p in assumption_problems(plant, tol)]


def require_assumptions(plant: Plant, tol: float = DEFAULT_TOL) -> None:
    """Raise :class:`~agent_runtime.core.errors.AssumptionError` listing every violation."""
    raise_if(check_assumptions(plant, tol), AssumptionError,
             f"{plant.label} breaks the assumptions of the paper")


def transfer_zeros(plant: Plant) -> np.ndarray:
    """Finite invariant (transmission) zeros of a square plant, sorted.

    They are the finite generalized eigenvalues of the pencil
    ``[[A, B], [C, 0]] - s [[I, 0], [0, 0]]``.  For a minimal plant these are
    the transmission zeros.  If the pencil is singular (the transfer matrix is
    singular for every s), every complex number is a zero and this function
    returns an array containing ``nan``.
    """
    n = plant.n
    M = regulator_matrix(plant)
    E = np.zeros_like(M)
    E[:n, :n] = np.eye(n)
    # Regularity test: det(M - s E) at a few random points.
    rng = np.random.default_rng(0)
    scale = max(1.0, float(np.linalg.norm(M, 2)))
    pts = scale * (rng.standard_normal(3) + 1j * rng.standard_normal(3))
    sing = [np.linalg.svd(M - s * E, compute_uv=False) for s in pts]
    if all(sv[-1] <= 1e-10 * sv[0] for sv in sing):
        return np.array([np.nan])
    import scipy.linalg as sla  # lazily: agent processes load plants and must stay light

    alpha, beta = sla.eigvals(M, E, homogeneous_eigvals=True)
    # Infinite eigenvalues have beta = 0; keep the ones of moderate size.
    finite = np.abs(alpha) < 1e8 * scale * np.abs(beta)
    zeros = alpha[finite] / beta[finite]
    zeros = np.where(np.abs(zeros.imag) <= 1e-10 * np.maximum(1.0, np.abs(zeros)),
                     zeros.real + 0j, zeros)
    return np.array(sorted(zeros, key=lambda z: (z.real, z.imag)), dtype=complex)
