import json
from pathlib import Path

import pytest

from infuser.learn import runs


def test_a_torn_last_row_is_left_out_and_repaired(tmp_path):
    path = tmp_path / runs.METRICS
    path.write_text(json.dumps({"step": 1}) + "\n" + '{"step": 2, "lo')
    assert runs.read_jsonl(path) == [{"step": 1}]
    assert path.read_text().endswith('"lo')  # reading alone changes nothing
    assert runs.read_jsonl(path, repair=True) == [{"step": 1}]
    runs.append_jsonl(path, {"step": 2})
    assert runs.read_jsonl(path) == [{"step": 1}, {"step": 2}]


def test_a_corrupt_row_before_the_end_is_an_error(tmp_path):
    path = tmp_path / runs.EVALS
    path.write_text('{"step": 1}\nnot json\n{"step": 3}\n')
    with pytest.raises(RuntimeError, match="line 2 is corrupt"):
        runs.read_jsonl(path)


def test_rows_after_a_checkpoint_are_dropped_on_resume(tmp_path):
    path = tmp_path / runs.METRICS
    for s in (100, 200, 300):
        runs.append_jsonl(path, {"step": s})
    with path.open("a") as f:
        f.write('{"step": 4')  # killed mid-row
    runs.keep_jsonl(path, lambda r: r["step"] <= 200)
    assert runs.read_jsonl(path) == [{"step": 100}, {"step": 200}]
    assert runs.read_jsonl(tmp_path / "absent.jsonl") == []


def test_the_grid_layout():
    assert runs.throttled(Path("g"), "sb", 4).as_posix() == "g/throttled/sb/T4"
    assert runs.dropped_result(Path("g"), "sb", "stale", 0.1).as_posix() == (
        "g/dropped/sb/stale_p0.1.json"
    )
