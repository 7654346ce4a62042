"""Design choices as the scenario states them (no numerics here).

Kept apart from ``design.py`` so that reading a scenario needs neither scipy
nor python-control: an agent process that only steps stays light.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True, eq=False)
class GainSpec:
    """How to obtain one gain (``k`` or ``l``).

    * ``method="lqr"``: LQR with state weight ``q`` (a float: ``Q = q I``, or an
      n x n PSD matrix; None means 1) and input weight ``r`` (float or m x m
      positive definite; None means 1).  For ``l`` the LQR is solved on the
      dual pair ``(A^T, C^T)`` with the same meaning of ``q`` and ``r``.
    * ``method="place"``: the closed loop gets exactly ``poles`` (n values,
      closed under conjugation, negative real parts, multiplicity <= m).
    * ``method="given"``: ``value`` is the gain itself (``k``: m x n, or m x m
      for ``"static"``; ``l``: n x m); it is checked to be stabilizing.

    For controller ``"static"`` only ``"given"`` and the default ``"lqr"``
    are meaningful; the latter means "the certificate of thm:static-output".
    """

    method: str = "lqr"
    q: float | np.ndarray | None = None
    r: float | np.ndarray | None = None
    poles: tuple[complex, ...] | None = None
    value: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class DesignOptions:
    """Choices for :func:`design_agent`.

    ``controller``: ``"state"`` (ctr:state), ``"output"`` (ctr:output) or
    ``"static"`` (thm:static-output).  ``k``/``l``: see :class:`GainSpec`
    (``l`` is used only by ``"output"``).  ``R``: m x m, or None for the R
    minimizing ``||P (B R - X)||`` (:func:`optimal_R`).  ``static_lambda``: the
    paper's ``lambda_hat > 1`` in ``k = -lambda_hat nu``.
    """

    controller: str = "state"
    k: GainSpec = field(default_factory=GainSpec)
    l: GainSpec = field(default_factory=GainSpec)  # noqa: E741
    R: np.ndarray | None = None
    static_lambda: float = 2.0
