"""Diffusion models trained alike but conditioned differently, compared on the validation split.

    python benchmarks/bench_condition_layouts.py --data DATA --runs z=RUN_Z,points+z=RUN_PZ,points=RUN_P \
        [--guidance 1,2,3] [--guidance-models 30] [--max-models 0] [--out REPORT.json]

The runs share everything but the diffusion model (the same tokens, condition bank,
codebooks and alignment; trained with the same data, steps and batch): the first is the
reference the others are paired with. For each run, on the validation split of DATA:

- training: its optimiser steps, samples/s (the average over the run that the last row
  of <run>/diffusion/metrics.csv gives; only as clean as the machine was while it
  trained: `bench_training.py` times the layouts alone) and seconds per step;
- condition information: the masked-token cross-entropy with each sequence's own
  condition, another model's and the null one, nats per masked token
  (`eval.diagnostics.condition_usage`), of the export and of each checkpoint Ray Train
  kept along the training (the learning curve);
- guidance: best-of-4 ranking Chamfer for each scale on `--guidance-models` models of the
  split (`eval.diagnostics.guidance_sweep`); the scale with the lowest mean is the run's;
- points CD at the product's settings (4 candidates, 10 steps, the fit of 2), with and
  without the fit, and the retrieval rows, by the evaluation itself
  (`eval.evaluate.evaluate_run`, setting points, split val) at the run's scale, and for
  the reference also at guidance 1 (today's product): <run>/eval_val_points_g<scale>/;
- paired differences, model by model, of each run's full and full + fit CD (at its
  scale) against the reference's (at guidance 1 and at its own scale) and against
  retrieval (+ fit).

Retrieval does not involve the diffusion model, so its rows are the same for every run
(same bank, clouds and seeds); they are read from one run's evaluation, `--retrieval-from`
(default the last run's). Evaluations made before 2026-12-25 did not fit the retrieved
part (`eval.evaluate` dropped the fitted candidate its child sent back), so their
retrieval + fit row equals retrieval: take the rows from a run evaluated since.

Writes the JSON report and prints a Markdown table. Evaluations and guidance sweeps
already in the run folders are read, not redone (delete them to redo them).
"""
from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np

from img2cadseq.eval.dataset import EvalData
from img2cadseq.eval.diagnostics import condition_usage, guidance_sweep
from img2cadseq.eval.evaluate import evaluate_run
from img2cadseq.eval.intervals import paired_row
from img2cadseq.models.diffusion import DiffusionConfig, VQDiffusion
from img2cadseq.plainfile import load_plain
from img2cadseq.runs.layout import RunLayout, portable_name
from img2cadseq.runs.stages import load_tokens

SCALE = 100.0  # CD x10^2, as the tables
SPLIT = "val"
PRODUCT = dict(candidates=4, steps=10, fit=2)
USAGE_KEYS = ("own", "shuffled", "null", "gain_over_shuffled")


def _runs(text: str) -> dict[str, Path]:
    out = {}
    for item in text.split(","):
        label, sep, path = item.partition("=")
        if not sep or not label or not path:
            raise argparse.ArgumentTypeError(f"--runs takes label=path pairs, got {item!r}")
        out[label] = Path(path)
    return out


def training_figures(run: Path) -> dict:
    log = RunLayout(run).diffusion / "metrics.csv"
    with open(log) as f:
        rows = list(csv.DictReader(f))
    export = load_plain(RunLayout(run).diffusion_model)
    cfg, metrics = export["config"], export.get("metrics", {})
    rate = float(rows[-1]["samples_per_s"])  # the stage logs the average since its start
    batch = None
    events = RunLayout(run).diffusion / "events.jsonl"
    for line in events.read_text().splitlines():
        event = json.loads(line)
        if event.get("event") == "start":
            batch = event.get("global_batch")
    return {"steps": int(metrics.get("steps", rows[-1]["step"])), "global_batch": batch,
            "samples_per_s": round(rate, 1), "seconds_per_step": round(batch / rate, 3) if batch else None,
            "train_seconds": metrics.get("train_seconds"), "final_loss": float(rows[-1]["loss"]),
            "cond_layout": cfg.get("cond_layout", "z"), "cond_points": cfg.get("cond_points", 0)}


def _val_tokens(run: Path) -> tuple[list[str], np.ndarray]:
    arrays, _ = load_tokens(run)
    keep = arrays["splits"] == SPLIT
    return arrays["ids"][keep].tolist(), arrays["tokens"][keep]


def _evaluation(run: Path, data: Path, guidance: float, max_models: int, log) -> tuple[dict, list]:
    out = run / f"eval_val_points_g{guidance:g}"
    if not (out / "metrics.json").is_file():
        evaluate_run(run, data, settings=("points",), out=out, split=SPLIT, max_models=max_models,
                     baselines=("retrieval",), guidance=guidance, log=log, **PRODUCT)
    metrics = json.loads((out / "metrics.json").read_text())
    records = json.loads((out / "per_model.json").read_text())["pairs"]["points"]
    return metrics, records


