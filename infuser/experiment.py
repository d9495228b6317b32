"""The paper's protocols as a resumable grid: Throttled-BC and Dropped-BC.

- Throttled-BC: each model trains at T0 on the expert dataset, then fine-tunes,
  warm-started from its T0 weights, at every larger T on the same episodes re-paired.
  Every `eval_every` training steps each seed runs `eval_rollouts` closed-loop
  rollouts; a run's figure is the mean of its last `window` evaluations (the same
  training steps for every model), then mean and sigma across seeds.
- Dropped-BC: the T0 models fine-tune at p_drop = 0.1, then each seed is evaluated
  over `drop_rollouts` rollouts at every p_drop in `drop_grid`, for both drop modes
  ("stale": the interval restarts when an image was due, as the paper; "continue":
  the interval runs on until an image arrives).

Layout under `root/{env}-{preset}/`: `data/` (the expert dataset),
`throttled/{model}/T{T}/` and `dropped/{model}/finetune/` (training run directories,
each with `evals.jsonl` and, once complete, `result.json`), and
`dropped/{model}/{mode}_p{p}.json`. A re-run skips whatever has its result file and
resumes whatever was interrupted (training from its checkpoint, evaluations from
the last step recorded).
"""

from __future__ import annotations

import dataclasses
import json
import platform
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from . import envs, runs
from . import seeds as seed_ranges
from .checkpoint import read as read_checkpoint
from .checkpoint import write_json_atomic
from .config import DROP_MODES, MODELS, ActionSpec, PolicyConfig, preset
from .data import collect_to_store, load_episodes
from .data.dataset import metadata
from .evaluate import evaluate_checkpoint, summarise
from .streams import Episode
from .train import TrainConfig, stop_reason, train

# Environment options that change what a policy observes: a preset that sets one
# runs a variant of the task, not just a smaller or faster version of it.
OBSERVATION_OPTIONS = ("action_in_stream",)


@dataclasses.dataclass(frozen=True)
class ExperimentPreset:
    """How big a grid runs. `paper` is the published scale (for a GPU); `cpu` is
    sized for a 2-core machine; `smoke` is for tests."""

    name: str
    episodes: int
    policy: str  # the policy-width preset: "cpu" or "paper"
    pool: int  # average-pool input images by this factor (1: full resolution)
    steps_t0: int
    steps_finetune: int
    eval_every: int
    eval_rollouts: int
    window: int  # evaluations averaged at the end of each run
    drop_rollouts: int
    drop_grid: tuple[float, ...] = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5)
    # Rollouts per seed of the final evaluation of each run, on fixed held-out
    # seeds; 0: a run's figure is the mean of its last `window` evaluations.
    final_rollouts: int = 0
    # The stall/stop rule (TrainConfig's fields of the same names) and a wall-clock
    # budget per training run.
    stop_on: str = "train"
    stall_epochs: int = 50
    stop_epochs: int = 100
    max_seconds: float | None = None
    # Per environment, the DART noise of the expert's executed actions when the
    # grid's data are collected (data.collect.expert_episode).
    dart: Mapping[str, float] = dataclasses.field(default_factory=dict)
    # TrainConfig.anneal for every run of the grid.
    anneal: float = 0.0
    # The CDE solver, instead of the policy preset's (the paper's rk4).
    solver: str | None = None
    encoder_width: int | None = None
    width: int | None = None  # fusion and decoder widths
    memory: int = 0  # PolicyConfig.memory: the hybrid reset with memory
    # Per environment, the environment config and EnvProtocol fields this preset
    # changes from their defaults.
    env_overrides: Mapping[str, Mapping[str, Any]] = dataclasses.field(
        default_factory=dict
    )
    protocol_overrides: Mapping[str, Mapping[str, Any]] = dataclasses.field(
        default_factory=dict
    )
    # Per environment, the fields of this preset that its grid replaces (a task
    # that needs wider policies or a shorter budget), so one preset name serves
    # every environment; see `for_env`.
    per_env: Mapping[str, Mapping[str, Any]] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        for env, fields in self.per_env.items():
            bad = set(fields) - {f.name for f in dataclasses.fields(self)}
            if bad or {"name", "per_env"} & set(fields):
                raise ValueError(
                    f"Preset {self.name}: per_env[{env!r}] may replace the preset's "
                    f"fields except name and per_env; got {sorted(fields)}."
                )
        if self.window < 1 or self.steps_t0 < self.eval_every * self.window:
            raise ValueError(
                f"Preset {self.name}: the window ({self.window} evaluations every "
                f"{self.eval_every} steps) must fit in {self.steps_t0} T0 steps."
            )
        if self.steps_finetune < self.eval_every * self.window:
            raise ValueError(
                f"Preset {self.name}: the window must fit in the "
                f"{self.steps_finetune} fine-tuning steps."
            )

    def variant(self, env: str) -> str:
        """What this preset changes in the task's observation or the policy's
        reset, as summary.json names it ("default": the paper's)."""
        e = self.for_env(env)
        parts = [k for k in OBSERVATION_OPTIONS if e.env_overrides.get(env, {}).get(k)]
        if e.memory:
            parts.append(f"memory={e.memory}")
        return "+".join(parts) or "default"

    def for_env(self, env: str) -> ExperimentPreset:
        """The preset as the grid of `env` runs it: its per_env fields replaced."""
        fields = self.per_env.get(env)
        if not fields:
            return self
        return dataclasses.replace(self, **fields, per_env={})


