"""A grid process's memory, cell after cell.

`python -m benchmarks.grid_memory --env vbic --preset P --root runs/experiments
[--models infuser,sb] [--steps 20] [--rollouts 2] [--clear]`

Runs one short T0 cell per model, one after another in this process: its
training through `Grid.run_cell`, then its evaluation through `Grid.evaluate`, on
the grid's own dataset under `--root` (collected first if missing) and its own
configuration, shortened to `--steps` steps, with `--rollouts` rollouts per seed
(a grid's final evaluation has 100). The run directories are temporary, inside
the grid's. After each part it prints the process's resident memory, its peak
during that part, its count of memory maps and the bytes of JAX arrays still
alive: what one part leaves behind for the next shows as the growth between rows.
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MUJOCO_GL", "egl")

import jax  # noqa: E402

from infuser.experiment.cells import Cell
from infuser.experiment.configs import get_preset
from infuser.experiment.grid import Grid
from infuser.learn import runs


def _status_kib(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise KeyError(field)


def _reset_peak() -> None:
    # Linux: writing 5 resets the process's VmHWM to its current RSS.
    Path("/proc/self/clear_refs").write_text("5")


def _row(label: str, t0: float) -> str:
    gc.collect()
    live = sum(a.nbytes for a in jax.live_arrays())
    maps = len(Path("/proc/self/maps").read_text().splitlines())
    return (
        f"{label:30s} RSS {_status_kib('VmRSS') / 2**20:6.2f} GiB  peak "
        f"{_status_kib('VmHWM') / 2**20:6.2f} GiB  maps {maps:6d}  live JAX "
        f"arrays {live / 2**20:6.1f} MiB  ({time.perf_counter() - t0:5.0f} s)"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env", default="bic")
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--root", default="runs/experiments")
    ap.add_argument("--models", default="infuser,sb")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--rollouts", type=int, default=2)
    ap.add_argument(
        "--clear",
        action="store_true",
        help="let go of JAX's compiled programs between cells (jax.clear_caches)",
    )
    a = ap.parse_args()

    # The preset's name is kept, so the grid finds its dataset under --root.
    exp = dataclasses.replace(
        get_preset(a.preset).for_env(a.env),
        steps_t0=a.steps,
        eval_every=a.steps,
        window=1,
        held_out_every=a.steps,
    )
    grid = Grid(a.root, a.env, exp, seeds=a.seeds, log=lambda _: None)
    t0 = time.perf_counter()
    grid.episodes  # noqa: B018 - loaded before the first row, as a grid does
    print(
        f"{a.env}, preset {a.preset}: {a.seeds} seeds, {a.steps} steps and "
        f"{a.rollouts} rollouts per seed per cell"
    )
    print(_row("dataset loaded", t0))
    T0 = grid.proto.Ts[0]
    # Inside the grid's directory, where a grid's run directories are.
    with tempfile.TemporaryDirectory(dir=grid.dir, prefix="grid-memory-") as tmp:
        for i, model in enumerate(a.models.split(",")):
            if i and a.clear:
                jax.clear_caches()
            cell = Cell(
                f"{model} T={T0}",
                Path(tmp) / f"{i}-{model}",
                model,
                T0,
                a.steps,
                grid.proto.lr_t0,
                grid.proto.constant_lr_t0,
                track=False,
            )
            _reset_peak()
            grid.run_cell(cell)
            print(_row(f"{cell.label}: trained", t0))
            _reset_peak()
            grid.evaluate(cell.run_dir / runs.CHECKPOINT, T0, a.rollouts)
            print(_row(f"{cell.label}: evaluated", t0))


if __name__ == "__main__":
    main()
