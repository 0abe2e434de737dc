"""The product's candidates: generated only, retrieved only, or both ranked together, on the validation split.

    python benchmarks/bench_product.py --run RUN --data DATA [--retrieved 1,2,4] [--guidance 2] \
        [--max-models 0] [--out REPORT.json]

For each r of --retrieved, the evaluation itself (`eval.evaluate.evaluate_run`, setting
points, split val, the product's settings: 4 candidates, 10 steps, fit of 2, at the run's
guidance) scores, on the same models with the same seeds:

- full, full + fit: the 4 generated candidates alone (the paper's method), the best 2 fitted;
- retrieval, retrieval + fit: the training part nearest by z_P, and it fitted;
- product, product + fit: the 4 generated and the r nearest retrieved parts ranked together
  by Chamfer to the input cloud, the best 2 fitted (`reconstruct --retrieved r`).

and the paired differences, model by model, of the product against each source alone.
The product is adopted (`ReconstructOptions.retrieved`) at the r whose product + fit has
the lowest mean among those that beat both full + fit and retrieval + fit with the 95%
interval of the paired difference below 0; none is adopted otherwise.

Evaluations already in the run folder (<run>/eval_val_points_g<g>_product<r>/) are read,
not redone. Writes the JSON report and its Markdown table.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from bench_condition_layouts import PRODUCT, SPLIT, _cd, _row, pair_text
from img2cadseq.eval.evaluate import evaluate_run
from img2cadseq.eval.intervals import paired_row
from img2cadseq.runs.layout import RunLayout, portable_name

METHODS = ("full", "full_fit", "retrieval", "retrieval_fit", "product", "product_fit")
PAIRS = (("product", "full"), ("product", "retrieval"), ("product_fit", "full_fit"), ("product_fit", "retrieval_fit"))


def evaluation(run: Path, data: Path, retrieved: int, guidance: float, max_models: int, log) -> tuple[dict, list]:
    out = run / f"eval_val_points_g{guidance:g}_product{retrieved}"
    if not (out / "metrics.json").is_file():
        evaluate_run(run, data, settings=("points",), out=out, split=SPLIT, max_models=max_models,
                     baselines=("retrieval",), guidance=guidance, product=retrieved, log=log, **PRODUCT)
    metrics = json.loads((out / "metrics.json").read_text())
    return metrics, json.loads((out / "per_model.json").read_text())["pairs"]["points"]


def measure(run: Path, data: Path, retrieved: int, guidance: float, max_models: int, log) -> dict:
    metrics, records = evaluation(run, data, retrieved, guidance, max_models, log)
    pairs = {f"{a}_vs_{b}": paired_row(_cd(records, a), _cd(records, b), digits=2) for a, b in PAIRS}
    chosen = [r for r in records if r["method"] == "product" and "metrics" in r]
    return {"rows": {m: _row(metrics, records, m) for m in METHODS}, "paired": pairs,
            "best_is_retrieved": sum(bool(r.get("from_retrieved")) for r in chosen), "scored": len(chosen),
            "seconds_per_model": round(metrics["seconds"] / max(1, metrics["models"]), 2)}


def adopted(results: dict) -> int:
    """The r to adopt (0: none), by the rule in the module docstring."""
    def beats(pair: dict) -> bool:
        return pair["interval"] is not None and pair["interval"][1] < 0
    wins = [r for r, res in results.items()
            if beats(res["paired"]["product_fit_vs_full_fit"]) and beats(res["paired"]["product_fit_vs_retrieval_fit"])]
    return int(min(wins, key=lambda r: (results[r]["rows"]["product_fit"]["cd"], r))) if wins else 0


def table(results: dict) -> str:
    lines = ["| retrieved r | full / + fit | retrieval / + fit | product / + fit | product - full (+ fit) "
             "| product - retrieval (+ fit) | best is retrieved | s / model |", "|---|" + "---|" * 7]

    def cell(row: dict) -> str:
        return f"{row['cd']} {row['interval']}"

    for r, res in results.items():
        rows, p = res["rows"], res["paired"]
        lines.append(
            f"| {r} | {rows['full']['cd']} / {rows['full_fit']['cd']} | {rows['retrieval']['cd']} / "
            f"{rows['retrieval_fit']['cd']} | {cell(rows['product'])} / {cell(rows['product_fit'])} "
            f"| {pair_text(p['product_vs_full'])} ({pair_text(p['product_fit_vs_full_fit'])}) "
            f"| {pair_text(p['product_vs_retrieval'])} ({pair_text(p['product_fit_vs_retrieval_fit'])}) "
            f"| {res['best_is_retrieved']}/{res['scored']} | {res['seconds_per_model']} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--run", required=True, type=Path, help="a trained run with its condition bank")
    ap.add_argument("--data", required=True, type=Path, help="the prepared folder it was trained on")
    ap.add_argument("--retrieved", default="1,2,4", help="retrieved parts beside the generated ones (default 1,2,4)")
    ap.add_argument("--guidance", type=float, default=1.0, help="the run's guidance scale (default 1)")
    ap.add_argument("--max-models", type=int, default=0, help="evaluate this many validation models (0: all)")
    ap.add_argument("--out", type=Path, help="the JSON report (default: printed only)")
    args = ap.parse_args(argv)
    if not RunLayout(args.run).condition_bank.is_file() or not args.data.is_dir():
        print(f"error: {args.run}: no condition bank" if args.data.is_dir() else f"error: {args.data}: no such folder",
              file=sys.stderr)
        return 2
    try:
        sizes = [int(r) for r in args.retrieved.split(",")]
    except ValueError:
        sizes = []
    if not sizes or min(sizes) < 1:
        print(f"error: --retrieved {args.retrieved}: expected positive integers, comma-separated", file=sys.stderr)
        return 2
    log = lambda *a: print(*a, file=sys.stderr, flush=True)  # noqa: E731
    results = {r: measure(args.run, args.data, r, args.guidance, args.max_models, log) for r in sizes}
    report = {"run": portable_name(args.run), "data": portable_name(args.data), "split": SPLIT,
              "product": PRODUCT, "guidance": args.guidance,
              "cd": "unsquared Chamfer x10^2, normalised frame, 10,000 points",
              "results": {str(r): res for r, res in results.items()}, "adopted_retrieved": adopted(results)}
    md = table(results) + f"\n\nadopted: retrieved = {report['adopted_retrieved']}\n"
    print(md)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(report, indent=1))
        args.out.with_suffix(".md").write_text(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
