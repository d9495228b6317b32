"""How a training run is set up: one frozen config."""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    T: int
    batch_size: int = 128
    min_lr: float = 1e-3
    lr_ratio: float = 5.0
    cycle_epochs: float = 8.0
    constant_lr: bool = False
    stall_epochs: int = 50
    stop_epochs: int = 100
    # Which loss the stall/stop rule watches: "train" (the paper: each epoch's mean
    # training loss) or "test" (the held-out loss, at every evaluation).
    stop_on: str = "train"
    # Wall-clock budget of the run in seconds (over every resumed invocation).
    max_seconds: float | None = None
    max_steps: int = 10_000
    # The last `anneal` fraction of the run decays the rate to ANNEAL_FLOOR of its
    # value (a half cosine), so a run ends at a low rate whichever limit ends it:
    # progress is the larger of step / total_steps and seconds / max_seconds.
    # `total_steps` is the whole run's length when it is trained in pieces (each
    # piece's max_steps pauses it); by default max_steps.
    anneal: float = 0.0
    total_steps: int | None = None
    eval_every: int = 200
    checkpoint_every: int = 1_000
    seeds: int = 3
    seed: int = 0
    penalty_weight: float = 1e-4
    p_drop: float = 0.0
    test_fraction: float = 0.1
    # Devices to split the ensemble and the batch over (infuser.sharding); the
    # weights agree with one device's to float round-off.
    devices: int = 1
    # For a policy with memory: each window's predecessor starts from the memory it
    # last received (kept per window and refreshed whenever the window is drawn)
    # instead of from zero, so the memory can carry what many intervals showed, as
    # it does when deployed; the gradient still reaches back one interval (stored
    # state, as in recurrent replay). The held-out loss then chains every episode's
    # memory exactly. A task whose hidden parameters only a history reveals (vBiC's
    # ball mass and string length) needs it.
    stored_memory: bool = False
    # With stored memory: train on chains of `chain` consecutive windows of an
    # episode (cut short where it ends), `batch_size // chain` chains a step,
    # instead of each window after its one predecessor. A chain's first window
    # starts from the memory it last received, each passes its memory to the next,
    # every window is scored and the gradient runs back through the whole chain:
    # truncated backpropagation through `chain` intervals. How deep the gradient
    # reaches decides how much of the history a memory learns to keep: the GRU
    # ceiling of results/ceiling reached r_max 0.769 trained through 2 intervals,
    # 0.864 through 8 and 0.955 through whole episodes.
    chain: int = 0
    # With chains: privileged arrays of the episodes (`Episode.privileged`, e.g.
    # vBiC's ball_mass and string_length) that a linear head on the memory each
    # window passes on learns to predict (standardised over the training
    # windows), with this weight on its squared error beside the BC loss. The
    # policy acts on the memory alone; the head only shapes what the memory
    # gathers, which a gradient through `chain` intervals reaches only partly
    # (the privileged targets of Rapid Motor Adaptation, Kumar et al. 2021).
    hidden: tuple[str, ...] = ()
    hidden_weight: float = 0.0
    # Delayed-BC: each image reaches the policy this many control steps after it
    # was taken. A window runs T + delay steps from its image's stamp and is
    # scored from the image's arrival on (`make_windows`' delay).
    delay: int = 0
    # Dropped-BC's `continue` mode, trained for: with image drops, a dropped
    # image lengthens the interval in progress (windows from one delivered image
    # to the next, at most `stretch` image periods; `make_windows`) instead of
    # re-pairing the last image as if new. 0: the paper's re-pairing.
    stretch: int = 0
    # The encoder's convolutions in "fp32" or "bf16" (EncoderConfig.precision),
    # or "auto": bf16 where the device computes it natively
    # (`learn.precision`). fp32 by default until a training run on such a device
    # shows bf16 reaching the same r_max sooner.
    precision: str = "fp32"

    @property
    def per_step(self) -> int:
        """Samples a step trains on: windows, or with `chain` chains of them."""
        return self.batch_size // self.chain if self.chain else self.batch_size

    def __post_init__(self) -> None:
        checks = {
            "devices >= 1": self.devices >= 1,
            "T >= 1": self.T >= 1,
            "batch_size >= 1": self.batch_size >= 1,
            "seeds >= 1": self.seeds >= 1,
            "min_lr > 0": self.min_lr > 0,
            "lr_ratio >= 1": self.lr_ratio >= 1,
            "0 <= p_drop < 1": 0 <= self.p_drop < 1,
            "0 <= test_fraction < 1": 0 <= self.test_fraction < 1,
            "max_steps >= 1": self.max_steps >= 1,
            "stop_on in ('train', 'test')": self.stop_on in ("train", "test"),
            "max_seconds > 0": self.max_seconds is None or self.max_seconds > 0,
            "0 <= anneal <= 1": 0 <= self.anneal <= 1,
            "total_steps >= 1": self.total_steps is None or self.total_steps >= 1,
            "chain == 0 or 2 <= chain <= batch_size": self.chain == 0
            or 2 <= self.chain <= self.batch_size,
            "stored_memory with chain > 0": self.chain == 0 or self.stored_memory,
            "hidden only with chain > 0 and hidden_weight > 0": not self.hidden
            or (self.chain > 0 and self.hidden_weight > 0),
            "hidden_weight > 0 only with hidden": self.hidden_weight == 0
            or bool(self.hidden),
            "delay >= 0": self.delay >= 0,
            "delay == 0 with stored_memory (chains of delayed windows overlap)": (
                self.delay == 0 or not self.stored_memory
            ),
            "stretch >= 0": self.stretch >= 0,
            "precision in ('auto', 'fp32', 'bf16')": self.precision
            in ("auto", "fp32", "bf16"),
            "stretch == 0 with delay or stored_memory": self.stretch == 0
            or (self.delay == 0 and not self.stored_memory),
        }
        bad = [k for k, ok in checks.items() if not ok]
        if bad:
            raise ValueError(f"TrainConfig needs {', '.join(bad)}; got {self}.")
