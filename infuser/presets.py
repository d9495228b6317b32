"""Grid presets (how big a grid runs, per environment) and the paper's
per-environment protocols: the settings `experiment.Grid` reads."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from . import envs
from .actions import ActionSpec
from .config import PolicyConfig, ndp_stable_substeps, policy_preset
from .streams import Episode, hidden_width

# Environment options that change what a policy observes: a preset that sets one
# runs a variant of the task, not just a smaller or faster version of it.
OBSERVATION_OPTIONS = ("action_in_stream", "proprio_in_stream", "ball_in_stream")


@dataclasses.dataclass(frozen=True)
class Dagger:
    """A round of DAgger episodes that a grid adds after its expert episodes and
    earlier rounds (`dagger.collect_dagger`): rolled out by `model`'s finished T0
    of the same environment at preset `source`, whose data are the grid's up to
    this round, labelled by the expert, the expert's action executed at a share
    `beta` of the steps."""

    source: str
    episodes: int
    beta: float = 0.0
    model: str = "infuser"

    def __post_init__(self) -> None:
        if self.episodes < 1 or not 0.0 <= self.beta <= 1.0:
            raise ValueError(
                f"DAgger from {self.source}: episodes must be at least 1 and beta "
                f"in [0, 1]; got {self.episodes} and {self.beta}."
            )


@dataclasses.dataclass(frozen=True)
class ExperimentPreset:
    """How big a grid runs. `paper` is the published scale (for a GPU); `cpu` is
    sized for a 2-core machine; `smoke` is for tests."""

    name: str
    episodes: int
    widths: str  # the policy's widths (config.policy_preset): "cpu" or "paper"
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
    # The budget of a fine-tune, which starts from converged T0 weights (None: the
    # same as max_seconds).
    max_seconds_finetune: float | None = None
    # Fine-tunes run to steps_finetune (or the stall/stop rule) with no wall-clock
    # budget: the paper's protocol. A CDE model's step grows with T, so a budget in
    # seconds gives it fewer fine-tuning steps the larger T is.
    finetune_on_steps: bool = False
    # Per environment, the DART noise of the expert's executed actions when the
    # grid's data are collected (data.collect.expert_episode).
    dart: Mapping[str, float] = dataclasses.field(default_factory=dict)
    # Per environment, a named expert that collects its data instead of the
    # environment's own (`vbic-blind`).
    expert: Mapping[str, str] = dataclasses.field(default_factory=dict)
    # Per environment, DAgger rounds added to the expert data in order, each
    # rolled out by a T0 trained on the data before it.
    dagger: Mapping[str, tuple[Dagger, ...]] = dataclasses.field(default_factory=dict)
    # TrainConfig.anneal for every run of the grid.
    anneal: float = 0.0
    # The CDE solver, instead of the policy preset's (the paper's rk4).
    solver: str | None = None
    encoder_width: int | None = None
    width: int | None = None  # fusion and decoder widths
    # The learnt part of the CDE latent (PolicyConfig.fusion_out; None: `width`,
    # else the policy preset's). Every solver stage pays for it, where the
    # widths are paid for once an interval (fusion) or once a sample (decoder).
    latent: int | None = None
    memory: int = 0  # PolicyConfig.memory: the hybrid reset with memory
    memory_cell: str = "map"  # PolicyConfig.memory_cell
    stored_memory: bool = False  # TrainConfig.stored_memory
    chain: int = 0  # TrainConfig.chain
    # TrainConfig.hidden_weight, on the environment's hidden parameters
    # (`envs.hidden_parameters`); 0: pure behaviour cloning.
    hidden_weight: float = 0.0
    # Training steps between readings of the held-out loss (TrainConfig.eval_every,
    # at most `eval_every`). A reading chains the memory over every held-out
    # episode, outside the budget: `-m128-3000ep`, reading its 300 every 100
    # steps, took 1.8 times its budget in wall time.
    held_out_every: int = 100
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
        if self.held_out_every < 1:
            raise ValueError(
                f"Preset {self.name}: held_out_every must be at least 1 step; got "
                f"{self.held_out_every}."
            )
        if self.steps_finetune < self.eval_every * self.window:
            raise ValueError(
                f"Preset {self.name}: the window must fit in the "
                f"{self.steps_finetune} fine-tuning steps."
            )

    def budget(self, finetune: bool) -> float | None:
        """A training run's wall-clock budget in seconds: T0's or a fine-tune's
        (None: none)."""
        if not finetune:
            return self.max_seconds
        if self.finetune_on_steps:
            return None
        if self.max_seconds_finetune is None:
            return self.max_seconds
        return self.max_seconds_finetune

    def variant(self, env: str) -> str:
        """What this preset changes in the task's observation or the policy's
        reset, as summary.json names it ("default": the paper's)."""
        e = self.for_env(env)
        parts = [k for k in OBSERVATION_OPTIONS if e.env_overrides.get(env, {}).get(k)]
        if e.memory:
            parts.append(f"memory={e.memory}")
        if e.memory and e.memory_cell != "map":
            parts.append(e.memory_cell)
        if e.stored_memory:
            parts.append("stored")
        if e.chain:
            parts.append(f"chain={e.chain}")
        if e.hidden_weight and envs.hidden_parameters(env):
            parts.append(f"hidden={e.hidden_weight:g}")
        if e.dagger.get(env):
            parts.append("dagger=" + ",".join(str(r.episodes) for r in e.dagger[env]))
        return "+".join(parts) or "default"

    def for_env(self, env: str) -> ExperimentPreset:
        """The preset as the grid of `env` runs it: its per_env fields replaced."""
        fields = self.per_env.get(env)
        if not fields:
            return self
        return dataclasses.replace(self, **fields, per_env={})

    def env_config(self, env: str) -> Any:
        """`env`'s default config with the fields this preset overrides for it."""
        e = self.for_env(env)
        return dataclasses.replace(
            envs.default_config(env), **e.env_overrides.get(env, {})
        )

    def env_protocol(self, env: str) -> EnvProtocol:
        """`env`'s protocol with the fields this preset overrides for it."""
        e = self.for_env(env)
        return dataclasses.replace(protocol(env), **e.protocol_overrides.get(env, {}))


# CC's high-rate stream is thinned from 500 to 100 Hz (its T0 window held 180
# samples of 28 channels and trained at 0.36 steps/s), and its T0 learning rate
# raised to BiC's constant 1e-3: at the paper's 1e-4, 500 steps had not learnt to
# close the gripper.
_CPU_ENV = {"cc": {"sensor_every": 5}}
_CPU_PROTOCOL = {"cc": {"lr_t0": 1e-3, "constant_lr_t0": True}}

_PAPER = ExperimentPreset(
    "paper",
    episodes=1000,
    widths="paper",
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
    widths="cpu",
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
    # CC's fine-tunes get half the T0 budget, the paper's ratio of fine-tuning
    # to T0 steps (10000 to 20000): eight of them within two hours.
    per_env={
        "cc": {
            "max_seconds": 1380.0,
            "max_seconds_finetune": 690.0,
            "solver": "midpoint",
        }
    },
)
# `cpu-converged` with CC's fine-tunes on a step budget (6000 steps, or the
# held-out stall/stop rule) instead of 690 s: at 690 s InFuser fitted about 1100
# fine-tuning steps at T = 20 and 30, where SB fitted about 3000. Its T0 runs are
# `cpu-converged`'s (the same settings), copied into its grid directory.
_CPU_CONVERGED_STEPS = dataclasses.replace(
    _CPU_CONVERGED, name="cpu-converged-steps", finetune_on_steps=True
)


def _batch_64(p: ExperimentPreset, env: str, **changes: Any) -> ExperimentPreset:
    """`p` with `env`'s batch halved from 128 to 64 and its step counts and
    evaluation spacing doubled, so that it sees the same windows."""
    e = p.for_env(env)
    return dataclasses.replace(
        p,
        protocol_overrides={
            **p.protocol_overrides,
            env: {**p.protocol_overrides.get(env, {}), "batch_size": 64},
        },
        per_env={
            **p.per_env,
            env: {
                **p.per_env.get(env, {}),
                "steps_t0": 2 * e.steps_t0,
                "steps_finetune": 2 * e.steps_finetune,
                "eval_every": 2 * e.eval_every,
            },
        },
        **changes,
    )


# `cpu-converged-steps` with BiC's batch halved to 64: its step takes about half as
# long, and on `cpu-long` it reached held-out loss 0.0082 in 477 s where the code
# of 389cf26 at batch 128 took 2192 (benchmarks.time_to_loss, both in one run).
# Its step counts and evaluation spacing are doubled so that each sees the same
# number of windows. Its held-out loss is still read every 100 steps, and a
# reading costs the same at either batch: its InFuser T0 spent 3429 s of wall
# time on a 3000 s budget of training steps, where batch 128 spent 3258 s.
_CPU_CONVERGED_B64 = _batch_64(_CPU_CONVERGED_STEPS, "bic", name="cpu-converged-b64")

# `cpu-converged` on BiC data with DART noise 0.1 on the expert's executed
# actions (its clean actions recorded), so the data hold the way back to the
# expert's path: on 100 episodes each, the noisy expert still succeeded in 0.97 at
# 0.1, 0.83 at 0.2 and 0.62 at 0.3 (`infuser collect --env bic --dart D`). Its
# InFuser T0 scored r_max 0.591 against 0.933 on clean data, so BiC's grids keep
# clean data; the preset stays so that the result can be reproduced.
_CPU_CONVERGED_DART = dataclasses.replace(
    _CPU_CONVERGED,
    name="cpu-converged-dart",
    dart={**_CPU_CONVERGED.dart, "bic": 0.1},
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
# `-proprio` adds the cup's position and velocity to every sample (a real arm's
# joint encoders), and `-proprio-memory` passes the latent on as well.


def _vbic_variant(
    option: str, suffix: str
) -> tuple[ExperimentPreset, ExperimentPreset]:
    """`cpu-converged` with vBiC's `option` on, alone and with memory."""
    plain = dataclasses.replace(
        _CPU_CONVERGED,
        name=f"cpu-converged-{suffix}",
        env_overrides={**_CPU_CONVERGED.env_overrides, "vbic": {option: True}},
    )
    return plain, dataclasses.replace(plain, name=f"{plain.name}-memory", memory=16)


_CPU_CONVERGED_ACTION, _CPU_CONVERGED_ACTION_MEMORY = _vbic_variant(
    "action_in_stream", "action"
)
_CPU_CONVERGED_PROPRIO, _CPU_CONVERGED_PROPRIO_MEMORY = _vbic_variant(
    "proprio_in_stream", "proprio"
)
_CPU_CONVERGED_MEMORY = dataclasses.replace(
    _CPU_CONVERGED, name="cpu-converged-memory", memory=16
)
# `-proprio` on data collected with DART noise 0.1 on the expert's executed
# actions: with the cup's state in its input the ceiling MLP fitted held-out
# actions better (BC loss 0.034 against 0.057) yet scored 0.205 closed loop
# against 0.563, a shortcut that demonstrations of recovery should take away.
_CPU_CONVERGED_PROPRIO_DART = dataclasses.replace(
    _CPU_CONVERGED_PROPRIO,
    name="cpu-converged-proprio-dart",
    dart={**_CPU_CONVERGED_PROPRIO.dart, "vbic": 0.1},
)

# vBiC's best observation so far for an image policy: the cup's state in the
# stream on data with DART noise 0.2 (ceiling 0.780, results/ceiling), at BiC's
# batch 64 with the step counts doubled (batch 64 reached BiC's `cpu-long` loss
# about 4x sooner), and with the hybrid reset's memory, which can carry the ball's
# mass and the string's length (fixed per episode, shown by no single interval)
# from one interval to the next.
_CPU_CONVERGED_B64_PROPRIO_DART_MEMORY = _batch_64(
    _CPU_CONVERGED_PROPRIO_MEMORY,
    "vbic",
    name="cpu-converged-b64-proprio-dart-memory",
    dart={**_CPU_CONVERGED_PROPRIO.dart, "vbic": 0.2},
    finetune_on_steps=True,
)

# The same, the memory trained from what each predecessor last received rather
# than from zero: a GRU under the ceiling's MLP, trained through whole episodes,
# reached r_max 0.955 where the feed-forward ceiling reached 0.780
# (results/ceiling), so the history holds what vBiC's hidden parameters take.
_CPU_CONVERGED_B64_PROPRIO_DART_STORED_MEMORY = dataclasses.replace(
    _CPU_CONVERGED_B64_PROPRIO_DART_MEMORY,
    name="cpu-converged-b64-proprio-dart-stored-memory",
    stored_memory=True,
)

# The same, the memory trained on chains of 8 intervals (16 control steps), 8
# chains a step. Stored memory alone, its gradient one interval deep, gave
# InFuser's T0 0.647; the ceiling's GRU went from 0.769 with 2 intervals of
# gradient to 0.864 with 8 (results/ceiling). InFuser's T0 here scored 0.650.
_CPU_CONVERGED_B64_PROPRIO_DART_CHAIN = dataclasses.replace(
    _CPU_CONVERGED_B64_PROPRIO_DART_STORED_MEMORY,
    name="cpu-converged-b64-proprio-dart-chain8",
    chain=8,
)

# `-chain8` with a GRU cell making the memory (memory_cell "gru"): its update gate
# can keep what the memory holds over many intervals, where the map must carry it
# through every interval's CDE latent. `-chain8` scored as stored memory alone
# (InFuser T0 0.650 against 0.647) at 4.6-5.3 steps/s against 3.7-4.1, so the
# chains stay for their speed and for the gradient a gate can pass back.
_CPU_CONVERGED_B64_PROPRIO_DART_CHAIN_GRU = dataclasses.replace(
    _CPU_CONVERGED_B64_PROPRIO_DART_CHAIN,
    name="cpu-converged-b64-proprio-dart-chain8-gru",
    memory_cell="gru",
)

# `-chain8-gru` at fusion and decoder width 128 (the `cpu` widths are 32). The
# feed-forward ceiling on the same data scored 0.482 at width 32, 0.626 at 64 and
# 0.752 at 256 (results/ceiling, "The ceiling's width"), and InFuser at width 32
# with perfect perception of the ball scored as without it (0.654 against 0.650),
# so its width was the next suspect. The CDE latent stays at 32: at 128 the step
# took 1355 ms, at 32 727, against 374 at the `cpu` widths
# (benchmarks.preset_step), hence a budget of 5400 s. InFuser's T0 fitted 14748
# steps (the narrow run 17370 in 3000 s) and scored 0.734 against 0.703, about
# one standard error: width is not what holds it under 0.85.
_CPU_CONVERGED_B64_PROPRIO_DART_CHAIN_GRU_WIDE = dataclasses.replace(
    _CPU_CONVERGED_B64_PROPRIO_DART_CHAIN_GRU,
    name="cpu-converged-b64-proprio-dart-chain8-gru-w128",
    width=128,
    latent=32,
    max_seconds=5400.0,
)

# `-chain8-gru-w128` with a memory of 64 on chains of 16 intervals. The ceiling's
# GRU (hidden 128) went from 0.769 trained on segments of 2 intervals to 0.864 on
# 8 and 0.955 through whole episodes (results/ceiling), where InFuser's memory is
# 16 wide on chains of 8. Its T0 spent the budget at step 12232, reached the
# other run's held-out loss in fewer steps, and scored 0.706 against 0.734,
# where the ceiling at the same memory, width and chain reached 0.822: at 64,
# InFuser stays 0.12 below perfect perception.
_CPU_CONVERGED_B64_PROPRIO_DART_CHAIN16_GRU_WIDE_M64 = dataclasses.replace(
    _CPU_CONVERGED_B64_PROPRIO_DART_CHAIN_GRU_WIDE,
    name="cpu-converged-b64-proprio-dart-chain16-gru-w128-m64",
    memory=64,
    chain=16,
)

# `-chain8-gru-w128` with a memory of 128, the ceiling GRU's width. The ceiling at
# InFuser's own memory (results/ceiling) scored 0.692 with 16 numbers on 16
# control steps, where InFuser scored 0.734: at a memory of 16 the memory is the
# limit, not the images. A GRU of 128 on the same 16 steps (under an MLP of 256)
# reached 0.864. Chains stay at 8, which train faster than 16 (2.0-2.9 steps/s
# against 1.6-2.5), and the budget is 7200 s, as the held-out loss was still
# falling at the end of the 5400 s runs. Its T0 fitted 20746 steps and scored
# 0.748 against 0.734, half a standard error: InFuser stays 0.12 under the
# ceiling's GRU of the same width.
_CPU_CONVERGED_B64_PROPRIO_DART_CHAIN_GRU_WIDE_M128 = dataclasses.replace(
    _CPU_CONVERGED_B64_PROPRIO_DART_CHAIN_GRU_WIDE,
    name="cpu-converged-b64-proprio-dart-chain8-gru-w128-m128",
    memory=128,
    max_seconds=7200.0,
)

# `-chain8-gru-w128-m128` on 3000 episodes. That run ended at train loss
# 0.002-0.004 and held-out loss 0.016 after 41 epochs of 1000 episodes: it had
# learnt the training episodes far better than new ones. The ceiling's MLP had
# gone from success 0.38 on 200 episodes to 0.58 on 1000 (issue 15). The first
# 1000 episodes are `-m128`'s (collection seeds run in order), and the budget
# is 5400 s, against `-m128`'s 7200, so that a gain is the data's. Its T0
# fitted 23310 steps (16 epochs) to a held-out loss of 0.013 and scored 0.783
# against 0.748: more data helped, by 1.4 standard errors.
_CPU_CONVERGED_B64_PROPRIO_DART_CHAIN_GRU_WIDE_M128_3000 = dataclasses.replace(
    _CPU_CONVERGED_B64_PROPRIO_DART_CHAIN_GRU_WIDE_M128,
    name="cpu-converged-b64-proprio-dart-chain8-gru-w128-m128-3000ep",
    episodes=3000,
    max_seconds=5400.0,
)

# `-m128-3000ep` with a linear head on the memory that each window passes on,
# trained to predict the episode's ball mass and string length (standardised,
# weight 0.01 against BC losses of 0.02-0.03; TrainConfig.hidden). The probe of
# results/memory found the memory of 128 holding at most 0.3-0.6 of the mass,
# and only from interval 10 on, where the privileged expert told the nominal
# mass scores about what InFuser scores (0.774). A departure from pure
# behaviour cloning: the targets are privileged, so it needs simulated
# demonstrations; the policy still acts on images and the stream alone. Its
# T0 fitted 19919 steps in the same 5400 s to a held-out BC loss of 0.0105
# (0.013 without the head) and scored 0.822 against 0.783.
_CPU_CONVERGED_B64_PROPRIO_DART_CHAIN_GRU_WIDE_M128_3000_HIDDEN = dataclasses.replace(
    _CPU_CONVERGED_B64_PROPRIO_DART_CHAIN_GRU_WIDE_M128_3000,
    name="cpu-converged-b64-proprio-dart-chain8-gru-w128-m128-3000ep-hidden",
    hidden_weight=0.01,
    # The stall/stop spans are in epochs, so the rule is the same at this
    # cadence as at `-m128-3000ep`'s 100.
    held_out_every=500,
)

# `-m128-3000ep-hidden` on 6000 episodes, with `-m128`'s 7200 s budget.
# Tripling the data took r_max from 0.748 to 0.783 (held-out loss 0.016 to
# 0.013), and the head on hidden parameters from 0.783 to 0.822 (0.0105), each
# in a shorter budget; both runs' train losses still sat below their held-out
# losses at the end. The first 3000 episodes are `-m128-3000ep`'s. Its T0
# fitted 21532 steps to a held-out loss of 0.0093-0.0096 and scored 0.822
# against 0.822: past 3000 episodes the held-out loss falls and r_max does not.
_CPU_CONVERGED_B64_PROPRIO_DART_CHAIN_GRU_WIDE_M128_6000_HIDDEN = dataclasses.replace(
    _CPU_CONVERGED_B64_PROPRIO_DART_CHAIN_GRU_WIDE_M128_3000_HIDDEN,
    name="cpu-converged-b64-proprio-dart-chain8-gru-w128-m128-6000ep-hidden",
    episodes=6000,
    max_seconds=7200.0,
)

# `-m128-3000ep-hidden` on chains of 16 intervals (32 control steps), 4 chains a
# step. The ceiling's GRU of 128 scored 0.769 trained on segments of 4 control
# steps, 0.864 on 16 and 0.955 through whole episodes (results/ceiling), and
# InFuser on chains of 8 (16 steps) sits at 0.822 however much data it gets: the
# depth of the gradient through the memory is the lever left. The same data
# (`-m128-3000ep`'s 3000 episodes) and budget, so that a gain is the chains'.
# Its T0 spent the budget at step 13889 (19919 on chains of 8), its held-out
# loss still falling (0.0118), and scored 0.839 against 0.822.
_CPU_CONVERGED_B64_PROPRIO_DART_CHAIN16_GRU_WIDE_M128_3000_HIDDEN = dataclasses.replace(
    _CPU_CONVERGED_B64_PROPRIO_DART_CHAIN_GRU_WIDE_M128_3000_HIDDEN,
    name="cpu-converged-b64-proprio-dart-chain16-gru-w128-m128-3000ep-hidden",
    chain=16,
)

# `-chain16-...-3000ep-hidden` on chains of 32 intervals (64 control steps, about
# half an episode; 2 chains a step), with `-m128`'s 7200 s budget, as chains of
# 16 ended their 5400 s with the held-out loss still falling: 16 intervals took
# r_max from 0.822 to 0.839 in 30% fewer steps. Its T0 spent the budget at step
# 12642 at a held-out loss of 0.0144 (0.0118 on chains of 16) and scored 0.675:
# with 2 chains a step the loss fell more slowly at every step.
_CPU_CONVERGED_B64_PROPRIO_DART_CHAIN32_GRU_WIDE_M128_3000_HIDDEN = dataclasses.replace(
    _CPU_CONVERGED_B64_PROPRIO_DART_CHAIN16_GRU_WIDE_M128_3000_HIDDEN,
    name="cpu-converged-b64-proprio-dart-chain32-gru-w128-m128-3000ep-hidden",
    chain=32,
    max_seconds=7200.0,
)

# `-chain16-...-3000ep-hidden` and `-chain32-...` on their 3000 expert episodes
# plus 1500 DAgger episodes (`dagger`): rolled out by that preset's own finished
# InFuser T0 and labelled by the expert at every state the policy reached. More
# expert data lowered the held-out loss and left r_max where it was (6000
# episodes: 0.822, as 3000), so what is missing is not the expert's states but
# the policy's own: its failures gather on light balls and long strings, where it
# strays from every demonstration. The episodes reuse the collection seeds of the
# 6000-episode grid's expert episodes 3000-4499. Each keeps its base's budget.
# On chains of 16 its T0 spent the budget at step 15221 and scored 0.913 against
# 0.839 without DAgger, every seed above 0.88: the preset vBiC's grid runs at.
_DAGGER_1500 = {
    base.name: dataclasses.replace(
        base,
        name=f"{base.name}-dagger1500",
        dagger={"vbic": (Dagger(base.name, 1500),)},
    )
    for base in (
        _CPU_CONVERGED_B64_PROPRIO_DART_CHAIN16_GRU_WIDE_M128_3000_HIDDEN,
        _CPU_CONVERGED_B64_PROPRIO_DART_CHAIN32_GRU_WIDE_M128_3000_HIDDEN,
    )
}

# DAgger's second round on `-chain16-...-dagger1500`: 1500 more episodes rolled
# out by that preset's T0, trained on the expert episodes and the first round, so
# the new states are those the better policy reaches (the 6000-episode grid's
# collection seeds 4500-5999). The same budget.
_CHAIN16_DAGGER = _DAGGER_1500[
    _CPU_CONVERGED_B64_PROPRIO_DART_CHAIN16_GRU_WIDE_M128_3000_HIDDEN.name
]
_CHAIN16_DAGGER_2 = dataclasses.replace(
    _CHAIN16_DAGGER,
    name=f"{_CHAIN16_DAGGER.name}x2",
    dagger={
        "vbic": (*_CHAIN16_DAGGER.dagger["vbic"], Dagger(_CHAIN16_DAGGER.name, 1500))
    },
)

# The perception split: `-chain8` with the ball's position and velocity in the
# high-rate stream as well (`ball_in_stream`, privileged: a real robot would not
# have it). The feed-forward ceiling, which reads those from privileged state,
# reached 0.780 where InFuser without memory reached 0.608 from its images; if this
# run closes that gap, what holds InFuser back is reading the ball from 32 px.
_CPU_CONVERGED_B64_PROPRIO_BALL_DART_CHAIN = dataclasses.replace(
    _CPU_CONVERGED_B64_PROPRIO_DART_CHAIN,
    name="cpu-converged-b64-proprio-ball-dart-chain8",
    env_overrides={
        **_CPU_CONVERGED_B64_PROPRIO_DART_CHAIN.env_overrides,
        "vbic": {"proprio_in_stream": True, "ball_in_stream": True},
    },
)

PRESETS = {
    p.name: p
    for p in (
        _PAPER,
        _CPU,
        _CPU_LONG,
        _CPU_CONVERGED,
        _CPU_CONVERGED_STEPS,
        _CPU_CONVERGED_B64,
        _CPU_CONVERGED_DART,
        _CPU_CONVERGED_RK4,
        _CPU_CONVERGED_MIDPOINT,
        _CPU_CONVERGED_ACTION,
        _CPU_CONVERGED_MEMORY,
        _CPU_CONVERGED_ACTION_MEMORY,
        _CPU_CONVERGED_PROPRIO,
        _CPU_CONVERGED_PROPRIO_MEMORY,
        _CPU_CONVERGED_PROPRIO_DART,
        _CPU_CONVERGED_B64_PROPRIO_DART_MEMORY,
        _CPU_CONVERGED_B64_PROPRIO_DART_STORED_MEMORY,
        _CPU_CONVERGED_B64_PROPRIO_DART_CHAIN,
        _CPU_CONVERGED_B64_PROPRIO_DART_CHAIN_GRU,
        _CPU_CONVERGED_B64_PROPRIO_DART_CHAIN_GRU_WIDE,
        _CPU_CONVERGED_B64_PROPRIO_DART_CHAIN16_GRU_WIDE_M64,
        _CPU_CONVERGED_B64_PROPRIO_DART_CHAIN_GRU_WIDE_M128,
        _CPU_CONVERGED_B64_PROPRIO_DART_CHAIN_GRU_WIDE_M128_3000,
        _CPU_CONVERGED_B64_PROPRIO_DART_CHAIN_GRU_WIDE_M128_3000_HIDDEN,
        _CPU_CONVERGED_B64_PROPRIO_DART_CHAIN_GRU_WIDE_M128_6000_HIDDEN,
        _CPU_CONVERGED_B64_PROPRIO_DART_CHAIN16_GRU_WIDE_M128_3000_HIDDEN,
        _CPU_CONVERGED_B64_PROPRIO_DART_CHAIN32_GRU_WIDE_M128_3000_HIDDEN,
        *_DAGGER_1500.values(),
        _CHAIN16_DAGGER_2,
        _CPU_CONVERGED_B64_PROPRIO_BALL_DART_CHAIN,
        # The image-resolution ablation: `cpu` on the full 64 px images.
        dataclasses.replace(_CPU, name="cpu-fullres", pool=1),
        # The data-size ablation: `cpu-long` on the paper's 1000 episodes, where
        # the 200-episode run's train and test losses had parted. The first 200
        # episodes are `cpu`'s (collection seeds run in order).
        dataclasses.replace(_CPU_LONG, name="cpu-long-1000ep", episodes=1000),
        ExperimentPreset(
            "smoke",
            episodes=6,
            widths="cpu",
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
    exp: ExperimentPreset,
    model: str,
    episode: Episode,
    action: ActionSpec,
    hidden: tuple[str, ...] = (),
) -> PolicyConfig:
    """The policy a grid at preset `exp` trains on data shaped like `episode`;
    `hidden`: the privileged arrays its memory's head reads (TrainConfig.hidden)."""
    pc = policy_preset(
        exp.widths,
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
        pc,
        encoder=encoder,
        solver=exp.solver or pc.solver,
        memory=exp.memory,
        memory_cell=exp.memory_cell,
        hidden=hidden_width(episode, hidden),
    )
    pc = dataclasses.replace(pc, substeps=ndp_stable_substeps(pc))
    if exp.width is not None:
        pc = dataclasses.replace(
            pc, fusion_width=exp.width, fusion_out=exp.width, decoder_width=exp.width
        )
    if exp.latent is not None:
        pc = dataclasses.replace(pc, fusion_out=exp.latent)
    return pc
