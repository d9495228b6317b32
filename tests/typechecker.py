"""The run-time type checker of the suite (pyproject's `--jaxtyping-packages`):
beartype with PEP 484's numeric tower, as mypy reads the same annotations, so an
int passes where a float is declared."""

from beartype import BeartypeConf, beartype

typechecker = beartype(conf=BeartypeConf(is_pep484_tower=True))
