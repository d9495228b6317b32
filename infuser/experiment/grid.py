"""The paper's protocols as a resumable grid: Throttled-BC and Dropped-BC, and
Delayed-BC beyond the paper.

- Throttled-BC: each model trains at T0 on the expert dataset, then fine-tunes,
  warm-started from its T0 weights, at every larger T on the same episodes re-paired.
  Every `eval_every` training steps each seed runs `eval_rollouts` closed-loop
  rollouts; a run's figure is the mean of its last `window` evaluations (the same
  training steps for every model), then mean and sigma across seeds.
- Dropped-BC: the T0 models fine-tune at p_drop = 0.1, then each seed is evaluated
  over `drop_rollouts` rollouts at every p_drop in `drop_grid`, for both drop modes
  ("stale": the interval restarts when an image was due, as the paper; "continue":
  the interval runs on until an image arrives); with `continue-trained`, a
  second fine-tune whose dropped images lengthen the interval (`drop_stretch`),
  evaluated in `continue` mode.
- Delayed-BC: the T0 models fine-tune with every image arriving
  `delay_finetune` control steps after it was taken, then each seed is evaluated
  over `drop_rollouts` rollouts at every delay in `delay_grid`, with the images'
  capture stamps ("stamped") and stamped at arrival ("naive"; `sim.delayed`).

Layout under `root/{env}-{preset}/`: `data/` (the expert dataset),
`throttled/{model}/T{T}/`, `dropped/{model}/finetune[-continue]/` and
`delayed/{model}/finetune/` (training run directories, each with `evals.jsonl` and,
once complete, `result.json`), `dropped/{model}/{mode}_p{p}.json` and
`delayed/{model}/{setting}_d{ms}ms.json`. A re-run skips whatever has its result
file and resumes whatever was interrupted (training from its checkpoint,
evaluations from the last step recorded).

A grid's data are `collection`'s, how one cell trains and is evaluated is
`training`'s; here are the cells of each protocol and the order they run in.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

from infuser.core.actions import ActionSpec
from infuser.core.config import CONTINUE_TRAINED, DROP_MODES, PolicyConfig
from infuser.core.streams import Episode
from infuser.experiment.cells import Cell
from infuser.experiment.collection import GridData
from infuser.experiment.presets import ExperimentPreset, policy_config
from infuser.experiment.summary import _check_models, check_drop_modes
from infuser.experiment.training import run_cell
from infuser.learn import runs
from infuser.learn.atomic import write_json_atomic
from infuser.sim import envs
from infuser.sim import seeds as seed_ranges
from infuser.sim.data import load_episodes
from infuser.sim.delayed import SETTINGS, evaluate_delayed
from infuser.sim.evaluate import evaluate_checkpoint, summarise


@dataclasses.dataclass(frozen=True)
class GridSpec:
    """What rebuilds a Grid in another process (an executor's worker)."""

    root: Path
    env: str
    exp: ExperimentPreset
    seeds: int

    def grid(self) -> Grid:
        return Grid(self.root, self.env, self.exp, seeds=self.seeds)


# runtime_checkable: the suite's annotation checks test `executor` arguments.
@runtime_checkable
class Executor(Protocol):
    """Runs a grid's cells, each after the cells it warm-starts from."""

    def run(self, spec: GridSpec, cells: list[Cell]) -> list[dict[str, Any]]: ...


class Grid(GridData):
    """One environment at one preset: its dataset, policies and run directories.

    Building a Grid does no work. Its expert data are collected by `collect()`,
    which everything that needs them calls first, after checking its own
    arguments, so a bad argument is refused before any collection."""

    def __init__(
        self,
        root: str | Path,
        env: str,
        exp: ExperimentPreset,
        *,
        seeds: int = 3,
        log: Callable[[str], None] = print,
        workers: int = 2,
    ):
        exp = exp.for_env(env)
        self.proto = exp.env_protocol(env)
        self.env, self.exp, self.seeds, self.log = env, exp, seeds, log
        self.root = Path(root)
        self.dir = runs.grid_dir(root, env, exp.name)
        self.data = runs.data_dir(self.dir)
        cfg = exp.env_config(env)
        T0 = self.proto.Ts[0]
        self._env_cfg = dataclasses.replace(cfg, T=T0) if cfg.T != T0 else cfg
        self._workers = workers
        self._meta: dict[str, Any] | None = None
        self._episodes: list[Episode] | None = None

    def at_preset(self, exp: ExperimentPreset) -> Grid:
        return Grid(self.root, self.env, exp, seeds=self.seeds, log=self.log)

    @property
    def meta(self) -> dict[str, Any]:
        return self.collect()

    @property
    def episodes(self) -> list[Episode]:
        if self._episodes is None:
            self.collect()
            self._episodes = load_episodes(self.data)
        return self._episodes

    def policy_config(self, model: str) -> PolicyConfig:
        return policy_config(
            self.exp,
            model,
            self.episodes[0],
            ActionSpec(**self.meta["action"]),
            self.hidden,
        )

    @property
    def hidden(self) -> tuple[str, ...]:
        """The hidden parameters the memory's head learns (none without a
        weight on them)."""
        return envs.hidden_parameters(self.env) if self.exp.hidden_weight else ()

    def evaluate(
        self, ckpt: Path, T: int, rollouts: int, p_drop=0.0, drop_mode="stale"
    ) -> list[dict[str, float]]:
        """r_max, r_sum and success of each seed over the same rollouts."""
        seeds = seed_ranges.seeds(seed_ranges.GRID_EVAL, rollouts)
        cut = envs.success_threshold(self.env)
        cfg = {**self.meta["env_config"], "T": T, "p_drop": p_drop}
        per_member = evaluate_checkpoint(
            ckpt, self.env, cfg, seeds, drop_mode=drop_mode
        )
        return [summarise(rolls, cut) for rolls, _ in per_member]

    # -- the protocols ---------------------------------------------------------

    def throttled_cells(self, models: list[str], Ts: list[int]) -> list[Cell]:
        """Every model at T0, then at each larger T warm-started from its T0."""
        T0 = self.proto.Ts[0]
        if not Ts or min(Ts) < T0:
            raise ValueError(f"T must be >= T0 = {T0} for {self.env}, got {Ts}.")
        _check_models(models)
        cells = [self._t0_cell(model) for model in models]
        for T in sorted(set(Ts) - {T0}):
            for i, model in enumerate(models):
                cells.append(
                    Cell(
                        f"{self.env} throttled {model} T={T}",
                        runs.throttled(self.dir, model, T),
                        model,
                        T,
                        self.exp.steps_finetune,
                        self.proto.lr_finetune,
                        False,
                        self.t0_dir(model) / runs.CHECKPOINT,
                        after=(i,),
                    )
                )
        return cells

    def dropped_cells(
        self, models: list[str], modes: tuple[str, ...] = DROP_MODES
    ) -> list[Cell]:
        """Every model at T0, then its fine-tunes at p_drop 0.1 for the modes
        asked (the paper's, and `continue-trained`)."""
        cells: list[Cell] = []
        if set(modes) & set(DROP_MODES):
            cells += self._t0_finetunes(
                models,
                "dropped",
                "fine-tune at p_drop 0.1",
                runs.dropped_finetune,
                p_drop=0.1,
            )
        if CONTINUE_TRAINED in modes:
            more = self._t0_finetunes(
                models,
                "dropped",
                "fine-tune at p_drop 0.1, dropped images lengthening the interval",
                runs.continue_finetune,
                p_drop=0.1,
                stretch=self.exp.drop_stretch,
            )
            cells += more[len(models) :] if cells else more
        return cells

    def delayed_cells(self, models: list[str]) -> list[Cell]:
        """Every model at T0, then its fine-tune with every image arriving
        `delay_finetune` control steps late."""
        delay = self.exp.delay_finetune
        return self._t0_finetunes(
            models,
            "delayed",
            f"fine-tune at {self.delay_ms(delay):g} ms",
            runs.delayed_finetune,
            delay=delay,
        )

    def _t0_finetunes(
        self,
        models: list[str],
        protocol: str,
        what: str,
        run_dir: Callable[[Path, str], Path],
        **change: Any,
    ) -> list[Cell]:
        """Every model at T0, then one untracked fine-tune of each at T0 from it,
        with `change` (p_drop, delay) to the Cell."""
        _check_models(models)
        cells = [self._t0_cell(model) for model in models]
        for i, model in enumerate(models):
            cells.append(
                Cell(
                    f"{self.env} {protocol} {model}: {what}",
                    run_dir(self.dir, model),
                    model,
                    self.proto.Ts[0],
                    self.exp.steps_finetune,
                    self.proto.lr_finetune,
                    False,
                    self.t0_dir(model) / runs.CHECKPOINT,
                    track=False,
                    after=(i,),
                    **change,
                )
            )
        return cells

    def delay_ms(self, steps: int) -> float:
        """A delay of `steps` control steps, in milliseconds."""
        return round(steps * 1000.0 * self._env_cfg.control_dt, 6)

    def _t0_cell(self, model: str) -> Cell:
        T0 = self.proto.Ts[0]
        return Cell(
            f"{self.env} throttled {model} T={T0}",
            self.t0_dir(model),
            model,
            T0,
            self.exp.steps_t0,
            self.proto.lr_t0,
            self.proto.constant_lr_t0,
        )

    def run_cell(self, cell: Cell, *, wait: bool = True) -> dict[str, Any]:
        """One cell's training run with its evaluations (skipped when its result is
        written, resumed when it was interrupted); its result. A cell another
        process is training is waited for, or without `wait` refused (`runs.Busy`)."""
        self.log(cell.label)
        return run_cell(self, cell, wait=wait)

    def run(self, cells: list[Cell], executor: Executor | None = None) -> None:
        """The cells here, or on `executor` (infuser.executors), which starts a
        cell once the cells it warm-starts from are done.

        Here they run in order, but for a cell that another grid process is
        training: this process goes on to the next cell it can start, and waits
        for the busy one only when no other is left. Two processes on one grid
        (say, one per model) thus share its cells without running one twice."""
        self.collect()
        if executor is not None:
            executor.run(self.spec(), cells)
            return
        pending = list(range(len(cells)))
        while pending:
            # The first pending cell's warm starts are done (they come before it).
            ready = [i for i in pending if not set(cells[i].after) & set(pending)]
            for i in ready:
                try:
                    self.run_cell(cells[i], wait=False)
                except runs.Busy:
                    self.log(f"  {cells[i].label}: another process is training it")
                    continue
                pending.remove(i)
                break
            else:
                self.log(f"  waiting for {cells[ready[0]].label}")
                self.run_cell(cells[ready[0]])
                pending.remove(ready[0])

    def delayed(
        self,
        models: list[str],
        settings: tuple[str, ...] = SETTINGS,
        executor: Executor | None = None,
    ) -> None:
        """Delayed-BC: the fine-tunes, then each at every delay of `delay_grid`
        in each setting (stamped, naive), `drop_rollouts` rollouts a seed."""
        bad = [s for s in settings if s not in SETTINGS]
        if bad:
            raise ValueError(f"Unknown settings {bad}; expected some of {SETTINGS}.")
        self.run(self.delayed_cells(models), executor)
        seeds = seed_ranges.seeds(seed_ranges.GRID_EVAL, self.exp.drop_rollouts)
        cut = envs.success_threshold(self.env)
        cfg = {**self.meta["env_config"], "T": self.proto.Ts[0], "p_drop": 0.0}
        for model in models:
            ft = runs.delayed_finetune(self.dir, model) / runs.CHECKPOINT
            for setting in settings:
                for ms in map(self.delay_ms, self.exp.delay_grid):
                    path = runs.delayed_result(self.dir, model, setting, ms)
                    if path.exists():
                        continue
                    # On time, the settings are one computation: reuse.
                    done = [
                        runs.delayed_result(self.dir, model, other, ms)
                        for other in SETTINGS
                        if other != setting
                    ]
                    done = [q for q in done if ms == 0 and q.exists()]
                    if done:
                        members = json.loads(done[0].read_text())["members"]
                    else:
                        members = [
                            summarise(rolls, cut)
                            for rolls in evaluate_delayed(
                                ft, self.env, cfg, seeds, ms / 1000.0, setting
                            )
                        ]
                    write_json_atomic(
                        path,
                        {
                            "model": model,
                            "setting": setting,
                            "delay_ms": ms,
                            "members": members,
                        },
                    )
                    self.log(
                        f"  {model} {setting} delay {ms:g} ms: r_max "
                        + " ".join(f"{m['r_max_mean']:.3f}" for m in members)
                    )

    def spec(self) -> GridSpec:
        """What rebuilds this grid in another process."""
        return GridSpec(self.root, self.env, self.exp, self.seeds)

    def throttled(
        self, models: list[str], Ts: list[int], executor: Executor | None = None
    ) -> None:
        self.run(self.throttled_cells(models, Ts), executor)

    def dropped(
        self,
        models: list[str],
        modes: tuple[str, ...] = DROP_MODES,
        executor: Executor | None = None,
    ) -> None:
        check_drop_modes(modes)
        self.run(self.dropped_cells(models, modes), executor)
        T0 = self.proto.Ts[0]
        for model in models:
            for mode in modes:
                trained = mode == CONTINUE_TRAINED
                ft = (runs.continue_finetune if trained else runs.dropped_finetune)(
                    self.dir, model
                )
                for p in self.exp.drop_grid:
                    path = runs.dropped_result(self.dir, model, mode, p)
                    if path.exists():
                        continue
                    # With no drops the paper's fine-tune's two modes are one
                    # computation: reuse the other's numbers.
                    done = [
                        runs.dropped_result(self.dir, model, other, p)
                        for other in DROP_MODES
                        if other != mode and p == 0.0 and not trained
                    ]
                    done = [q for q in done if q.exists()]
                    if done:
                        members = json.loads(done[0].read_text())["members"]
                    else:
                        members = self.evaluate(
                            ft / runs.CHECKPOINT,
                            T0,
                            self.exp.drop_rollouts,
                            p,
                            "continue" if trained else mode,
                        )
                    write_json_atomic(
                        path,
                        {"model": model, "mode": mode, "p_drop": p, "members": members},
                    )
                    self.log(
                        f"  {model} {mode} p_drop {p:.1f}: r_max "
                        + " ".join(f"{m['r_max_mean']:.3f}" for m in members)
                    )
