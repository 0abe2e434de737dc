"""An evaluation's figures part by part: one row per model, one column per method, the CD
x10^2 of its prediction or why it has none (from `evaluate`'s per_model.json).

    python jobs/part_table.py RUN/eval_cadprompt/per_model.json [--setting image] [-o parts.md]
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

CD_SCALE = 100  # eval.metrics.PAPER_SCALE["cd"]: the tables' x10^2


def part_rows(per_model: dict, setting: str) -> tuple[list[str], dict[str, dict[str, str]]]:
    """(methods in order of first appearance, {model id: {method: cell}})."""
    methods, rows = [], {}
    for record in per_model["pairs"].get(setting, []):
        method = record["method"]
        if method not in methods:
            methods.append(method)
        if "metrics" in record:
            cell = f"{record['metrics']['cd'] * CD_SCALE:.2f}"
        else:
            cell = f"no valid STEP: {record.get('reason') or record.get('error', 'unknown')}"
        rows.setdefault(record["id"], {})[method] = cell
    return methods, rows


def part_table(per_model: dict, setting: str) -> str:
    methods, rows = part_rows(per_model, setting)
    valid = {m: sum(not r.get(m, "-").startswith(("no valid", "-")) for r in rows.values()) for m in methods}
    lines = [f"{len(rows)} models, {setting}-conditioned; CD x10^2 (unsquared) of each method's prediction. "
             + "Valid STEP: " + ", ".join(f"{m} {valid[m]}/{len(rows)}" for m in methods) + ".", "",
             "| model | " + " | ".join(methods) + " |", "|---" * (len(methods) + 1) + "|"]
    lines += [f"| {i} | " + " | ".join(rows[i].get(m, "-") for m in methods) + " |" for i in sorted(rows)]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("per_model", help="an evaluation's per_model.json")
    ap.add_argument("--setting", default="image", choices=("image", "points"))
    ap.add_argument("-o", "--output", help="write the markdown here (default: print it)")
    args = ap.parse_args(argv)
    try:
        per_model = json.loads(Path(args.per_model).read_text())
        text = part_table(per_model, args.setting)
    except (OSError, json.JSONDecodeError, KeyError, TypeError) as e:
        print(f"part_table: error: {args.per_model}: not an evaluation's per_model.json ({e})", file=sys.stderr)
        return 2
    if args.output:
        Path(args.output).write_text(text)
    else:
        print(text, end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
