"""The report's opening: each environment's best preset first, its departures
from the paper read off the preset files, the other grids in a file of their
own."""

import shutil
from pathlib import Path

from infuser.report import build_report
from infuser.report.headline import best_presets, departures

RESULTS = Path(__file__).resolve().parents[1] / "results" / "experiments" / "runs"


def test_each_best_alias_names_its_grid_preset():
    best = best_presets()
    assert best["bic"] == "cpu-converged-b64"
    assert best["cc"] == "cpu-converged-steps"


def test_departures_name_the_field_its_value_the_papers_and_the_file_setting_it(
    tmp_path,
):
    lines = departures("bic", "cpu-converged-b64", tmp_path)
    # configs/cpu-converged-b64.toml halves BiC's batch (the paper's is 128).
    (batch,) = [x for x in lines if x.startswith("- `protocol.batch_size`")]
    assert "`64` (the paper: `128`)" in batch
    assert "(configs/cpu-converged-b64.toml)" in batch
    # The paper's own values are no departure.
    assert not any(x.startswith("- `eval_rollouts`") for x in lines)
    assert not any(x.startswith("- `episodes`") for x in lines)


def test_the_best_preset_opens_the_report_and_the_rest_move_out(tmp_path):
    root = tmp_path / "root"
    for grid in ("bic-cpu-converged-b64", "bic-cpu"):
        shutil.copytree(RESULTS / grid, root / grid)
    out = tmp_path / "out"
    text = build_report(root, out, command="test", gifs=0).read_text()
    head = text.index("## Each environment at its best preset")
    assert text.index("## Departures from the paper") < head
    assert "### Ball-in-Cup (`bic`), preset `cpu-converged-b64`" in text[head:]
    assert "preset `cpu`" not in text
    other = (out / "report-other.md").read_text()
    assert "## bic, preset `cpu`" in other
    assert "What it was for: " in other
    assert (out / "dropped_paper.png").stat().st_size > 1000
