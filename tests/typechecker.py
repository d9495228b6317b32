"""Annotations checked at run time in the suite: jaxtyping's import hook with
beartype on every `infuser` module (derived from the package, so a new module is
checked too) but the two packages that take untrusted input and check it
themselves, with errors that name what was expected: deployment (the online
controller) and the CLI. beartype
is told PEP 484's numeric tower, as mypy reads the same annotations: an int passes
where a float is declared."""

import pkgutil

from beartype import BeartypeConf, beartype
from jaxtyping import install_import_hook

import infuser

UNCHECKED = ("infuser.deploy", "infuser.cli")
CHECKED = sorted(
    name
    for m in pkgutil.iter_modules(infuser.__path__)
    if (name := f"infuser.{m.name}") not in UNCHECKED
)

typechecker = beartype(conf=BeartypeConf(is_pep484_tower=True))
# The hook names the checker by the path the hooked modules import it from.
install_import_hook(CHECKED, "tests.typechecker.typechecker")
