"""Where a run and an experiment grid keep their files, and the JSON-lines files
in them: the one place that knows these paths.

    RUN/config.json      the policy and training configs (train)
    RUN/metrics.jsonl    one row per held-out loss evaluation (train)
    RUN/evals.jsonl      one row per rollout evaluation (the grid)
    RUN/result.json      a finished run's figures (the grid)
    RUN/checkpoint.ckpt  weights, optimiser and schedule state (train)

    GRID = ROOT/{env}-{preset}
    GRID/data/                                 the expert dataset
    GRID/throttled/{model}/T{T}/               one run per model and T
    GRID/dropped/{model}/finetune/             the run trained with drops
    GRID/dropped/{model}/{mode}_p{p:.1f}.json  its evaluation per drop rate

    DIR.lock beside a run directory or GRID/data: held by the process writing it
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

CONFIG = "config.json"
METRICS = "metrics.jsonl"
EVALS = "evals.jsonl"
RESULT = "result.json"
CHECKPOINT = "checkpoint.ckpt"
# Stored memory (TrainConfig.stored_memory) at the checkpoint's step.
RECEIVED = "received.npz"
# A grid's resolved preset, in full (infuser.experiment.grid).
PRESET = "preset.json"


def grid_dir(root: str | Path, env: str, preset_name: str) -> Path:
    return Path(root) / f"{env}-{preset_name}"


def grid_parts(grid: Path) -> tuple[str, str]:
    """(env, preset name) of a grid directory made by `grid_dir`."""
    env, _, preset_name = grid.name.partition("-")
    return env, preset_name


def data_dir(grid: Path) -> Path:
    return grid / "data"


def throttled(grid: Path, model: str, T: int) -> Path:
    return grid / "throttled" / model / f"T{T}"


def dropped_finetune(grid: Path, model: str) -> Path:
    return grid / "dropped" / model / "finetune"


def continue_finetune(grid: Path, model: str) -> Path:
    """Dropped-BC's fine-tune whose dropped images lengthen the interval."""
    return grid / "dropped" / model / "finetune-continue"


def dropped_result(grid: Path, model: str, mode: str, p: float) -> Path:
    return grid / "dropped" / model / f"{mode}_p{p:.1f}.json"


def delayed_finetune(grid: Path, model: str) -> Path:
    return grid / "delayed" / model / "finetune"


def delayed_result(grid: Path, model: str, setting: str, delay_ms: float) -> Path:
    return grid / "delayed" / model / f"{setting}_d{delay_ms:g}ms.json"


def delayed_results(grid: Path, model: str, setting: str) -> list[Path]:
    return sorted((grid / "delayed" / model).glob(f"{setting}_d*ms.json"))


class Busy(RuntimeError):
    """Another process holds the directory (it is training that run or collecting
    that dataset)."""


@contextlib.contextmanager
def hold(directory: Path, *, wait: bool = True) -> Iterator[None]:
    """Hold `directory` for this process, so that two grid processes never write
    one run or one dataset at once; without `wait`, raise `Busy` if another
    process holds it. The lock file sits beside the directory, where nothing that
    reads or copies the directory sees it. The kernel releases the lock when its
    holder exits, however it exits (SIGKILL included), so what a dead process
    left is free to resume."""
    directory.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(directory.with_name(directory.name + ".lock"), os.O_RDWR | os.O_CREAT)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
        except BlockingIOError:
            raise Busy(f"{directory} is held by another process.") from None
        yield
    finally:
        os.close(fd)


def dropped_results(grid: Path, model: str, mode: str) -> list[Path]:
    return sorted((grid / "dropped" / model).glob(f"{mode}_p*.json"))


def read_jsonl(path: Path, *, repair: bool = False) -> list[dict[str, Any]]:
    """The rows of a JSON-lines file ([] if it does not exist). A torn last line
    (a writer killed mid-row) is left out and, with `repair`, cut from the file so
    that the next row appended starts on a line of its own; a corrupt line
    anywhere else is an error."""
    if not path.exists():
        return []
    rows = []
    lines = path.read_text().splitlines()
    for k, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            if k != len(lines) - 1:
                raise RuntimeError(
                    f"{path} line {k + 1} is corrupt (not JSON): {line[:80]!r}"
                ) from None
            if repair:
                write_jsonl(path, rows)
    return rows


def write_jsonl(path: Path, rows: list[dict[str, Any]]) -> None:
    """Replace the file with `rows`, atomically."""
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text("".join(json.dumps(r) + "\n" for r in rows))
    os.replace(tmp, path)


def append_jsonl(path: Path, row: dict[str, Any]) -> None:
    with path.open("a") as f:
        f.write(json.dumps(row) + "\n")
        f.flush()


def keep_jsonl(path: Path, keep: Callable[[dict[str, Any]], bool]) -> None:
    """Drop the rows for which `keep` is false (e.g. those logged after the
    checkpoint a run resumes from, which it will log again)."""
    write_jsonl(path, [r for r in read_jsonl(path) if keep(r)])
