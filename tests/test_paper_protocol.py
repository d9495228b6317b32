"""The paper's protocol for a cell: one window for every model of a cell, each
seed's mean over it, then mean and sigma across seeds, checked on numbers worked
out by hand."""

from __future__ import annotations

import json

import pytest

from infuser.learn import runs
from infuser.report.paper_protocol import paper_protocol, record_fields, window


def _write(grid, model, T, evals):
    d = runs.throttled(grid, model, T)
    d.mkdir(parents=True)
    with (d / runs.EVALS).open("w") as f:
        for step, r_max in evals:
            members = [
                {"rollouts": 15, "r_max_mean": v, "r_sum_mean": 10 * v} for v in r_max
            ]
            f.write(json.dumps({"step": step, "members": members}) + "\n")


def test_the_window_is_the_common_steps_from_half_the_last_one():
    assert window([{1, 2, 3, 4}, {2, 3, 4, 5}]) == [2, 3, 4]
    assert window([{6000, 12000, 18000, 24000, 25353}, {6000, 12000, 30030}]) == [
        6000,
        12000,
    ]
    assert window([{1, 2}, {3}]) == []
    assert window([]) == []


def test_each_seed_is_averaged_over_the_same_window_then_across_seeds(tmp_path):
    # InFuser stopped early at 250: the window ends at the last common step, 200.
    _write(
        tmp_path, "infuser", 2, [(100, [0.0, 0.2]), (200, [0.4, 0.6]), (250, [1, 1])]
    )
    _write(tmp_path, "sb", 2, [(100, [0.5, 0.5]), (200, [0.7, 0.9]), (300, [0, 0])])
    _write(tmp_path, "sb", 4, [(50, [0.1]), (100, [0.3])])
    # ACT, beyond the paper's four, stopped before the window: it neither sets
    # nor shares it.
    _write(tmp_path, "act", 2, [(100, [0.9]), (150, [0.9])])
    res = {"infuser": {2: {}}, "sb": {2: {}, 4: {}}, "act": {2: {}}}
    pp = paper_protocol(tmp_path, res)
    # Window [100, 200]; InFuser's seeds 0.2 and 0.4, SB's 0.6 and 0.7.
    assert pp["infuser"][2]["window_steps"] == [100, 200]
    assert pp["infuser"][2]["r_max_mean"] == pytest.approx(0.3)
    assert pp["infuser"][2]["r_max_std"] == pytest.approx(0.1)
    assert pp["sb"][2]["r_max_mean"] == pytest.approx(0.65)
    assert pp["sb"][2]["r_sum_mean"] == pytest.approx(6.5)
    assert pp["sb"][2]["rollouts"] == 30
    # A cell only SB ran has its own window: [50, 100], one seed.
    assert pp["sb"][4]["r_max_mean"] == pytest.approx(0.2)
    assert pp["sb"][4]["r_max_std"] == 0.0
    assert record_fields(pp, "sb", 2)["r_max_paper_protocol_mean"] == pytest.approx(
        0.65
    )
    assert record_fields(pp, "infuser", 8)["r_max_paper_protocol_mean"] is None
    assert 2 not in pp.get("act", {})
