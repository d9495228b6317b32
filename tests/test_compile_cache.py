"""The `infuser` command's persistent compilation cache: one folder per CPU and
jaxlib, off on request, and never over a folder the user chose."""

import jax
import pytest

from infuser.learn import compile_cache
from infuser.learn.compile_cache import enable_compile_cache, machine_fingerprint

KEYS = (
    "jax_compilation_cache_dir",
    "jax_persistent_cache_min_compile_time_secs",
    "jax_compilation_cache_max_size",
)


@pytest.fixture
def jax_cache_settings():
    before = {k: jax.config.values[k] for k in KEYS}
    yield
    for k, v in before.items():
        jax.config.update(k, v)


def test_a_cpu_with_other_flags_gets_another_folder():
    avx2 = "model name : AMD EPYC|flags : fpu sse avx2"
    avx512 = "model name : AMD EPYC|flags : fpu sse avx2 avx512f"
    assert machine_fingerprint(avx2) == machine_fingerprint(avx2)
    assert machine_fingerprint(avx2) != machine_fingerprint(avx512)
    assert len(machine_fingerprint()) == 12


def test_the_cache_goes_to_this_machines_folder(
    tmp_path, monkeypatch, jax_cache_settings
):
    jax.config.update("jax_compilation_cache_dir", None)
    monkeypatch.setenv("INFUSER_XLA_CACHE", str(tmp_path))
    folder = enable_compile_cache()
    assert folder == tmp_path / machine_fingerprint()
    assert jax.config.values["jax_compilation_cache_dir"] == str(folder)
    assert jax.config.values["jax_persistent_cache_min_compile_time_secs"] == 0.0
    assert jax.config.values["jax_compilation_cache_max_size"] == (
        compile_cache.MAX_BYTES
    )


def test_off_and_a_folder_already_chosen_are_left_alone(
    tmp_path, monkeypatch, jax_cache_settings
):
    jax.config.update("jax_compilation_cache_dir", None)
    monkeypatch.setenv("INFUSER_XLA_CACHE", "off")
    assert enable_compile_cache() is None
    assert jax.config.values["jax_compilation_cache_dir"] is None
    jax.config.update("jax_compilation_cache_dir", str(tmp_path / "mine"))
    monkeypatch.setenv("INFUSER_XLA_CACHE", str(tmp_path / "ours"))
    assert enable_compile_cache() is None
    assert jax.config.values["jax_compilation_cache_dir"] == str(tmp_path / "mine")
