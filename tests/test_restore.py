"""Carrying a grid across machines: what `keep` commits, what `restore` puts back,
and that neither overwrites a good file."""

from __future__ import annotations

import json

import jax.numpy as jnp
import pytest

from infuser.experiment.restore import keep, restore
from infuser.learn import runs
from infuser.learn.checkpoint import CheckpointError, save
from infuser.report import copy_evaluations

# The slow tier (make test-slow): minutes of training or real processes.
pytestmark = pytest.mark.slow

GRID = "bic-smoke"


def _run(grid, rel, *, finished, ckpt, step=10):
    run = grid / rel
    run.mkdir(parents=True)
    (run / runs.CONFIG).write_text(json.dumps({"rel": rel}))
    runs.write_jsonl(run / runs.METRICS, [{"step": step, "test": 0.1}])
    if finished:
        (run / runs.RESULT).write_text(json.dumps({"rel": rel, "steps_run": step}))
    if ckpt:
        save(run / runs.CHECKPOINT, {"step": step}, {"w": jnp.arange(3.0) + step})
    return run


@pytest.fixture
def grid(tmp_path):
    g = tmp_path / "runs" / GRID
    _run(g, "throttled/infuser/T2", finished=True, ckpt=True)
    _run(g, "throttled/infuser/T4", finished=True, ckpt=True)
    _run(g, "throttled/sb/T2", finished=True, ckpt=True)
    _run(g, "throttled/sb/T4", finished=False, ckpt=True, step=6)
    _run(g, "throttled/sb/T6", finished=False, ckpt=False)
    _run(g, "dropped/infuser/finetune", finished=True, ckpt=True)
    _run(g, "delayed/sb/finetune", finished=True, ckpt=True)
    (g / "dropped/infuser/stale_p0.1.json").write_text('{"r_max": 0.5}')
    (g / "data").mkdir()
    return g


def _commit(grid, results):
    """What a session commits: `keep`, then the report's copy of the JSON."""
    kept = keep(grid.parent, results, GRID)
    copy_evaluations(grid, results / "runs" / GRID)
    return kept


def test_keep_commits_what_the_rest_of_the_grid_needs(grid, tmp_path):
    results = tmp_path / "results"
    kept = _commit(grid, results)
    base = results / "checkpoints" / GRID
    assert sorted(p.parent.relative_to(base).as_posix() for p in kept) == [
        "delayed/sb/finetune",  # the delay sweep evaluates it
        "dropped/infuser/finetune",  # the p_drop sweep evaluates it
        "throttled/infuser/T2",  # T0s: every fine-tune starts from them
        "throttled/sb/T2",
        "throttled/sb/T4",  # unfinished: resumes instead of restarting
    ]
    # A finished fine-tune's kept checkpoint goes once it is no longer needed.
    stale = base / "throttled/infuser/T4" / runs.CHECKPOINT
    stale.parent.mkdir(parents=True)
    stale.write_bytes((grid / "throttled/infuser/T4" / runs.CHECKPOINT).read_bytes())
    keep(grid.parent, results, GRID)
    assert not stale.exists()


def test_restore_puts_back_what_keep_committed(grid, tmp_path):
    results = tmp_path / "results"
    _commit(grid, results)
    fresh = tmp_path / "fresh"
    done = restore(results, fresh)
    g = fresh / GRID
    assert sorted(p.relative_to(g).as_posix() for p in done.finished) == [
        "delayed/sb/finetune",
        "dropped/infuser/finetune",
        "throttled/infuser/T2",
        "throttled/infuser/T4",
        "throttled/sb/T2",
    ]
    assert [p.relative_to(g).as_posix() for p in done.resumable] == ["throttled/sb/T4"]
    # Evaluations without weights would not resume, so that run starts again.
    assert not (g / "throttled/sb/T6").exists()
    for rel in ("throttled/infuser/T2", "throttled/sb/T4"):
        for name in (runs.CHECKPOINT, runs.CONFIG, runs.METRICS):
            assert (g / rel / name).read_bytes() == (grid / rel / name).read_bytes()
    assert not (g / "throttled/infuser/T4" / runs.CHECKPOINT).exists()
    assert (g / "dropped/infuser/stale_p0.1.json").read_text() == '{"r_max": 0.5}'


