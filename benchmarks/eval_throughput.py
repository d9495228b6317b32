"""One 300-rollout BiC evaluation, as a grid cell ends: before and after, side by
side, each `infuser eval` in a process of its own (so each pays its start-up and
compilation, as a grid's evaluation does).

`python -m benchmarks.eval_throughput [--before TREE] [--rounds 2]`

"before" is `infuser eval` run from the source tree TREE (a worktree of an
earlier commit); without `--before`, this tree with its environments stepped in
this process (`--workers 0`) and no compilation cache. "after" is this tree as
a user runs it: the environments stepped in worker processes, one per core, and
the compilation cache, cold on the first round and warm after. The runs
alternate, and every run's 300 rollouts must equal the first's, rollout by
rollout. Prints wall time, the evaluation's own control steps a second
(`eval.json`), and the ratio.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.eval_split import CKPT

ROOT = Path(__file__).resolve().parent.parent


def _eval(tree: Path, out: Path, extra: list[str], cache: str) -> tuple[float, dict]:
    cmd = [sys.executable, "-m", "infuser.cli", "eval", "--checkpoint", str(CKPT)]
    cmd += ["--grid-seeds", "--rollouts", "100", "--out", str(out), *extra]
    env = {**os.environ, "PYTHONPATH": str(tree), "INFUSER_XLA_CACHE": cache}
    start = time.perf_counter()
    subprocess.run(cmd, check=True, cwd=tree, env=env, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - start
    return wall, json.loads((out / "eval.json").read_text())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", type=Path, default=None, help="source tree")
    ap.add_argument("--rounds", type=int, default=2)
    a = ap.parse_args()
    before_tree = a.before.resolve() if a.before else ROOT
    before_extra = [] if a.before else ["--workers", "0"]
    print(f"before: {before_tree} {' '.join(before_extra)}; after: {ROOT}")
    walls: dict[str, list[float]] = {"before": [], "after": []}
    first = None
    with tempfile.TemporaryDirectory() as tmp:
        cache = str(Path(tmp) / "xla")
        for r in range(a.rounds):
            for name in ("before", "after"):
                out = Path(tmp) / f"{name}{r}"
                if name == "before":
                    wall, res = _eval(before_tree, out, before_extra, "off")
                else:
                    wall, res = _eval(ROOT, out, [], cache)
                rolls = [m["per_rollout"] for m in res["members"]]
                first = first or rolls
                same = rolls == first
                walls[name].append(wall)
                steps = sum(len(m) for m in rolls)
                label = name + (" (cache cold)" if name == "after" and r == 0 else "")
                print(
                    f"round {r} {label:20s} {wall:6.1f} s wall, "
                    f"{res['control_steps_per_s']:5.0f} control steps/s in the "
                    f"evaluation, {steps} rollouts, same rollouts: {same}",
                    flush=True,
                )
                if not same:
                    raise SystemExit("the rollouts differ: not the same evaluation")
    for r in range(a.rounds):
        print(f"round {r}: before / after {walls['before'][r] / walls['after'][r]:.2f}")
    if a.rounds > 1:
        warm = statistics.median(
            b / w for b, w in zip(walls["before"][1:], walls["after"][1:], strict=True)
        )
        print(f"median before / after, warm cache: {warm:.2f}")


if __name__ == "__main__":
    main()
