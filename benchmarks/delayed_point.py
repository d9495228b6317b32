"""One Delayed-BC sweep point as the grid evaluates it: every member of the
committed BiC InFuser Delayed-BC fine-tune over 100 held-out episodes, images
40 ms late, stamped.

`python -m benchmarks.delayed_point [--workers N] [--out F]`

Prints the wall time (compilation included, as a sweep's first point pays it)
and each member's r_max; `--out` writes every rollout's r_max, so that two
source trees' runs can be compared rollout by rollout (run an earlier tree's
`infuser` with `PYTHONPATH=TREE python benchmarks/delayed_point.py`, without
`--workers`, which it may not have).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

from infuser.experiment.provenance import checkpoint_env
from infuser.learn.ensemble import load_policy
from infuser.sim import seeds as seed_ranges
from infuser.sim.delayed import evaluate_delayed

CKPT = (
    Path(__file__).resolve().parent.parent
    / "results/experiments/checkpoints/bic-cpu-converged-b64/delayed/infuser"
    / "finetune/checkpoint.ckpt"
)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args()
    _, header = load_policy(CKPT)
    name, cfg = checkpoint_env(CKPT, header)
    size = header["policy"]["image_shape"][0]
    config = dataclasses.asdict(dataclasses.replace(cfg, image_size=size))
    seeds = seed_ranges.seeds(seed_ranges.GRID_EVAL, 100)
    extra = {} if a.workers is None else {"workers": a.workers}
    start = time.perf_counter()
    members = evaluate_delayed(CKPT, name, config, seeds, 0.04, "stamped", **extra)
    wall = time.perf_counter() - start
    r_max = [[r.reward_max for r in rolls] for rolls in members]
    means = [round(sum(m) / len(m), 3) for m in r_max]
    print(f"{wall:.1f} s for {len(members)} x {len(seeds)} rollouts; r_max {means}")
    if a.out:
        a.out.write_text(json.dumps(r_max))


if __name__ == "__main__":
    main()
