"""Tests of agent_runtime.core.plant (sys:agent and the paper's assumptions)."""
from __future__ import annotations

import numpy as np
import pytest
from scipy import signal

from agent_runtime.core.errors import AssumptionError, ConsensusError, ShapeError
from agent_runtime.core.plant import (Plant, agent_label, check_assumptions, make_plant, regulator_matrix,
                                      require_assumptions, shape_problem, transfer_zeros)

A3 = [[0, 1, 0], [-1, 0, 1], [2, 0, 1]]
PAPER = {
    "1": (1, 1, 1),
    "2": ([[0, 1], [-1, 0]], [0, 1], [1, 0]),
    "3": (A3, [0, 1, 1], [0, 0, 1]),  # corrected c3
    "4": ([[0, 1], [0, 0]], [0, 1], [1, 0]),
}
PRINTED_3 = (A3, [0, 1, 1], [0, 1, 0])


def paper_plant(i: str) -> Plant:
    return make_plant(i, *PAPER[i])


# --------------------------------------------------------------------------- coercion


def test_scalar_plant_is_one_by_one() -> None:
    p = make_plant("1", 1, 1, 1)
    assert p.A.shape == p.B.shape == p.C.shape == (1, 1)
    assert (p.n, p.m) == (1, 1)


def test_flat_b_is_column_and_flat_c_is_row() -> None:
    p = make_plant("2", [[0, 1], [-1, 0]], [0, 1], [1, 0])
    assert p.B.shape == (2, 1) and p.C.shape == (1, 2)
    np.testing.assert_array_equal(p.B[:, 0], [0, 1])
    np.testing.assert_array_equal(p.C[0], [1, 0])


def test_arrays_are_read_only_float_copies() -> None:
    A = np.array([[0, 1], [-1, 0]])  # int input
    p = make_plant("2", A, [0, 1], [1, 0])
    assert p.A.dtype == np.float64
    with pytest.raises(ValueError):
        p.A[0, 0] = 5.0
    A[0, 0] = 7  # the plant holds a copy
    assert p.A[0, 0] == 0.0


def test_square_mimo_plant() -> None:
    p = make_plant("m", np.diag([-1.0, 2.0, 3.0]), np.eye(3)[:, :2], np.eye(3)[:2])
    assert (p.n, p.m) == (3, 2)


def test_agent_label() -> None:
    assert agent_label("3") == "agent 3"
    assert agent_label("agent 7") == "agent 7"


# --------------------------------------------------------------------------- shape errors


def test_shape_errors_list_every_problem() -> None:
    with pytest.raises(ShapeError) as info:
        make_plant("2", [[1, 2, 3], [4, 5, 6]], [[1], [2], [3]], [[1, 2], [3, np.nan]])
    err = info.value
    assert len(err.problems) == 4
    assert all(p.startswith("agent 2:") for p in err.problems)
    text = str(err)
    for what in ("A must be square", "B must have shape (2, m)", "C must have shape (1, 2)",
                 "C must be finite"):
        assert what in text, what
    assert "found (3, 1)" in text and "found (2, 3)" in text


def test_outputs_must_equal_inputs() -> None:
    with pytest.raises(ShapeError) as info:
        make_plant("5", np.eye(3), np.ones((3, 1)), np.eye(3)[:2])
    assert len(info.value.problems) == 1
    msg = info.value.problems[0]
    assert "agent 5" in msg and "C" in msg and "(1, 3)" in msg and "found (2, 3)" in msg


def test_non_finite_and_unreadable_are_reported_together() -> None:
    with pytest.raises(ShapeError) as info:
        make_plant("x", [[np.inf]], "abc", [1])
    probs = info.value.problems
    assert any("A must be finite" in p for p in probs)
    assert any("B could not be read" in p for p in probs)
    assert isinstance(info.value, ConsensusError) and isinstance(info.value, ValueError)


def test_flat_a_longer_than_one_is_refused() -> None:
    with pytest.raises(ShapeError, match="A must be a square 2-D matrix"):
        make_plant("x", [1, 2], [1, 0], [1, 0])


def test_shape_problem_helper() -> None:
    assert shape_problem("agent 1", "B", np.zeros((2, 1)), (2, "m")) is None
    msg = shape_problem("agent 1", "B", np.zeros((3, 1)), (2, "m"), "(n = 2)")
    assert msg == "agent 1: B must have shape (2, m) (n = 2), found (3, 1)"


# --------------------------------------------------------------------------- assumptions