# CC's high-rate stream is thinned from 500 to 100 Hz (its T0 window held 180
# samples of 28 channels and trained at 0.36 steps/s), and its T0 learning rate
# raised to BiC's constant 1e-3: at the paper's 1e-4, 500 steps had not learnt to
# close the gripper.
_CPU_ENV = {"cc": {"sensor_every": 5}}
_CPU_PROTOCOL = {"cc": {"lr_t0": 1e-3, "constant_lr_t0": True}}

_PAPER = ExperimentPreset(
    "paper",
    episodes=1000,
    policy="paper",
    pool=1,
    steps_t0=20_000,
    steps_finetune=10_000,
    eval_every=1000,
    eval_rollouts=15,
    window=5,
    drop_rollouts=100,
)
# Reduced from `paper`: 200 episodes, widths of the cpu policy preset, images pooled
# 64 -> 32, 1000 T0 steps and 500 fine-tuning steps, so the BiC Throttled grid
# (4 models x 4 T x 3 seeds) takes about 5 hours on 2 cores. CC also changes, see
# _CPU_ENV.
_CPU = ExperimentPreset(
    "cpu",
    episodes=200,
    policy="cpu",
    pool=2,
    steps_t0=1000,
    steps_finetune=500,
    eval_every=250,
    eval_rollouts=15,
    window=2,
    drop_rollouts=100,
    env_overrides=_CPU_ENV,
    protocol_overrides=_CPU_PROTOCOL,
)
# `cpu` trained four times longer, averaged over the last 1000 steps: the ablation
# that measures how much of the gap to the paper is training length. Its
# evaluations up to step 1000 land where `cpu`'s do, on the same data.
_CPU_LONG = dataclasses.replace(
    _CPU, name="cpu-long", steps_t0=4000, steps_finetune=2000, window=4
)

# Trained to convergence on 2 cores: the paper's 1000 episodes; each run stops when
# its held-out loss has gone 20 epochs without a new best (the paper's stall/stop
# rule, on held-out rather than training loss), at its step limit, or after 50
# minutes of training; its figure is a final evaluation over 100 rollouts per seed
# on fixed held-out seeds. The periodic evaluations only draw the learning curves.
# BiC's T0 rate is the paper's triangular cycle between 2e-4 and 1e-3 instead of a
# constant 1e-3, so that a held-out stall cuts it (to 2e-4) before the run stops.
# The last 30% of each run (by steps or by the time budget) anneals the rate: the
# first converged run (now `cpu-converged-rk4`) stopped on its budget mid-cycle,
# its held-out loss lowest wherever the cycle had been low.
_CPU_CONVERGED = dataclasses.replace(
    _CPU,
    name="cpu-converged",
    protocol_overrides={
        **_CPU_PROTOCOL,
        "bic": {"lr_t0": 2e-4, "constant_lr_t0": False},
    },
    episodes=1000,
    steps_t0=24_000,
    steps_finetune=6000,
    eval_every=3000,
    window=2,
    final_rollouts=100,
    stop_on="test",
    stall_epochs=10,
    stop_epochs=20,
    max_seconds=3000.0,
    anneal=0.3,
    # CC: all four T0 runs within 2 hours (23 minutes of training each, then their
    # evaluations). Its stream at 50 Hz and the CDE on midpoint steps cut the
    # InFuser step from 647 to 188 ms (benchmarks.preset_step); fusion and decoder
    # widths of 128 would make it 2612 ms. DART noise on the executed moves (in
    # units of the action: 0.2 is 4 mm per control step) shows the way back.
    env_overrides={"cc": {"sensor_every": 10}},
    dart={"cc": 0.2},
    per_env={"cc": {"max_seconds": 1380.0, "solver": "midpoint"}},
)
# The first converged preset, kept so its committed results stay reproducible: no
# anneal, 20000 T0 steps, evaluations every 2000.
_CPU_CONVERGED_RK4 = dataclasses.replace(
    _CPU_CONVERGED,
    name="cpu-converged-rk4",
    steps_t0=20_000,
    eval_every=2000,
    anneal=0.0,
)
# `cpu-converged` with the CDE on midpoint steps (half rk4's vector-field
# evaluations, 17% off the step): the same held-out loss at the same step
# (results/bench), but its final r_max is measured against rk4's, not assumed.
_CPU_CONVERGED_MIDPOINT = dataclasses.replace(
    _CPU_CONVERGED, name="cpu-converged-midpoint", solver="midpoint"
)

