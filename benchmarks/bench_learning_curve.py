"""What more steps and more data buy: the diffusion model's val figures along its training, at several data sizes.

    python benchmarks/bench_learning_curve.py --data DATA \
        --runs "950=RUN_A+RUN_A_RESUMED,475=RUN_B+RUN_B_RESUMED" [--guidance 2] [--max-models 0] \
        [--steps 1000,1500,3000] [--out REPORT.json] [--plot PLOT.png]

Each label is a data size (the training programs its runs saw); its runs are the pieces of
one training (a run, then the same run resumed into a copy of its folder: `train diffusion
--max-steps` again), sharing everything but the diffusion model. At every checkpoint Ray
Train kept of every piece and at each piece's export:

- condition information: the masked-token cross-entropy with each sequence's own
  condition, another model's and the null one, nats per masked token, on the validation
  split (`eval.diagnostics.condition_usage`);
- points CD at the product's settings (4 candidates, 10 steps, fit of 2) at the given
  guidance, full model (generated only) and full + fit, by the evaluation itself
  (`eval.evaluate.evaluate_run`, setting points, split val, no baselines), with 95%
  intervals. A checkpoint is evaluated as a run folder of its own,
  <piece>/curve/step<N>/ (the piece's files linked, its export's metadata with the
  checkpoint's weights); what is there already is read, not redone.

Writes the JSON report, its Markdown table and the plot.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from bench_condition_layouts import (PRODUCT, SPLIT, _cd, _row, _val_tokens, checkpoint_weights, pair_text,
                                     training_figures, usage_row)
from img2cadseq.eval.diagnostics import condition_usage
from img2cadseq.eval.evaluate import evaluate_run
from img2cadseq.eval.intervals import paired_row
from img2cadseq.plainfile import load_plain
from img2cadseq.runs.layout import RunLayout, portable_name
from img2cadseq.runs.stages import load_tokens


def _labelled(text: str) -> dict[str, list[Path]]:
    out = {}
    for item in text.split(","):
        label, sep, paths = item.partition("=")
        if not sep or not label or not paths:
            raise argparse.ArgumentTypeError(f"--runs takes label=run[+run...] items, got {item!r}")
        out[label] = [Path(p) for p in paths.split("+")]
    return out


def checkpoints(piece: Path) -> dict[int, dict | None]:
    """{step: the checkpoint's weights, or None for the export itself} of one piece."""
    out: dict[int, dict | None] = dict(checkpoint_weights(piece))
    export = load_plain(RunLayout(piece).diffusion_model)
    out[int(export.get("metrics", {}).get("steps", max(out, default=0)))] = None
    return out


def step_run(piece: Path, step: int, weights: dict | None) -> Path:
    """A run folder whose diffusion model is the piece's at `step` (the piece itself for its export)."""
    if weights is None:
        return piece
    folder = piece / "curve" / f"step{step}"
    model = RunLayout(folder).diffusion_model
    if not model.is_file():
        model.parent.mkdir(parents=True, exist_ok=True)
        for name in ("vqvae", "tokens", "image2points", "align"):
            link = folder / name
            if not link.exists():
                link.symlink_to((piece / name).resolve())
        export = load_plain(RunLayout(piece).diffusion_model)
        torch.save({**export, "state_dict": weights,
                    "metrics": {**export.get("metrics", {}), "steps": step}}, model)
    return folder


def measure_step(run: Path, data: Path, ids: list[str], tokens: np.ndarray, guidance: float, max_models: int,
                 log) -> dict:
    usage = condition_usage(run, ids, tokens)
    out = run / f"eval_val_points_g{guidance:g}_curve"
    if not (out / "metrics.json").is_file():
        evaluate_run(run, data, settings=("points",), out=out, split=SPLIT, max_models=max_models, baselines=(),
                     guidance=guidance, log=log, **PRODUCT)
    metrics = json.loads((out / "metrics.json").read_text())
    records = json.loads((out / "per_model.json").read_text())["pairs"]["points"]
    return {**usage_row(usage),
            "full": _row(metrics, records, "full"), "full_fit": _row(metrics, records, "full_fit"),
            "_cd": {m: _cd(records, m) for m in ("full", "full_fit")}}


def measure(label: str, pieces: list[Path], data: Path, guidance: float, max_models: int, log,
            only: set[int] | None = None) -> dict:
    arrays, _ = load_tokens(pieces[0])
    ids, tokens = _val_tokens(pieces[0])
    curve = {}
    for piece in pieces:
        for step, weights in sorted(checkpoints(piece).items()):
            if step in curve or (only and step not in only):
                continue
            log(f"{label}: step {step} ({portable_name(piece)})")
            curve[step] = {"step": step, "piece": portable_name(piece),
                           **measure_step(step_run(piece, step, weights), data, ids, tokens, guidance, max_models, log)}
    return {"training_programs": int((arrays["splits"] == "train").sum()),
            "pieces": [{"run": portable_name(p), **training_figures(p)} for p in pieces],
            "curve": [curve[s] for s in sorted(curve)]}


def paired_sizes(results: dict) -> dict:
    """At each step every size reached: the first size's CD minus each other's, model by
    model (full and full + fit); the per-model CDs are dropped from the rows after."""
    labels = list(results)
    by_step = [{row["step"]: row for row in results[label]["curve"]} for label in labels]
    out = {}
    for step in sorted(set.intersection(*(set(b) for b in by_step))):
        for label, rows in zip(labels[1:], by_step[1:]):
            a, b = by_step[0][step]["_cd"], rows[step]["_cd"]
            out[f"{labels[0]}_minus_{label}_at_{step}"] = {m: paired_row(a[m], b[m], digits=2) for m in a}
    for r in results.values():
        for row in r["curve"]:
            row.pop("_cd")
    return out


def table(results: dict) -> str:
    lines = ["| training programs | steps | nats own / other / null | gain | full CD (valid) | full + fit CD |",
             "|---|---|---|---|---|---|"]
    for r in results.values():
        for row in r["curve"]:
            lines.append(f"| {r['training_programs']} | {row['step']} | {row['own']:.3f} / {row['shuffled']:.3f} / "
                         f"{row['null']:.3f} | {row['gain_over_shuffled']:.3f} | {row['full']['cd']} "
                         f"{row['full']['interval']} ({row['full']['scored']}/{row['full']['models']}) "
                         f"| {row['full_fit']['cd']} {row['full_fit']['interval']} |")
    return "\n".join(lines)


def plot(results: dict, path: Path, guidance: float) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 3, figsize=(11, 3.3), dpi=120)
    for r in results.values():
        steps = [row["step"] for row in r["curve"]]
        name = f"{r['training_programs']} programs"
        axes[0].plot(steps, [row["gain_over_shuffled"] for row in r["curve"]], marker="o", label=name)
        for ax, key in ((axes[1], "full"), (axes[2], "full_fit")):
            cd = np.array([row[key]["cd"] for row in r["curve"]], float)
            lo = np.array([row[key]["interval"][0] for row in r["curve"]], float)
            hi = np.array([row[key]["interval"][1] for row in r["curve"]], float)
            ax.errorbar(steps, cd, yerr=[cd - lo, hi - cd], marker="o", capsize=3, label=name)
    axes[0].set_ylabel("nats per masked token\n(own condition vs another's)")
    axes[1].set_ylabel("val points CD x10^2 (95% CI)")
    axes[1].set_title(f"full model, generated only (guidance {guidance:g})", fontsize=9)
    axes[2].set_title("full model + fit", fontsize=9)
    for ax in axes:
        ax.set_xlabel("optimiser steps (global batch 32)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", required=True, type=Path, help="the prepared folder the runs were trained on")
    ap.add_argument("--runs", required=True, type=_labelled,
                    help="label=run[+resumed run...] items, comma-separated, one label per data size")
    ap.add_argument("--guidance", type=float, default=1.0, help="guidance scale of the evaluations (default 1)")
    ap.add_argument("--max-models", type=int, default=0, help="evaluate this many validation models (0: all)")
    ap.add_argument("--steps", default="", help="only these steps, comma-separated (default: every one kept)")
    ap.add_argument("--out", type=Path, help="the JSON report (default: printed only)")
    ap.add_argument("--plot", type=Path, help="the learning curve's PNG")
    args = ap.parse_args(argv)
    missing = [str(p) for pieces in args.runs.values() for p in pieces if not RunLayout(p).diffusion_model.is_file()]
    if missing or not args.data.is_dir():
        print(f"error: no trained diffusion model in {', '.join(missing)}" if missing else
              f"error: {args.data}: no such folder", file=sys.stderr)
        return 2
    try:
        only = {int(s) for s in args.steps.split(",") if s.strip()}
    except ValueError:
        print(f"error: --steps {args.steps}: expected integers, comma-separated", file=sys.stderr)
        return 2
    log = lambda *a: print(*a, file=sys.stderr, flush=True)  # noqa: E731
    results = {label: measure(label, pieces, args.data, args.guidance, args.max_models, log, only)
               for label, pieces in args.runs.items()}
    pairs = paired_sizes(results)
    report = {"data": portable_name(args.data), "split": SPLIT, "product": PRODUCT, "guidance": args.guidance,
              "cd": "unsquared Chamfer x10^2, normalised frame, 10,000 points", "sizes": results,
              "paired_sizes": pairs}
    md = table(results) + "\n\n" + "\n".join(
        f"- {name}: full {pair_text(p['full'])}, full + fit {pair_text(p['full_fit'])}" for name, p in pairs.items())
    print(md)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(report, indent=1))
        args.out.with_suffix(".md").write_text(md + "\n")
    if args.plot:
        plot(results, args.plot, args.guidance)
    return 0


if __name__ == "__main__":
    sys.exit(main())