def _cd(records: list, method: str) -> dict:
    return {r["id"]: SCALE * r["metrics"]["cd"] for r in records
            if r["method"] == method and "cd" in r.get("metrics", {})}


def _row(metrics: dict, records: list, method: str) -> dict:
    cds = _cd(records, method)
    values = np.array(list(cds.values()))
    ci = (metrics.get("intervals", {}).get("points", {}).get(method, {}).get("cd"))
    return {"cd": round(float(values.mean()), 2) if len(values) else None,
            "interval": None if ci is None else [round(SCALE * v, 2) for v in ci],
            "scored": len(values), "models": metrics["models"]}


def checkpoint_weights(run: Path) -> dict[int, dict]:
    """{step: the diffusion model's state_dict} of each checkpoint Ray Train kept of the
    run's diffusion stage (the last two: `train.common`), by step."""
    out = {}
    for path in sorted((RunLayout(run).diffusion / "ray").glob("**/checkpoint_*/state.pt")):
        state = load_plain(path)
        out[int(state["step"])] = {k.removeprefix("model."): v for k, v in state["model"].items()}
    return dict(sorted(out.items()))


def usage_row(usage: dict) -> dict:
    """`condition_usage`'s figures as the reports keep them."""
    return {k: round(usage[k], 4) for k in USAGE_KEYS}


def pair_text(pair: dict) -> str:
    """A `paired_row` as a table cell: its mean and interval."""
    return f"{pair['mean']} {pair['interval']}"


def condition_curve(run: Path, ids: list[str], tokens: np.ndarray) -> list[dict]:
    """Condition information at each checkpoint Ray Train kept of the run's diffusion stage:
    [{"step", "own", "shuffled", "null", "gain_over_shuffled"}], by step."""
    cfg = DiffusionConfig(**load_plain(RunLayout(run).diffusion_model)["config"])
    rows = []
    for step, weights in checkpoint_weights(run).items():
        model = VQDiffusion(cfg)
        model.load_state_dict(weights)
        rows.append({"step": step, **usage_row(condition_usage(run, ids, tokens, model=model.eval()))})
    return rows


