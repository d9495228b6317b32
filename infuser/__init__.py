"""infuser: hybrid continuous-time robot policies with multi-rate sensor fusion."""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

# Public names, each from its own module, imported when first used: importing
# `infuser.envs` or `infuser.data` (or the `infuser` command's parser) then needs
# no JAX, Equinox or Diffrax.
_PUBLIC = {
    "ActionSpec": "actions",
    "CheckpointError": "checkpoint",
    "EncoderConfig": "config",
    "NDPConfig": "config",
    "PolicyConfig": "config",
    "policy_preset": "config",
    "Controller": "controller",
    "load_policy": "ensemble",
    "member": "ensemble",
    "PiecewisePath": "interpolation",
    "interval_path": "interpolation",
    "window_paths": "interpolation",
    "batch_loss": "loss",
    "window_loss": "loss",
    "Normaliser": "normalise",
    "MASB": "policies",
    "NDP": "policies",
    "SB": "policies",
    "AbstractPolicy": "policies",
    "InFuser": "policies",
    "flow": "policies",
    "make_policy": "policies",
    "online_restart": "policies",
    "online_start": "policies",
    "online_step": "policies",
    "RK4": "solvers",
    "Episode": "streams",
    "Stream": "streams",
    "Windows": "streams",
    "make_windows": "streams",
    "TrainConfig": "train",
    "train": "train",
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
    from .actions import ActionSpec as ActionSpec
    from .checkpoint import CheckpointError as CheckpointError
    from .config import EncoderConfig as EncoderConfig
    from .config import NDPConfig as NDPConfig
    from .config import PolicyConfig as PolicyConfig
    from .config import policy_preset as policy_preset
    from .controller import Controller as Controller
    from .ensemble import load_policy as load_policy
    from .ensemble import member as member
    from .interpolation import PiecewisePath as PiecewisePath
    from .interpolation import interval_path as interval_path
    from .interpolation import window_paths as window_paths
    from .loss import batch_loss as batch_loss
    from .loss import window_loss as window_loss
    from .normalise import Normaliser as Normaliser
    from .policies import MASB as MASB
    from .policies import NDP as NDP
    from .policies import SB as SB
    from .policies import AbstractPolicy as AbstractPolicy
    from .policies import InFuser as InFuser
    from .policies import flow as flow
    from .policies import make_policy as make_policy
    from .policies import online_restart as online_restart
    from .policies import online_start as online_start
    from .policies import online_step as online_step
    from .solvers import RK4 as RK4
    from .streams import Episode as Episode
    from .streams import Stream as Stream
    from .streams import Windows as Windows
    from .streams import make_windows as make_windows
    from .train import TrainConfig as TrainConfig
    from .train import train as train
