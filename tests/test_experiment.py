"""The experiment grid end to end at the smoke preset: both protocols, the report,
and resuming an interrupted run."""

import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import threading

import numpy as np
import pytest

from infuser.core.actions import ActionSpec
from infuser.experiment.configs import get_preset
from infuser.experiment.grid import Grid
from infuser.experiment.presets import policy_config
from infuser.experiment.summary import parse_models
from infuser.learn import runs
from infuser.report import build_report
from infuser.sim.data import collect_episodes
from infuser.sim.envs import OscillatorConfig

# The slow tier (make test-slow): minutes of training or real processes.
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def grid(tmp_path_factory):
    root = tmp_path_factory.mktemp("exp")
    g = Grid(root, "oscillator", get_preset("smoke"), seeds=2, log=lambda s: None)
    g.throttled(["infuser", "sb"], [2, 4])
    g.dropped(["infuser", "sb"])
    return g


def test_each_run_has_its_evaluations_and_result(grid):
    for model in ("infuser", "sb"):
        for T, steps in ((2, 4), (4, 2)):
            run = grid.dir / "throttled" / model / f"T{T}"
            evals = [
                json.loads(x) for x in (run / "evals.jsonl").read_text().splitlines()
            ]
            assert [e["step"] for e in evals] == list(range(2, steps + 1, 2))
            res = json.loads((run / "result.json").read_text())
            assert res["window_steps"] == [steps]  # the window is the last evaluation
            assert len(res["per_seed"]["r_max"]) == 2
        for mode in ("stale", "continue"):
            for p in (0.0, 0.5):
                row = json.loads(
                    (grid.dir / "dropped" / model / f"{mode}_p{p:.1f}.json").read_text()
                )
                assert len(row["members"]) == 2 and row["p_drop"] == p


def test_the_reused_no_drop_point_equals_evaluating_that_mode(grid):
    ft = grid.dir / "dropped" / "sb" / "finetune" / "checkpoint.ckpt"
    stored = json.loads(
        (grid.dir / "dropped" / "sb" / "continue_p0.0.json").read_text()
    )
    direct = grid.evaluate(ft, 2, grid.exp.drop_rollouts, 0.0, "continue")
    assert stored["members"] == direct


def test_a_rerun_skips_complete_runs_and_finishes_an_interrupted_one(grid, tmp_path):
    # On a copy: the module's grid stays as the other tests expect it.
    shutil.copytree(grid.dir, tmp_path / grid.dir.name)
    grid = Grid(tmp_path, "oscillator", get_preset("smoke"), seeds=2, log=print)
    run = grid.dir / "throttled" / "sb" / "T2"
    evals = run / "evals.jsonl"
    first = evals.read_text().splitlines()[0]
    (run / "result.json").unlink()
    # Interrupted while writing the second evaluation.
    evals.write_text(first + "\n" + '{"step": 4, "memb')
    untouched = (grid.dir / "throttled" / "infuser" / "T2" / "evals.jsonl").read_text()
    grid.throttled(["infuser", "sb"], [2, 4])
    rows = evals.read_text().splitlines()
    assert rows[0] == first and [json.loads(r)["step"] for r in rows] == [2, 4]
    assert (run / "result.json").exists()
    assert (
        grid.dir / "throttled" / "infuser" / "T2" / "evals.jsonl"
    ).read_text() == untouched


def test_report_has_every_table_and_figure(grid, tmp_path):
    path = build_report(grid.dir.parent, tmp_path, command="test", gifs=1)
    text = path.read_text()
    for heading in ("### Throttled-BC", "**r_max**", "**r_Σ**", "### Dropped-BC"):
        assert heading in text
    assert "| InFuser | " in text and "| SB | " in text
    assert "drop mode `stale`" in text and "drop mode `continue`" in text
    assert "What limits the T0 runs, measured:" in text
    for name in ("throttled", "loss", "learning", "dropped"):
        png = tmp_path / f"{name}_oscillator_smoke.png"
        assert png.stat().st_size > 1000 and png.name in text
    assert (tmp_path / "rollouts_oscillator_smoke.gif").exists()
    copied = tmp_path / "runs" / "oscillator-smoke" / "throttled" / "sb" / "T4"
    assert (copied / "result.json").exists() and (copied / "evals.jsonl").exists()
    assert not any((tmp_path / "runs").rglob("*.ckpt"))
    assert not (tmp_path / "runs" / "oscillator-smoke" / "data").exists()


