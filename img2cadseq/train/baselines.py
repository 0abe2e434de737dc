"""Train the generative baselines of the evaluation (`eval/baselines.py` says what each
is) into <run>/baselines/<name>/, each laid out as a run folder whose missing parts are
relative links into the run. Retrieval needs no training.
"""
from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np
import torch

from img2cadseq.config import ConfigError
from img2cadseq.data.datasets import ImagePointDataset
from img2cadseq.models.image2points import image_batch, image_features, prepare_image
from img2cadseq.plainfile import load_plain
from img2cadseq.runs.layout import IMAGE_FEATURES, RunLayout
from img2cadseq.runs.stages import load_image2points
from img2cadseq.train.config import apply_overrides, diffusion_profile, vqvae_profile
from img2cadseq.train.diffusion_stage import train_diffusion
from img2cadseq.train.tokens_stage import encode_tokens, evaluate_autoencoding
from img2cadseq.train.vqvae_stage import train_vqvae

TRAINED_BASELINES = ("flat_codebook", "no_bridge")


def _baseline_dir(run: Path, name: str) -> Path:
    return RunLayout(run).baseline(name).root


def _link(run: Path, folder: Path, name: str) -> None:
    """folder/name -> run/name as a relative link (so the run folder can move)."""
    target, link = run / name, folder / name
    if not target.exists():
        return
    if link.is_symlink() or link.exists():
        if link.is_symlink():
            link.unlink()
        else:
            raise ConfigError(f"{link}: exists and is not a link into {run}")
    link.symlink_to(os.path.relpath(target, folder))


@torch.no_grad()
def build_image_feature_bank(run: str | Path, data: str | Path, out: str | Path, batch: int = 32,
                             log=print) -> Path:
    """Like `align_stage.build_condition_bank`, with the ViT features of every rendered
    view of every model with tokens instead of point embeddings: out (ids, splits,
    z (n, V, C), sources ["view0", ...], condition "image_features")."""
    run = Path(run)
    i2p = load_image2points(run)
    with np.load(RunLayout(run).tokens_npz) as z:
        wanted = dict(zip(z["ids"].tolist(), z["splits"].tolist()))
    images = ImagePointDataset(data)
    rows = [i for i, m in enumerate(images.ids) if m in wanted]
    if not rows:
        raise ConfigError(f"{data}: no model with tokens has renders")
    n_views = int(images.row(rows[0])["view_mask"].shape[0])
    t0 = time.time()
    zs = []
    for a in range(0, len(rows), batch):
        views = [images.row(i) for i in rows[a:a + batch]]
        per_view = []
        for v in range(n_views):
            img = image_batch([prepare_image(i2p.cfg, np.asarray(r["images"][v]))[0] for r in views], "cpu")
            per_view.append(image_features(i2p, img))
        feats = torch.stack(per_view, 1)  # (b, V, C)
        # a model without some view repeats its first real one there
        for k, r in enumerate(views):
            mask = np.asarray(r["view_mask"], bool)
            if mask.any() and not mask.all():
                feats[k, ~torch.from_numpy(mask)] = feats[k, int(np.flatnonzero(mask)[0])]
        zs.append(feats)
    ids = [images.ids[i] for i in rows]
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez(out, ids=np.array(ids), splits=np.array([wanted[m] for m in ids]),
             z=torch.cat(zs).numpy().astype(np.float32), sources=np.array([f"view{v}" for v in range(n_views)]),
             condition=np.array(IMAGE_FEATURES))
    log(f"image-feature bank: {len(ids)} models x {n_views} views in {time.time() - t0:.0f} s -> {out}")
    return out


def train_no_bridge(run: Path, data: Path, profile: str, max_steps, schedule: dict, log=print) -> dict:
    folder = _baseline_dir(run, "no_bridge")
    folder.mkdir(parents=True, exist_ok=True)
    for name in ("tokens", "vqvae"):
        _link(run, folder, name)
    build_image_feature_bank(run, data, folder / "align" / "condition_bank.npz", log=log)
    # its bank holds one image feature per view and no cloud: the one-vector layout
    return _train_diffusion(folder, data, profile, max_steps, schedule, log, model={"cond_layout": "z"})


def train_flat_codebook(run: Path, data: Path, profile: str, max_steps, schedule: dict, log=print) -> dict:
    folder = _baseline_dir(run, "flat_codebook")
    folder.mkdir(parents=True, exist_ok=True)
    for name in ("align", "image2points", "image2points_base"):
        _link(run, folder, name)
    train_vqvae([apply_overrides(vqvae_profile(profile, level), {"run": str(folder), "data": str(data),
                                                                 "encoding": "flat", **_steps(max_steps, "vqvae")})
                 for level in ("eb", "sp", "cc")], log)
    evaluate_autoencoding(folder, data, log)
    # the same programs as the full model: its length cap, if it had one
    full_layout = json.loads((run / "tokens" / "layout.json").read_text())
    encode_tokens(folder, data, log, max_len=full_layout.get("max_len", 0))
    # and the full model's condition, whatever the profile's (an ablation of the codebooks only)
    full = RunLayout(run).diffusion_model
    layout = load_plain(full)["config"].get("cond_layout", "z") if full.is_file() else "z"
    return _train_diffusion(folder, data, profile, max_steps, schedule, log, model={"cond_layout": layout})


def _train_diffusion(folder: Path, data: Path, profile: str, max_steps, schedule: dict, log,
                     model: dict | None = None) -> dict:
    """The baseline's diffusion model: the profile's, the step cap and the full model's
    schedule fields (model: fields of the profile's model replaced)."""
    sched = {**schedule, **_steps(max_steps, "diffusion").get("schedule", {})}
    overrides = {"run": str(folder), "data": str(data), "condition": "points", "schedule": sched}
    return train_diffusion(apply_overrides(diffusion_profile(profile), {**overrides, "model": model or {}}), log)


def _steps(max_steps, stage: str) -> dict:
    cap = max_steps.get(stage) if isinstance(max_steps, dict) else max_steps
    return {"schedule": {"max_steps": cap}} if cap else {}


def train_baselines(run: str | Path, data: str | Path, profile: str = "cpu", max_steps: int | dict | None = None,
                    names=TRAINED_BASELINES, log=print, diffusion_schedule: dict | None = None) -> dict:
    """Train the generative baselines into <run>/baselines/ (retrieval needs no training).
    max_steps caps every stage's optimiser steps (None: the profile's), or is a mapping
    {"vqvae": n, "diffusion": m} per stage (a stage left out keeps the profile's), so that
    a baseline gets the same budget as the full model's stages; diffusion_schedule holds
    other schedule fields the full model's diffusion stage was given (its batch_size)."""
    run, data = Path(run).resolve(), Path(data).resolve()
    for need in ("tokens/tokens.npz", "align/condition_bank.npz", "vqvae"):
        if not (run / need).exists():
            raise ConfigError(f"{run}: no {need} (train the full model first: jobs/run_all.py)")
    trainers = {"flat_codebook": train_flat_codebook, "no_bridge": train_no_bridge}
    results = {}
    for name in names:
        if name not in trainers:
            raise ConfigError(f"unknown trained baseline {name!r}; known: {', '.join(trainers)}")
        log(f"baseline {name}: training into {_baseline_dir(run, name)}")
        results[name] = trainers[name](run, data, profile, max_steps, diffusion_schedule or {}, log)
    return results
