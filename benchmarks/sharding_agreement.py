"""How far training split over devices and processes lands from one device.

`python -m benchmarks.sharding_agreement`

Trains the small oscillator ensemble of `tests/test_sharding.py` (2 members, with
and without memory) on 1, 2 and 4 forced CPU devices and over two processes on
this machine (jax.distributed, Gloo), and prints the largest weight difference
from the one-device run.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from tests.test_sharding import _two_process_weights, _weights


def main() -> None:
    tmp = Path(tempfile.mkdtemp())
    one = _weights(1, tmp / "1")
    runs = {f"{d} devices": _weights(d, tmp / str(d)) for d in (2, 4)}
    runs["2 processes"] = _two_process_weights(tmp / "two")[0]
    scale = max(float(np.max(np.abs(a))) for a in one["0"])
    print(f"one device: {len(one['0'])} arrays, largest |w| {scale:.2f}")
    for name, got in runs.items():
        for memory in ("0", "2"):
            diff = max(
                float(np.max(np.abs(a - b)))
                for a, b in zip(one[memory], got[memory], strict=True)
            )
            print(f"{name}, memory {memory}: max |w - w_1device| = {diff:.2e}")


if __name__ == "__main__":
    main()
