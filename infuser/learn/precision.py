"""Which precision the encoder computes in, from the hardware: bf16 where the
device has native bfloat16 arithmetic (a TPU, an NVIDIA GPU of compute
capability 8.0 or later, a CPU with AMX or AVX512-BF16), fp32 elsewhere. On a
CPU without them XLA emulates bf16, and an encoder step took 8x as long
(`benchmarks.preset_step` on an AVX2 EPYC)."""

from __future__ import annotations

from pathlib import Path

import jax

from infuser.core.config import PRECISIONS

CHOICES = ("auto", *PRECISIONS)
_CPU_FLAGS = ("amx_bf16", "avx512_bf16")


def native_bf16(
    platform: str | None = None,
    capability: str | None = None,
    cpu_flags: str | None = None,
) -> tuple[bool, str]:
    """Whether the default device computes bf16 natively, and why. The
    arguments stand in for what is read from JAX and /proc/cpuinfo."""
    if platform is None:
        device = jax.devices()[0]
        platform = device.platform
        capability = getattr(device, "compute_capability", None)
    if platform == "tpu":
        return True, "a TPU"
    if platform == "gpu":
        try:
            major = int(str(capability).split(".")[0])
        except ValueError:
            return False, f"a GPU of unknown compute capability ({capability})"
        return major >= 8, f"a GPU of compute capability {capability}"
    if cpu_flags is None:
        try:
            cpu_flags = Path("/proc/cpuinfo").read_text()
        except OSError:
            cpu_flags = ""
    words = set(cpu_flags.split())
    have = [f for f in _CPU_FLAGS if f in words]
    if have:
        return True, f"a CPU with {' and '.join(have)}"
    return False, f"a CPU without {' or '.join(_CPU_FLAGS)}"


def resolve(choice: str, **probe: str) -> tuple[str, str]:
    """The precision `choice` ("auto", "fp32" or "bf16") comes to here, and why."""
    if choice not in CHOICES:
        raise ValueError(f"precision must be one of {CHOICES}, got {choice!r}.")
    if choice != "auto":
        return choice, "asked for"
    native, why = native_bf16(**probe)
    return ("bf16" if native else "fp32"), f"auto: {why}"