# vBiC's observability variants (issue notes and results/ceiling): the paper's
# force-torque stream holds no velocity. `-action` adds the commanded action to
# every high-rate sample; `-memory` passes 16 numbers of each interval's final
# latent on to the next (the hybrid reset with memory); `-action-memory` both.
_VBIC_ACTION = {"vbic": {"action_in_stream": True}}
_CPU_CONVERGED_ACTION = dataclasses.replace(
    _CPU_CONVERGED,
    name="cpu-converged-action",
    env_overrides={**_CPU_CONVERGED.env_overrides, **_VBIC_ACTION},
)
_CPU_CONVERGED_MEMORY = dataclasses.replace(
    _CPU_CONVERGED, name="cpu-converged-memory", memory=16
)
_CPU_CONVERGED_ACTION_MEMORY = dataclasses.replace(
    _CPU_CONVERGED_ACTION, name="cpu-converged-action-memory", memory=16
)

PRESETS = {
    p.name: p
    for p in (
        _PAPER,
        _CPU,
        _CPU_LONG,
        _CPU_CONVERGED,
        _CPU_CONVERGED_RK4,
        _CPU_CONVERGED_MIDPOINT,
        _CPU_CONVERGED_ACTION,
        _CPU_CONVERGED_MEMORY,
        _CPU_CONVERGED_ACTION_MEMORY,
        # The image-resolution ablation: `cpu` on the full 64 px images.
        dataclasses.replace(_CPU, name="cpu-fullres", pool=1),
        # The data-size ablation: `cpu-long` on the paper's 1000 episodes, where
        # the 200-episode run's train and test losses had parted. The first 200
        # episodes are `cpu`'s (collection seeds run in order).
        dataclasses.replace(_CPU_LONG, name="cpu-long-1000ep", episodes=1000),
        ExperimentPreset(
            "smoke",
            episodes=6,
            policy="cpu",
            pool=1,
            steps_t0=4,
            steps_finetune=2,
            eval_every=2,
            eval_rollouts=2,
            window=1,
            drop_rollouts=2,
            drop_grid=(0.0, 0.5),
            encoder_width=4,
            width=8,
        ),
    )
}


@dataclasses.dataclass(frozen=True)
class EnvProtocol:
    """Per-environment settings from the paper's appendix."""

    Ts: tuple[int, ...]
    batch_size: int
    lr_t0: float
    constant_lr_t0: bool
    lr_finetune: float


PROTOCOLS = {
    "bic": EnvProtocol((2, 4, 6, 8), 128, 1e-3, True, 1e-4),
    "vbic": EnvProtocol((2, 4, 6, 8), 128, 5e-4, False, 1e-4),
    "cc": EnvProtocol((10, 20, 30), 64, 1e-4, False, 5e-5),
    "oscillator": EnvProtocol((2, 4), 32, 1e-3, False, 1e-4),
}


def protocol(env: str) -> EnvProtocol:
    try:
        return PROTOCOLS[env]
    except KeyError:
        raise ValueError(
            f"No experiment protocol for {env!r}; have {', '.join(sorted(PROTOCOLS))}."
        ) from None


def get_preset(name: str) -> ExperimentPreset:
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(
            f"Unknown experiment preset {name!r}; have {', '.join(PRESETS)}."
        ) from None


