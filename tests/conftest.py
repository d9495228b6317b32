import gc
import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MUJOCO_GL", "egl")

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_numpy_rank_promotion", "raise")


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