@pytest.mark.parametrize("i", ["1", "2", "3", "4"])
def test_paper_agents_satisfy_assumptions(i: str) -> None:
    p = paper_plant(i)
    assert check_assumptions(p) == []
    require_assumptions(p)
    # independent: the Rosenbrock matrix at 0 is nonsingular
    assert abs(np.linalg.det(regulator_matrix(p))) > 1e-6


def test_printed_agent_3_has_a_zero_at_the_origin() -> None:
    p = make_plant("3", *PRINTED_3)
    # independent computation: the numerator of the transfer function is s^2
    num, den = signal.ss2tf(p.A, p.B, p.C, np.zeros((1, 1)))
    np.testing.assert_allclose(np.trim_zeros(np.round(num[0], 12), "f"), [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(den, [1, -1, 1, -3], atol=1e-12)
    problems = check_assumptions(p)
    assert len(problems) == 1
    with pytest.raises(AssumptionError) as info:
        require_assumptions(p)
    msg = str(info.value)
    assert "agent 3" in msg
    assert "A X + B U = 0, C X = I" in msg and "no solution" in msg
    assert "not reachable" in msg and "[[A, B], [C, 0]]" in msg
    assert "smallest singular value" in msg


def test_uncontrollable_plant_is_refused() -> None:
    p = make_plant("u", [[1, 0], [0, 2]], [1, 0], [1, 1])
    problems = check_assumptions(p)
    assert len(problems) == 1 and "not controllable" in problems[0]
    assert "agent u" in problems[0] and "s = 2" in problems[0]
    with pytest.raises(AssumptionError, match="controllab"):
        require_assumptions(p)


def test_unobservable_plant_is_refused() -> None:
    p = make_plant("o", [[-1, 0], [0, -3]], [1, 1], [1, 0])
    problems = check_assumptions(p)
    assert len(problems) == 1 and "not observable" in problems[0]
    assert "s = -3" in problems[0]


def test_all_problems_at_once() -> None:
    # uncontrollable and unobservable mode at 0 -> also a zero at the origin
    p = make_plant("z", [[0, 0], [0, -1]], [0, 1], [0, 1])
    problems = check_assumptions(p)
    assert len(problems) == 3
    with pytest.raises(AssumptionError) as info:
        require_assumptions(p)
    assert len(info.value.problems) == 3


def test_mimo_zero_at_origin() -> None:
    # G(s) = diag(1/(s+1), s/((s+2)(s+3))): minimal, the second channel has a zero at 0
    A = np.zeros((3, 3))
    A[0, 0] = -1.0
    A[1:, 1:] = [[0.0, 1.0], [-6.0, -5.0]]
    B = np.array([[1.0, 0.0], [0.0, 0.0], [0.0, 1.0]])
    C = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    p = make_plant("m", A, B, C)
    probs = check_assumptions(p)
    assert len(probs) == 1 and "s = 0" in probs[0] and "agent m" in probs[0]
    np.testing.assert_allclose(transfer_zeros(p), [0.0], atol=1e-9)
    ok = make_plant("m", A, B, np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]))
    assert check_assumptions(ok) == []


# --------------------------------------------------------------------------- zeros


def _tf_zeros(p: Plant) -> np.ndarray:
    num, _ = signal.ss2tf(p.A, p.B, p.C, np.zeros((1, 1)))
    coeffs = np.trim_zeros(np.where(np.abs(num[0]) < 1e-10, 0.0, num[0]), "f")
    return np.sort_complex(np.roots(coeffs).astype(complex))


@pytest.mark.parametrize("case", ["printed3", "corrected3", "mp3"])
def test_transfer_zeros_match_transfer_function(case: str) -> None:
    if case == "printed3":
        p = make_plant("3", *PRINTED_3)
    elif case == "corrected3":
        p = paper_plant("3")
    else:
        p = make_plant("mp", [[0, 1, 0], [0, 0, 1], [-2, -3, 1]], [0, 0, 1], [2, 3, 1])
    np.testing.assert_allclose(np.sort_complex(transfer_zeros(p)), _tf_zeros(p), atol=1e-6)


def test_corrected_agent_3_zeros_on_imaginary_axis() -> None:
    z = transfer_zeros(paper_plant("3"))
    np.testing.assert_allclose(np.sort_complex(z), [-1j * np.sqrt(3), 1j * np.sqrt(3)], atol=1e-9)


def test_no_zeros() -> None:
    assert transfer_zeros(paper_plant("1")).size == 0
    assert transfer_zeros(paper_plant("4")).size == 0
