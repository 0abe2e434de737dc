"""Why a run's reconstructions are as good as they are: the figures behind each stage
(`jobs/diagnose.py`). Every figure is computed on a held-out split of the run's data.

- condition: does the denoiser use its condition (z_P, point tokens or both, as its
  layout says)? The masked-token cross-entropy of held-out sequences at fixed noise
  levels, with each sequence's own ground-truth condition, with another model's (the rows
  shuffled) and with the null condition. The gap between
  own and shuffled, in nats per masked token, is what the condition tells the model.
- embedding: does z_P carry shape? Top-1 / top-5 retrieval among the held-out models,
  by cosine: one ground-truth draw's z_P against another draw's (is z_P stable under
  resampling?), and a predicted view's z_P against the ground-truth ones (what the
  image side keeps).
- codebooks: codes used per level by the training sequences, and the sequence lengths.
- ceiling: each held-out model's own token sequence decoded by the codebooks and
  compiled, against its ground truth: the best the generator could do with perfect
  tokens (compile rate, CD). A low ceiling caps every reconstruction.
- fidelity: DeepCAD's parameter accuracy per level (within 3 of 256 levels) with the
  VQ-VAE code alone and with each residual stage.
- real_ceiling, real_fidelity: the same two on a folder of real parts (its test split,
  e.g. cadprompt's held-out half), encoded by the run's codebooks.
- image: Chamfer distance (unsquared, normalised frame) of each view's predicted cloud,
  and of the fused clouds of all views, to the ground-truth cloud.
- guidance: best-of-k Chamfer to the given cloud (points setting) for a few guidance
  scales, on models of the split (use val to choose a scale, then evaluate on test).
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from img2cadseq.cad.errors import CADError
from img2cadseq.config import ConfigError
from img2cadseq.data.augment import BACKGROUNDS, composite
from img2cadseq.data.datasets import ImagePointDataset, load_program_features
from img2cadseq.encoding.hierarchy import ProgramFeatures
from img2cadseq.encoding.tokens import features_to_program
from img2cadseq.eval.dataset import EvalData
from img2cadseq.geometry.distance import chamfer_distance
from img2cadseq.models.diffusion import load_diffusion
from img2cadseq.models.fidelity import accuracy_by_stages
from img2cadseq.models.image2points import fuse_clouds, predict_images
from img2cadseq.pipeline.reconstructor import Reconstructor
from img2cadseq.runs.layout import RunLayout, portable_name
from img2cadseq.runs.stages import condition_rows, load_image2points, load_tokenizer, load_tokens


def _bank_path(run: Path) -> Path:
    path = RunLayout(run).condition_bank
    if not path.is_file():
        raise ConfigError(f"{path}: no condition bank (jobs/train_align.py builds it)")
    return path


def _bank(run: Path, ids: list[str]):
    """(z (n, A, D) of `ids` in order, sources (A,)) from the run's condition bank."""
    path = _bank_path(run)
    with np.load(path) as b:
        index = {m: i for i, m in enumerate(b["ids"].tolist())}
        _require_rows(path, ids, [m in index for m in ids])
        return b["z"][[index[m] for m in ids]].astype(np.float32), b["sources"].tolist()


def _require_rows(path: Path, ids: list[str], has: list[bool]) -> None:
    missing = [m for m, ok in zip(ids, has) if not ok]
    if missing:
        raise ConfigError(f"{path}: no embedding for {len(missing)} of the models (first: {missing[0]})")


