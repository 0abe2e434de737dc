"""Real DeepCAD parts through a trained run: render them with the project's own renderer
(the data preparation, 4 views each), reconstruct each from its view-0 render and from
its ground-truth cloud, and report the Chamfer distance part by part.

    python jobs/eval_real_parts.py [--run RUN] [--input ../shared/data/deepcad] [--out OUT]

The parts are out of the procedural training distribution: the figures are reported, not
tuned on. Writes OUT/data (the prepared parts), OUT/metrics.json, per_model.json,
report.md, grid.png and OUT/real_parts.md (the per-part table). RUN defaults to the
shipped model; OUT to RUN/eval_real_parts (for the shipped model: runs/real_parts).
"""
import argparse
import json
import sys
from pathlib import Path

import pyarrow.parquet as pq

from img2cadseq.config import ConfigError, PrepareConfig
from img2cadseq.runs.layout import SHIPPED_RUN, portable_name, resolve_run

REPO = Path(__file__).resolve().parents[1]


def per_part_table(per_model: dict, failed: dict) -> str:
    """The markdown table of real_parts.md: one row per input part (failed: {id: reason}
    of the parts that could not be prepared)."""
    from img2cadseq.eval.metrics import PAPER_SCALE  # OCC: loaded only where it is needed
    rows = {}
    for setting in ("image", "points"):
        for r in per_model["pairs"].get(setting, []):
            if r["method"] == "full":
                rows.setdefault(r["id"], {})[setting] = r
    lines = ["| part | image: CD x10^2 | image: valid candidates | points: CD x10^2 | points: Acc / Comp x10^3 |",
             "|---|---|---|---|---|"]

    def cd(r):
        return f"{r['metrics']['cd'] * PAPER_SCALE['cd']:.2f}" if r and "metrics" in r else \
            ("failed: " + (r or {}).get("error", "no prediction").split(" (")[0])

    for model_id in sorted(rows):
        im, pt = rows[model_id].get("image"), rows[model_id].get("points")
        acc = (f"{pt['metrics']['acc_err'] * PAPER_SCALE['acc_err']:.1f} / "
               f"{pt['metrics']['comp_err'] * PAPER_SCALE['comp_err']:.1f}") if pt and "metrics" in pt else "-"
        lines.append(f"| {model_id} | {cd(im)} | {(im or {}).get('valid_candidates', '-')} | {cd(pt)} | {acc} |")
    for model_id, reason in sorted(failed.items()):
        lines.append(f"| {model_id} | not prepared: {reason} | - | - | - |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", help="a trained run folder (default: the shipped model)")
    ap.add_argument("--input", default=str(REPO.parent / "shared" / "data" / "deepcad"),
                    help="a folder of DeepCAD JSON files (default ../shared/data/deepcad)")
    ap.add_argument("--out", help="output folder")
    ap.add_argument("--candidates", type=int, default=8)
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--guidance", type=float, default=1.0, help="classifier-free guidance scale (default 1)")
    args = ap.parse_args(argv)
    from img2cadseq.data.prepare import prepare  # OCC: loaded only where it is needed
    from img2cadseq.eval.evaluate import evaluate_run  # OCC: loaded only where it is needed
    try:
        run = resolve_run(args.run)
        out = Path(args.out) if args.out else (REPO / "runs" / "real_parts" if run == SHIPPED_RUN
                                               else run / "eval_real_parts")
        if not Path(args.input).is_dir():
            raise ConfigError(f"{args.input}: no such folder of DeepCAD JSON files")
        manifest = prepare(PrepareConfig(source="deepcad", input=args.input, output=str(out / "data")))
        evaluate_run(run, out / "data", settings=("image", "points"), out=out, candidates=args.candidates,
                     steps=args.steps, baselines=(), split="all", guidance=args.guidance)
    except ConfigError as e:
        print(f"eval_real_parts: error: {e}", file=sys.stderr)
        return 2
    per_model = json.loads((out / "per_model.json").read_text())
    errors = out / "data" / manifest["errors_table"]
    failed = {e["id"]: f"{e['error_type']}: {e['reason']}" for e in pq.read_table(errors).to_pylist()} \
        if errors.is_file() else {}
    table = per_part_table(per_model, failed)
    # the table ships with the model: no absolute path of this machine in it
    (out / "real_parts.md").write_text(f"# Real DeepCAD parts through `{portable_name(run)}`\n\n"
                                       f"Input `{portable_name(args.input)}`, "
                                       f"{args.candidates} candidates, {args.steps} steps, guidance {args.guidance:g}, view-0 renders of the "
                                       f"project's renderer; CD scaled as the paper's tables.\n\n{table}\n")
    print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
