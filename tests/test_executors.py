"""The grid on a local Ray cluster: the same result files as the local executor,
and a worker killed mid-cell costs nothing but time."""

import dataclasses
import json
import os
import signal
import threading
import time
from pathlib import Path

import pytest

from infuser import runs
from infuser.executors import RayExecutor, make_executor
from infuser.experiment import Grid
from infuser.presets import get_preset

ray = pytest.importorskip("ray")
# Ray starts its daemons with fork and exec from this process, where JAX runs
# threads: JAX's warning is about a fork without exec.
pytestmark = pytest.mark.filterwarnings(
    "ignore:os.fork\\(\\) was called:RuntimeWarning"
)

# Long enough that a cell is still training when the killer finds it, with a
# checkpoint to resume from (every eval_every steps).
EXP = dataclasses.replace(
    get_preset("smoke"), steps_t0=60, steps_finetune=20, eval_every=20
)
MODELS = ["sb"]


def _grid(root: Path) -> Grid:
    return Grid(root, "oscillator", EXP, seeds=1, log=lambda s: None)


def _results(grid: Grid) -> dict[str, object]:
    """Every run's evaluations and result, less its wall time."""
    out: dict[str, object] = {}
    for result in sorted(grid.dir.glob("throttled/*/T*/" + runs.RESULT)):
        run = result.parent
        r = json.loads(result.read_text())
        r.pop("seconds")
        out[str(run.relative_to(grid.dir))] = {
            "result": r,
            "evals": runs.read_jsonl(run / runs.EVALS),
        }
    return out


@pytest.fixture(scope="module")
def local(tmp_path_factory):
    g = _grid(tmp_path_factory.mktemp("local"))
    g.throttled(MODELS, [2, 4])
    return _results(g)


@pytest.fixture(scope="module")
def cluster():
    """One local Ray instance (2 CPUs) for the module; the executor joins it."""
    ray.init(
        num_cpus=2,
        include_dashboard=False,
        log_to_driver=False,
        object_store_memory=100 * 1024**2,
    )
    yield RayExecutor()
    ray.shutdown()


def test_ray_cells_write_the_local_executors_results(tmp_path, local, cluster):
    g = _grid(tmp_path)
    g.throttled(MODELS, [2, 4], cluster)
    got = _results(g)
    assert sorted(got) == ["throttled/sb/T2", "throttled/sb/T4"]
    assert got == local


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


def test_a_worker_killed_mid_cell_is_retried_and_the_grid_completes(
    tmp_path, local, cluster
):
    g = _grid(tmp_path)
    killed: list[int] = []
    done = threading.Event()

    def killer():
        # Once a T0 cell has a checkpoint but no result, kill every busy worker.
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
        g.throttled(MODELS, [2, 4], cluster)
    finally:
        done.set()
        thread.join()
    assert killed, "no worker was caught mid-cell"
    # Resumed from their checkpoints, the killed cells end where uninterrupted
    # ones do.
    assert _results(g) == local


def test_unknown_executors_are_refused():
    with pytest.raises(ValueError, match="Unknown executor 'dask'"):
        make_executor("dask")
    assert make_executor("local") is None
