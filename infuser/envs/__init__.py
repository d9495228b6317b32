"""Environment registry: `make(name, **overrides)` with a frozen default config."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

from .ball_in_cup import BallInCupConfig as BallInCupConfig
from .ball_in_cup import BallInCupEnv as BallInCupEnv
from .oscillator import OscillatorConfig as OscillatorConfig
from .oscillator import OscillatorEnv as OscillatorEnv

_REGISTRY: dict[str, tuple[Callable[..., Any], Any]] = {
    "oscillator": (OscillatorEnv, OscillatorConfig()),
    "bic": (BallInCupEnv, BallInCupConfig()),
    "vbic": (BallInCupEnv, BallInCupConfig(variable=True, max_steps=120)),
}


def names() -> tuple[str, ...]:
    return tuple(sorted(_REGISTRY))


def default_config(name: str) -> Any:
    return _lookup(name)[1]


def _lookup(name: str):
    try:
        return _REGISTRY[name]
    except KeyError:
        raise ValueError(
            f"Unknown environment {name!r}; registered: {', '.join(names())}."
        ) from None


def make(name: str, **overrides: Any) -> Any:
    """Build a registered environment; `overrides` replace config fields."""
    cls, config = _lookup(name)
    return cls(dataclasses.replace(config, **overrides))
