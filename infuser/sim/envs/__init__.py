"""Environment registry: `make(name, **overrides)` with a frozen default config."""

from __future__ import annotations

import os

# Headless rendering, the one place it is chosen: it must be set before MuJoCo is
# first imported, and every environment module is imported through this package.
os.environ.setdefault("MUJOCO_GL", "egl")

import dataclasses  # noqa: E402
from collections.abc import Callable
from typing import Any

from infuser.sim.envs.ball_in_cup import BallInCupConfig as BallInCupConfig
from infuser.sim.envs.ball_in_cup import BallInCupEnv as BallInCupEnv
from infuser.sim.envs.cloth import ClothConfig as ClothConfig
from infuser.sim.envs.cloth import ClothEnv as ClothEnv
from infuser.sim.envs.multirate import PhysicsError as PhysicsError
from infuser.sim.envs.oscillator import OscillatorConfig as OscillatorConfig
from infuser.sim.envs.oscillator import OscillatorEnv as OscillatorEnv

# name -> (class, default config, the r_max above which an episode succeeded: a
# catch is reward 1 in Ball-in-Cup, the cloth must cover at least 95% of the block,
# and the oscillator must end within 0.05 of its goal).
_REGISTRY: dict[str, tuple[Callable[..., Any], Any, float]] = {
    "oscillator": (OscillatorEnv, OscillatorConfig(), -0.05),
    "bic": (BallInCupEnv, BallInCupConfig(), 0.5),
    "vbic": (BallInCupEnv, BallInCupConfig(variable=True, max_steps=120), 0.5),
    "cc": (ClothEnv, ClothConfig(), 0.95 - 1e-9),
}


# The privileged parameters an environment draws per episode and shows in no
# single interval (what a policy's memory must gather).
_HIDDEN = {"vbic": ("ball_mass", "string_length")}


def hidden_parameters(name: str) -> tuple[str, ...]:
    """The names of `name`'s hidden per-episode parameters in its privileged
    state (none for most environments)."""
    _lookup(name)
    return _HIDDEN.get(name, ())


def names() -> tuple[str, ...]:
    return tuple(sorted(_REGISTRY))


def default_config(name: str) -> Any:
    return _lookup(name)[1]


def action_spec(name: str) -> Any:
    """How the environment's actions split into continuous and binary dims."""
    return _lookup(name)[0].action_spec


def success_threshold(name: str) -> float:
    """An episode succeeded when its r_max exceeds this."""
    return _lookup(name)[2]


def _lookup(name: str):
    try:
        return _REGISTRY[name]
    except KeyError:
        raise ValueError(
            f"Unknown environment {name!r}; registered: {', '.join(names())}."
        ) from None


def make(name: str, **overrides: Any) -> Any:
    """Build a registered environment; `overrides` replace config fields."""
    cls, config, _ = _lookup(name)
    return cls(dataclasses.replace(config, **overrides))