@torch.no_grad()
def condition_usage(run: Path, ids: list[str], tokens: np.ndarray, noise_levels=(0.25, 0.5, 0.75, 1.0),
                    seed: int = 0, batch: int = 64, model=None) -> dict:
    """{"own", "shuffled", "null": masked-token cross-entropy (nats), "gain_over_shuffled",
    "gain_over_null", "per_level": {t/T: {...}}} (module docstring). model: a VQDiffusion
    in eval mode (a checkpoint along the training, say); default the run's export."""
    if model is None:
        model, _ = load_diffusion(RunLayout(run).diffusion_model)
    path = _bank_path(run)
    rows, has, sources = condition_rows(path, ids, model.cfg)
    _require_rows(path, ids, has.tolist())
    truth = [j for j, s in enumerate(sources) if s == "points"] or [0]
    cond = rows[:, truth[0]]
    x0 = torch.from_numpy(tokens.astype(np.int64))
    # each row takes the condition of the next row along a random cycle: never its own
    order = np.random.default_rng(seed).permutation(len(ids))
    nxt = np.empty(len(ids), np.int64)
    nxt[order] = np.roll(order, -1)
    perm = torch.from_numpy(nxt)
    T = model.cfg.num_timesteps
    per_level = {}
    for level in noise_levels:
        t_val = max(1, min(T, round(level * T)))
        g = torch.Generator().manual_seed(seed + t_val)
        sums = {"own": 0.0, "shuffled": 0.0, "null": 0.0}
        count = 0
        for a in range(0, len(ids), batch):
            x = x0[a:a + batch]
            t = torch.full((len(x),), t_val)
            x_t = model.schedule.add_noise(x, t, g)
            masked = x_t == model.mask_id
            for name, c in (("own", cond[a:a + batch]), ("shuffled", cond[perm[a:a + batch]]), ("null", None)):
                log_p = model.log_p_x0(x_t, t, c)
                nll = -log_p.gather(-1, x[..., None])[..., 0]
                sums[name] += float((nll * masked).sum())
            count += int(masked.sum())
        per_level[f"{t_val / T:.2f}"] = {k: v / max(count, 1) for k, v in sums.items()}
    mean = {k: float(np.mean([lv[k] for lv in per_level.values()])) for k in ("own", "shuffled", "null")}
    return {**mean, "gain_over_shuffled": mean["shuffled"] - mean["own"], "gain_over_null": mean["null"] - mean["own"],
            "per_level": per_level, "models": len(ids)}


def _retrieval(query: np.ndarray, keys: np.ndarray) -> dict:
    q = query / np.linalg.norm(query, axis=1, keepdims=True).clip(1e-12)
    k = keys / np.linalg.norm(keys, axis=1, keepdims=True).clip(1e-12)
    rank = (-(q @ k.T)).argsort(axis=1)
    hit = rank == np.arange(len(q))[:, None]
    return {"top1": float(hit[:, :1].any(1).mean()), "top5": float(hit[:, :5].any(1).mean()), "models": len(q)}


def embedding_retrieval(run: Path, ids: list[str]) -> dict:
    """Retrieval among `ids` by z_P (module docstring)."""
    z, sources = _bank(run, ids)
    truth = [j for j, s in enumerate(sources) if s == "points"]
    views = [j for j, s in enumerate(sources) if s != "points"]
    out = {}
    if len(truth) >= 2:
        out["truth_draw_vs_truth_draw"] = _retrieval(z[:, truth[1]], z[:, truth[0]])
    if truth and views:
        out["view0_vs_truth"] = _retrieval(z[:, views[0]], z[:, truth[0]])
        out["views_mean_vs_truth"] = _retrieval(z[:, views].mean(1), z[:, truth[0]])
    return out


def codebook_usage(run: Path) -> dict:
    """Codes used by the training sequences per level, and the sequence lengths."""
    arrays, layout = load_tokens(run)
    train = arrays["tokens"][arrays["splits"] == "train"]
    out = {"seq_len": layout.seq_len, "vocab_size": layout.vocab_size}
    offsets = layout.offsets
    sizes = {"eb": layout.eb_size, "sp": layout.sp_size, "cc": layout.cc_size}
    for level in ("eb", "sp", "cc"):
        lo = offsets[level]
        used = np.unique(train[(train >= lo) & (train < lo + sizes[level])])
        out[level] = {"codebook_size": sizes[level], "used": int(len(used)), "share_used": len(used) / sizes[level]}
    special = train < min(offsets.values())
    out["length"] = {"mean_real_tokens": float((~special).sum(1).mean()), "max_real_tokens": int((~special).sum(1).max())}
    return out


