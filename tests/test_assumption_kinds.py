"""Plant assumption problems are typed (plant.AssumptionKind); design picks them by kind, not by text.

regulator_equations used to keep the problems whose text contained "s = 0",
which also caught the PBH hints "the mode s = 0 is uncontrollable" of a plant
whose uncontrollable mode sits at the origin.
"""
from __future__ import annotations

import pytest

from agent_runtime.core import design
from agent_runtime.core.errors import AssumptionError
from agent_runtime.core.plant import (AssumptionKind, AssumptionProblem, assumption_problems, check_assumptions,
                                      make_plant)

K = AssumptionKind


@pytest.mark.parametrize("A, B, C, kinds", [
    ([[1, 0], [0, 2]], [1, 0], [1, 1], [K.NOT_CONTROLLABLE]),
    ([[-1, 0], [0, -3]], [1, 1], [1, 0], [K.NOT_OBSERVABLE]),
    ([[0, 1, 0], [-1, 0, 1], [2, 0, 1]], [0, 1, 1], [0, 1, 0], [K.ZERO_AT_ORIGIN]),  # the paper's printed agent 3
    ([[0, 0], [0, -1]], [0, 1], [0, 1], [K.NOT_CONTROLLABLE, K.NOT_OBSERVABLE, K.ZERO_AT_ORIGIN]),
    ([[0, 1], [-2, -3]], [0, 1], [1, 0], []),
])
def test_each_problem_has_its_kind_and_the_same_text_as_before(A, B, C, kinds) -> None:
    p = make_plant("t", A, B, C)
    typed = assumption_problems(p)
    assert [q.kind for q in typed] == kinds
    assert [q.text for q in typed] == check_assumptions(p)
    assert all(isinstance(q, AssumptionProblem) and str(q) == q.text for q in typed)


def test_regulator_equations_report_only_the_zero_at_the_origin() -> None:
    # uncontrollable and unobservable mode at s = 0: all three texts contain "s = 0"
    p = make_plant("z", [[0, 0], [0, -1]], [0, 1], [0, 1])
    assert all("s = 0" in t for t in check_assumptions(p))
    with pytest.raises(AssumptionError) as info:
        design.regulator_equations(p)
    (zero,) = [q.text for q in assumption_problems(p) if q.kind is K.ZERO_AT_ORIGIN]
    assert info.value.problems == (zero,)


def test_design_chooses_by_kind_whatever_the_wording(monkeypatch: pytest.MonkeyPatch) -> None:
    p = make_plant("z", [[0, 0], [0, -1]], [0, 1], [0, 1])
    reworded = [AssumptionProblem(K.NOT_CONTROLLABLE, "agent z: zero at s = 0 mentioned, wrong kind"),
                AssumptionProblem(K.ZERO_AT_ORIGIN, "agent z: the regulator matrix is singular")]
    monkeypatch.setattr(design, "assumption_problems", lambda plant, tol=None: reworded)
    with pytest.raises(AssumptionError) as info:
        design.regulator_equations(p)
    assert info.value.problems == ("agent z: the regulator matrix is singular",)
