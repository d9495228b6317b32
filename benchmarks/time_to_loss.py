"""Wall time to a held-out loss, this tree against an earlier commit, side by side.

`python -m benchmarks.time_to_loss [--before 389cf26] [--after HEAD] [--target 0.0082]`

Both sides train the same model on the same expert dataset with the grid's own
configuration for (env, preset) at T0: `Grid.policy_config` and the TrainConfig a
grid run uses. Each commit is checked out into a temporary git worktree and
imported from there, so edits to this checkout during a run cannot leak into it.
Each side runs in its own process, one after the other, on an otherwise idle
machine. The clock starts when the process starts (imports, data loading and
compilation count), and stops at the first held-out evaluation whose mean over the
seeds is at or below the target, or at the wall-clock budget.
`--after-solver` trains this tree's side with another solver, and `--after-train
min_lr=2e-3,batch_size=64` with other TrainConfig fields (a recipe, measured
against the same "before").
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent

_DRIVER = r"""
import dataclasses, json, os, sys
import importlib
import infuser

# The tree may be from before the package split (a flat `infuser/`), and before
# presets left experiment.py for their own module. The editable install can still
# find this checkout's modules that the tree lacks, so ask the tree's own modules
# first and check where everything came from.
try:
    from infuser.experiment.grid import Grid
    from infuser.experiment.presets import get_preset
    from infuser import TrainConfig, train
except ImportError:
    experiment = importlib.import_module("infuser.experiment")
    Grid = experiment.Grid
    get_preset = getattr(experiment, "get_preset", None) or importlib.import_module(
        "infuser.presets"
    ).get_preset
    from infuser.train import TrainConfig, train

tree = os.path.realpath(os.getcwd())
a = json.loads(sys.argv[1])
print("training with", infuser.__file__, flush=True)
grid = Grid(a["root"], a["env"], get_preset(a["preset"]), seeds=a["seeds"])
pc = grid.policy_config(a["model"])
if a.get("solver"):
    pc = dataclasses.replace(pc, solver=a["solver"])