CEILING_POINTS = 10_000  # as the evaluation: at 2,000 points the sampling noise alone is as large as the differences measured (docs/codebooks.md)


def _ceiling(decoded: list, truth: list, n_points: int, features: list[dict] | None = None) -> dict:
    """Compile rate and CD of `decoded` against `truth`; with the models' `features`, also
    the floor: the same CD for each model's exact features decoded the same way (what the
    sampling and the decoder's leniency cost with nothing lost to the codes)."""
    from img2cadseq.eval.tasks import pair_metrics_limited  # OCC: loaded only where it is needed
    cds = []
    for i, (prog, true) in enumerate(zip(decoded, truth)):
        r = pair_metrics_limited(prog, true, n_points, i)
        if "metrics" in r:
            cds.append(r["metrics"]["cd"])
    out = {"models": len(truth), "compiled": len(cds) / max(len(truth), 1), "n_points": n_points,
           "mean_cd": float(np.mean(cds)) if cds else None, "median_cd": float(np.median(cds)) if cds else None}
    if features is not None:
        floor = []
        for i, (f, true) in enumerate(zip(features, truth)):
            try:
                exact = features_to_program(ProgramFeatures(*(np.asarray(f[k]) for k in
                                                              ("eb", "sp", "sp_block", "cc", "cc_loop"))), f["id"])
            except (CADError, ValueError, ZeroDivisionError):  # a part whose own features do not decode
                continue
            r = pair_metrics_limited(exact, true, n_points, i)
            if "metrics" in r:
                floor.append(r["metrics"]["cd"])
        out["floor_mean_cd"] = float(np.mean(floor)) if floor else None
    return out


def tokenizer_ceiling(run: Path, ds, ids: list[str], n_points: int = CEILING_POINTS, features=None) -> dict:
    """{"models", "compiled", "mean_cd", "median_cd"}: the held-out models' own tokens
    through the decoders (module docstring), scored like the evaluation; with the models'
    features, also the floor (`_ceiling`). ds: the run's data as an `EvalData`."""
    arrays, layout = load_tokens(run)
    index = {m: i for i, m in enumerate(arrays["ids"].tolist())}
    programs = load_tokenizer(run, seq_len=layout.seq_len).decode(arrays["tokens"][[index[m] for m in ids]],
                                                                 name_prefix="ceiling")
    by_id = {f["id"]: f for f in features or []}
    return _ceiling(programs, [ds.programs[m] for m in ids], n_points,
                    [by_id[m] for m in ids] if features is not None else None)


def real_ceiling(run: Path, features: list[dict], truth: dict, n_points: int = CEILING_POINTS) -> dict:
    """The ceiling on parts outside the run's data (features: `load_program_features` rows;
    truth: {id: program JSON}): each encoded and decoded by the run's codebooks."""
    tokenizer = load_tokenizer(run)
    decoded = tokenizer.decode(tokenizer.encode(features, pad=False), name_prefix="real")
    return _ceiling(decoded, [truth[p["id"]] for p in features], n_points, features)


def level_fidelity(run: Path, features: list[dict]) -> dict:
    """{level: DeepCAD parameter accuracy with 0..R residual stages} on `features`."""
    tokenizer = load_tokenizer(run)
    return {level: accuracy_by_stages(model, codec, tokenizer.residuals.get(level), features)
            for level, (model, codec) in tokenizer.models.items()}


