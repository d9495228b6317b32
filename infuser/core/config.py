"""Frozen configuration of a policy, with the paper and CPU presets."""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Literal

import numpy as np

from infuser.core.actions import ActionSpec
from infuser.core.interpolation import KINDS
from infuser.core.solvers import REAL_STABILITY, SOLVERS

# The policies: each name's class is in policies.POLICIES, its display name here.
# The paper's four are the HCT policies; ACT is today's action-chunking baseline.
MODEL_NAMES = {
    "infuser": "InFuser",
    "sb": "SB",
    "masb": "MA-SB",
    "ndp": "NDP",
    "act": "ACT",
}
MODELS = tuple(MODEL_NAMES)
PAPER_MODELS = ("infuser", "sb", "masb", "ndp")
MEMORY_CELLS = ("map", "gru")
# What happens when a due image does not come: "stale" restarts the interval on the
# last image (the paper's policy), "continue" keeps integrating the latent.
DropMode = Literal["stale", "continue"]
DROP_MODES: tuple[DropMode, ...] = ("stale", "continue")
# Dropped-BC's sweeps: each drop mode on the fine-tune that re-pairs dropped
# images (the paper's), and "continue-trained": the `continue` mode on a
# fine-tune whose dropped images lengthen the interval (TrainConfig.stretch).
CONTINUE_TRAINED = "continue-trained"
SWEEP_MODES = (*DROP_MODES, CONTINUE_TRAINED)
# Delayed-BC: a late image keeps its capture stamp, or is stamped on arrival.
DELAY_SETTINGS = ("stamped", "naive")


PRECISIONS = ("fp32", "bf16")


@dataclasses.dataclass(frozen=True)
class EncoderConfig:
    """The shared image encoder F_s: a 10-layer ResNet (stem conv, 4 residual
    blocks of 2 convs, dense head), average-pooled."""

    width: int = 16
    embed: int = 32
    stem_stride: int = 2
    # Average-pool the input image by this factor first: a cheap lower resolution
    # that, unlike rendering smaller, keeps a 3-pixel ball visible as a blob.
    pool: int = 1
    # What the convolutions compute in: "fp32", or "bf16" (inputs and weights
    # rounded to bfloat16, products summed in float32; parameters stay
    # float32), as PyTorch's autocast does. bf16 keeps fp32's exponent range, so
    # the loss needs no scaling. Set by TrainConfig.precision.
    precision: str = "fp32"

    def __post_init__(self) -> None:
        if min(self.width, self.embed, self.stem_stride, self.pool) < 1:
            raise ValueError(f"EncoderConfig fields must be >= 1, got {self}.")
        if self.precision not in PRECISIONS:
            raise ValueError(
                f"EncoderConfig.precision must be one of {PRECISIONS}, got "
                f"{self.precision!r}."
            )


@dataclasses.dataclass(frozen=True)
class NDPConfig:
    alpha_phi: float = 1.0
    alpha_u: float = 10.0
    beta: float = 2.5
    basis: int = 4
    # Phase range covered by the RBF centres, in control steps.
    horizon: float = 8.0


@dataclasses.dataclass(frozen=True)
class ACTConfig:
    """ACT (Zhao et al. 2023) at a CPU's size. LeRobot's defaults, for scale:
    chunk 100, width 512, 8 heads, feed-forward 3200, 4 encoder layers, 1 decoder
    layer, 4 CVAE-encoder layers, latent 32, KL weight 10; the paper's ensemble
    coefficient is 0.01. At these widths and BiC's `cpu-converged-b64` encoder
    ACT has 96,100 parameters against InFuser's 56,596 (1.7x; the encoder is
    45,040 of each), so the comparison is of architectures, not sizes."""

    chunk: int = 16  # k: actions per query, at the control rate
    width: int = 32
    heads: int = 4
    feedforward: int = 64
    encoder_layers: int = 2
    decoder_layers: int = 1
    vae_layers: int = 2
    latent: int = 16
    kl_weight: float = 10.0
    # Temporal ensembling: each step's action is the average of every chunk that
    # covers it, weighted exp(-m i) with i = 0 the oldest. None: plain chunks,
    # each executed whole before the next is taken.
    ensemble: float | None = 0.01

    def __post_init__(self) -> None:
        sizes = (self.chunk, self.width, self.heads, self.feedforward, self.latent)
        if min(sizes) < 1 or min(self.encoder_layers, self.decoder_layers) < 1:
            raise ValueError(f"ACTConfig sizes must be >= 1, got {self}.")
        if self.vae_layers < 1 or self.width % self.heads:
            raise ValueError(
                f"ACTConfig needs vae_layers >= 1 and width divisible by heads, "
                f"got {self}."
            )
        if self.kl_weight < 0 or (self.ensemble is not None and self.ensemble < 0):
            raise ValueError(
                f"ACTConfig kl_weight and ensemble must be >= 0, got {self}."
            )