def test_a_report_rebuilt_from_the_committed_json_alone_keeps_every_table(
    grid, tmp_path
):
    """The committed per-run JSON, without checkpoints or data, rebuilds the same
    tables, and the GIF an earlier build recorded stays in the report."""
    out = tmp_path / "results"
    first = build_report(grid.dir.parent, out, command="test", gifs=1).read_text()
    restored = tmp_path / "restored"
    shutil.copytree(out / "runs", restored)
    second = build_report(restored, out, command="test", gifs=1).read_text()

    def tables(text):
        return [x for x in text.splitlines() if x.startswith("| ")]

    assert tables(second) == tables(first)
    gif = "rollouts_oscillator_smoke.gif"
    assert (out / gif).exists()
    assert [x for x in second.splitlines() if gif in x] == [
        x for x in first.splitlines() if gif in x
    ]


def test_a_restored_grid_whose_dataset_is_not_yet_collected_keeps_its_gif(
    grid, tmp_path
):
    """`infuser experiment restore` brings back checkpoints but not the dataset a
    GIF's environment settings are read from: the report keeps the earlier GIF."""
    out = tmp_path / "results"
    first = build_report(grid.dir.parent, out, command="test", gifs=1).read_text()
    restored = tmp_path / "restored"
    shutil.copytree(grid.dir.parent, restored, ignore=shutil.ignore_patterns("data"))
    assert any(restored.rglob("*.ckpt"))
    second = build_report(restored, out, command="test", gifs=1).read_text()
    gif = "rollouts_oscillator_smoke.gif"
    assert (out / gif).exists()
    assert [x for x in second.splitlines() if gif in x] == [
        x for x in first.splitlines() if gif in x
    ]


def test_a_gif_is_recorded_again_only_when_what_it_shows_changes(grid, tmp_path):
    out = tmp_path / "results"
    build_report(grid.dir.parent, out, command="test", gifs=1)
    gif = out / "rollouts_oscillator_smoke.gif"
    first = gif.stat().st_mtime_ns
    build_report(grid.dir.parent, out, command="test", gifs=1)
    assert gif.stat().st_mtime_ns == first
    # Two rollouts instead of one: another GIF.
    build_report(grid.dir.parent, out, command="test", gifs=2)
    assert gif.stat().st_mtime_ns != first
    entry = json.loads((out / "rollouts.json").read_text())[gif.name]
    assert entry["source"].split()[1] == "2"


def test_act_beside_infuser_gets_a_gif_of_its_own(grid, tmp_path):
    shutil.copytree(grid.dir, tmp_path / "exp" / grid.dir.name)
    g = Grid(tmp_path / "exp", "oscillator", get_preset("smoke"), seeds=2, log=print)
    g.throttled(["act"], [2])
    out = tmp_path / "results"
    text = build_report(tmp_path / "exp", out, command="test", gifs=1).read_text()
    entries = json.loads((out / "rollouts.json").read_text())
    assert (out / "rollouts_oscillator_smoke_act.gif").stat().st_size > 1000
    assert entries["rollouts_oscillator_smoke_act.gif"]["caption"].startswith(
        "ACT (seed 0) at T = 2"
    )
    # InFuser's stays where it was, from its largest T.
    assert entries["rollouts_oscillator_smoke.gif"]["caption"].startswith(
        "InFuser (seed 0) at T = 4"
    )
    assert "![rollouts](rollouts_oscillator_smoke_act.gif)" in text


def test_a_grid_with_no_finished_run_is_left_out_of_the_report(grid, tmp_path):
    root = tmp_path / "root"
    shutil.copytree(grid.dir / "throttled", root / "oscillator-smoke" / "throttled")
    # Data collected for a diagnostic; a first run still training (no result yet).
    (root / "oscillator-data" / "data").mkdir(parents=True)
    started = root / "oscillator-started" / "throttled" / "sb" / "T2"
    shutil.copytree(grid.dir / "throttled" / "sb" / "T2", started)
    (started / "result.json").unlink()
    out = tmp_path / "out"
    text = build_report(root, out, command="test", gifs=0).read_text()
    assert "## oscillator, preset `smoke`" in text
    assert "preset `data`" not in text and "preset `started`" not in text
    assert not list(out.glob("*_oscillator_started.png"))


