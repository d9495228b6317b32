"""Privileged experts that generate the demonstrations."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from infuser.sim.experts.mlp_expert import MLPExpert as MLPExpert
from infuser.sim.experts.mlp_expert import check_expert_for as check_expert_for
from infuser.sim.experts.mlp_expert import load_expert as load_expert


def make_expert(name: str, env: Any) -> Callable[[dict[str, Any]], np.ndarray]:
    """The privileged expert of a registered environment."""
    if name == "oscillator":
        return env.expert
    if name == "cc":
        from infuser.sim.experts.cloth_expert import ClothExpert

        return ClothExpert()
    return load_expert(name)
