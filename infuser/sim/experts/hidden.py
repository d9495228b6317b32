"""What vBiC's privileged expert loses when an episode's parameters are hidden.

The expert reads the ball's mass and the string's length, which vBiC draws anew at
every reset. Each row runs it with some of them replaced: by the nominal value (what
a controller that is not told knows), or, for the length, by the longest
ball-to-anchor distance seen so far in the episode (what a series of images shows
once the string has been taut). A parameter whose loss is small need not be
observed; one whose loss is large bounds any policy that cannot infer it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np

from infuser.sim import envs
from infuser.sim.envs.ball_in_cup import NOMINAL_STRING
from infuser.sim.experts.mlp_expert import (
    NOMINAL_MASS,
    MLPExpert,
    load_expert,
    string_vector,
)


@dataclasses.dataclass(frozen=True)
class Substitution:
    """How the expert is told the mass and the length: `true` (the episode's),
    `nominal`, or for the length `seen` (the longest distance so far)."""

    mass: str = "true"
    length: str = "true"

    def __post_init__(self) -> None:
        if self.mass not in ("true", "nominal"):
            raise ValueError(f"mass is 'true' or 'nominal', got {self.mass!r}.")
        if self.length not in ("true", "nominal", "seen"):
            raise ValueError(
                f"length is 'true', 'nominal' or 'seen', got {self.length!r}."
            )


SUBSTITUTIONS = (
    Substitution(),
    Substitution(mass="nominal"),
    Substitution(length="nominal"),
    Substitution(mass="nominal", length="nominal"),
    Substitution(length="seen"),
    Substitution(mass="nominal", length="seen"),
)


def told(priv: dict[str, Any], sub: Substitution, longest: float) -> dict[str, Any]:
    """The privileged state as the expert is told it under `sub`."""
    out = dict(priv)
    if sub.mass == "nominal":
        out["ball_mass"] = NOMINAL_MASS
    if sub.length == "nominal":
        out["string_length"] = NOMINAL_STRING
    elif sub.length == "seen":
        out["string_length"] = longest
    return out


def run_substituted(
    expert: MLPExpert, sub: Substitution, seeds: Sequence[int]
) -> np.ndarray:
    """Each episode's r_max with the expert told the parameters as `sub` says."""
    if not expert.variable:
        raise ValueError("Only an expert that reads mass and length can be told them.")
    env = envs.make("vbic", render=False)
    out = []
    for s in seeds:
        _, info = env.reset(seed=int(s))
        longest, r_max = 0.0, -np.inf
        while True:
            priv = info["privileged"]
            longest = max(longest, float(np.hypot(*string_vector(priv))))
            action = expert({**info, "privileged": told(priv, sub, longest)})
            _, r, term, trunc, info = env.step(action)
            r_max = max(r_max, float(r))
            if term or trunc:
                break
        out.append(r_max)
    env.close()
    return np.asarray(out)


def hidden_parameter_rows(
    seeds: Sequence[int], subs: Sequence[Substitution] = SUBSTITUTIONS
) -> list[dict[str, Any]]:
    expert = load_expert("vbic")
    cut = envs.success_threshold("vbic")
    rows = []
    for sub in subs:
        r_max = run_substituted(expert, sub, seeds)
        rows.append(
            {
                "mass": sub.mass,
                "length": sub.length,
                "episodes": len(r_max),
                "success": float(np.mean(r_max > cut)),
                "r_max_mean": float(r_max.mean()),
                "r_max_se": float(r_max.std() / np.sqrt(len(r_max))),
            }
        )
    return rows
