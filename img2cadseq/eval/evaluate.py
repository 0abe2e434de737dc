"""Evaluate a trained run on its held-out split, in the paper's three settings, with the
baselines beside the full model (`jobs/evaluate.py`).

- image: each held-out model's view-0 render -> the method's prediction; the pair
  (prediction, ground truth) is scored by `metrics.reconstruction_metrics` (10,000
  surface points each): CD, HF, Seg Acc (and Acc/Comp Err, precision/recall, reported
  under the image setting too).
- points: the model's ground-truth cloud (the prepared points) as the input; scored the
  same way, reported as the paper's Tab. 2 (Acc Err, Comp Err, Precision, Recall).
- unconditional: `samples` sequences with the null condition (default 3 x the held-out
  models, at most 3,000, as BrepGen's protocol) -> IR, and for the valid ones MMD, COV,
  JSD against the held-out shapes (`max_models` limits only the conditioned
  settings; 2,000 points each, `fit_unit_cube`d, the repeated-subset protocol: draws of
  min(1,000, held-out, samples / 3) references, `metrics.reference_subset_size`, so the
  default samples of a split under 1,000 give identical draws of all of it),
  Novelty against the training shapes and Uniqueness within the batch (both by
  `metrics.geometry_key`; the token-sequence versions are reported beside them).

Generation runs in the driver (the models are loaded once); compiling, sampling and
scoring run on Ray tasks, submitted as soon as each prediction exists. A prediction that
fails (no valid candidate) is excluded from the means, as the paper does, and counted with
its reason; so is a model whose ground truth does not compile. Per-model seeds are
seed + index, the same for every method. No method snaps its candidates (snap=False, unlike
`reconstruct`): the figures stay comparable with those measured before snapping existed.

For images, "full_picture" is the full model's same candidates ranked by the picture as
`reconstruct` ranks them (`pipeline.picture`: the cloud Chamfer with the silhouette IoU
at each candidate's camera, at the product's weights); "full" stays the paper's ranking
by the cloud alone.

With `fit` (K, default 2 as `reconstruct`), two more methods are scored beside them in the
image and point settings: "full_fit", the same candidates with the K best fitted to the
cloud (`candidates.fit_candidate`, without snapping) and ranked again, and
"retrieval_fit", the retrieved training part fitted the same way: what a user would
otherwise do by hand with the nearest known part.

With `product` (r > 0, and the retrieval baseline on), "product" is what `reconstruct
--retrieved r` gives: the full model's candidates ranked together with the r training
parts nearest by z_P (the chain's retrieved candidates), and with fit "product_fit" its K
best fitted. "full" stays the generated candidates alone: the paper's method.
"""
from __future__ import annotations

import json
import time
from collections import Counter
from pathlib import Path

import numpy as np

from img2cadseq.config import ConfigError
from img2cadseq.eval import metrics as M
from img2cadseq.eval.baselines import (
    BASELINE_SETTINGS,
    BASELINES,
    NoBridgeReconstructor,
    baseline_dir,
    is_trained,
)
from img2cadseq.eval.dataset import EvalData
from img2cadseq.eval.intervals import orderings, pair_intervals, wilson_interval
from img2cadseq.pipeline.candidates import rank_by_picture
from img2cadseq.pipeline.chain import apply_fits
from img2cadseq.pipeline.picture import PictureWeights
from img2cadseq.pipeline.reconstructor import Reconstructor
from img2cadseq.pipeline.unconditional import sample_tokens
from img2cadseq.ray_session import ray_session, run_chunks
from img2cadseq.reasons import kind_of
from img2cadseq.runs.layout import RunLayout
from img2cadseq.runs.retrieval import RetrievalLibrary
from img2cadseq.runs.stages import load_tokens

SETTINGS = ("image", "points", "unconditional")
PAIR_KEYS = ("cd", "cd_squared", "hf", "seg_acc", "acc_err", "comp_err", "precision", "recall")


def _best_program(cands) -> dict:
    best = cands[0] if cands and cands[0].valid else None
    if best is not None:
        return {"program": best.program, "valid_candidates": sum(c.valid for c in cands)}
    reasons = Counter(kind_of(c.reason) for c in cands)
    return {"program": None, "valid_candidates": 0,
            "reason": "no valid candidate (" + ", ".join(f"{n} {r}" for r, n in reasons.most_common()) + ")"}


