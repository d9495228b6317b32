"""A grid's results as the report reads them: per-run JSON under the run layout
of `infuser.runs`, and the records of `summary.json`."""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from infuser.core.config import DELAY_SETTINGS as SETTINGS
from infuser.core.config import MODELS, SWEEP_MODES
from infuser.experiment.configs import find_preset
from infuser.experiment.presets import PROTOCOLS
from infuser.learn import runs
from infuser.report.paper_protocol import paper_protocol, record_fields

# Per model, the metrics rows of its T0 run that carry a test loss.
LossRows = Mapping[str, list[dict[str, Any]]]


def load_json(path: Path) -> dict[str, Any] | None:
    return json.loads(path.read_text()) if path.exists() else None


def figures(res: dict[str, Any]) -> dict[str, Any]:
    """A run's result with its figures from the final evaluation where it has one
    (mean and sigma across seeds, and the standard error)."""
    final = res.get("final")
    if final is None:
        return res
    keys = [f"{k}_{s}" for k in ("r_max", "r_sum") for s in ("mean", "std", "se")]
    return {**res, **{k: final[k] for k in keys}}


def throttled_results(grid: Path, env: str) -> dict[str, dict[int, dict[str, Any]]]:
    out: dict[str, dict[int, dict[str, Any]]] = {}
    for model in MODELS:
        for T in PROTOCOLS[env].Ts:
            res = load_json(runs.throttled(grid, model, T) / runs.RESULT)
            if res is not None:
                out.setdefault(model, {})[T] = figures(res)
    return out


def dropped_results(grid: Path) -> dict[str, dict[str, list[dict[str, Any]]]]:
    """model -> drop mode -> the Dropped-BC points, by p_drop."""
    return _sweep(grid, runs.dropped_results, SWEEP_MODES, "p_drop")


def delayed_results(grid: Path) -> dict[str, dict[str, list[dict[str, Any]]]]:
    """model -> setting -> the Delayed-BC points, by delay."""
    return _sweep(grid, runs.delayed_results, SETTINGS, "delay_ms")


def _sweep(grid: Path, files, modes, key: str) -> dict[str, Any]:
    out: dict[str, dict[str, list[dict[str, Any]]]] = {}
    for model in MODELS:
        for mode in modes:
            rows = [json.loads(p.read_text()) for p in files(grid, model, mode)]
            if rows:
                out.setdefault(model, {})[mode] = sorted(rows, key=lambda r: r[key])
    return out


def summary_records(root: Path) -> list[dict[str, Any]]:
    """One record per finished grid cell under `root`, from the per-run JSON: a
    Throttled-BC run's figure (its final evaluation where the preset has one,
    else its last evaluations' mean), or one Dropped-BC (mode, p_drop) point."""
    records = []
    for grid in sorted(p for p in Path(root).iterdir() if p.is_dir() and "-" in p.name):
        env, preset_name = runs.grid_parts(grid)
        if env in PROTOCOLS:
            records += grid_records(
                grid,
                env,
                preset_name,
                throttled_results(grid, env),
                dropped_results(grid),
            )
    return records


def grid_records(grid: Path, env: str, preset_name: str, res, drop) -> list[Any]:
    preset = find_preset(preset_name)
    variant = preset.variant(env) if preset is not None else "default"
    base = {"env": env, "variant": variant, "preset": preset_name}
    pp = paper_protocol(grid, res)
    records = []
    for model, byT in res.items():
        for T, r in sorted(byT.items()):
            records.append(
                {
                    **base,
                    "protocol": "throttled",
                    "model": model,
                    "T": T,
                    "p_drop": 0.0,
                    "drop_mode": None,
                    **run_figures(runs.throttled(grid, model, T), r),
                    **record_fields(pp, model, T),
                }
            )
    T0 = PROTOCOLS[env].Ts[0]
    points = [
        ("dropped", model, mode, row, {"p_drop": row["p_drop"], "drop_mode": mode})
        for model, by_mode in drop.items()
        for mode, rows in by_mode.items()
        for row in rows
    ] + [
        (
            "delayed",
            model,
            setting,
            row,
            {"p_drop": 0.0, "drop_mode": None, "delay_ms": row["delay_ms"]},
        )
        for model, by_setting in delayed_results(grid).items()
        for setting, rows in by_setting.items()
        for row in rows
    ]
    for protocol, model, mode, row, where in points:
        record = {**base, "protocol": protocol, "model": model, "T": T0, **where}
        if protocol == "delayed":
            record["setting"] = mode
        records.append({**record, **_sweep_figures(row["members"]), **_NO_WINDOW})
    return records


# The paper's protocol averages evaluations made along training; a sweep point is
# one evaluation of a finished fine-tune, which tracks none along the way.
_NO_WINDOW = {
    "r_max_paper_protocol_mean": None,
    "r_max_paper_protocol_std": None,
    "paper_protocol_note": "a sweep point is one evaluation of the finished "
    "fine-tune, which tracks no evaluations along its training: no window to average",
}


def _sweep_figures(ms: list[dict[str, Any]]) -> dict[str, Any]:
    """A sweep point's seeds, rollouts and figures across its members."""
    return {
        "seeds": len(ms),
        "rollouts_per_seed": ms[0]["rollouts"],
        **{
            f"{k}_{s}": float(getattr(np, s)([m[f"{k}_mean"] for m in ms]))
            for k in ("r_max", "r_sum")
            for s in ("mean", "std")
        },
        "success_mean": float(np.mean([m["success"] for m in ms])),
    }


def run_figures(run: Path, res: dict[str, Any]) -> dict[str, Any]:
    """Seeds, rollouts per seed and the figures of a run (`figures` applied)."""
    final = res.get("final")
    if final is not None:
        rollouts = final["rollouts_per_seed"]
    else:
        window = set(res["window_steps"])
        evals = runs.read_jsonl(run / runs.EVALS)
        rollouts = sum(
            r["members"][0]["rollouts"] for r in evals if r["step"] in window
        )
    keys = [f"{k}_{s}" for k in ("r_max", "r_sum") for s in ("mean", "std", "se")]
    return {
        "seeds": len(res["per_seed"]["r_max"]),
        "rollouts_per_seed": rollouts,
        **{k: res[k] for k in keys if k in res},
    }


def loss_rows(grid: Path, model: str, T: int) -> list[dict[str, Any]]:
    """A run's metrics rows with a test loss (none without a test split)."""
    rows = runs.read_jsonl(runs.throttled(grid, model, T) / runs.METRICS)
    return [r for r in rows if r.get("test_loss") and r.get("train_loss")]


def end_losses(row: Mapping[str, Any]) -> tuple[float, float]:
    """Test loss and train − test gap of one metrics row, mean across seeds."""
    test = float(np.mean(row["test_loss"]))
    return test, float(np.mean(row["train_loss"])) - test
