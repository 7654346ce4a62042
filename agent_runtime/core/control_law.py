"""The local closed loop of one agent: plant sys:agent + interface + abstraction.

Every controller of the paper makes the local state ``s_i = (x_i, xi_i, z_i)``
evolve linearly in ``s_i`` and the consensus input ``v_i``::

    ds_i/dt = M_i s_i + N_i v_i

with ``v_i = (1/w_i) sum_j a_ij (z_j - z_i)`` (ctr:abs, rem:weighted).  Written
out per controller (``Ub = U - K X``):

* ``ctr:state``:  u = K (x - X z) + U z + R v
  -> dx = (A + B K) x + B Ub z + B R v,                    dz = v
* ``ctr:output``: u = K (xi - X z) + U z + R v,  dxi = A xi + B u - L (y - C xi)
  -> dx = A x + B K xi + B Ub z + B R v
     dxi = -L C x + (A + B K + L C) xi + B Ub z + B R v,   dz = v
* ``thm:static-output``: u = K (y - z) + U z + R v
  -> dx = (A + B K C) x + B (U - K) z + B R v,             dz = v

This module needs only numpy, so that an agent process stays light: it gets
the numbers of its design (computed elsewhere, see ``design.py``) and builds
``M``, ``N`` here.  ``LocalDynamics`` is immutable; the state lives in the
caller (the reference simulation or the agent process).
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

CONTROLLERS = ("state", "output", "static")


def _frozen(a: Any) -> np.ndarray:
    arr = np.array(a, dtype=float)
    arr.flags.writeable = False
    return arr


@dataclass(frozen=True)
class LocalDynamics:
    """The numbers an agent needs to step: its closed loop and its read-outs.

    ``s = [x (n), xi (n if output feedback else 0), z (m)]``.
    ``y = C x``; ``u = Cu s + Du v``; the simulation function of
    lem:ab:integrator is ``V = c_hat (x - X z)^T P (x - X z)`` (state feedback).
    """

    agent_id: int
    controller: str
    n: int
    m: int
    M: np.ndarray
    N: np.ndarray
    C: np.ndarray
    Cu: np.ndarray
    Du: np.ndarray
    X: np.ndarray
    P: np.ndarray
    c_hat: float
    gamma: float

    def __post_init__(self) -> None:
        # Read on every stage of every step: computed once (the dataclass stays immutable).
        object.__setattr__(self, "_z", slice(self.M.shape[0] - self.m, self.M.shape[0]))
        object.__setattr__(self, "_N1", self.N[:, 0].copy() if self.m == 1 else None)

    @property
    def size(self) -> int:
        return self.M.shape[0]

    @property
    def z_slice(self) -> slice:
        return self._z

    @property
    def has_observer(self) -> bool:
        return self.controller == "output"

    # --- construction -----------------------------------------------------
    @classmethod
    def from_design(cls, agent_id: int, plant: Any, design: Any) -> "LocalDynamics":
        """Assemble ``M``, ``N`` from a plant (A, B, C) and a design (X, U, K, L, R)."""
        A, B, C = (np.asarray(a, dtype=float) for a in (plant.A, plant.B, plant.C))
        X, U, K, R = (np.asarray(a, dtype=float) for a in (design.X, design.U, design.K, design.R))
        n, m = B.shape
        kind = design.controller
        if kind not in CONTROLLERS:
            raise ValueError(f"agent {agent_id}: unknown controller {kind!r}, expected one of {CONTROLLERS}")
        if kind == "state":
            Ub = U - K @ X
            M = np.block([[A + B @ K, B @ Ub], [np.zeros((m, n)), np.zeros((m, m))]])
            Cu = np.hstack([K, Ub])
        elif kind == "output":
            L = np.asarray(design.L, dtype=float)
            Ub = U - K @ X
            M = np.block([
                [A, B @ K, B @ Ub],
                [-L @ C, A + B @ K + L @ C, B @ Ub],
                [np.zeros((m, n)), np.zeros((m, n)), np.zeros((m, m))],
            ])
            Cu = np.hstack([np.zeros((m, n)), K, Ub])
        else:  # static output feedback: K acts on y - z
            M = np.block([[A + B @ K @ C, B @ (U - K)], [np.zeros((m, n)), np.zeros((m, m))]])
            Cu = np.hstack([K @ C, U - K])
        size = M.shape[0]
        N = np.zeros((size, m))
        N[:n] = B @ R
        if kind == "output":
            N[n:2 * n] = B @ R
        N[size - m:] = np.eye(m)
        return cls(
            agent_id=agent_id, controller=kind, n=n, m=m,
            M=_frozen(M), N=_frozen(N), C=_frozen(C), Cu=_frozen(Cu), Du=_frozen(R),
            X=_frozen(X), P=_frozen(design.P), c_hat=float(design.c_hat), gamma=float(design.gamma),
        )

    # --- the right-hand side and read-outs --------------------------------
    def rhs(self, s: np.ndarray, v: np.ndarray) -> np.ndarray:
        """ds/dt = M s + N v (N v as one column times a number when m = 1: the same products).

        ``M.dot(s)``, not ``M @ s``: the same product (the same bits) without the matmul ufunc's
        dispatch, which costs more than the product itself at these sizes (it runs once per stage; the
        read-outs below, once per step for the telemetry, likewise)."""
        if self._N1 is not None:
            return self.M.dot(s) + self._N1 * v[0]
        return self.M.dot(s) + self.N.dot(v)

    def initial_state(self, x0: np.ndarray, xi0: np.ndarray | None = None) -> np.ndarray:
        """(x(0), xi(0), z(0)) with z(0) = y(0) = C x(0), the paper's initialisation."""
        x0 = np.asarray(x0, dtype=float).reshape(self.n)
        parts = [x0]
        if self.has_observer:
            parts.append(np.zeros(self.n) if xi0 is None else np.asarray(xi0, dtype=float).reshape(self.n))
        parts.append(self.C @ x0)
        return np.concatenate(parts)

    def output(self, s: np.ndarray) -> np.ndarray:
        return self.C.dot(s[: self.n])

    def abstraction(self, s: np.ndarray) -> np.ndarray:
        return s[self._z]

    def control(self, s: np.ndarray, v: np.ndarray) -> np.ndarray:
        return self.Cu.dot(s) + self.Du.dot(v)

    def simulation_value(self, s: np.ndarray) -> float:
        """V of lem:ab:integrator at the local state s (see :func:`simulation_value`)."""
        return simulation_value(self.c_hat, self.P, self.X, s[: self.n], self.abstraction(s))

    def gain_of(self, v: np.ndarray) -> float:
        """gamma(|v|) of lem:ab:integrator (see :func:`iss_gain`)."""
        return iss_gain(self.gamma, v)

    # --- transport between the design process and the stepping process ---
    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"agent_id": self.agent_id, "controller": self.controller,
                             "n": self.n, "m": self.m, "c_hat": self.c_hat, "gamma": self.gamma}
        for name in ("M", "N", "C", "Cu", "Du", "X", "P"):
            d[name] = getattr(self, name).tolist()
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "LocalDynamics":
        arrays = {name: _frozen(d[name]) for name in ("M", "N", "C", "Cu", "Du", "X", "P")}
        for name in ("M", "N", "C", "Cu", "Du", "X", "P"):
            if arrays[name].ndim != 2:
                arrays[name] = arrays[name].reshape(len(d[name]), -1)
        return cls(agent_id=int(d["agent_id"]), controller=str(d["controller"]), n=int(d["n"]),
                   m=int(d["m"]), c_hat=float(d["c_hat"]), gamma=float(d["gamma"]), **arrays)


