"""Bootstrap intervals for the evaluation, and the orderings they decide.

A mean over a held-out set of this size moves noticeably from one draw of models to the
next, so "method A beats method B" is claimed only when the paired bootstrap interval of
the per-model difference (over the models both methods scored) lies wholly on one side of
zero. Per-method means get a plain bootstrap interval over their scored models; a rate
(IR) gets the Wilson score interval.
"""
from __future__ import annotations

import math

import numpy as np

RESAMPLES = 2000
LEVEL = 0.95

# (setting, metric, better) for each ordering the evaluation decides: the full model
# against each baseline that applies in the setting
ORDERED_METRICS = (("points", "acc_err", "lower"), ("points", "comp_err", "lower"), ("points", "cd", "lower"),
                   ("image", "cd", "lower"), ("image", "seg_acc", "higher"))
BASELINES_FOR_ORDERING = ("retrieval", "flat_codebook")
# (method, baseline) pairs the fit's goals are judged on, in the image and point settings by CD
FIT_ORDERINGS = (("full_fit", "full"), ("full_fit", "retrieval_fit"), ("retrieval_fit", "retrieval"),
                 ("full_picture", "full"), ("product", "full"), ("product", "retrieval"),
                 ("product_fit", "full_fit"), ("product_fit", "retrieval_fit"))


def _quantiles(stats: np.ndarray, level: float) -> tuple[float, float]:
    tail = (1.0 - level) / 2.0
    return float(np.quantile(stats, tail)), float(np.quantile(stats, 1.0 - tail))


def bootstrap_mean_ci(values, resamples: int = RESAMPLES, level: float = LEVEL, seed: int = 0):
    """(lo, hi) percentile interval of the mean of `values` (1-d), or None for fewer than 2."""
    v = np.asarray(values, np.float64)
    if v.size < 2:
        return None
    idx = np.random.default_rng(seed).integers(0, v.size, (resamples, v.size))
    return _quantiles(v[idx].mean(axis=1), level)


def paired_difference(a: dict, b: dict, resamples: int = RESAMPLES, level: float = LEVEL, seed: int = 0) -> dict:
    """a, b: {model id: value}. The mean of a - b over the shared ids and its bootstrap
    interval: {"n", "mean", "ci" ((lo, hi) or None)}."""
    ids = sorted(set(a) & set(b))
    d = np.array([a[i] - b[i] for i in ids], np.float64)
    return {"n": len(ids), "mean": float(d.mean()) if len(ids) else None,
            "ci": bootstrap_mean_ci(d, resamples, level, seed)}


def wilson_interval(successes: int, n: int, level: float = LEVEL):
    """(lo, hi) Wilson score interval of a proportion, or None when n is 0."""
    if n <= 0:
        return None
    z = {0.9: 1.6449, 0.95: 1.96, 0.99: 2.5758}.get(level, 1.96)
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def verdict(diff: dict, better: str) -> str:
    """'holds' (the full model is better: the interval of full - baseline lies on the
    better side of 0), 'reversed' (wholly on the worse side) or 'unresolved'."""
    ci = diff.get("ci")
    if ci is None:
        return "unresolved"
    lo, hi = ci
    good, bad = (hi < 0, lo > 0) if better == "lower" else (lo > 0, hi < 0)
    return "holds" if good else "reversed" if bad else "unresolved"


def paired_row(a: dict, b: dict, better: str = "lower", digits: int = 3) -> dict:
    """a, b: {model id: value} -> the paired difference a - b as a report row:
    {"n", "mean", "interval" ([lo, hi] or None), "verdict"}, rounded to digits."""
    diff = paired_difference(a, b)
    return {"n": diff["n"], "mean": None if diff["mean"] is None else round(diff["mean"], digits),
            "interval": None if diff["ci"] is None else [round(v, digits) for v in diff["ci"]],
            "verdict": verdict(diff, better)}


def _per_model(records: list[dict], method: str, key: str) -> dict:
    return {r["id"]: r["metrics"][key] for r in records
            if r["method"] == method and key in r.get("metrics", {})}


def pair_intervals(records: list[dict], keys) -> dict:
    """{method: {key: (lo, hi) or None}} over each method's scored models."""
    out: dict = {}
    for method in dict.fromkeys(r["method"] for r in records):
        out[method] = {k: bootstrap_mean_ci(list(_per_model(records, method, k).values())) for k in keys}
    return out


def orderings(records_by_setting: dict) -> list[dict]:
    """The full model against each baseline, per ORDERED_METRICS entry whose setting was
    evaluated and whose baseline was scored there; then the FIT_ORDERINGS pairs by CD.
    Each entry names its "method" (the one the difference is taken of) and "baseline"."""
    out = []
    pairs = [(s, k, b, "full", base) for s, k, b in ORDERED_METRICS for base in BASELINES_FOR_ORDERING]
    pairs += [(s, "cd", "lower", m, base) for s in ("points", "image") for m, base in FIT_ORDERINGS]
    for setting, key, better, method, baseline in pairs:
        records = records_by_setting.get(setting) or []
        mine, other = _per_model(records, method, key), _per_model(records, baseline, key)
        if not mine or not other:
            continue
        diff = paired_difference(mine, other)
        out.append({"setting": setting, "metric": key, "better": better, "method": method, "baseline": baseline,
                    **diff, "verdict": verdict(diff, better),
                    "ratio": _mean_ratio(mine, other)})
    return out


def _mean_ratio(a: dict, b: dict) -> float | None:
    """mean(a) / mean(b) over the ids both have."""
    ids = sorted(set(a) & set(b))
    den = float(np.mean([b[i] for i in ids])) if ids else 0.0
    return float(np.mean([a[i] for i in ids])) / den if den > 0 else None


__all__ = ["bootstrap_mean_ci", "paired_difference", "wilson_interval", "verdict", "paired_row", "pair_intervals", "orderings",
           "ORDERED_METRICS", "RESAMPLES", "LEVEL"]
