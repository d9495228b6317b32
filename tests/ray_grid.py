"""The Ray side of tests/test_executors.py, run as `python -m tests.ray_grid OUT`
in a process of its own: on one local Ray instance it runs the test grid under
OUT, with every busy worker SIGKILLed once a T0 cell has a checkpoint but no
result. It prints {"killed": [pids]} as JSON.

Why a process of its own: `ray.init` replaces the process's fatal-signal
handlers, and `ray.shutdown` leaves them, with some of Ray's threads, in place.
In the pytest process a later abort in an unrelated test (XLA out of memory maps,
see conftest.py) then ended as a bare "Segmentation fault", with neither LLVM's
message nor faulthandler's traceback."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import sys
import threading
import time
from pathlib import Path

from infuser.experiment.configs import get_preset
from infuser.experiment.executors import RayExecutor
from infuser.experiment.grid import Grid
from infuser.learn import runs

# Long enough that a cell is still training when the killer finds it, with a
# checkpoint to resume from (every eval_every steps).
EXP = dataclasses.replace(
    get_preset("smoke"), steps_t0=60, steps_finetune=20, eval_every=20
)
MODELS = ["sb"]
TS = [2, 4]


def grid(root: Path) -> Grid:
    return Grid(root, "oscillator", EXP, seeds=1, log=lambda s: None)


def results(g: Grid) -> dict[str, object]:
    """Every run's evaluations and result, less its wall time."""
    out: dict[str, object] = {}
    for result in sorted(g.dir.glob("throttled/*/T*/" + runs.RESULT)):
        run = result.parent
        r = json.loads(result.read_text())
        r.pop("seconds")
        out[str(run.relative_to(g.dir))] = {
            "result": r,
            "evals": runs.read_jsonl(run / runs.EVALS),
        }
    return out


def _cell_workers() -> list[int]:
    """Ray workers running a cell (Ray titles a busy worker after its task)."""
    pids = []
    for proc in Path("/proc").iterdir():
        if proc.name.isdigit():
            try:
                cmd = (proc / "cmdline").read_bytes()
            except OSError:
                continue
            if cmd.startswith(b"ray::_run_cell"):
                pids.append(int(proc.name))
    return pids


def _killed_run(g: Grid, executor: RayExecutor) -> list[int]:
    killed: list[int] = []
    done = threading.Event()

    def killer() -> None:
        while not done.is_set() and not killed:
            for run in g.dir.glob("throttled/*/T2"):
                mid = (run / runs.CHECKPOINT).exists()
                if mid and not (run / runs.RESULT).exists():
                    for pid in _cell_workers():
                        os.kill(pid, signal.SIGKILL)
                        killed.append(pid)
                    break
            time.sleep(0.05)

    thread = threading.Thread(target=killer)
    thread.start()
    try:
        g.throttled(MODELS, TS, executor)
    finally:
        done.set()
        thread.join()
    return killed


def main(out: Path) -> None:
    import ray

    # One local instance (2 CPUs); the executor joins it.
    ray.init(
        num_cpus=2,
        include_dashboard=False,
        log_to_driver=False,
        object_store_memory=100 * 1024**2,
    )
    try:
        killed = _killed_run(grid(out), RayExecutor())
    finally:
        ray.shutdown()
    print(json.dumps({"killed": killed}))


if __name__ == "__main__":
    main(Path(sys.argv[1]))