def test_presets_of_one_environment_are_compared_at_t0(grid, tmp_path):
    root = tmp_path / "root"
    for name in ("oscillator-smoke", "oscillator-other"):
        shutil.copytree(grid.dir / "throttled", root / name / "throttled")
    text = build_report(root, tmp_path / "out", command="test", gifs=0).read_text()
    section = text.split("## Presets compared at T0", 1)[1]
    res = json.loads((grid.dir / "throttled" / "sb" / "T2" / "result.json").read_text())
    cell = f"{res['r_max_mean']:.3f} ± {res['r_max_std']:.3f}"
    scores, losses = section.split("test loss at the last step", 1)
    rows = [x for x in scores.splitlines() if x.startswith("| `")]
    assert [r.split(" |")[0] for r in rows] == ["| `other`", "| `smoke`"]
    assert all(cell in r.split(" | ")[2] for r in rows)  # the SB column
    metrics = (grid.dir / "throttled" / "sb" / "T2" / "metrics.jsonl").read_text()
    last = json.loads(metrics.splitlines()[-1])
    test = sum(last["test_loss"]) / len(last["test_loss"])
    gap = sum(last["train_loss"]) / len(last["train_loss"]) - test
    rows = [x for x in losses.splitlines() if x.startswith("| `")]
    assert len(rows) == 2
    assert all(r.split(" | ")[2] == f"{test:.4f} ({gap:+.4f})" for r in rows)


def test_bad_names_are_refused():
    with pytest.raises(ValueError, match="Unknown models"):
        parse_models("infuser,lstm")
    with pytest.raises(ValueError, match="Unknown experiment preset"):
        get_preset("huge")


def test_a_preset_changes_the_environment_and_protocol_fields_it_names(tmp_path):
    exp = dataclasses.replace(
        get_preset("smoke"),
        env_overrides={"oscillator": {"N": 4}, "cc": {"N": 5}},
        protocol_overrides={"oscillator": {"lr_t0": 3e-3}},
        held_out_every=1,
    )
    g = Grid(tmp_path, "oscillator", exp, seeds=1, log=lambda s: None)
    assert g.meta["env_config"]["N"] == 4
    assert all(ep.samples_per_step == 4 for ep in g.episodes)
    g.throttled(["sb"], [2])
    run = json.loads((g.dir / "throttled" / "sb" / "T2" / "config.json").read_text())
    assert run["train"]["min_lr"] == 3e-3
    assert run["policy"]["samples_per_step"] == 4
    # The held-out loss is read at the preset's cadence (smoke evaluates every 2).
    assert run["train"]["eval_every"] == 1
    with pytest.raises(ValueError, match="held_out_every"):
        dataclasses.replace(exp, held_out_every=0)


def test_a_preset_replaces_its_fields_for_the_environments_it_names(tmp_path):
    exp = dataclasses.replace(
        get_preset("smoke"),
        per_env={
            "oscillator": {"solver": "midpoint", "width": 6, "latent": 5},
            "cc": {"pool": 2},
        },
    )
    assert exp.for_env("bic") is exp
    assert exp.for_env("cc").pool == 2 and exp.for_env("cc").solver is None
    g = Grid(tmp_path, "oscillator", exp, seeds=1, log=lambda s: None)
    g.throttled(["infuser"], [2])
    run = json.loads(
        (g.dir / "throttled" / "infuser" / "T2" / "config.json").read_text()
    )
    assert run["policy"]["solver"] == "midpoint"
    # `width` is the fusion's and the decoder's, `latent` the CDE's.
    assert run["policy"]["decoder_width"] == run["policy"]["fusion_width"] == 6
    assert run["policy"]["fusion_out"] == 5
    with pytest.raises(ValueError, match="per_env"):
        dataclasses.replace(exp, per_env={"cc": {"name": "other"}})
    with pytest.raises(ValueError, match="per_env"):
        dataclasses.replace(exp, per_env={"cc": {"pixels": 2}})


