"""The suite checks annotations at run time (tests/typechecker.py)."""

import pytest
from jaxtyping import TypeCheckError

from infuser.solvers import make_solver
from tests.typechecker import CHECKED


def test_every_module_but_the_two_input_boundaries_is_checked():
    assert "infuser.executors" in CHECKED and "infuser.envs" in CHECKED
    assert "infuser.controller" not in CHECKED and "infuser.cli" not in CHECKED
    # Unchecked, a number would reach the lookup and be refused as unknown.
    with pytest.raises(TypeCheckError):
        make_solver(4)  # type: ignore[arg-type]
