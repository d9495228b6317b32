"""Where each use of environment seeds begins, in one place, so that the ranges
stay apart: no evaluation ever meets an episode a policy was trained on.
Collection seeds come from `data.collect.episode_seed(seed, index)`."""

from __future__ import annotations

CLI_EVAL = 10_000_000  # `infuser eval` (+ 100_000 per --seed) and the ceiling
EXPERT_EVAL = 20_000_000  # `infuser expert eval`: the experts' held-out episodes
GRID_EVAL = 30_000_000  # every evaluation of the experiment grid
VIDEO = 123  # the report's rollout GIFs
ES_TRAIN_BELOW = 20_000_000  # ES draws its training episodes from [0, this)
ES_CHECK = 10**9  # ES's progress check


def seeds(base: int, n: int) -> list[int]:
    return [base + i for i in range(n)]