def simulation_value(c_hat: float, P: np.ndarray, X: np.ndarray, x: np.ndarray, z: np.ndarray) -> float:
    """V(x, z) = c_hat (x - X z)^T P (x - X z), the simulation function of lem:ab:integrator.

    V >= |y - z|^2 with y = C x: the abstraction z_i bounds the tracking error.
    """
    xbar = x - X.dot(z)
    return c_hat * float(xbar.dot(P).dot(xbar))


def iss_gain(gamma: float, v: np.ndarray) -> float:
    """gamma(|v|) = gamma |v|^2 of lem:ab:integrator: V is pushed below this level."""
    return gamma * float(v.dot(v))


def edge_terms(z_self: np.ndarray, neighbours: Sequence[tuple[float, Any]]) -> list:
    """The terms a_ij (z_j - z_i) of v_i, one per neighbour, in the order given.

    For one output (m = 1) they are Python floats (the same IEEE operations as
    numpy's, without its per-call cost), otherwise arrays.  They are also the
    stage values of the per-edge flows of open membership (docs/membership.md).
    """
    if len(z_self) == 1:
        zi = float(z_self[0])
        return [a_ij * (float(z_j[0]) - zi) for a_ij, z_j in neighbours]
    return [a_ij * (np.asarray(z_j) - z_self) for a_ij, z_j in neighbours]


def sum_terms(terms: Sequence[Any], z_self: np.ndarray, weight: float = 1.0) -> np.ndarray:
    """(1/w_i) times the sum of ``edge_terms``, added in the order given."""
    if len(z_self) == 1:
        acc1 = 0.0
        for t in terms:
            acc1 = acc1 + t
        if weight != 1.0:
            acc1 = acc1 / weight
        return np.array((acc1,))
    acc = np.zeros_like(z_self)
    for t in terms:
        acc = acc + t
    if weight != 1.0:
        acc = acc / weight
    return acc


def consensus_input(z_self: np.ndarray, neighbours: Sequence[tuple[float, Any]],
                    weight: float = 1.0) -> np.ndarray:
    """v_i = (1/w_i) sum_j a_ij (z_j - z_i)  (ctr:abs; rem:weighted for w_i != 1).

    ``neighbours`` are ``(a_ij, z_j)`` in increasing j: the summation order is
    fixed so that every process computes the same bits.  ``z_j`` may be an
    array or a sequence of floats.
    """
    return sum_terms(edge_terms(z_self, neighbours), z_self, weight)