class Methods:
    """The full model and whichever baselines are trained, loaded once.

    With the retrieval baseline on, the full model's chain also retrieves (`retrieved`
    candidates: the nearest training parts by z_P, from the bank and the data's programs),
    so one sampling gives every row: "full" is its generated candidates alone, "retrieval"
    its nearest retrieved part, and with product = r > 0 "product" the generated ones
    ranked together with the r nearest retrieved parts."""

    def __init__(self, run: Path, programs: dict, baselines, steps, log, guidance: float = 1.0, fit: int = 0,
                 product: int = 0):
        self.missing = {}
        for name in baselines:
            if not is_trained(run, name):
                self.missing[name] = ("no align/condition_bank.npz (jobs/train_align.py builds it)" if name == "retrieval"
                                      else f"not trained: python jobs/evaluate.py --run {run} --train-baselines "
                                           f"(or jobs/run_all.py trains them)")
        for name, why in self.missing.items():
            log(f"baseline {name}: {why}")
        self.retrieves = "retrieval" in baselines and "retrieval" not in self.missing
        self.product = product if self.retrieves else 0
        if product and not self.retrieves:
            log("product: not scored (it needs the retrieval baseline's condition bank)")
        # ranked as the product ranks (the picture's weights, when on: "full_picture"); "full"
        # is the same candidates ranked by the cloud alone, as the paper does
        library = RetrievalLibrary.from_bank(RunLayout(run).condition_bank, programs) if self.retrieves else None
        self.full = Reconstructor(run, steps=steps, guidance=guidance, snap=False, fit=False, library=library,
                                  retrieved=max(self.product, 1) if self.retrieves else 0)
        self.picture_weights = self.full.options.picture_weights
        self.fit = fit
        self.flat = self.no_bridge = None
        if "flat_codebook" in baselines and "flat_codebook" not in self.missing:
            self.flat = Reconstructor(baseline_dir(run, "flat_codebook"), steps=steps, guidance=guidance, snap=False,
                                      fit=False, picture=False)  # ranked as "full": by the cloud
        if "no_bridge" in baselines and "no_bridge" not in self.missing:
            self.no_bridge = NoBridgeReconstructor(run, steps=steps, guidance_scale=guidance)

    def _sources(self, ranked: list) -> tuple[list, list, list]:
        """A ranked list of the chain's candidates -> (the generated ones, the retrieved ones
        nearest first, the product's: generated and the `product` nearest retrieved), each ranked."""
        generated = [c for c in ranked if not c.retrieved]
        retrieved = sorted((c for c in ranked if c.retrieved), key=lambda c: c.sample)
        chosen = {c.sample for c in retrieved[:self.product]}
        return generated, retrieved, [c for c in ranked if not c.retrieved or c.sample in chosen]

    def image(self, image: np.ndarray, k: int, seed: int) -> dict:
        """{method: prediction dict} for one render."""
        r = self.full.reconstruct_image(image, k, seed)
        generated, retrieved, product = self._sources(r.candidates)
        by_cloud = rank_by_picture(generated, PictureWeights()) if self.picture_weights.on else generated
        out = {"full": _best_program(by_cloud)}
        if self.picture_weights.on:
            out["full_picture"] = _best_program(generated)
        self._add_sourced(out, by_cloud, retrieved, product, r.coarse_points, seed)
        if self.flat is not None:
            out["flat_codebook"] = _best_program(self.flat.reconstruct_image(image, k, seed).candidates)
        if self.no_bridge is not None:
            out["no_bridge"] = _best_program(self.no_bridge.reconstruct_image(image, k, seed))
        return out

    def points(self, cloud: np.ndarray, k: int, seed: int) -> dict:
        r = self.full.reconstruct_cloud(cloud, k, seed, kind="points")
        generated, retrieved, product = self._sources(r.candidates)
        out = {"full": _best_program(generated)}
        self._add_sourced(out, generated, retrieved, product, cloud, seed)
        if self.flat is not None:
            out["flat_codebook"] = _best_program(self.flat.reconstruct_cloud(cloud, k, seed, kind="points").candidates)
        return out

    def _add_sourced(self, out: dict, generated: list, retrieved: list, product: list, cloud: np.ndarray,
                     seed: int) -> None:
        """The rows that take retrieved parts ("retrieval", "product") and, with fit on, each
        row fitted ("full_fit", "retrieval_fit", "product_fit"): its K best valid candidates
        (the retrieved part) fitted to the cloud and ranked again. A candidate is fitted once
        and shared by the rows it is in; each fitted row records whether its fit was kept and
        the seconds of the fits it ran itself."""
        rows = {"full": generated}
        if self.retrieves:
            rows["retrieval"] = retrieved[:1]
            out["retrieval"] = {**_best_program(retrieved[:1]),
                                "retrieved": retrieved[0].retrieved if retrieved else None}
        if self.product:
            rows["product"] = product
            out["product"] = {**_best_program(product), "from_retrieved": bool(product and product[0].retrieved)}
        if not self.fit:
            return
        fitted = {}
        for name, ranked in rows.items():
            t0 = time.perf_counter()
            best = [c for c in ranked if c.valid][:self.fit]
            for c in best:
                if c.sample not in fitted:
                    fitted[c.sample] = self.full.sampler.fit_one(c, cloud, seed, None)  # back from its child
            ranked = apply_fits(ranked, [fitted[c.sample] for c in best])
            out[f"{name}_fit"] = {**_best_program(ranked), **_fit_note(ranked[:1], t0),
                                  **({"retrieved": ranked[0].retrieved} if ranked and ranked[0].retrieved else {})}

    def samplers(self) -> dict:
        """{method: CandidateSampler} of the generative methods."""
        out = {"full": self.full.sampler}
        if self.flat is not None:
            out["flat_codebook"] = self.flat.sampler
        if self.no_bridge is not None:
            out["no_bridge"] = self.no_bridge.sampler
        return out


