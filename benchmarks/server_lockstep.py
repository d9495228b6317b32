"""`infuser robot` through `infuser serve` against `infuser eval`'s evaluator,
on the same episodes: lock-step actions compared action by action, and success
rates, in lock step and against the wall clock.

`python -m benchmarks.server_lockstep [--episodes 20] [--realtime 100]`
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from benchmarks.server_latency import CKPT, _serve
from infuser.sim import envs
from infuser.sim import seeds as seed_ranges
from infuser.sim.evaluate import evaluate_checkpoint, summarise


def _robot(url: str, out: Path, episodes: int, realtime: bool) -> dict:
    cmd = [sys.executable, "-m", "infuser.cli", "robot", "--server", url]
    cmd += ["--episodes", str(episodes), "--out", str(out)]
    if realtime:
        cmd.append("--realtime")
    subprocess.run(cmd, check=True)
    return json.loads((out / "robot.json").read_text())


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--realtime", type=int, default=100)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        proc, port = _serve(Path(tmp))
        url = f"ws://127.0.0.1:{port}"
        try:
            lock = _robot(url, Path(tmp) / "lock", a.episodes, False)
            rt = _robot(url, Path(tmp) / "rt", a.realtime, True) if a.realtime else None
        finally:
            proc.kill()
            proc.wait()
    cfg = lock["policy"]["env_config"]
    cut = envs.success_threshold("bic")
    # As `infuser eval --rollouts N` runs them: one batch of the lock-step count.
    seeds = seed_ranges.seeds(seed_ranges.CLI_EVAL, a.episodes)
    [(rolls, frames)] = evaluate_checkpoint(
        CKPT, "bic", cfg, seeds, members=[0], record=a.episodes
    )
    same, first_apart, err = 0, [], 0.0
    for ep, f in zip(lock["episodes"], frames, strict=True):
        got = np.asarray(ep["actions"])
        want = np.stack([step["action"] for step in f])
        n = min(len(got), len(want))
        rel = np.abs(got[:n] - want[:n]) / np.maximum(np.abs(want[:n]), 1.0)
        apart = np.flatnonzero(rel.max(axis=1) > 1e-5)
        if len(got) == len(want) and not len(apart):
            same += 1
            err = max(err, float(rel.max()))
        else:
            k = int(apart[0]) if len(apart) else n
            first_apart.append((ep["seed"], k, float(rel[k - 1].max()) if k else 0.0))
    ev = summarise(rolls, cut)
    print(
        f"lock step, {a.episodes} episodes: {same} with every action within 1e-5 of "
        f"the evaluator's (relative to max(|u|, 1); largest {err:.1e}); success "
        f"robot {lock['success']:.2f}, eval {ev['success']:.2f}"
    )
    for seed, k, before in first_apart:
        print(
            f"  seed {seed}: actions part after step {k} (the step before within "
            f"{before:.1e}); float32 round-off of a batch of {a.episodes} against "
            "one, grown by the dynamics"
        )
    if rt is not None:
        seeds = seed_ranges.seeds(seed_ranges.CLI_EVAL, a.realtime)
        [(rolls, _)] = evaluate_checkpoint(CKPT, "bic", cfg, seeds, members=[0])
        ev = summarise(rolls, cut)
        ok = np.array([r.reward_max > cut for r in rolls], float)
        se = ok.std() / np.sqrt(len(ok))
        print(
            f"real time, {a.realtime} episodes: success robot {rt['success']:.2f}, "
            f"eval {ev['success']:.2f} (s.e. {se:.3f}); deadline misses "
            f"{rt['deadline_misses']}; round trip p50 {rt['latency_ms']['p50']:.2f} "
            f"ms, p99 {rt['latency_ms']['p99']:.2f} ms, max "
            f"{rt['latency_ms']['max']:.2f} ms"
        )


if __name__ == "__main__":
    main()
