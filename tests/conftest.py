import atexit
import gc
import os
import shutil
import tempfile

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MUJOCO_GL", "egl")

# Most of the suite's time was XLA compiling the same programs again: in each of a
# kill test's restarted processes, in each Ray cell, in each module after
# `_free_compiled_code` below. One persistent compilation cache for the run, made
# by the first process (pytest itself, before it starts its xdist workers) and
# inherited by every process after it, compiles each program once. JAX writes an
# entry in place, so a process killed mid-write can leave a torn one: zlib's
# checksum fails on it, and JAX warns and compiles afresh (the warning is let
# through in pyproject.toml), so a torn entry costs a compilation, never a result.
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _cache = tempfile.mkdtemp(prefix="infuser-tests-xla-cache-")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _cache
    atexit.register(shutil.rmtree, _cache, ignore_errors=True)

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_numpy_rank_promotion", "raise")
# Read from the environment when jax was first imported, which a plugin may have
# done before this file ran.
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])


@pytest.fixture
def getkey():
    keys = iter(jax.random.split(jax.random.key(1234), 1000))
    return lambda: next(keys)


@pytest.fixture(scope="module", autouse=True)
def _free_compiled_code():
    """Each module's compiled XLA executables are let go when it ends. XLA:CPU maps
    each executable's code into memory of its own, and the suite's thousands of
    them, all cached, reached the kernel's limit on one process's memory maps
    (vm.max_map_count, 65530): LLVM could not place the next one's code and the run
    aborted. Two test modules alone left about 15000 maps."""
    yield
    jax.clear_caches()
    gc.collect()