def _fit_note(best: list, t0: float) -> dict:
    fit = best[0].fit if best and best[0].fit else {}
    return {"fitted": bool(fit.get("applied")), "fit_reverted": fit.get("reverted"),
            "fit_seconds": round(time.perf_counter() - t0, 3)}


def _summarise_pairs(rows: list[dict], n_models: int) -> dict:
    """Means over the scored pairs, plus medians and the failures with their reasons."""
    ok = [r for r in rows if "metrics" in r]
    out = {k: (float(np.mean([r["metrics"][k] for r in ok])) if ok else None) for k in PAIR_KEYS}
    out["median"] = {k: (float(np.median([r["metrics"][k] for r in ok])) if ok else None) for k in PAIR_KEYS}
    out.update(models=n_models, scored=len(ok), failed=len(rows) - len(ok),
               failures=dict(Counter(kind_of(r["error"]) for r in rows if "error" in r)))
    return out


def _pair_setting(setting: str, methods: Methods, ds: EvalData, rows: list[int], k: int, seed: int,
                  n_points: int, render_rows: int, render_size: int, log) -> tuple[dict, list]:
    """Predict for every held-out model, score on Ray; ({method: summary}, per-model records)."""
    import ray  # Ray: loaded only where it is needed

    from img2cadseq.eval.tasks import pair_metrics_limited  # OCC: loaded only where it is needed
    remote = ray.remote(num_cpus=1, max_retries=1)(pair_metrics_limited)
    pending, records = [], []
    t0 = time.time()
    for n, row in enumerate(rows):
        item = ds.item(row)
        seed_i = seed + n
        preds = methods.image(item["image"], k, seed_i) if setting == "image" else \
            methods.points(item["points"], k, seed_i)
        truth = ds.programs[item["id"]]
        render = n < render_rows
        for method, p in preds.items():
            pending.append(remote.remote(p["program"], truth, n_points, seed_i, render_size if render else 0))
            records.append({"id": item["id"], "method": method, "seed": seed_i,
                            **{key: v for key, v in p.items() if key != "program"},
                            "input_image": item["image"] if render and setting == "image" else None})
        if (n + 1) % 10 == 0 or n + 1 == len(rows):
            log(f"{setting}: {n + 1}/{len(rows)} models predicted ({time.time() - t0:.0f} s)")
    for rec, res in zip(records, ray.get(pending)):
        rec.update(res)
        if res.get("error") and not rec.get("reason"):
            rec["reason"] = res["error"]
    by_method = {}
    for rec in records:
        by_method.setdefault(rec["method"], []).append(rec)
    return {m: _summarise_pairs(rs, len(rows)) for m, rs in by_method.items()}, records


def _clouds(items: list[tuple], n_points: int, cloud: bool = True) -> list[dict]:
    from img2cadseq.eval.tasks import cloud_chunk  # OCC: loaded only where it is needed
    return run_chunks(cloud_chunk, items, 8, n_points, cloud)


