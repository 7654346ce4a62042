"""Classical fixed-step fourth-order Runge-Kutta, usable stage by stage.

The distributed runtime cannot call a closed ``f(s)``: between two stages an
agent must publish its stage abstraction value and wait for its neighbours'.
So the method is split into its two pure pieces, the stage point and the
final combination, which the lockstep kernel (``lockstep.py``) calls for the
in-process reference and for every agent process alike.  The same
floating-point operations in the same order are what makes the two agree to
the last bit.
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np

#: c_s of the Butcher tableau: stage s is evaluated at t + c_s h.
STAGE_OFFSETS: tuple[float, float, float, float] = (0.0, 0.5, 0.5, 1.0)
N_STAGES = 4


def stage_point(s: np.ndarray, k_prev: np.ndarray | None, stage: int, h: float) -> np.ndarray:
    """The state at which stage ``stage`` (0..3) evaluates the right-hand side.

    Stage 0 uses ``s`` itself; stage j uses ``s + c_j h k_{j-1}``.
    """
    if stage == 0:
        return s
    return s + (STAGE_OFFSETS[stage] * h) * k_prev


def combine(s: np.ndarray, ks: Sequence[np.ndarray], h: float) -> np.ndarray:
    """The RK4 update ``s + h/6 (k1 + 2 k2 + 2 k3 + k4)``."""
    return s + (h / 6.0) * (ks[0] + 2.0 * ks[1] + 2.0 * ks[2] + ks[3])