def measure(label: str, run: Path, data: Path, scales: list[float], guidance_models: int, max_models: int,
            reference: bool, log) -> dict:
    ids, tokens = _val_tokens(run)
    log(f"{label}: training figures, condition information on {len(ids)} {SPLIT} sequences")
    out = {"run": portable_name(run), "training": training_figures(run), "condition": condition_usage(run, ids, tokens)}
    out["condition"].pop("per_level", None)
    out["condition_curve"] = condition_curve(run, ids, tokens)
    ds = EvalData(data)
    _, rows = ds.heldout_rows(SPLIT)
    held = [ds.images.ids[r] for r in rows]
    chosen = held[::max(1, len(held) // guidance_models)][:guidance_models]
    log(f"{label}: guidance {scales} on {len(chosen)} models")
    cache = run / f"guidance_val_{len(chosen)}.json"  # read, not redone, like the evaluations
    sweep = json.loads(cache.read_text()) if cache.is_file() else {}
    if set(sweep) != {f"{g:g}" for g in scales}:
        sweep = guidance_sweep(run, ds, chosen, scales=tuple(scales), k=PRODUCT["candidates"], steps=PRODUCT["steps"])
        cache.write_text(json.dumps(sweep, indent=1))
    best = min(sweep, key=lambda s: (sweep[s]["mean_cd"] if sweep[s]["mean_cd"] is not None else np.inf, float(s)))
    out["guidance"] = {"sweep": sweep, "chosen": float(best), "models": len(chosen)}
    out["evaluations"] = {}
    for g in sorted({1.0, float(best)} if reference else {float(best)}):
        log(f"{label}: evaluation at guidance {g:g}")
        metrics, records = _evaluation(run, data, g, max_models, log)
        out["evaluations"][f"{g:g}"] = {
            "rows": {m: _row(metrics, records, m) for m in ("full", "full_fit", "retrieval", "retrieval_fit")},
            "seconds": metrics.get("seconds"), "records": records}
    return out


def share_retrieval(results: dict, source: str) -> None:
    """Every run's retrieval rows and records replaced by `source`'s (see the docstring)."""
    src = results[source]
    records = src["evaluations"][f"{src['guidance']['chosen']:g}"]["records"]
    rows = src["evaluations"][f"{src['guidance']['chosen']:g}"]["rows"]
    for r in results.values():
        for e in r["evaluations"].values():
            e["records"] = [x for x in e["records"] if not x["method"].startswith("retrieval")] + \
                [x for x in records if x["method"].startswith("retrieval")]
            e["rows"].update({m: rows[m] for m in ("retrieval", "retrieval_fit")})
            e["retrieval_from"] = source


def paired(results: dict) -> dict:
    """Each run's full and full + fit CD at its scale against the reference run's (at
    guidance 1 and at the reference's scale) and against retrieval (+ fit) on the same models."""
    labels = list(results)
    first = results[labels[0]]
    ref = {"g1": first["evaluations"]["1"]["records"],
           "own_guidance": first["evaluations"][f"{first['guidance']['chosen']:g}"]["records"]}
    out = {}
    for label, r in results.items():
        own = r["evaluations"][f"{r['guidance']['chosen']:g}"]["records"]
        rows = {"full_vs_retrieval": paired_row(_cd(own, "full"), _cd(own, "retrieval"), digits=2),
                "full_fit_vs_retrieval_fit": paired_row(_cd(own, "full_fit"), _cd(own, "retrieval_fit"), digits=2)}
        for method in ("full", "full_fit"):
            for name, records in ref.items():
                if not (label == labels[0] and name == "own_guidance"):
                    rows[f"{method}_vs_{labels[0]}_{name}"] = paired_row(_cd(own, method), _cd(records, method),
                                                                         digits=2)
        out[label] = rows
    return out


def table(results: dict, pairs: dict) -> str:
    lines = ["| condition | nats own / other / null | gain over other | guidance | full CD | full + fit CD "
             "| retrieval / + fit | full - retrieval | samples/s | s/step |", "|---|" + "---|" * 9]
    for label, r in results.items():
        c, g = r["condition"], r["guidance"]["chosen"]
        for scale in r["evaluations"]:
            rows = r["evaluations"][scale]["rows"]
            t = r["training"]
            pair = pairs[label]["full_vs_retrieval"] if float(scale) == g else None
            versus = "" if pair is None else pair_text(pair)
            lines.append(
                f"| {label} | {c['own']:.3f} / {c['shuffled']:.3f} / {c['null']:.3f} | {c['gain_over_shuffled']:.3f} "
                f"| {scale}{' (chosen)' if float(scale) == g else ''} "
                f"| {rows['full']['cd']} {rows['full']['interval']} "
                f"| {rows['full_fit']['cd']} {rows['full_fit']['interval']} "
                f"| {rows['retrieval']['cd']} / {rows['retrieval_fit']['cd']} "
                f"| {versus} "
                f"| {t['samples_per_s']} | {t['seconds_per_step']} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", required=True, type=Path, help="the prepared folder the runs were trained on")
    ap.add_argument("--runs", required=True, type=_runs, help="label=run folder pairs, comma-separated; the "
                                                               "first is the reference")
    ap.add_argument("--guidance", default="1,2,3", help="guidance scales to choose from (default 1,2,3)")
    ap.add_argument("--guidance-models", type=int, default=30)
    ap.add_argument("--max-models", type=int, default=0, help="evaluate this many validation models (0: all)")
    ap.add_argument("--retrieval-from", help="the run label whose evaluation gives the retrieval rows "
                                             "(default the last)")
    ap.add_argument("--out", type=Path, help="the JSON report (default: printed only)")
    args = ap.parse_args(argv)
    missing = [f"{label} ({p})" for label, p in args.runs.items() if not RunLayout(p).diffusion_model.is_file()]
    if missing or not args.data.is_dir():
        print(f"error: no trained diffusion model in {', '.join(missing)}" if missing else
              f"error: {args.data}: no such folder", file=sys.stderr)
        return 2
    if args.retrieval_from and args.retrieval_from not in args.runs:
        print(f"error: --retrieval-from {args.retrieval_from}: not one of the --runs labels", file=sys.stderr)
        return 2
    scales = [float(s) for s in args.guidance.split(",")]
    log = lambda *a: print(*a, file=sys.stderr, flush=True)  # noqa: E731
    results = {label: measure(label, run, args.data, scales, args.guidance_models, args.max_models, i == 0, log)
               for i, (label, run) in enumerate(args.runs.items())}
    share_retrieval(results, args.retrieval_from or list(results)[-1])
    pairs = paired(results)
    report = {"data": portable_name(args.data), "split": SPLIT, "product": PRODUCT, "cd": "unsquared Chamfer x10^2, "
              "normalised frame, 10,000 points", "runs": {label: {k: v for k, v in r.items()}
                                                          for label, r in results.items()},
              "paired": pairs}
    for r in report["runs"].values():
        for e in r["evaluations"].values():
            e.pop("records")
    md = table(results, pairs)
    print(md)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(report, indent=1))
        args.out.with_suffix(".md").write_text(md + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