def unconditional_clouds(programs: list, seed: int) -> list:
    """The (2,000, 3) clouds of the programs that compile, in the unconditional frame, the
    i-th drawn with seed + i (on Ray: call inside a Ray session). The held-out reference
    and the samples are both taken this way."""
    return [r["cloud"] for r in _clouds([(p, seed + i) for i, p in enumerate(programs)], M.UNCONDITIONAL_POINTS)
            if r["valid"]]


def unconditional_protocol(gen: list, ref: list, size: int, repeats: int, seed: int, distances) -> dict:
    """`metrics.repeated_subset_protocol` as the evaluation runs it: draws of `size`
    references against up to 3 x size generated clouds; distances: the full Chamfer matrix."""
    return M.repeated_subset_protocol(gen, ref, subset_size=size, repeats=repeats, seed=seed,
                                      gen_subset_size=min(len(gen), 3 * size), distances=distances)


def _unconditional(methods: Methods, ds: EvalData, held_ids: list[str], run: Path, n_samples: int, seed: int,
                   repeats: int, truncation: float, log) -> tuple[dict, dict]:
    """({method: metrics}, {method: per-sample squared Chamfer to the nearest held-out shape})."""
    from img2cadseq.eval.tasks import pairwise_chamfer_on_ray  # OCC: loaded only where it is needed
    ref = unconditional_clouds([ds.programs[m] for m in held_ids], seed)
    if not ref:
        raise ConfigError("unconditional: no held-out ground truth compiles")
    train_keys = {r["key"] for r in _clouds([(ds.programs[m], 0) for m in ds.ids("train")], 1, cloud=False)
                  if r["valid"]}
    size = M.reference_subset_size(n_samples, len(ref))
    out, nearest = {}, {}
    for method, sampler in methods.samplers().items():
        t0 = time.time()
        tokens = sample_tokens(sampler.diffusion, n_samples, 64, sampler.steps, truncation, seed,
                               next(sampler.diffusion.parameters()).device)
        programs = sampler.tokenizer.decode(tokens, name_prefix="sample")
        shapes = _clouds([(p, seed + i) for i, p in enumerate(programs)], M.UNCONDITIONAL_POINTS)
        valid = [s for s in shapes if s["valid"]]
        arrays, _ = load_tokens(run if method == "full" else baseline_dir(run, method))
        train_tokens = {tuple(t) for t in arrays["tokens"][arrays["splits"] == "train"].tolist()}
        seqs = [tuple(t) for t in tokens.tolist()]
        res = {"samples": n_samples, "valid": len(valid), "ir": M.invalid_rate([s["valid"] for s in shapes]),
               "failures": dict(Counter(kind_of(s["error"]) for s in shapes if not s["valid"])),
               "novelty_tokens": M.novelty(seqs, train_tokens), "uniqueness_tokens": M.uniqueness(seqs),
               "reference_shapes": len(ref), "subset_size": size, "repeats": repeats,
               "mmd": None, "cov": None, "jsd": None, "novelty": None, "uniqueness": None}
        if valid:
            gen = [s["cloud"] for s in valid]
            full = pairwise_chamfer_on_ray(gen, ref)  # once; the protocol's draws slice it
            protocol = unconditional_protocol(gen, ref, size, repeats, seed, full)
            keys = [s["key"] for s in valid]
            res.update(mmd=protocol["mean"]["mmd"], cov=protocol["mean"]["cov"], jsd=protocol["mean"]["jsd"],
                       std=protocol["std"], novelty=M.novelty(keys, train_keys), uniqueness=M.uniqueness(keys))
            nearest[method] = full.min(axis=1).tolist()
        res["seconds"] = round(time.time() - t0, 1)
        log(f"unconditional {method}: {len(valid)}/{n_samples} valid"
            + (f", MMD {res['mmd']:.4f}, COV {res['cov']:.3f}, JSD {res['jsd']:.4f}" if valid else ""))
        out[method] = res
    return out, nearest


def add_intervals(metrics: dict, records: dict) -> None:
    """metrics["intervals"] (95% bootstrap interval of each method's mean, per pair
    setting), metrics["orderings"] (paired full - baseline differences and their verdicts)
    and each unconditional method's "ir_ci" (Wilson)."""
    metrics["intervals"] = {s: pair_intervals(rs, PAIR_KEYS) for s, rs in records.items()}
    metrics["orderings"] = orderings(records)
    for values in [metrics.get("unconditional"), *(b.get("unconditional") for b in metrics["baselines"].values())]:
        if values and "samples" in values:
            values["ir_ci"] = wilson_interval(values["samples"] - values["valid"], values["samples"])


