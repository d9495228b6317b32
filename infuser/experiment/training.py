"""One cell of a grid: its training run, with evaluations along the way, resumed
where it stopped and skipped once its result is written."""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from infuser.experiment.cells import Cell
from infuser.experiment.provenance import env_record
from infuser.experiment.summary import final_summary
from infuser.learn import runs
from infuser.learn.atomic import write_json_atomic
from infuser.learn.checkpoint import read as read_checkpoint
from infuser.learn.config import TrainConfig
from infuser.learn.loop import train
from infuser.learn.schedule import stop_reason

if TYPE_CHECKING:
    from infuser.experiment.grid import Grid


def run_cell(grid: Grid, cell: Cell, *, wait: bool) -> dict[str, Any]:
    """The cell's result: read when written, else trained (resumed) and evaluated
    while holding its directory's lock (`runs.Busy` without `wait`)."""
    result_path = cell.run_dir / runs.RESULT
    if result_path.exists():
        return json.loads(result_path.read_text())
    if cell.init_from is not None and not cell.init_from.exists():
        raise RuntimeError(
            f"{cell.run_dir} warm-starts from {cell.init_from}, missing."
        )
    with runs.hold(cell.run_dir, wait=wait):
        # Finished by the process this one waited for.
        if result_path.exists():
            return json.loads(result_path.read_text())
        return _train_and_evaluate(grid, cell)


def _train_and_evaluate(grid: Grid, cell: Cell) -> dict[str, Any]:
    run_dir, model, T, steps = cell.run_dir, cell.model, cell.T, cell.steps
    init_from, p_drop, track = cell.init_from, cell.p_drop, cell.track
    result_path = run_dir / runs.RESULT
    run_dir.mkdir(parents=True, exist_ok=True)
    e = grid.exp
    tc = TrainConfig(
        T=T,
        batch_size=grid.proto.batch_size,
        min_lr=cell.lr,
        constant_lr=cell.constant_lr,
        max_steps=steps,
        eval_every=min(e.eval_every, e.held_out_every),
        # Often enough that a run cut off (a session's end) loses minutes,
        # not an evaluation interval; resuming is exact, so results match.
        checkpoint_every=min(e.eval_every, 1000),
        seeds=grid.seeds,
        p_drop=p_drop,
        delay=cell.delay,
        stretch=cell.stretch,
        precision=e.precision,
        stop_on=e.stop_on,
        stall_epochs=e.stall_epochs,
        stop_epochs=e.stop_epochs,
        max_seconds=e.budget(finetune=init_from is not None),
        anneal=e.anneal,
        total_steps=steps,
        stored_memory=e.stored_memory,
        chain=e.chain,
        hidden=grid.hidden,
        hidden_weight=e.hidden_weight if grid.hidden else 0.0,
    )
    pc = grid.policy_config(model)
    evals = runs.read_jsonl(run_dir / runs.EVALS, repair=True)
    done_steps = {r["step"] for r in evals}
    targets = list(range(e.eval_every, steps + 1, e.eval_every)) if track else []
    if not targets or targets[-1] != steps:
        targets.append(steps)
    t0 = time.perf_counter()
    for target in targets:
        if target in done_steps:
            continue
        train(
            run_dir,
            pc,
            dataclasses.replace(tc, max_steps=target),
            grid.episodes,
            resume=True,
            init_from=init_from,
            progress=False,
            env=env_record(grid.env, grid.meta["env_config"]),
        )
        header, _ = read_checkpoint(run_dir / runs.CHECKPOINT)
        stop = stop_reason(header)
        if stop is not None:
            target = int(header["step"])
        if track and target not in done_steps:
            _record_evaluation(grid, run_dir, T, target, evals)
        if stop is not None:
            break
    header, _ = read_checkpoint(run_dir / runs.CHECKPOINT)
    result: dict[str, Any] = {
        "model": model,
        "T": T,
        "steps": steps,
        "steps_run": int(header["step"]),
        "stop": stop_reason(header),
        "p_drop": p_drop,
        # Wall time of the invocation that finished the run.
        "seconds": time.perf_counter() - t0,
    }
    if track:
        evals = sorted(evals, key=lambda r: r["step"])
        window = evals[-e.window :]
        per_seed = {
            k: [
                float(np.mean([r["members"][i][f"{k}_mean"] for r in window]))
                for i in range(grid.seeds)
            ]
            for k in ("r_max", "r_sum")
        }
        result.update(
            window_steps=[r["step"] for r in window],
            per_seed=per_seed,
            **{
                f"{k}_{s}": float(getattr(np, s)(v))
                for k, v in per_seed.items()
                for s in ("mean", "std")
            },
        )
        if e.final_rollouts:
            members = grid.evaluate(run_dir / runs.CHECKPOINT, T, e.final_rollouts)
            result["final"] = final_summary(members)
    write_json_atomic(result_path, result)
    return result


def _record_evaluation(
    grid: Grid, run_dir: Path, T: int, step: int, evals: list[dict[str, Any]]
) -> None:
    members = grid.evaluate(run_dir / runs.CHECKPOINT, T, grid.exp.eval_rollouts)
    row = {"step": step, "members": members}
    runs.append_jsonl(run_dir / runs.EVALS, row)
    evals.append(row)
    grid.log(
        f"  {run_dir.relative_to(grid.dir)} step {step}: r_max "
        + " ".join(f"{m['r_max_mean']:.3f}" for m in members)
        + "  r_sum "
        + " ".join(f"{m['r_sum_mean']:.2f}" for m in members)
    )
