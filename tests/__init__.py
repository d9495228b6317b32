# The run-time type checker that pyproject names, importable as an attribute.
from . import typechecker as typechecker