def policy_config(
    exp: ExperimentPreset, model: str, episode: Episode, action: ActionSpec
) -> PolicyConfig:
    """The policy a grid at preset `exp` trains on data shaped like `episode`."""
    pc = preset(
        exp.policy,
        model=model,
        image_shape=tuple(episode.images.values.shape[1:]),
        sensor_dim=episode.sensor_values().shape[1],
        samples_per_step=episode.samples_per_step,
        action=action,
    )
    encoder = dataclasses.replace(
        pc.encoder, pool=exp.pool, width=exp.encoder_width or pc.encoder.width
    )
    pc = dataclasses.replace(
        pc, encoder=encoder, solver=exp.solver or pc.solver, memory=exp.memory
    )
    if exp.width is not None:
        pc = dataclasses.replace(
            pc, fusion_width=exp.width, fusion_out=exp.width, decoder_width=exp.width
        )
    return pc


def grid_dir(root: str | Path, env: str, preset_name: str) -> Path:
    return Path(root) / f"{env}-{preset_name}"


class Grid:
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
        self.proto = dataclasses.replace(
            protocol(env), **exp.protocol_overrides.get(env, {})
        )
        self.env, self.exp, self.seeds, self.log = env, exp, seeds, log
        self.dir = grid_dir(root, env, exp.name)
        self.data = runs.data_dir(self.dir)
        cfg = dataclasses.replace(
            envs.default_config(env), **exp.env_overrides.get(env, {})
        )
        T0 = self.proto.Ts[0]
        self._env_cfg = dataclasses.replace(cfg, T=T0) if cfg.T != T0 else cfg
        self._workers = workers
        self._meta: dict[str, Any] | None = None
        self._episodes: list[Episode] | None = None

    def collect(self) -> dict[str, Any]:
        """Collect whatever part of the grid's expert data is missing (resumable);
        the dataset's metadata."""
        if self._meta is None:
            stats = collect_to_store(
                self.env,
                self._env_cfg,
                self.exp.episodes,
                self.data,
                seed=0,
                workers=self._workers,
                progress=False,
                dart=self.exp.dart.get(self.env, 0.0),
            )
            if stats["new_episodes"]:
                self.log(
                    f"{self.env}: collected {stats['new_episodes']} expert episodes "
                    f"({stats['steps_per_s']:.0f} control steps/s)"
                )
            self._meta = metadata(self.data)
        return self._meta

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
            self.exp, model, self.episodes[0], ActionSpec(**self.meta["action"])
        )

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

    # -- one training run with evaluations along the way ------------------------

    def _tracked_run(
        self,
        run_dir: Path,
        model: str,
        T: int,
        steps: int,
        lr: float,
        constant_lr: bool,
        init_from: Path | None,
        p_drop: float = 0.0,
        track: bool = True,
    ) -> dict[str, Any]:
        result_path = run_dir / runs.RESULT
        if result_path.exists():
            return json.loads(result_path.read_text())
        if init_from is not None and not init_from.exists():
            raise RuntimeError(f"{run_dir} warm-starts from {init_from}, missing.")
        run_dir.mkdir(parents=True, exist_ok=True)
        e = self.exp
        tc = TrainConfig(
            T=T,
            batch_size=self.proto.batch_size,
            min_lr=lr,
            constant_lr=constant_lr,
            max_steps=steps,
            eval_every=min(e.eval_every, 100),
            checkpoint_every=e.eval_every,
            seeds=self.seeds,
            p_drop=p_drop,
            stop_on=e.stop_on,
            stall_epochs=e.stall_epochs,
            stop_epochs=e.stop_epochs,
            max_seconds=e.max_seconds,
            anneal=e.anneal,
            total_steps=steps,
        )
        pc = self.policy_config(model)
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
                self.episodes,
                resume=True,
                init_from=init_from,
                progress=False,
            )
            header, _ = read_checkpoint(run_dir / runs.CHECKPOINT)
            stop = stop_reason(header)
            if stop is not None:
                target = int(header["step"])
            if track and target not in done_steps:
                self._record_evaluation(run_dir, T, target, evals)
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
                    for i in range(self.seeds)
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
                members = self.evaluate(run_dir / runs.CHECKPOINT, T, e.final_rollouts)
                result["final"] = final_summary(members)
        write_json_atomic(result_path, result)
        return result

    def _record_evaluation(
        self, run_dir: Path, T: int, step: int, evals: list[dict[str, Any]]
    ) -> None:
        members = self.evaluate(run_dir / runs.CHECKPOINT, T, self.exp.eval_rollouts)
        row = {"step": step, "members": members}
        runs.append_jsonl(run_dir / runs.EVALS, row)
        evals.append(row)
        self.log(
            f"  {run_dir.relative_to(self.dir)} step {step}: r_max "
            + " ".join(f"{m['r_max_mean']:.3f}" for m in members)
            + "  r_sum "
            + " ".join(f"{m['r_sum_mean']:.2f}" for m in members)
        )

    # -- the protocols ---------------------------------------------------------

    def t0_dir(self, model: str) -> Path:
        return runs.throttled(self.dir, model, self.proto.Ts[0])

    def throttled(self, models: list[str], Ts: list[int]) -> None:
        T0 = self.proto.Ts[0]
        if not Ts or min(Ts) < T0:
            raise ValueError(f"T must be >= T0 = {T0} for {self.env}, got {Ts}.")
        _check_models(models)
        self.collect()
        # Every model at T0 first: the larger T warm-start from those weights.
        for T in sorted(set(Ts) | {T0}):
            for model in models:
                self.log(f"{self.env} throttled {model} T={T}")
                if T == T0:
                    self._tracked_run(
                        self.t0_dir(model),
                        model,
                        T0,
                        self.exp.steps_t0,
                        self.proto.lr_t0,
                        self.proto.constant_lr_t0,
                        None,
                    )
                else:
                    self._tracked_run(
                        runs.throttled(self.dir, model, T),
                        model,
                        T,
                        self.exp.steps_finetune,
                        self.proto.lr_finetune,
                        False,
                        self.t0_dir(model) / runs.CHECKPOINT,
                    )

    def dropped(self, models: list[str], modes: tuple[str, ...] = DROP_MODES) -> None:
        check_drop_modes(modes)
        _check_models(models)
        T0 = self.proto.Ts[0]
        self.throttled(models, [T0])
        for model in models:
            self.log(f"{self.env} dropped {model}: fine-tune at p_drop 0.1")
            ft = runs.dropped_finetune(self.dir, model)
            self._tracked_run(
                ft,
                model,
                T0,
                self.exp.steps_finetune,
                self.proto.lr_finetune,
                False,
                self.t0_dir(model) / runs.CHECKPOINT,
                p_drop=0.1,
                track=False,
            )
            for mode in modes:
                for p in self.exp.drop_grid:
                    path = runs.dropped_result(self.dir, model, mode, p)
                    if path.exists():
                        continue
                    # With no drops the modes are one computation (same policy,
                    # seeds and images): reuse another mode's numbers.
                    done = (
                        [q for q in path.parent.glob("*_p0.0.json") if q != path]
                        if p == 0.0
                        else []
                    )
                    if done:
                        members = json.loads(done[0].read_text())["members"]
                    else:
                        members = self.evaluate(
                            ft / runs.CHECKPOINT, T0, self.exp.drop_rollouts, p, mode
                        )
                    write_json_atomic(
                        path,
                        {"model": model, "mode": mode, "p_drop": p, "members": members},
                    )
                    self.log(
                        f"  {model} {mode} p_drop {p:.1f}: r_max "
                        + " ".join(f"{m['r_max_mean']:.3f}" for m in members)
                    )