@dataclasses.dataclass(frozen=True)
class PolicyConfig:
    model: str
    image_shape: tuple[int, int, int]
    sensor_dim: int
    samples_per_step: int
    action: ActionSpec
    encoder: EncoderConfig = EncoderConfig()
    fusion_width: int = 32
    fusion_out: int = 32
    decoder_width: int = 32
    layers: int = 4  # weight layers of each fusion and decoder MLP
    cde_bottleneck: int = 16
    interpolation: str = "cubic"
    solver: str = "rk4"
    substeps: int = 1
    ndp: NDPConfig = NDPConfig()
    act: ACTConfig = ACTConfig()
    # The hybrid reset with memory: at an image arrival the new interval's context
    # is the image embedding and a `memory`-wide summary of the previous interval's
    # final latent, so z_o(0) = F_o(z_s, x(0), z_prev). 0 is the paper's reset,
    # which forgets everything but the new image.
    memory: int = 0
    # How an interval makes the memory it passes on: "map", tanh of a linear map
    # of its final latent; "gru", a GRU cell's update of the memory it started
    # with from that latent, whose gates can keep what it held over many
    # intervals instead of carrying it through every interval's latent.
    memory_cell: str = "map"
    # The width of the episode's hidden parameters (TrainConfig.hidden) that a
    # linear head learns to read from the memory each interval passes on: a
    # training signal only, as the policy acts on the memory, never on the head.
    hidden: int = 0

    @property
    def actions_ahead(self) -> int:
        """How many expert actions past its window each training window needs:
        ACT's chunk of the window's last query runs k - 1 steps beyond it."""
        return self.act.chunk - 1 if self.model == "act" else 0

    @property
    def context_dim(self) -> int:
        """What every map of an interval is conditioned on: z_s, then the memory."""
        return self.encoder.embed + self.memory

    def __post_init__(self) -> None:
        if self.memory < 0:
            raise ValueError(f"memory must be >= 0, got {self.memory}.")
        if self.hidden < 0 or (self.hidden and not self.memory):
            raise ValueError(
                "hidden (the head that reads hidden parameters from the memory) "
                f"must be >= 0 and needs memory > 0; got hidden={self.hidden}, "
                f"memory={self.memory}."
            )
        if self.memory_cell not in MEMORY_CELLS:
            raise ValueError(
                f"Unknown memory_cell {self.memory_cell!r}; "
                f"expected one of {MEMORY_CELLS}."
            )
        if self.model not in MODELS:
            raise ValueError(f"Unknown model {self.model!r}; expected one of {MODELS}.")
        if self.model == "act" and self.memory:
            raise ValueError(
                "ACT carries its pending chunks from step to step itself; it takes "
                f"no PolicyConfig.memory, got {self.memory}."
            )
        if self.interpolation not in KINDS:
            raise ValueError(
                f"Unknown interpolation {self.interpolation!r}; "
                f"expected one of {KINDS}."
            )
        if self.solver not in SOLVERS:
            raise ValueError(
                f"Unknown solver {self.solver!r}; expected one of {sorted(SOLVERS)}."
            )
        h, w, c = self.image_shape
        if min(h, w, c) < 1 or self.sensor_dim < 1 or self.samples_per_step < 1:
            raise ValueError(
                f"image_shape, sensor_dim and samples_per_step must be positive, got "
                f"{self.image_shape}, {self.sensor_dim}, {self.samples_per_step}."
            )

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> PolicyConfig:
        d = dict(d)
        d["image_shape"] = tuple(d["image_shape"])
        d["action"] = ActionSpec(**d["action"])
        d["encoder"] = EncoderConfig(**d["encoder"])
        d["ndp"] = NDPConfig(**d["ndp"])
        # Checkpoints from before ACT have no "act" field.
        d["act"] = ACTConfig(**d.get("act", {}))
        if "depth" in d:  # its name before equinox's `depth` (layers - 1) clashed
            d["layers"] = d.pop("depth")
        return cls(**d)


def policy_preset(name: str, **fields: Any) -> PolicyConfig:
    """`cpu`: widths sized for 2-core training; `paper`: the published widths
    (ResNet width 128, image embedding 64, fusion 32)."""
    if name == "cpu":
        return PolicyConfig(**fields)
    if name == "paper":
        base = dict(
            encoder=EncoderConfig(width=128, embed=64, stem_stride=1),
            fusion_width=32,
            fusion_out=32,
            decoder_width=64,
            cde_bottleneck=32,
        )
        base.update(fields)
        return PolicyConfig(**base)  # type: ignore[arg-type]
    raise ValueError(f"Unknown preset {name!r}; expected 'cpu' or 'paper'.")


def ndp_stable_substeps(pc: PolicyConfig) -> int:
    """The fewest solver steps per sample interval (at least `pc.substeps`) for
    which NDP's DMP stays inside the solver's stability region; another model's
    `pc.substeps`, since only the DMP has modes of its own. Its fastest mode
    decays at |lambda| = the larger root of lambda^2 + alpha_u lambda + alpha_u
    beta = 0 (5 per control step at the defaults); a step covers 1 / (N *
    substeps) control steps. CC at 50 Hz (N = 2) on midpoint steps needs 2: at
    1 its loss grew to 140-270 (others 0.15-0.3) and r_max stayed at 0.00-0.02."""
    if pc.model != "ndp":
        return pc.substeps
    c = pc.ndp
    roots = np.roots([1.0, c.alpha_u, c.alpha_u * c.beta])
    fastest = float(max(np.abs(roots).max(), c.alpha_phi))
    bound = REAL_STABILITY[pc.solver]
    need = math.ceil(fastest / (pc.samples_per_step * bound) - 1e-9)
    return max(pc.substeps, need)
