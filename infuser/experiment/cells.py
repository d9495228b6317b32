"""A grid's unit of work: one training run and what it warm-starts from."""

from __future__ import annotations

import dataclasses
from pathlib import Path


@dataclasses.dataclass(frozen=True)
class Cell:
    """One training run of a grid. `after`: the positions, in the grid's list of
    cells, of the cells whose weights this one warm-starts from."""

    label: str
    run_dir: Path
    model: str
    T: int
    steps: int
    lr: float
    constant_lr: bool
    init_from: Path | None = None
    p_drop: float = 0.0
    delay: int = 0  # TrainConfig.delay, in control steps
    stretch: int = 0  # TrainConfig.stretch: continue-mode windows
    track: bool = True
    after: tuple[int, ...] = ()
