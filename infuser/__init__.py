"""infuser: hybrid continuous-time robot policies with multi-rate sensor fusion."""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

# Public names, each from its own module, imported when first used: importing
# `infuser.envs` or `infuser.data` (or the `infuser` command's parser) then needs
# no JAX, Equinox or Diffrax.
_PUBLIC = {
    "ActionSpec": "core.actions",
    "CheckpointError": "learn.checkpoint",
    "EncoderConfig": "core.config",
    "NDPConfig": "core.config",
    "PolicyConfig": "core.config",
    "policy_preset": "core.config",
    "Controller": "deploy.controller",
    "load_policy": "learn.ensemble",
    "member": "learn.ensemble",
    "PiecewisePath": "core.interpolation",
    "interval_path": "core.interpolation",
    "window_paths": "core.interpolation",
    "batch_loss": "core.loss",
    "window_loss": "core.loss",
    "Normaliser": "core.normalise",
    "MASB": "core.policies",
    "NDP": "core.policies",
    "SB": "core.policies",
    "AbstractPolicy": "core.policies",
    "InFuser": "core.policies",
    "flow": "core.policies",
    "make_policy": "core.policies",
    "online_restart": "core.policies",
    "online_start": "core.policies",
    "online_step": "core.policies",
    "RK4": "core.solvers",
    "Episode": "core.streams",
    "Stream": "core.streams",
    "Windows": "core.streams",
    "make_windows": "core.streams",
    "TrainConfig": "learn.config",
    "train": "learn.loop",
}

__all__ = sorted(_PUBLIC)
__version__ = "0.1.0"


def __getattr__(name: str) -> Any:
    try:
        module = _PUBLIC[name]
    except KeyError:
        raise AttributeError(f"module 'infuser' has no attribute {name!r}") from None
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


if TYPE_CHECKING:
    from infuser.core.actions import ActionSpec as ActionSpec
    from infuser.core.config import EncoderConfig as EncoderConfig
    from infuser.core.config import NDPConfig as NDPConfig
    from infuser.core.config import PolicyConfig as PolicyConfig
    from infuser.core.config import policy_preset as policy_preset
    from infuser.core.interpolation import PiecewisePath as PiecewisePath
    from infuser.core.interpolation import interval_path as interval_path
    from infuser.core.interpolation import window_paths as window_paths
    from infuser.core.loss import batch_loss as batch_loss
    from infuser.core.loss import window_loss as window_loss
    from infuser.core.normalise import Normaliser as Normaliser
    from infuser.core.policies import MASB as MASB
    from infuser.core.policies import NDP as NDP
    from infuser.core.policies import SB as SB
    from infuser.core.policies import AbstractPolicy as AbstractPolicy
    from infuser.core.policies import InFuser as InFuser
    from infuser.core.policies import flow as flow
    from infuser.core.policies import make_policy as make_policy
    from infuser.core.policies import online_restart as online_restart
    from infuser.core.policies import online_start as online_start
    from infuser.core.policies import online_step as online_step
    from infuser.core.solvers import RK4 as RK4
    from infuser.core.streams import Episode as Episode
    from infuser.core.streams import Stream as Stream
    from infuser.core.streams import Windows as Windows
    from infuser.core.streams import make_windows as make_windows
    from infuser.deploy.controller import Controller as Controller
    from infuser.learn.checkpoint import CheckpointError as CheckpointError
    from infuser.learn.config import TrainConfig as TrainConfig
    from infuser.learn.ensemble import load_policy as load_policy
    from infuser.learn.ensemble import member as member
    from infuser.learn.loop import train as train
