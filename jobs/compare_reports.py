"""Two evaluations side by side (an earlier shipped model's and a new one's): the headline
metrics of each method that both or either scored, in the tables' scale, with intervals.

    python jobs/compare_reports.py OLD/eval/metrics.json NEW/eval/metrics.json[,NEW/eval_unconditional/metrics.json] \
        [--labels v1,v2] [-o NEW/eval/change.md]

Either side may be several evaluations of one run, comma-separated (settings evaluated
apart): each setting is read from the first file that has it. Where both sides were
evaluated on some of the same models (the per_model.json beside each metrics.json), a
second table gives the paired difference (after - before) over those models, with its
interval and verdict.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from img2cadseq.eval.intervals import paired_difference, verdict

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


def per_model_records(paths: list[Path]) -> dict:
    """{setting: [record, ...]} from the per_model.json beside each metrics.json (those that exist)."""
    records: dict = {}
    for path in paths:
        beside = path.parent / "per_model.json"
        if beside.is_file():
            for setting, rows in json.loads(beside.read_text()).get("pairs", {}).items():
                records.setdefault(setting, rows)
    return records


def _values(records: list[dict], method: str, metric: str) -> dict:
    return {r["id"]: r["metrics"][metric] for r in records
            if r.get("method") == method and metric in r.get("metrics", {})}


def paired(old_records: dict, new_records: dict, scale: dict, labels=("before", "after")) -> str:
    """Markdown: after - before per headline metric and method, over the models both scored."""
    lines = []
    for setting, metric, lower in HEADLINE:
        for method in METHODS:
            a = _values(old_records.get(setting, []), method, metric)
            b = _values(new_records.get(setting, []), method, metric)
            diff = paired_difference(b, a)
            if not diff["n"]:
                continue
            k = scale.get(metric, 1)
            ci = f"[{diff['ci'][0] * k:.2f}, {diff['ci'][1] * k:.2f}]" if diff["ci"] else "-"
            word = {"holds": f"{labels[1]} better", "reversed": f"{labels[0]} better"}.get(
                verdict(diff, "lower" if lower else "higher"), "not resolved")
            better = "lower" if lower else "higher"
            lines.append(f"| {setting} | {metric} ({better} is better) | {method} | {diff['n']} | "
                         f"{diff['mean'] * k:+.2f} | {ci} | {word} |")
    if not lines:
        return ""
    return "\n".join(["", f"Paired over the models both evaluations scored ({labels[1]} - {labels[0]}):", "",
                      "| setting | metric | method | models | mean difference | interval | verdict |",
                      "|---|---|---|---|---|---|---|", *lines]) + "\n"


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
              "intervals. Where the two were judged on different held-out models, compare levels, not pairs."), "",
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
    sides = [[Path(p) for p in side.split(",")] for side in (args.old, args.new)]
    try:
        old, new = (merged([json.loads(p.read_text()) for p in side]) for side in sides)
        records = [per_model_records(side) for side in sides]
    except (OSError, json.JSONDecodeError) as e:
        print(f"compare_reports: error: {e}", file=sys.stderr)
        return 2
    text = compare(old, new, labels) + paired(*records, new.get("paper_scale", {}), labels)
    if args.output:
        Path(args.output).write_text(text)
    else:
        print(text, end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