@torch.no_grad()
def image_clouds(run: Path, data: Path, ids: list[str], n_views: int = 4) -> dict:
    """Chamfer of each view's predicted cloud, and of all views fused (`fuse_clouds`), to
    the ground truth; each render goes through the product's own framing. composite_ratio:
    per background, the mean over models of view 0's Chamfer as a composite photo
    (`data.augment.composite`: 25-60 % of a 448-pixel frame, off-centre, JPEG 60-90) over
    its Chamfer as the clean render."""
    i2p = load_image2points(run)
    images = ImagePointDataset(data)
    index = {m: i for i, m in enumerate(images.ids)}
    per_view, fused, unframed = [[] for _ in range(n_views)], [], 0
    composites = {bg: [] for bg in BACKGROUNDS}
    for m in ids:
        row = images.row(index[m])
        mask = np.asarray(row["view_mask"], bool)
        gt = np.asarray(row["points"], np.float32)
        clouds, framings = predict_images(i2p, [np.asarray(row["images"][v]) for v in range(n_views)])
        unframed += sum(1 for v, f in enumerate(framings) if mask[v] and i2p.cfg.framing and not f.framed)
        for v in range(n_views):
            if mask[v]:
                per_view[v].append(float(chamfer_distance(clouds[v], gt, squared=False)))
        real = [clouds[v] for v in range(n_views) if mask[v]]
        fused.append(float(chamfer_distance(fuse_clouds(i2p.cfg, real), gt, squared=False)))
        if mask[0]:  # view 0 as a photo: scaled, off-centre, on each background, JPEG
            rng = np.random.default_rng([len(fused), 7])
            for bg in BACKGROUNDS:
                photo, _ = composite(np.asarray(row["images"][0]), rng, 448, float(rng.uniform(0.25, 0.6)), bg,
                                     int(rng.integers(60, 91)))
                cloud = predict_images(i2p, [photo])[0][0]
                composites[bg].append(float(chamfer_distance(cloud, gt, squared=False)) / max(per_view[0][-1], 1e-9))
    return {"decoder": i2p.cfg.decoder, "per_view": [float(np.mean(v)) if v else None for v in per_view],
            "fused": float(np.mean(fused)), "framing_skipped": unframed,
            "composite_ratio": {bg: float(np.mean(r)) if r else None for bg, r in composites.items()},
            "models": len(ids)}


def guidance_sweep(run: Path, ds, ids: list[str], scales=(1.0, 2.0, 3.0), k: int = 4, steps: int = 20,
                   seed: int = 0) -> dict:
    """{scale: {"mean_cd", "valid_share"}}: best-of-k Chamfer to the given cloud (ds: `EvalData`)."""
    index = {m: i for i, m in enumerate(ds.images.ids)}
    clouds = [ds.item(index[m])["points"] for m in ids]
    out = {}
    for scale in scales:
        rec = Reconstructor(run, steps=steps, guidance=scale, image2points=False, snap=False, fit=False,
                            retrieved=0)
        cds, valid = [], 0
        for i, cloud in enumerate(clouds):
            best = rec.reconstruct_cloud(cloud, k, seed + i, kind="points").best
            if best is not None:
                cds.append(best.chamfer)
                valid += 1
        out[f"{scale:g}"] = {"mean_cd": float(np.mean(cds)) if cds else None, "valid_share": valid / len(clouds)}
    return out


# what each figure reads from the run folder: a figure whose input is missing is skipped
NEEDS = {"condition": lambda r: (r.diffusion_model, r.condition_bank), "embedding": lambda r: (r.condition_bank,),
         "codebooks": lambda r: (r.tokens_npz,), "ceiling": lambda r: (r.tokens_npz, r.vqvae),
         "fidelity": lambda r: (r.vqvae,), "image": lambda r: (r.latest_image2points() or r.image2points_model("lora"),),
         "guidance": lambda r: (r.diffusion_model, r.condition_bank)}


def _missing(run: Path, name: str) -> str | None:
    for path in NEEDS[name](RunLayout(run)):
        if not path.exists():
            return f"no {path.relative_to(run) if path.is_relative_to(run) else path}"
    return None


