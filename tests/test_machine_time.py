import json

from infuser.report.machine_time import machine_time_table


def _result(path, seconds):
    path.mkdir(parents=True)
    (path / "result.json").write_text(json.dumps({"seconds": seconds}))


def test_hours_per_run_and_total_with_unfinished_and_untimed_runs_left_out(tmp_path):
    _result(tmp_path / "throttled" / "infuser" / "T2", 5400.0)
    _result(tmp_path / "throttled" / "infuser" / "T4", 1800.0)
    _result(tmp_path / "delayed" / "infuser" / "finetune", 900.0)
    (tmp_path / "throttled" / "sb" / "T2").mkdir(parents=True)  # still training
    (tmp_path / "throttled" / "sb" / "T2" / "result.json").write_text("{}")  # untimed
    lines = machine_time_table(tmp_path, (2, 4, 6))
    assert lines[2] == "| model | T=2 | T=4 | Delayed-BC fine-tune | total |"
    assert lines[4] == "| InFuser | 1.50 | 0.50 | 0.25 | 2.25 |"
    assert not any(line.startswith("| SB") for line in lines)


def test_no_finished_run_no_table(tmp_path):
    assert machine_time_table(tmp_path, (2,)) == []
