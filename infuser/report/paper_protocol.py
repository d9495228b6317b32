"""The paper's own figure for each Throttled-BC cell, beside ours.

The paper scores a run by "a smoothed average of the average metrics over a fixed
window during training", from 15-rollout evaluations made along the way, "the
same window for all models" so that all have seen as much data, then mean ± σ
across seeds (its appendix, Evaluation Protocol). Ours is a final evaluation of
the finished checkpoint on 100 held-out rollouts a seed. A model that learns more
slowly looks worse under the paper's protocol and not under ours.

The window here, per environment and T: the evaluation steps that every model
of the paper's four which ran that cell has in its tracked evaluations
(`evals.jsonl`), from half the last such step to it; another model (ACT) is
scored over the same window if it tracked those steps. Each seed's figure is
its mean over the window; the cell's is their mean ± σ across seeds.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from infuser.core.config import PAPER_MODELS
from infuser.learn import runs

Results = dict[str, dict[int, dict[str, Any]]]
KEYS = ("r_max", "r_sum")


def _evals(grid: Path, model: str, T: int) -> dict[int, list[dict[str, Any]]]:
    rows = runs.read_jsonl(runs.throttled(grid, model, T) / runs.EVALS)
    return {int(r["step"]): r["members"] for r in rows}


def window(steps: list[set[int]]) -> list[int]:
    """The common evaluation steps from half the last one to it ([] if none)."""
    common = set.intersection(*steps) if steps else set()
    if not common:
        return []
    last = max(common)
    return sorted(s for s in common if s >= last / 2)


def paper_protocol(grid: Path, res: Results) -> Results:
    """model -> T -> the paper-protocol figures of each run in `res` (mean and σ
    of r_max and r_sum, the window's steps and its rollouts a seed); a cell with
    no common window is left out."""
    out: Results = {}
    for T in sorted({T for byT in res.values() for T in byT}):
        models = [m for m, byT in res.items() if T in byT]
        evals = {m: _evals(grid, m, T) for m in models}
        # The paper's table sets the window; a model beyond it (ACT) gets the
        # same one if it tracked those steps.
        setters = [m for m in models if m in PAPER_MODELS] or models
        steps = window([set(evals[m]) for m in setters])
        if not steps:
            continue
        for m in models:
            if not set(steps) <= set(evals[m]):
                continue
            rows = [evals[m][s] for s in steps]
            seeds = len(rows[0])
            fig: dict[str, Any] = {
                "window_steps": steps,
                "rollouts": int(sum(r[0]["rollouts"] for r in rows)),
            }
            for key in KEYS:
                per_seed = [
                    float(np.mean([r[i][f"{key}_mean"] for r in rows]))
                    for i in range(seeds)
                ]
                fig[f"{key}_mean"] = float(np.mean(per_seed))
                fig[f"{key}_std"] = float(np.std(per_seed))
            out.setdefault(m, {})[T] = fig
    return out


def record_fields(pp: Results, model: str, T: int) -> dict[str, Any]:
    """A summary record's paper-protocol fields (null, with the reason, where the
    cell has no window)."""
    fig = pp.get(model, {}).get(T)
    if fig is None:
        return {
            "r_max_paper_protocol_mean": None,
            "r_max_paper_protocol_std": None,
            "paper_protocol_note": "no window: the paper's models of the cell share "
            "no tracked evaluation step, or this run did not track the window's",
        }
    return {
        "r_max_paper_protocol_mean": fig["r_max_mean"],
        "r_max_paper_protocol_std": fig["r_max_std"],
        "paper_protocol_window_steps": fig["window_steps"],
        "paper_protocol_rollouts_per_seed": fig["rollouts"],
    }
