"""XLA's persistent compilation cache, for every `infuser` command.

Each command starts a process that compiles its policies' programs again: a
BiC evaluation spent about 20 of its first 30 seconds compiling. With the cache
a later process loads the compiled program instead. XLA compiles for the CPU it
runs on, so the cache lives in a folder of its own per CPU (its model and
feature flags) and jaxlib version: a folder shared between machines never hands
one CPU another's instructions.

`INFUSER_XLA_CACHE=off` turns it off; `INFUSER_XLA_CACHE=DIR` moves it (default
`$XDG_CACHE_HOME/infuser/xla`, else `~/.cache/infuser/xla`). A cache folder set
through JAX's own `JAX_COMPILATION_CACHE_DIR` is left as it is.
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import platform
from pathlib import Path

import jax
import jaxlib

# Beyond this the least recently used programs are deleted (JAX's LRU cache,
# which needs the filelock package to guard the folder between processes).
MAX_BYTES = 2 * 2**30


def machine_fingerprint(cpu: str | None = None) -> str:
    """12 hex digits naming this CPU (model and feature flags, from
    /proc/cpuinfo where there is one), its architecture and jaxlib's version."""
    if cpu is None:
        cpu = _cpuinfo()
    text = f"{platform.machine()}|{jaxlib.__version__}|{cpu}"
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def _cpuinfo() -> str:
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return platform.processor()
    keep = ("model name", "flags", "Features", "CPU part")
    return "|".join(sorted({ln for ln in lines if ln.split(":")[0].strip() in keep}))


def enable_compile_cache() -> Path | None:
    """Point JAX at this machine's cache folder (see the module's docstring);
    returns it, or None where the cache is off or set elsewhere."""
    choice = os.environ.get("INFUSER_XLA_CACHE", "")
    if choice == "off" or jax.config.values.get("jax_compilation_cache_dir"):
        return None
    base = Path(choice) if choice else _default_base()
    folder = base / machine_fingerprint()
    jax.config.update("jax_compilation_cache_dir", str(folder))
    # Even the programs that compile in under a second: an evaluation compiles
    # dozens of them.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    if importlib.util.find_spec("filelock") is not None:
        jax.config.update("jax_compilation_cache_max_size", MAX_BYTES)
    return folder


def _default_base() -> Path:
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "infuser" / "xla"
