"""Delayed-BC as a grid at the smoke preset: the fine-tunes train on delayed
windows, the sweep writes one point per (model, setting, delay), and the report
and summary.json carry them."""

import dataclasses
import json

import pytest

from infuser.experiment.configs import get_preset
from infuser.experiment.grid import Grid
from infuser.learn import runs
from infuser.learn.checkpoint import read as read_checkpoint
from infuser.report import build_report

# The slow tier (make test-slow): minutes of training.
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def grid(tmp_path_factory):
    root = tmp_path_factory.mktemp("exp")
    exp = dataclasses.replace(get_preset("smoke"), delay_grid=(0, 2), delay_finetune=1)
    g = Grid(root, "oscillator", exp, seeds=2, log=lambda s: None)
    g.delayed(["sb", "act"])
    return g


def test_each_point_is_written_once_per_setting(grid):
    dt_ms = grid.delay_ms(1)
    for model in ("sb", "act"):
        header, _ = read_checkpoint(
            runs.delayed_finetune(grid.dir, model) / runs.CHECKPOINT
        )
        assert header["train"]["delay"] == 1
        for setting in ("stamped", "naive"):
            for steps in (0, 2):
                path = runs.delayed_result(grid.dir, model, setting, steps * dt_ms)
                row = json.loads(path.read_text())
                assert row["delay_ms"] == steps * dt_ms and len(row["members"]) == 2
        # On time the settings are one computation, reused.
        on_time = [
            json.loads(runs.delayed_result(grid.dir, model, s, 0.0).read_text())
            for s in ("stamped", "naive")
        ]
        assert on_time[0]["members"] == on_time[1]["members"]


def test_the_report_and_summary_carry_the_sweep(grid, tmp_path):
    report = build_report(grid.root, tmp_path / "out", command="test", gifs=0)
    text = report.read_text()
    assert "### Delayed-BC (beyond the paper)" in text
    records = json.loads((tmp_path / "out" / "summary.json").read_text())
    delayed = [r for r in records if r["protocol"] == "delayed"]
    assert {(r["model"], r["setting"]) for r in delayed} == {
        (m, s) for m in ("sb", "act") for s in ("stamped", "naive")
    }
    assert {r["delay_ms"] for r in delayed} == {0.0, grid.delay_ms(2)}


def test_unknown_settings_are_refused_before_any_training(tmp_path):
    g = Grid(tmp_path, "oscillator", get_preset("smoke"), seeds=1, log=lambda s: None)
    with pytest.raises(ValueError, match="Unknown settings"):
        g.delayed(["sb"], ("late",))
    assert not (g.dir / "data").exists()
