"""Carry an experiment grid from one machine to the next through the committed
results, since run directories (datasets, checkpoints) are not committed.

`keep` copies into `RESULTS/checkpoints/GRID/...` the checkpoints that the rest of
a grid still needs: each model's T0 run, which every fine-tune warm-starts from,
its Dropped-BC and Delayed-BC fine-tunes, which the sweeps evaluate, and any run
that has not finished, so that it resumes where it stopped instead of from scratch. With
each checkpoint go its run's JSON files, as of the same moment, and an unfinished
run's stored memory unless it is left behind (`memory=False`: it is as large as
the training set's windows times the memory width), when the resumed run refills
it from the checkpoint's weights.

`restore` puts the committed runs back under a run root: a finished run's JSON,
an unfinished one's JSON with its checkpoint. It never overwrites: a run already
under the root is left as it is. The datasets are collected again by the grid
(collection is seeded, so they come out the same).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path

from infuser.experiment.presets import PROTOCOLS
from infuser.learn import runs
from infuser.learn.atomic import write_bytes_atomic
from infuser.learn.checkpoint import CheckpointError, read_verified_bytes

CHECKPOINTS = "checkpoints"
RUNS = "runs"


@dataclasses.dataclass(frozen=True)
class Restored:
    """What `restore` did, each a list of run directories under the root."""

    finished: list[Path]
    resumable: list[Path]
    skipped: list[Path]


def _run_dirs(grid: Path) -> list[Path]:
    """Every run directory of a grid (those holding a config), data aside."""
    return sorted(
        p.parent
        for phase in grid.iterdir()
        if phase.is_dir() and phase.name != "data"
        for p in phase.rglob(runs.CONFIG)
    )


def _needed_later(grid: Path) -> Callable[[Path], bool]:
    """Whether a run of `grid` is one that later cells or a resume still need."""
    env, _ = runs.grid_parts(grid)
    if env not in PROTOCOLS:
        raise ValueError(
            f"{grid} is not a grid directory: expected ENV-PRESET with ENV one of "
            f"{', '.join(sorted(PROTOCOLS))}, got {grid.name!r}."
        )
    T0 = PROTOCOLS[env].Ts[0]

    def needed(run: Path) -> bool:
        model = run.parent.name
        return (
            run
            in (
                runs.throttled(grid, model, T0),
                runs.dropped_finetune(grid, model),
                runs.continue_finetune(grid, model),
                runs.delayed_finetune(grid, model),
            )
            or not (run / runs.RESULT).exists()
        )

    return needed


def _copy(src: Path, dst: Path) -> None:
    write_bytes_atomic(dst, src.read_bytes())


def _json_files(run: Path) -> list[Path]:
    return [p for p in run.iterdir() if p.suffix in (".json", ".jsonl")]


def keep(
    root: str | Path, results: str | Path, grid_name: str, *, memory: bool = True
) -> list[Path]:
    """Copy the checkpoints grid `grid_name` under `root` still needs, with their
    runs' JSON, into `results`; drop kept checkpoints of fine-tunes that have
    finished since. An unfinished run's stored memory (`runs.RECEIVED`) goes with
    its checkpoint, so that it resumes exactly on another machine, unless
    `memory` is False. Returns the kept checkpoints' paths under `results`."""
    grid = Path(root) / grid_name
    if not grid.is_dir():
        raise FileNotFoundError(f"No grid {grid_name!r} under {root}.")
    dest = Path(results) / CHECKPOINTS / grid_name
    needed = _needed_later(grid)
    kept = []
    for run in _run_dirs(grid):
        rel = run.relative_to(grid)
        target = dest / rel / runs.CHECKPOINT
        ckpt = run / runs.CHECKPOINT
        received = run / runs.RECEIVED
        with_memory = memory and received.exists() and not (run / runs.RESULT).exists()
        if not with_memory:
            # A finished run needs none; an older step's kept copy would be
            # passed over on resume.
            (dest / rel / runs.RECEIVED).unlink(missing_ok=True)
        if not needed(run):
            target.unlink(missing_ok=True)
            continue
        if not ckpt.exists():
            # A run restored without its weights: its committed copy, if any,
            # is the only one left.
            continue
        # Verified before it replaces a good copy: a torn file is refused. The
        # stored memory first, as training writes it: a memory newer than its
        # checkpoint is passed over on resume, which then refills it.
        if with_memory:
            _copy(received, dest / rel / runs.RECEIVED)
        write_bytes_atomic(target, read_verified_bytes(ckpt))
        for p in _json_files(run):
            _copy(p, Path(results) / RUNS / grid_name / rel / p.name)
        kept.append(target)
    return kept


def restore(results: str | Path, root: str | Path) -> Restored:
    """Put the committed runs of every grid in `results` back under `root`."""
    results, root = Path(results), Path(root)
    committed = results / RUNS
    if not committed.is_dir():
        raise FileNotFoundError(
            f"{results} holds no committed runs: expected {committed}/GRID/..."
        )
    finished: list[Path] = []
    resumable: list[Path] = []
    skipped: list[Path] = []
    for grid in sorted(p for p in committed.iterdir() if p.is_dir()):
        for run in _run_dirs(grid):
            rel = run.relative_to(grid)
            target = root / grid.name / rel
            ckpt = results / CHECKPOINTS / grid.name / rel / runs.CHECKPOINT
            done = (run / runs.RESULT).exists()
            if target.exists() and any(target.iterdir()):
                skipped.append(target)
                continue
            if not done and not ckpt.exists():
                # Its evaluations without its weights would not resume: the run
                # starts again from scratch when the grid reaches it.
                continue
            if ckpt.exists():
                try:
                    data = read_verified_bytes(ckpt)
                except CheckpointError as e:
                    raise CheckpointError(
                        f"Refusing to restore {rel} of {grid.name}: {e}"
                    ) from None
                write_bytes_atomic(target / runs.CHECKPOINT, data)
                received = ckpt.parent / runs.RECEIVED
                if received.exists():
                    _copy(received, target / runs.RECEIVED)
            for p in _json_files(run):
                _copy(p, target / p.name)
            (finished if done else resumable).append(target)
        # Dropped-BC's per-p_drop evaluations sit beside the runs.
        for p in sorted((grid / "dropped").glob("*/*.json")):
            target = root / grid.name / p.relative_to(grid)
            if not target.exists():
                _copy(p, target)
    return Restored(finished, resumable, skipped)
