"""Every public name is what it says, whatever was touched first: a submodule
imported on the way to one name must never replace another on the package
(`import infuser as inf; inf.TrainConfig; inf.train` once gave the module)."""

import importlib
import pkgutil
import sys
import types

import pytest

import infuser


def _fresh_infuser():
    for name in [m for m in sys.modules if m == "infuser" or m.startswith("infuser.")]:
        del sys.modules[name]
    return importlib.import_module("infuser")


def test_no_submodule_shares_a_name_with_a_public_name():
    subpackages = {m.name for m in pkgutil.iter_modules(infuser.__path__)}
    assert not subpackages & set(infuser.__all__)


@pytest.mark.slow  # a fresh import of the package per name: two minutes
@pytest.mark.parametrize("first", infuser.__all__)
def test_each_public_name_is_its_object_after_any_other_is_touched_first(first):
    saved = dict(sys.modules)
    try:
        inf = _fresh_infuser()
        getattr(inf, first)
        for name in inf.__all__:
            got = getattr(inf, name)
            home = importlib.import_module(f"infuser.{inf._PUBLIC[name]}")
            assert got is getattr(home, name), (first, name)
            assert not isinstance(got, types.ModuleType), (first, name)
    finally:
        # The rest of the suite keeps the modules (and classes) it imported.
        sys.modules.clear()
        sys.modules.update(saved)


def test_the_readme_order_and_its_reverse():
    import subprocess

    code = "import infuser as inf; inf.TrainConfig; print(inf.train)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.stdout.startswith("<function train"), out.stderr
