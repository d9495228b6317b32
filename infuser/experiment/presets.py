"""Grid presets (how big a grid runs, per environment) and the paper's
per-environment protocols: the settings `experiment.Grid` reads. The presets in
code are the handful every environment starts from; `configs` finds the rest by
name, in files."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from infuser.core.actions import ActionSpec
from infuser.core.config import (
    ACTConfig,
    PolicyConfig,
    ndp_stable_substeps,
    policy_preset,
)
from infuser.core.streams import Episode, hidden_width
from infuser.sim import envs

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
    drop_rollouts: int  # rollouts per seed at each point of a sweep
    drop_grid: tuple[float, ...] = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5)
    # Delayed-BC: the image delays swept and the one the models fine-tune at, in
    # control steps (BiC's 20 ms steps: 0-160 ms, fine-tuned at 40 ms).
    delay_grid: tuple[int, ...] = (0, 1, 2, 4, 8)
    delay_finetune: int = 2
    # Dropped-BC's continue-trained fine-tune: the longest interval a window
    # holds, in image periods (TrainConfig.stretch). At p_drop 0.1 a longer one
    # comes once in 10^3 intervals; every window pays the CDE for all of it.
    drop_stretch: int = 3
    # TrainConfig.precision for every run of the grid.
    precision: str = "fp32"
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
    # The ACTConfig fields this preset changes, for the grid's ACT runs.
    act: Mapping[str, Any] = dataclasses.field(default_factory=dict)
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
        if min(self.delay_grid, default=0) < 0 or self.delay_finetune < 0:
            raise ValueError(
                f"Preset {self.name}: delays are control steps >= 0; got "
                f"{self.delay_grid} and {self.delay_finetune}."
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
# For the tests: a grid in seconds.
_SMOKE = ExperimentPreset(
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
)
# The presets in code. Every research variant is a file under configs/ that names
# its base and the fields it changes (infuser.experiment.configs).
CODE_PRESETS = {p.name: p for p in (_PAPER, _CPU, _CPU_CONVERGED, _SMOKE)}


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
    if model == "act":
        # ACT's memory is its buffer of pending chunks, which it keeps itself.
        pc = dataclasses.replace(pc, act=ACTConfig(**exp.act), memory=0, hidden=0)
    return pc
