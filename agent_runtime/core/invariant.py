"""The conserved quantity of the upper level and the value it fixes (cor:state, rem:weighted).

On a balanced graph, ctr:abs keeps sum_i z_i constant; with weights
(rem:weighted) it keeps sum_i w_i z_i; on an allowed unbalanced strongly
connected digraph it keeps sum_i q_i z_i with q = W p, p the left null
vector of the Laplacian.  Since z_i(0) = y_i(0), every output reaches
sum q_i y_i(0) / sum q_i.  The weights q are ``ScenarioSpec.consensus_weights``;
this module is the one place where the sum, its drift and the target are
computed from them (the launcher's summary, the monitor, ``simulate``).
"""
from __future__ import annotations

import numpy as np

#: RK4 keeps a linear invariant exactly in exact arithmetic, so what drifts is
#: round-off: measured about 1e-15 of the scale on every bundled scenario.  A
#: drift beyond this fraction of sum_i q_i |z_i(0)| means the numbers are wrong.
DRIFT_RTOL = 1e-9


def weighted_sum(q: np.ndarray, z: np.ndarray) -> np.ndarray:
    """sum_i q_i z_i over the agent axis (the second to last) of ``z`` (..., N, m)."""
    return np.tensordot(np.asarray(q, dtype=float), np.asarray(z, dtype=float), axes=([0], [-2]))


def target(q: np.ndarray, y0: np.ndarray) -> np.ndarray:
    """sum_i q_i y_i(0) / sum_i q_i, with ``y0`` (N, m): the value every output reaches."""
    q = np.asarray(q, dtype=float)
    return weighted_sum(q, y0) / q.sum()


def drift(q: np.ndarray, z: np.ndarray, z0: np.ndarray) -> np.ndarray:
    """max over channels of |sum q_i z_i - sum q_i z_i(0)|, per row of ``z`` (..., N, m)."""
    return np.abs(weighted_sum(q, z) - weighted_sum(q, z0)).max(axis=-1)


def drift_tolerance(q: np.ndarray, z0: np.ndarray) -> float:
    """The largest drift that round-off explains: ``DRIFT_RTOL`` of sum_i q_i |z_i(0)| (at least 1)."""
    scale = float(np.abs(weighted_sum(np.abs(np.asarray(q, dtype=float)), np.abs(z0))).max())
    return DRIFT_RTOL * max(1.0, scale)