def test_an_unfinished_runs_stored_memory_travels_with_its_checkpoint(grid, tmp_path):
    memory = b"stored memory of step 6"
    (grid / "throttled/sb/T4" / runs.RECEIVED).write_bytes(memory)
    (grid / "throttled/sb/T2" / runs.RECEIVED).write_bytes(b"of a finished T0")
    results = tmp_path / "results"
    _commit(grid, results)
    base = results / "checkpoints" / GRID
    assert (base / "throttled/sb/T4" / runs.RECEIVED).read_bytes() == memory
    # A finished run resumes no more: its stored memory stays behind.
    assert not (base / "throttled/sb/T2" / runs.RECEIVED).exists()
    g = tmp_path / "fresh" / GRID
    restore(results, tmp_path / "fresh")
    assert (g / "throttled/sb/T4" / runs.RECEIVED).read_bytes() == memory
    # Once the run finishes, the kept copy goes.
    (grid / "throttled/sb/T4" / runs.RESULT).write_text("{}")
    keep(grid.parent, results, GRID)
    assert not (base / "throttled/sb/T4" / runs.RECEIVED).exists()


def test_keep_can_leave_the_stored_memory_behind(grid, tmp_path):
    (grid / "throttled/sb/T4" / runs.RECEIVED).write_bytes(b"stored memory")
    results = tmp_path / "results"
    _commit(grid, results)
    base = results / "checkpoints" / GRID / "throttled/sb/T4"
    assert (base / runs.RECEIVED).exists()
    # Left behind, its older kept copy goes too: the checkpoint moves on.
    kept = keep(grid.parent, results, GRID, memory=False)
    assert base / runs.CHECKPOINT in kept
    assert not (base / runs.RECEIVED).exists()


def test_restore_never_overwrites_a_run_already_there(grid, tmp_path):
    results = tmp_path / "results"
    _commit(grid, results)
    fresh = tmp_path / "fresh"
    mine = fresh / GRID / "throttled/infuser/T2"
    mine.mkdir(parents=True)
    (mine / runs.METRICS).write_text('{"step": 99}\n')
    done = restore(results, fresh)
    assert mine in done.skipped
    assert (mine / runs.METRICS).read_text() == '{"step": 99}\n'
    assert not (mine / runs.CHECKPOINT).exists()


def test_a_corrupt_committed_checkpoint_is_refused_by_name(grid, tmp_path):
    results = tmp_path / "results"
    _commit(grid, results)
    ckpt = results / "checkpoints" / GRID / "throttled/sb/T4" / runs.CHECKPOINT
    ckpt.write_bytes(ckpt.read_bytes()[:-5])
    with pytest.raises(CheckpointError, match="throttled/sb/T4.*truncated"):
        restore(results, tmp_path / "fresh")
    assert not (tmp_path / "fresh" / GRID / "throttled/sb/T4").exists()


def test_keep_refuses_a_torn_checkpoint_and_keeps_the_committed_one(grid, tmp_path):
    results = tmp_path / "results"
    _commit(grid, results)
    committed = results / "checkpoints" / GRID / "throttled/sb/T2" / runs.CHECKPOINT
    before = committed.read_bytes()
    local = grid / "throttled/sb/T2" / runs.CHECKPOINT
    local.write_bytes(local.read_bytes()[:40])
    with pytest.raises(CheckpointError):
        keep(grid.parent, results, GRID)
    assert committed.read_bytes() == before
    # A run restored without its weights leaves the committed copy alone too.
    local.unlink()
    keep(grid.parent, results, GRID)
    assert committed.read_bytes() == before


def test_keep_and_restore_say_what_they_expected(tmp_path):
    with pytest.raises(FileNotFoundError, match="No grid 'bic-x'"):
        keep(tmp_path, tmp_path / "results", "bic-x")
    (tmp_path / "notagrid" / "throttled" / "m" / "T2").mkdir(parents=True)
    (tmp_path / "notagrid" / "throttled" / "m" / "T2" / runs.CONFIG).write_text("{}")
    with pytest.raises(ValueError, match="ENV-PRESET"):
        keep(tmp_path, tmp_path / "results", "notagrid")
    with pytest.raises(FileNotFoundError, match="no committed runs"):
        restore(tmp_path / "nothing", tmp_path / "fresh")


def test_the_commands_keep_and_restore_a_grid(grid, tmp_path, capsys):
    from infuser.cli import main

    results, fresh = tmp_path / "results", tmp_path / "fresh"
    root = str(grid.parent)
    assert (
        main(["experiment", "keep", GRID, "--root", root, "--out", str(results)]) == 0
    )
    assert "kept 5 checkpoint(s)" in capsys.readouterr().out
    copy_evaluations(grid, results / "runs" / GRID)
    main(["experiment", "restore", "--from", str(results), "--root", str(fresh)])
    out = " ".join(capsys.readouterr().out.split())
    assert "5 finished run(s), 1 to resume" in out
    with pytest.raises(SystemExit, match="No grid 'bic-nope'"):
        main(["experiment", "keep", "bic-nope", "--root", root])
