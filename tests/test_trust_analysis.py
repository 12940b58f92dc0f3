"""benchmarks/trust_analysis.py: the choice of a rule's form by cross-validation and the
trade-off of a score, on constructed pairs whose answer is known by hand (issue 26)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest


@pytest.fixture()
def ta(monkeypatch):
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import trust_analysis
    return trust_analysis


def _problem(ta, x, y, correct):
    """Pairs with signed ``inlier_excess`` x and ``mode_lead`` y (the other statistics 0), in two
    layout folds and two scene kinds, labelled correct / non-overlapping."""
    n = len(x)
    stats = np.zeros((n, len(ta.NAMES)))
    stats[:, ta.NAMES.index("inlier_excess")] = x
    stats[:, ta.NAMES.index("mode_lead")] = y
    labels = np.where(correct, "correct", "non_overlapping")
    records = [{"src": ["c", 2 * ((i // 2) % 2)], "scene": f"s{(i // 4) % 2}",
                "cell": f"c{(i // 4) % 2}"} for i in range(n)]
    return ta.Problem(stats, labels, records), records


def test_choose_form_keeps_the_bounds_when_one_count_separates(ta):
    rng = np.random.default_rng(0)
    correct = np.arange(400) % 2 == 0
    # the correct answers' counts take the same five values in both folds, so the bounds fitted
    # on one fold keep every correct answer of the other
    x = np.where(correct, 60 + 10 * (np.arange(400) // 2 % 5), rng.uniform(16, 30, 400))
    y = rng.uniform(0, 50, 400)
    p, records = _problem(ta, x, y, correct)
    form, lines = ta.choose_form(p, records, ta.signed(ta.GUARD), ["inlier_excess"],
                                 ["inlier_excess", "mode_lead"])
    assert form == "bounds"
    assert "bounds +1.0000, guard + score" in lines[0] and lines[0].endswith("-> bounds")


def test_choose_form_takes_the_score_when_only_a_sum_separates(ta):
    # correct: x + y > 110, wrong: x + y < 90, both over the same ranges of x and of y, so no
    # pair of thresholds on x and y keeps the correct answers without the wrong ones
    rng = np.random.default_rng(1)
    x, y = rng.uniform(16, 100, 4000), rng.uniform(0, 100, 4000)
    keep = np.abs(x + y - 100) > 10
    x, y = x[keep], y[keep]
    p, records = _problem(ta, x, y, x + y > 100)
    form, lines = ta.choose_form(p, records, ta.signed(ta.GUARD), ["inlier_excess", "mode_lead"],
                                 ["inlier_excess", "mode_lead"])
    assert form == "score", lines


def test_tradeoff_reads_the_correct_share_at_each_cap(ta):
    # five correct answers (x = 50 .. 90) and 100 wrong ones (99 at x = 20, one at 85); the
    # score is x / 100: at most 0 wrong trusted keeps only x > 85 (1 of 5 correct), one wrong
    # allowed keeps every correct answer
    x = np.r_[50, 60, 70, 80, 90, np.full(99, 20.0), 85.0]
    correct = np.r_[np.ones(5, bool), np.zeros(100, bool)]
    p, _ = _problem(ta, x, np.zeros_like(x), correct)
    score = ta.TrustScore(names=("inlier_excess",), mean=(0.0,), scale=(100.0,),
                          weights=(1.0,), bias=0.0, threshold=0.0)
    lines = ta.tradeoff(p, ta.signed(ta.GUARD), score, caps=(0.0025, 0.01))
    assert "the guard alone trusts 100.0% of the correct answers and 100.00% of the wrong" \
        in lines[0]
    assert lines[1].endswith("wrong trusted <= 0.25%: correct trusted 20.0%")
    assert lines[2].endswith("wrong trusted <= 1.00%: correct trusted 100.0%")
