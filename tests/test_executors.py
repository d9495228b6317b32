"""The grid on a local Ray cluster, a worker killed mid-cell: the same result files
as the local executor, so the kill cost nothing but time. Ray runs in a child process
(tests/ray_grid.py says why); the local executor's reference runs here."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from infuser.experiment.executors import make_executor

from .ray_grid import MODELS, TS, grid, results

# The slow tier (make test-slow): minutes of training or real processes.
pytestmark = pytest.mark.slow

pytest.importorskip("ray")

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def local(tmp_path_factory):
    g = grid(tmp_path_factory.mktemp("local"))
    g.throttled(MODELS, TS)
    return results(g)


@pytest.fixture(scope="module")
def on_ray(tmp_path_factory):
    out = tmp_path_factory.mktemp("ray")
    proc = subprocess.run(
        [sys.executable, "-m", "tests.ray_grid", str(out)],
        cwd=ROOT,  # where `-m tests.ray_grid` finds the tests package
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    return out, report["killed"]


def test_ray_cells_write_the_local_executors_results_though_a_worker_is_killed(
    local, on_ray
):
    out, killed = on_ray
    assert killed, "no worker was caught mid-cell"
    got = results(grid(out))
    assert sorted(got) == ["throttled/sb/T2", "throttled/sb/T4"]
    # The killed cell was retried and, resumed from its checkpoint, ended where an
    # uninterrupted one does.
    assert got == local


def test_unknown_executors_are_refused():
    with pytest.raises(ValueError, match="Unknown executor 'dask'"):
        make_executor("dask")
    assert make_executor("local") is None