def diagnose(run: str | Path, data: str | Path | None = None, split: str = "test", max_models: int = 0,
             guidance_models: int = 40, real: str | Path | None = None, log=print) -> dict:
    """Every figure of the module docstring on `split` (at most max_models; 0: all), the
    ones whose inputs the run lacks skipped with the reason. real: a prepared folder of
    real parts (its test split) for the codebooks' figures side by side."""
    run = Path(run)
    data = Path(data) if data else run / "data"
    arrays, _ = load_tokens(run)
    wanted = ("val", "test") if split == "heldout" else (split,)
    real_programs = load_program_features(real) if real else []
    real_ids = {p["id"] for p in real_programs}
    # with a real folder beside, its parts (which a training mix may hold) are measured there only
    split_ids = [m for m, s in zip(arrays["ids"].tolist(), arrays["splits"].tolist()) if s in wanted
                 and m not in real_ids]
    if not split_ids:
        raise ConfigError(f"{run}/tokens: no {split} models")
    if max_models:  # spread over the split, as the evaluation's --max-models
        split_ids = split_ids[::max(1, len(split_ids) // max_models)][:max_models]
    ds = EvalData(data)
    on_disk = set(ds.images.ids)
    ids = [m for m in split_ids if m in on_disk]
    tok_index = {m: i for i, m in enumerate(arrays["ids"].tolist())}
    out = {"run": portable_name(run), "split": split, "models": len(ids), "skipped": {}}
    wanted_ids = set(ids)
    features = [p for p in load_program_features(data) if p["id"] in wanted_ids]
    steps = [("condition", lambda: condition_usage(run, ids, arrays["tokens"][[tok_index[m] for m in ids]])),
             ("embedding", lambda: embedding_retrieval(run, ids)),
             ("codebooks", lambda: codebook_usage(run)),
             ("ceiling", lambda: tokenizer_ceiling(run, ds, ids, features=features)),
             ("fidelity", lambda: level_fidelity(run, features)),
             ("image", lambda: image_clouds(run, data, ids))]
    if guidance_models:
        steps.append(("guidance", lambda: guidance_sweep(run, ds, ids[:guidance_models])))
    if real:
        real_ds = EvalData(real)
        real_features = [p for p in real_programs if p["split"] == "test"]
        if max_models:
            real_features = real_features[:max_models]
        out["real"] = {"data": str(real), "models": len(real_features)}
        steps += [("real_ceiling", lambda: real_ceiling(run, real_features, real_ds.programs)),
                  ("real_fidelity", lambda: level_fidelity(run, real_features))]
    for name, fn in steps:
        why = _missing(run, name.removeprefix("real_"))
        if why:
            out["skipped"][name] = why
            log(f"diagnostics: {name} skipped: {why}")
            continue
        t0 = time.time()
        out[name] = fn()
        log(f"diagnostics: {name} in {time.time() - t0:.0f} s: {out[name]}")
    return out


def _cd(c: dict) -> str:
    return "-" if c.get("mean_cd") is None else f"{100 * c['mean_cd']:.2f} (median {100 * c['median_cd']:.2f})"


def codebook_markdown(d: dict) -> list[str]:
    """The ceiling and the per-level accuracies, generated held-out and real side by side."""
    sets = [(f"{d['split']} split of the run's data" + (" (without the real folder's parts)" if d.get("real") else ""),
             "")]
    if d.get("real"):
        sets.append((f"real held-out ({d['real']['models']} models, test split of `{Path(d['real']['data']).name}`)",
                     "real_"))
    lines = ["## The tokenizer's ceiling", "",
             "Each held-out model's own tokens, decoded and compiled, against its ground truth (CD x10^2 at "
             f"{(d.get('ceiling') or d.get('real_ceiling') or {}).get('n_points', 2000):,} points; the floor: "
             "its exact features decoded the same way), and DeepCAD's parameter accuracy per level (within 3 "
             "of 256 levels of a fixed range) with the VQ-VAE code alone and with each residual stage:", "",
             "| parts | models | compile | CD x10^2 mean (median) | floor | EB | SP | CC |",
             "|---|---|---|---|---|---|---|---|"]
    for label, prefix in sets:
        c, f = d.get(prefix + "ceiling") or {}, d.get(prefix + "fidelity") or {}
        acc = [" / ".join(f"{a:.3f}" for a in f.get(lv, [])) or "-" for lv in ("eb", "sp", "cc")]
        compiled = f"{100 * c['compiled']:.1f}%" if c else "-"
        floor = f"{100 * c['floor_mean_cd']:.2f}" if c.get("floor_mean_cd") is not None else "-"
        lines.append(f"| {label} | {c.get('models', '-')} | {compiled} | {_cd(c) if c else '-'} | {floor} | "
                     + " | ".join(acc) + " |")
    lines += ["", "(accuracies: code alone / + 1 stage / ... / all stages)", ""]
    return lines


def diagnostics_markdown(d: dict) -> str:
    c, e, cb, im, gd, ce = (d.get(k, {}) for k in ("condition", "embedding", "codebooks", "image", "guidance",
                                                     "ceiling"))
    lines = [f"# Diagnostics of `{Path(d['run']).name}` ({d['split']} split, {d['models']} models)", ""]
    if d.get("skipped"):
        lines += ["Not measured (the run lacks their inputs): " +
                  ", ".join(f"{k} ({v})" for k, v in d["skipped"].items()) + ".", ""]
    if c:
        lines += ["## Does the denoiser use z_P?", "",
                  "Masked-token cross-entropy (nats per masked token), mean over noise levels "
                  f"{', '.join(c['per_level'])} of T:", "",
                  "| condition | cross-entropy |", "|---|---|",
                  f"| own z_P | {c['own']:.3f} |", f"| another model's z_P | {c['shuffled']:.3f} |",
                  f"| null | {c['null']:.3f} |", "",
                  f"Information from the condition: {c['gain_over_shuffled']:.3f} nats per masked token over a "
                  f"wrong z_P, {c['gain_over_null']:.3f} over none.", ""]
    if e:
        lines += ["## Does z_P carry shape?", "", "| query -> keys | top-1 | top-5 |", "|---|---|---|"]
        lines += [f"| {k.replace('_', ' ')} | {v['top1']:.3f} | {v['top5']:.3f} |" for k, v in e.items()]
        lines.append("")
    if cb:
        lines += ["## Codebooks and sequences", "", "| level | codes used | of |", "|---|---|---|"]
        lines += [f"| {lv} | {cb[lv]['used']} | {cb[lv]['codebook_size']} |" for lv in ("eb", "sp", "cc")]
        lines += ["", f"Sequence length {cb['seq_len']} (mean {cb['length']['mean_real_tokens']:.1f} real tokens, "
                      f"max {cb['length']['max_real_tokens']}).", ""]
    if ce or d.get("real_ceiling"):
        lines += codebook_markdown(d)
    if im:
        views = ", ".join("-" if v is None else f"{100 * v:.2f}" for v in im["per_view"])
        lines += ["## The image side", "", f"Chamfer x10^2 of the predicted cloud ({im.get('decoder', 'global')} "
                                           f"decoder) to the ground truth, per view: {views}; all views fused "
                                           f"(`fuse_clouds`): {100 * im['fused']:.2f}. Framing skipped on "
                                           f"{im.get('framing_skipped', 0)} views.", ""]
        ratios = im.get("composite_ratio") or {}
        if ratios:
            lines += ["View 0 as a composite photo (25-60 % of the frame, off-centre, JPEG 60-90): its Chamfer "
                      "over the clean render's, mean over models: " +
                      ", ".join(f"{bg} {r:.2f}" for bg, r in ratios.items() if r is not None) + ".", ""]
    if gd:
        lines += ["## Guidance scale (points setting, best of 4, 20 steps)", "",
                  "| scale | mean CD x10^2 | valid share |", "|---|---|---|"]
        for scale, v in gd.items():
            cd = "-" if v["mean_cd"] is None else f"{100 * v['mean_cd']:.2f}"
            lines.append(f"| {scale} | {cd} | {v['valid_share']:.2f} |")
        lines.append("")
    return "\n".join(lines)