@pytest.mark.parametrize(
    ("on_steps", "finetune_budget"), [(False, 500.0), (True, None)]
)
def test_a_fine_tune_runs_on_its_own_budget(tmp_path, on_steps, finetune_budget):
    exp = dataclasses.replace(
        get_preset("smoke"),
        max_seconds=1000.0,
        max_seconds_finetune=500.0,
        finetune_on_steps=on_steps,
    )
    g = Grid(tmp_path, "oscillator", exp, seeds=1, log=lambda s: None)
    g.throttled(["sb"], [2, 4])
    run = {T: g.dir / "throttled" / "sb" / f"T{T}" for T in (2, 4)}
    budget = {
        T: json.loads((d / "config.json").read_text())["train"]["max_seconds"]
        for T, d in run.items()
    }
    assert budget == {2: 1000.0, 4: finetune_budget}
    result = json.loads((run[4] / "result.json").read_text())
    assert result["steps_run"] == exp.steps_finetune


def test_a_presets_variant_names_what_it_changes_in_the_observation():
    assert get_preset("cpu-converged").variant("vbic") == "default"
    assert get_preset("cpu-converged-action").variant("bic") == "default"
    both = get_preset("cpu-converged-action-memory")
    assert both.variant("vbic") == "action_in_stream+memory=16"
    assert both.variant("bic") == "memory=16"
    proprio = get_preset("cpu-converged-proprio-memory")
    assert proprio.variant("vbic") == "proprio_in_stream+memory=16"
    assert proprio.variant("cc") == "memory=16"
    stored = get_preset("cpu-converged-b64-proprio-dart-stored-memory")
    assert stored.variant("vbic") == "proprio_in_stream+memory=16+stored"
    # A head on hidden parameters is named where the environment has them.
    hidden = get_preset(
        "cpu-converged-b64-proprio-dart-chain8-gru-w128-m128-3000ep-hidden"
    )
    assert hidden.variant("vbic") == (
        "proprio_in_stream+memory=128+gru+stored+chain=8+hidden=0.01"
    )
    assert "hidden" not in hidden.variant("bic")


def test_a_grid_with_a_weight_on_hidden_parameters_trains_a_head_on_them(tmp_path):
    exp = get_preset(
        "cpu-converged-b64-proprio-dart-chain8-gru-w128-m128-3000ep-hidden"
    )
    vbic = Grid(tmp_path, "vbic", exp, log=lambda s: None)
    assert vbic.hidden == ("ball_mass", "string_length")
    assert Grid(tmp_path, "bic", exp, log=lambda s: None).hidden == ()
    # The head's width is what the episodes' privileged arrays give a window.
    ep = collect_episodes("oscillator", OscillatorConfig(max_steps=6), 1)[0]
    pc = policy_config(exp.for_env("vbic"), "infuser", ep, ActionSpec(2), ("goal",))
    assert pc.hidden == 2 and pc.memory == 128
    assert policy_config(exp, "infuser", ep, ActionSpec(2)).hidden == 0


@pytest.mark.parametrize(
    "env, b64, b128",
    [
        ("bic", "cpu-converged-b64", "cpu-converged-steps"),
        ("vbic", "cpu-converged-b64-proprio-dart-memory", "cpu-converged-proprio"),
    ],
)
def test_the_batch_64_presets_see_as_many_windows_as_batch_128(
    tmp_path, env, b64, b128
):
    def seen(name):
        g = Grid(tmp_path, env, get_preset(name), log=lambda s: None)
        e = g.exp
        windows = (e.steps_t0, e.steps_finetune, e.eval_every)
        return g.proto.batch_size, [n * g.proto.batch_size for n in windows]

    assert seen(b64) == (64, seen(b128)[1])
    assert seen(b128)[0] == 128


