"""The suite checks annotations at run time (tests/typechecker.py)."""

import pytest
from jaxtyping import TypeCheckError

from infuser.core.solvers import make_solver
from tests.typechecker import CHECKED


def test_every_module_but_the_two_input_boundaries_is_checked():
    # Whole subpackages are hooked, so a new module in one is checked too.
    assert "infuser.experiment" in CHECKED and "infuser.sim" in CHECKED
    assert "infuser.deploy" not in CHECKED and "infuser.cli" not in CHECKED
    # Unchecked, a number would reach the lookup and be refused as unknown.
    with pytest.raises(TypeCheckError):
        make_solver(4)  # type: ignore[arg-type]
