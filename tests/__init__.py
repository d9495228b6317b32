# Before any test imports an infuser module: the run-time annotation checks.
from . import typechecker as typechecker
