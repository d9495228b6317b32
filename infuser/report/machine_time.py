"""How long each run of a grid trained: the machine time a reader needs to plan
a rerun, read from the `seconds` every finished run records."""

from __future__ import annotations

import functools
import json
from collections.abc import Callable
from pathlib import Path

from infuser.core.config import MODEL_NAMES, MODELS
from infuser.learn import runs

# Fine-tunes beside the Throttled-BC runs: (column, run directory of a model).
_FINETUNES = (
    ("Dropped-BC fine-tune", runs.dropped_finetune),
    ("continue-trained fine-tune", runs.continue_finetune),
    ("Delayed-BC fine-tune", runs.delayed_finetune),
)


def _seconds(run: Path) -> float | None:
    try:
        return float(json.loads((run / runs.RESULT).read_text())["seconds"])
    except (OSError, KeyError, TypeError, ValueError):
        return None  # unfinished, or a result from before runs timed themselves


def machine_time_table(grid: Path, Ts: tuple[int, ...]) -> list[str]:
    """Hours of training per model and run, with each model's total; empty when
    no run has finished. Evaluations are not in it: their JSON keeps no time."""
    cols: list[tuple[str, Callable[[Path, str], Path]]] = [
        (f"T={T}", functools.partial(runs.throttled, T=T)) for T in Ts
    ]
    cols += _FINETUNES
    rows: list[tuple[str, list[float | None]]] = []
    for m in MODELS:
        hours = [
            None if (s := _seconds(run(grid, m))) is None else s / 3600
            for _, run in cols
        ]
        if any(h is not None for h in hours):
            rows.append((m, hours))
    if not rows:
        return []
    used = [i for i in range(len(cols)) if any(h[i] is not None for _, h in rows)]
    head = [cols[i][0] for i in used]
    lines = [
        "Training time (hours of wall time, read from each run's `result.json`; "
        "often beside a second grid process on the same 2 cores):",
        "",
        "| model | " + " | ".join(head) + " | total |",
        "|---|" + "---|" * (len(head) + 1),
    ]
    for m, hours in rows:
        total = sum(h for h in hours if h is not None)
        shown = ["–" if hours[i] is None else f"{hours[i]:.2f}" for i in used]
        lines.append(f"| {MODEL_NAMES[m]} | " + " | ".join(shown) + f" | {total:.2f} |")
    return lines + [""]
