"""The report's verdict on the paper's claim: InFuser's mean above every
baseline's by more than the larger of the two sigmas, at each T above T0 and at
all of them together."""

from __future__ import annotations

from infuser.report.tables import claim


def _cell(r_max, r_max_std, r_sum=1.0, r_sum_std=0.0):
    return {
        "r_max_mean": r_max,
        "r_max_std": r_max_std,
        "r_sum_mean": r_sum,
        "r_sum_std": r_sum_std,
    }


def _grid(per_T):
    """per_T: {T: (InFuser r_max, baseline r_max, sigma)}; every baseline alike."""
    res: dict = {m: {} for m in ("infuser", "sb", "masb", "ndp")}
    for T, (ours, theirs, sd) in per_T.items():
        res["infuser"][T] = _cell(ours, sd)
        for m in ("sb", "masb", "ndp"):
            res[m][T] = _cell(theirs, sd)
    return res


def _line(lines, start):
    (hit,) = [x for x in lines if x.startswith(start)]
    return hit


def test_a_gap_of_more_than_one_sigma_at_every_T_is_a_yes():
    lines = claim(
        "bic", _grid({4: (0.9, 0.8, 0.05), 6: (0.8, 0.7, 0.02), 8: (0.7, 0.5, 0.1)})
    )
    assert "**yes**" in _line(lines, "- r_max, T = 4:")
    assert "SB +0.100 (σ 0.050)" in _line(lines, "- r_max, T = 4:")
    assert _line(lines, "- r_max, every T > 2:").endswith("**yes**")
    # r_Σ is level everywhere, so that metric's verdict is no.
    assert _line(lines, "- r_Σ, every T > 2:").endswith("**no**")


def test_one_T_within_sigma_makes_the_claim_a_no():
    # At T = 6 the gap (0.03) is below the sigma (0.04).
    lines = claim(
        "bic", _grid({4: (0.9, 0.8, 0.05), 6: (0.83, 0.8, 0.04), 8: (0.7, 0.5, 0.1)})
    )
    assert "**no**" in _line(lines, "- r_max, T = 6:")
    assert _line(lines, "- r_max, every T > 2:").endswith("**no**")


def test_the_larger_sigma_of_the_two_decides():
    res = _grid({4: (0.9, 0.8, 0.01), 6: (0.9, 0.8, 0.01), 8: (0.9, 0.8, 0.01)})
    res["ndp"][8]["r_max_std"] = 0.2  # only the baseline's spread is wide
    lines = claim("bic", res)
    assert "**no**" in _line(lines, "- r_max, T = 8:")


def test_a_missing_cell_leaves_the_claim_open_unless_another_T_is_a_no():
    res = _grid({4: (0.9, 0.8, 0.05), 6: (0.9, 0.8, 0.05)})  # T = 8 not run
    lines = claim("bic", res)
    assert _line(lines, "- r_max, T = 8:").endswith("not all four models ran.")
    assert "not yet known" in _line(lines, "- r_max, every T > 2:")
    res = _grid({4: (0.9, 0.89, 0.05), 6: (0.9, 0.8, 0.05)})
    assert _line(claim("bic", res), "- r_max, every T > 2:").endswith("**no**")
