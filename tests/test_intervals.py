"""Known answers for the evaluation's bootstrap intervals and orderings (eval/intervals.py)."""
import numpy as np
import pytest

from img2cadseq.eval.intervals import (bootstrap_mean_ci, orderings, paired_difference, verdict,
                                       wilson_interval)
from img2cadseq.eval.report import intervals_section


def test_bootstrap_of_a_constant_is_the_constant_and_a_spread_sample_covers_its_mean():
    assert bootstrap_mean_ci([0.3] * 20) == pytest.approx((0.3, 0.3))
    v = np.random.default_rng(1).normal(2.0, 1.0, 400)
    lo, hi = bootstrap_mean_ci(v)
    assert lo < v.mean() < hi
    # the standard error of the mean is 1 / sqrt(400) = 0.05: a 95% interval is about +-0.098
    assert hi - lo == pytest.approx(2 * 1.96 * 0.05, rel=0.15)
    assert bootstrap_mean_ci([1.0]) is None


def test_a_paired_difference_uses_only_the_shared_models():
    a = {"m1": 1.0, "m2": 2.0, "m3": 3.0, "only_a": 100.0}
    b = {"m1": 2.0, "m2": 3.0, "m3": 4.0, "only_b": -100.0}
    d = paired_difference(a, b)
    assert d["n"] == 3 and d["mean"] == pytest.approx(-1.0) and d["ci"] == pytest.approx((-1.0, -1.0))
    assert verdict(d, "lower") == "holds" and verdict(d, "higher") == "reversed"
    assert verdict({"ci": (-0.1, 0.2)}, "lower") == "unresolved"
    assert verdict({"ci": None}, "lower") == "unresolved"


def test_wilson_interval_known_values():
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-3)
    lo, hi = wilson_interval(50, 100)
    assert (lo, hi) == pytest.approx((0.4038, 0.5962), abs=1e-3)
    assert wilson_interval(0, 0) is None


def _records(method, cds):
    return [{"id": f"m{i}", "method": method, "metrics": {"cd": cd}} for i, cd in enumerate(cds)] + \
        [{"id": "failed", "method": method, "error": "no valid candidate"}]


def test_orderings_and_their_report_section():
    rng = np.random.default_rng(0)
    truth = rng.uniform(0.1, 0.3, 60)
    records = {"image": _records("full", truth) + _records("retrieval", truth + 0.05)
               + _records("flat_codebook", truth + rng.normal(0, 0.05, 60))}
    rows = {(o["baseline"], o["metric"]): o for o in orderings(records)}
    assert rows["retrieval", "cd"]["verdict"] == "holds" and rows["retrieval", "cd"]["n"] == 60
    assert rows["retrieval", "cd"]["mean"] == pytest.approx(-0.05)
    assert rows["flat_codebook", "cd"]["verdict"] == "unresolved"
    metrics = {"orderings": list(rows.values()), "intervals": {},
               "unconditional": {"samples": 100, "valid": 95, "ir": 0.05, "cov": 0.4, "ir_ci": wilson_interval(5, 100),
                                 "std": {"cov": 0.02}}}
    text = "\n".join(intervals_section(metrics))
    assert "| image | cd (lower is better) | retrieval | 60 | -5.00 |" in text
    assert "full model better" in text and "not resolved" in text
    assert "IR 5.0%" in text and "goal at most 10%, met" in text and "COV 40.0%" in text and "not met" in text


def test_paired_row_reports_the_difference_and_its_verdict():
    from img2cadseq.eval.intervals import paired_row
    a = {f"m{i}": 1.0 + 0.01 * (i % 3) for i in range(30)}
    b = {**{k: v + 0.5 for k, v in a.items()}, "only_b": 9.0}
    row = paired_row(a, b)
    assert row["n"] == 30 and row["mean"] == -0.5 and row["verdict"] == "holds"
    assert row["interval"][0] <= -0.5 <= row["interval"][1]
    assert paired_row(b, a)["verdict"] == "reversed"
    assert paired_row(a, b, better="higher")["verdict"] == "reversed"
    assert paired_row({}, b) == {"n": 0, "mean": None, "interval": None, "verdict": "unresolved"}