tc = TrainConfig(
    T=grid.proto.Ts[0],
    batch_size=grid.proto.batch_size,
    min_lr=grid.proto.lr_t0,
    constant_lr=grid.proto.constant_lr_t0,
    max_steps=a["steps"],
    eval_every=a["eval_every"],
    checkpoint_every=a["steps"],
    seeds=a["seeds"],
)
tc = dataclasses.replace(tc, **a.get("train", {}))
foreign = [
    m.__file__ for n, m in list(sys.modules.items())
    if n.split(".")[0] == "infuser" and getattr(m, "__file__", None)
    and not os.path.realpath(m.__file__).startswith(tree + os.sep)
]
assert not foreign, f"modules from outside {tree}: {foreign}"
train(a["run_dir"], pc, tc, grid.episodes, progress=False)
"""


def _rows(path: Path) -> list[dict]:
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            break  # a row being written
    return out


def side(tree: Path, args: dict, target: float, budget: float) -> dict:
    """Train in `tree` until the target held-out loss or the budget."""
    run_dir = Path(args["run_dir"])
    metrics = run_dir / "metrics.jsonl"
    if metrics.exists():
        metrics.unlink()
    env = {**os.environ, "PYTHONPATH": str(tree), "JAX_PLATFORMS": "cpu"}
    t0 = time.perf_counter()
    proc = subprocess.Popen(
        [sys.executable, "-c", _DRIVER, json.dumps(args)], cwd=tree, env=env
    )
    seen = 0
    reached = None
    curve = []
    try:
        while True:
            done = proc.poll() is not None
            rows = _rows(metrics)
            now = time.perf_counter() - t0
            for r in rows[seen:]:
                loss = sum(r["test_loss"]) / len(r["test_loss"])
                curve.append({"step": r["step"], "seconds": now, "test_loss": loss})
                if reached is None and loss <= target:
                    reached = curve[-1]
            seen = len(rows)
            if reached is not None or done or now > budget:
                break
            time.sleep(0.5)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    if proc.returncode not in (0, -9, None):
        raise RuntimeError(f"training in {tree} failed with code {proc.returncode}")
    rates = [r["steps_per_s"] for r in _rows(metrics)[1:]]
    return {
        "reached": reached,
        "last": curve[-1] if curve else None,
        "steps_per_s": sorted(rates)[len(rates) // 2] if rates else None,
        "curve": curve,
    }


def _fields(text: str) -> dict:
    """`name=value,...`, each value read as JSON (numbers, true/false) or else kept
    as a string."""
    out = {}
    for item in filter(None, text.split(",")):
        name, sep, value = item.partition("=")
        if not sep:
            raise argparse.ArgumentTypeError(f"expected name=value, got {item!r}")
        try:
            out[name.strip()] = json.loads(value)
        except json.JSONDecodeError:
            out[name.strip()] = value
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", default="389cf26")
    ap.add_argument("--after", default="HEAD")
    ap.add_argument("--target", type=float, default=0.0082)
    ap.add_argument("--env", default="bic")
    ap.add_argument("--preset", default="cpu-long")
    ap.add_argument("--model", default="infuser")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--steps", type=int, default=8000)
    ap.add_argument("--eval-every", type=int, default=100)
    ap.add_argument("--budget", type=float, default=5400.0, help="seconds per side")
    ap.add_argument("--after-solver", default=None)
    ap.add_argument(
        "--after-train",
        type=_fields,
        default={},
        help="TrainConfig fields for this tree's side: name=value,...",
    )
    ap.add_argument("--root", default="runs/bench/time_to_loss")
    ap.add_argument("--out", default=None, help="also write the figures as JSON")
    ap.add_argument("--sides", default="before,after")
    a = ap.parse_args()
    root = Path(a.root).resolve()
    base = {
        "root": str(root),
        "env": a.env,
        "preset": a.preset,
        "model": a.model,
        "seeds": a.seeds,
        "steps": a.steps,
        "eval_every": a.eval_every,
    }
    results = {}
    revs = {"before": a.before, "after": a.after}
    sides = [n for n in ("before", "after") if n in a.sides.split(",")]
    with tempfile.TemporaryDirectory() as tmp:
        trees = {n: Path(tmp) / n for n in sides}
        for n in sides:
            subprocess.run(
                ["git", "-C", str(REPO), "worktree", "add", "--detach", "-q"]
                + [str(trees[n]), revs[n]],
                check=True,
            )
        try:
            # The earlier side runs first, so any load this session puts on the
            # machine later can only slow this tree's side. Whichever runs first
            # collects the dataset (collection is unchanged); the other finds it.
            for name in sides:
                args = {**base, "run_dir": str(root / name)}
                if name == "after":
                    args.update(solver=a.after_solver, train=a.after_train)
                res = side(trees[name], args, a.target, a.budget)
                res["commit"] = subprocess.run(
                    ["git", "-C", str(trees[name]), "rev-parse", "--short", "HEAD"],
                    capture_output=True,
                    text=True,
                    check=True,
                ).stdout.strip()
                results[name] = res
                got = res["reached"] or res["last"]
                print(
                    f"{name:6s} ({res['commit']}): "
                    + (
                        f"held-out loss {got['test_loss']:.4f} at step {got['step']} "
                        f"after {got['seconds']:.0f} s"
                        if got
                        else "no evaluation"
                    )
                    + ("" if res["reached"] else " (target not reached)")
                    + f"; median {res['steps_per_s']:.2f} steps/s",
                    flush=True,
                )
        finally:
            for n in sides:
                subprocess.run(
                    ["git", "-C", str(REPO), "worktree", "remove", "--force"]
                    + [str(trees[n])],
                    check=False,
                )
    b = results.get("before", {}).get("reached")
    f = results.get("after", {}).get("reached")
    if b and f:
        ratio = b["seconds"] / f["seconds"]
        print(f"time to held-out loss {a.target}: this tree {ratio:.2f}x faster")
    if a.out:
        record = {
            "command": "python -m benchmarks.time_to_loss " + " ".join(sys.argv[1:]),
            "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
            "machine": f"{platform.machine()}, {os.cpu_count()} cores, no GPU used",
            "target": a.target,
            "results": results,
        }
        Path(a.out).write_text(json.dumps(record, indent=1) + "\n")


if __name__ == "__main__":
    main()