def final_summary(members: list[dict[str, float]]) -> dict[str, Any]:
    """Per seed: r_max and r_sum over its rollouts with their standard errors;
    across seeds: the mean, sigma, and the standard error of the mean (from the
    seeds' own standard errors)."""
    out: dict[str, Any] = {
        "rollouts_per_seed": int(members[0]["rollouts"]),
        "success": [m["success"] for m in members],
    }
    for k in ("r_max", "r_sum"):
        means = np.array([m[f"{k}_mean"] for m in members])
        se = np.array([m[f"{k}_std"] / np.sqrt(m["rollouts"]) for m in members])
        out[f"{k}_per_seed"] = means.tolist()
        out[f"{k}_se_per_seed"] = se.tolist()
        out[f"{k}_mean"] = float(means.mean())
        out[f"{k}_std"] = float(means.std())
        out[f"{k}_se"] = float(np.sqrt(np.sum(se**2)) / len(se))
    return out


def parse_models(text: str) -> list[str]:
    models = [m.strip() for m in text.split(",") if m.strip()]
    _check_models(models)
    return models


def check_drop_modes(modes: Sequence[str]) -> None:
    bad = [m for m in modes if m not in DROP_MODES]
    if bad or not modes:
        raise ValueError(
            f"Unknown drop modes {bad or list(modes)}; expected one or both of "
            f"{', '.join(DROP_MODES)}."
        )


def _check_models(models: list[str]) -> None:
    bad = [m for m in models if m not in MODELS]
    if bad or not models:
        raise ValueError(f"Unknown models {bad}; expected some of {', '.join(MODELS)}.")


def machine() -> str:
    return f"{platform.machine()}, {platform.system()}, {_cores()} cores"


def _cores() -> int:
    import os

    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1