def evaluate_run(run: str | Path, data: str | Path | None = None, settings=SETTINGS, out: str | Path | None = None,
                 candidates: int = 8, samples: int = 0, max_models: int = 0, seed: int = 0, steps: int | None = 50,
                 n_points: int = M.IMAGE_POINTS, baselines=BASELINES, repeats: int = 10, truncation: float = 0.8,
                 grid_rows: int = 8, render_size: int = 128, split: str = "auto", guidance: float = 1.0,
                 fit: int = 0, product: int = 0, log=print) -> dict:
    """Evaluate `run` (see the module docstring); writes OUT/metrics.json, OUT/per_model.json,
    OUT/report.md and the figures, and returns the metrics. OUT defaults to <run>/eval."""
    from img2cadseq.eval.report import write_report  # OCC: loaded only where it is needed
    run = Path(run)
    RunLayout(run).require_trained()
    data = Path(data) if data else run / "data"
    out = Path(out) if out else run / "eval"
    bad = [s for s in settings if s not in SETTINGS]
    if bad or not settings:
        raise ConfigError(f"unknown setting {bad[0] if bad else ''!r}; known: {', '.join(SETTINGS)}, all")
    unknown = [b for b in baselines if b not in BASELINES]
    if unknown:
        raise ConfigError(f"unknown baseline {unknown[0]!r}; known: {', '.join(BASELINES)}")
    if not guidance > 0:
        raise ConfigError(f"--guidance must be positive, got {guidance}")
    if candidates < 1 or n_points < 16 or samples < 0 or max_models < 0 or repeats < 1 or product < 0:
        raise ConfigError("--candidates and --repeats must be at least 1, --points at least 16, "
                          "--samples, --max-models and --product not negative")
    ds = EvalData(data)
    split, rows = ds.heldout_rows(split)
    held_ids = [ds.images.ids[r] for r in rows]  # the unconditional reference: the whole split
    if max_models:
        rows = rows[::max(1, len(rows) // max_models)][:max_models]  # spread over the split
    t_start = time.time()
    metrics = {"run": str(run), "data": str(data), "split": split, "models": len(rows), "settings": list(settings),
               "candidates": candidates, "points_per_shape": n_points, "seed": seed, "steps": steps,
               "guidance": guidance, "fit": fit, "product": product,
               "paper_scale": M.PAPER_SCALE, "baselines": {}}
    records, nearest = {}, {}
    with ray_session():
        methods = Methods(run, ds.programs, baselines, steps, log, guidance, fit, product)
        for setting in settings:
            t0 = time.time()
            if setting == "unconditional":
                n = samples or 3 * min(1000, len(held_ids))
                per, nearest = _unconditional(methods, ds, held_ids, run, n, seed, repeats, truncation, log)
            else:
                per, records[setting] = _pair_setting(setting, methods, ds, rows, candidates, seed, n_points,
                                                      grid_rows if setting == "image" else 0, render_size, log)
            for method, values in per.items():
                values["seconds"] = values.get("seconds", round(time.time() - t0, 1))
                if method == "full":
                    metrics[setting] = values
                else:
                    metrics["baselines"].setdefault(method, {})[setting] = values
            for name in baselines:
                if name in methods.missing and setting in BASELINE_SETTINGS[name]:
                    metrics["baselines"].setdefault(name, {})[setting] = {"missing": methods.missing[name]}
            log(f"== {setting}: done in {time.time() - t0:.0f} s")
    add_intervals(metrics, records)
    metrics["seconds"] = round(time.time() - t_start, 1)
    out.mkdir(parents=True, exist_ok=True)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=1))
    per_model = {s: [{k: v for k, v in r.items() if not k.endswith("image")} for r in rs] for s, rs in records.items()}
    (out / "per_model.json").write_text(json.dumps({"pairs": per_model, "unconditional_nearest": nearest}, indent=1))
    write_report(metrics, records, nearest, out)
    log(f"evaluation of {run} written to {out} (metrics.json, report.md, grid.png, distributions.png) "
        f"in {metrics['seconds']:.0f} s")
    return metrics