def test_final_summary_standard_errors():
    from infuser.experiment.summary import final_summary

    members = [
        {
            "rollouts": 100,
            "success": 0.9,
            "r_max_mean": 0.9,
            "r_max_std": 0.3,
            "r_sum_mean": 2.0,
            "r_sum_std": 1.0,
        },
        {
            "rollouts": 100,
            "success": 0.7,
            "r_max_mean": 0.7,
            "r_max_std": 0.4,
            "r_sum_mean": 1.0,
            "r_sum_std": 2.0,
        },
    ]
    got = final_summary(members)
    assert got["rollouts_per_seed"] == 100
    assert got["r_max_mean"] == pytest.approx(0.8)
    assert got["r_max_std"] == pytest.approx(0.1)  # population sigma of 0.9, 0.7
    assert got["r_max_se_per_seed"] == pytest.approx([0.03, 0.04])
    # The mean of two independent estimates: sqrt(0.03^2 + 0.04^2) / 2.
    assert got["r_max_se"] == pytest.approx(0.025)
    assert got["r_sum_se"] == pytest.approx(np.sqrt(0.1**2 + 0.2**2) / 2)


def test_summary_has_one_record_per_finished_cell(grid, tmp_path):
    build_report(grid.dir.parent, tmp_path, command="test", gifs=0)
    records = json.loads((tmp_path / "summary.json").read_text())
    keys = {
        "env",
        "variant",
        "preset",
        "protocol",
        "model",
        "T",
        "p_drop",
        "drop_mode",
        "seeds",
        "rollouts_per_seed",
        "r_max_mean",
        "r_max_std",
        "r_sum_mean",
        "r_sum_std",
    }
    assert all(keys <= set(r) for r in records)
    cells = {
        (r["protocol"], r["model"], r["T"], r["drop_mode"], r["p_drop"])
        for r in records
    }
    want = {("throttled", m, T, None, 0.0) for m in ("infuser", "sb") for T in (2, 4)}
    want |= {
        ("dropped", m, 2, mode, p)
        for m in ("infuser", "sb")
        for mode in ("stale", "continue")
        for p in (0.0, 0.5)
    }
    assert cells == want and len(records) == len(want)
    sb = next(
        r
        for r in records
        if r["protocol"] == "throttled" and r["model"] == "sb" and r["T"] == 4
    )
    res = json.loads((grid.dir / "throttled" / "sb" / "T4" / "result.json").read_text())
    assert sb["r_max_mean"] == res["r_max_mean"] and sb["seeds"] == 2
    # The smoke preset averages 1 evaluation of 2 rollouts per seed.
    assert sb["rollouts_per_seed"] == 2
    row = json.loads((grid.dir / "dropped" / "infuser" / "stale_p0.5.json").read_text())
    point = next(
        r
        for r in records
        if r["protocol"] == "dropped"
        and r["model"] == "infuser"
        and r["drop_mode"] == "stale"
        and r["p_drop"] == 0.5
    )
    assert point["r_max_mean"] == pytest.approx(
        np.mean([m["r_max_mean"] for m in row["members"]])
    )
    # Every record has the paper-protocol fields; a sweep point's are null, with
    # the reason.
    assert all("r_max_paper_protocol_mean" in r for r in records)
    assert point["r_max_paper_protocol_mean"] is None
    assert "no window" in point["paper_protocol_note"]


def test_a_final_evaluation_gives_the_runs_figure(tmp_path):
    from infuser.report import summary_records

    exp = dataclasses.replace(get_preset("smoke"), final_rollouts=3)
    g = Grid(tmp_path, "oscillator", exp, seeds=2, log=lambda s: None)
    g.throttled(["sb"], [2])
    res = json.loads((g.dir / "throttled" / "sb" / "T2" / "result.json").read_text())
    final = res["final"]
    assert final["rollouts_per_seed"] == 3 and len(final["r_max_per_seed"]) == 2
    direct = g.evaluate(g.dir / "throttled" / "sb" / "T2" / "checkpoint.ckpt", 2, 3)
    assert final["r_max_per_seed"] == [m["r_max_mean"] for m in direct]
    assert res["stop"] is None and res["steps_run"] == exp.steps_t0
    (record,) = summary_records(tmp_path)
    assert record["rollouts_per_seed"] == 3
    assert record["r_max_mean"] == final["r_max_mean"]
    assert record["r_max_se"] == final["r_max_se"]
    text = build_report(tmp_path, tmp_path / "out", command="t", gifs=0).read_text()
    cell = (
        f"{final['r_max_mean']:.3f} ± {final['r_max_std']:.3f} "
        f"(s.e. {final['r_max_se']:.3f})"
    )
    assert any(x.startswith("| SB | " + cell) for x in text.splitlines())


