"""Two evaluations side by side (an earlier shipped model's and a new one's): the headline
metrics of each method that both or either scored, in the tables' scale, with intervals.

    python jobs/compare_reports.py OLD/eval/metrics.json NEW/eval/metrics.json[,NEW/eval_unconditional/metrics.json] \
        [--labels v1,v2] [-o NEW/eval/change.md]

Either side may be several evaluations of one run, comma-separated (settings evaluated
apart): each setting is read from the first file that has it.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

# (setting, metric, lower is better), as the report's headline columns
HEADLINE = (("image", "cd", True), ("image", "seg_acc", False), ("points", "cd", True),
            ("points", "acc_err", True), ("points", "comp_err", True))
UNCONDITIONAL = (("ir", True), ("cov", False), ("mmd", True), ("jsd", True))
METHODS = ("full", "full_fit", "retrieval", "retrieval_fit", "flat_codebook")
SETTINGS = ("image", "points", "unconditional")


def merged(parts: list[dict]) -> dict:
    """One evaluation from several of the same run: each setting (and each baseline's) from
    the first part that has it; the header fields from the first part."""
    out = {k: v for k, v in parts[0].items() if k not in SETTINGS}
    out["baselines"], out["intervals"] = {}, {}
    for part in parts:
        for setting in SETTINGS:
            if setting in part:
                out.setdefault(setting, part[setting])
            if setting in part.get("intervals", {}):
                out["intervals"].setdefault(setting, part["intervals"][setting])
        for name, block in part.get("baselines", {}).items():
            for setting, values in block.items():
                out["baselines"].setdefault(name, {}).setdefault(setting, values)
    return out


def method_values(metrics: dict, method: str, setting: str) -> dict | None:
    """The metrics of one method in one setting (the full model's sit at the top level)."""
    block = metrics.get(setting) if method == "full" else metrics.get("baselines", {}).get(method, {}).get(setting)
    return block or None


def cell(metrics: dict, method: str, setting: str, metric: str) -> str:
    values = method_values(metrics, method, setting)
    if values is None or values.get(metric) is None:
        return "-"
    k = metrics.get("paper_scale", {}).get(metric, 1)
    ci = metrics.get("intervals", {}).get(setting, {}).get(method, {}).get(metric)
    text = f"{values[metric] * k:.2f}"
    return text + (f" [{ci[0] * k:.2f}, {ci[1] * k:.2f}]" if ci else "")


def compare(old: dict, new: dict, labels=("before", "after")) -> str:
    lines = [(f"{labels[0]}: `{old.get('run')}` ({old.get('models')} models, {old.get('candidates')} candidates, "
              f"{old.get('steps')} steps); {labels[1]}: `{new.get('run')}` ({new.get('models')} models, "
              f"{new.get('candidates')} candidates, {new.get('steps')} steps). Scaled as the tables, 95% "
              "intervals. Each model is judged on its own held-out split, so compare levels, not pairs."), "",
             f"| setting | metric | method | {labels[0]} | {labels[1]} |", "|---|---|---|---|---|"]
    for setting, metric, lower in HEADLINE:
        for method in METHODS:
            a, b = cell(old, method, setting, metric), cell(new, method, setting, metric)
            if a != "-" or b != "-":
                better = "lower" if lower else "higher"
                lines.append(f"| {setting} | {metric} ({better} is better) | {method} | {a} | {b} |")
    for metric, lower in UNCONDITIONAL:
        for method in ("full", "flat_codebook"):
            pair = []
            for metrics in (old, new):
                values = method_values(metrics, method, "unconditional")
                k = metrics.get("paper_scale", {}).get(metric, 1)
                pair.append("-" if not values or values.get(metric) is None else f"{values[metric] * k:.2f}")
            if pair != ["-", "-"]:
                better = "lower" if lower else "higher"
                lines.append(f"| unconditional | {metric} ({better} is better) | {method} | {pair[0]} | {pair[1]} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("old")
    ap.add_argument("new")
    ap.add_argument("--labels", default="before,after", help="the two columns' names (default before,after)")
    ap.add_argument("-o", "--output", help="write the markdown here (default: print it)")
    args = ap.parse_args(argv)
    labels = tuple(args.labels.split(","))
    if len(labels) != 2:
        print("compare_reports: error: --labels needs two names, comma-separated", file=sys.stderr)
        return 2
    try:
        old, new = (merged([json.loads(Path(p).read_text()) for p in side.split(",")]) for side in (args.old, args.new))
    except (OSError, json.JSONDecodeError) as e:
        print(f"compare_reports: error: {e}", file=sys.stderr)
        return 2
    text = compare(old, new, labels)
    if args.output:
        Path(args.output).write_text(text)
    else:
        print(text, end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