def test_bad_grid_arguments_are_refused_before_any_collection(tmp_path):
    g = Grid(tmp_path, "oscillator", get_preset("smoke"), seeds=1, log=lambda s: None)
    with pytest.raises(ValueError, match="T must be >= T0"):
        g.throttled(["sb"], [1])
    with pytest.raises(ValueError, match="Unknown models"):
        g.throttled(["transformer"], [2])
    with pytest.raises(ValueError, match="Unknown drop modes"):
        g.dropped(["sb"], ("sideways",))
    assert not g.data.exists(), "a refused grid collected data"


# Holds a directory's lock as a grid process training that run would, until killed.
_HOLDER = """
import sys, time
from pathlib import Path
from infuser.learn import runs
with runs.hold(Path(sys.argv[1])):
    print("held", flush=True)
    time.sleep(600)
"""


def test_a_second_grid_process_skips_a_busy_cell_and_resumes_it_when_its_holder_dies(
    grid, tmp_path
):
    # On a copy of the module's grid, two runs left unfinished: their results
    # unwritten, everything they trained still there.
    shutil.copytree(grid.dir, tmp_path / grid.dir.name)
    logs: list[str] = []
    g = Grid(tmp_path, "oscillator", get_preset("smoke"), seeds=2, log=logs.append)
    busy, free = g.t0_dir("infuser"), g.t0_dir("sb")
    for run in (busy, free):
        (run / runs.RESULT).unlink()
    with subprocess.Popen(
        [sys.executable, "-c", _HOLDER, str(busy)],
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "JAX_PLATFORMS": "cpu"},
    ) as holder:
        try:
            assert holder.stdout is not None and holder.stdout.readline() == "held\n"
            with pytest.raises(runs.Busy, match="held by another process"):
                with runs.hold(busy, wait=False):
                    pass
            worker = threading.Thread(target=g.throttled, args=(["infuser", "sb"], [2]))
            worker.start()
            waiting = "  waiting for oscillator throttled infuser T=2"
            while waiting not in logs and worker.is_alive():
                worker.join(0.1)
            assert worker.is_alive(), f"the grid returned without the busy cell: {logs}"
            # SB's run was finished past the busy one, which nothing here touched.
            assert (free / runs.RESULT).exists()
            assert not (busy / runs.RESULT).exists()
            skipped = (
                "  oscillator throttled infuser T=2: another process is training it"
            )
            assert skipped in logs
        finally:
            holder.send_signal(signal.SIGKILL)
    # The kernel freed the dead holder's lock: the waiting grid finishes the cell.
    worker.join()
    for run in (busy, free):
        was = json.loads((grid.dir / run.relative_to(g.dir) / runs.RESULT).read_text())
        now = json.loads((run / runs.RESULT).read_text())
        assert {**now, "seconds": 0} == {**was, "seconds": 0}


def test_the_continue_trained_fine_tune_lengthens_intervals_and_is_swept_in_continue(
    tmp_path,
):
    g = Grid(tmp_path, "oscillator", get_preset("smoke"), seeds=2, log=lambda s: None)
    g.dropped(["sb"], ("stale", "continue-trained"))
    ft = g.dir / "dropped" / "sb" / "finetune-continue"
    cfg = json.loads((ft / "config.json").read_text())["train"]
    assert cfg["stretch"] == g.exp.drop_stretch and cfg["p_drop"] == 0.1
    assert (g.dir / "dropped" / "sb" / "finetune" / "result.json").exists()
    row = json.loads(
        (g.dir / "dropped" / "sb" / "continue-trained_p0.5.json").read_text()
    )
    direct = g.evaluate(ft / "checkpoint.ckpt", 2, g.exp.drop_rollouts, 0.5, "continue")
    assert row["members"] == direct
    assert not (g.dir / "dropped" / "sb" / "continue_p0.5.json").exists()
