"""The objective of a sweep trial: the point-conditioned Chamfer of a small held-out set,
run through the whole chain (UA-DGCNN embedding -> diffusion sampler -> decode -> compile
-> rank), the same for every trial (same clouds, same seeds)."""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from img2cadseq.config import ConfigError
from img2cadseq.eval.dataset import EvalData


def heldout_set(data: str | Path, wanted: str, n: int) -> tuple[str, list[str], list[np.ndarray]]:
    """(split, ids, ground-truth clouds (N, 3) float32) of the first `n` models of the
    held-out split: `wanted` when it holds at least 2 models with a program, else test, val,
    then train (a tiny dataset may hold out almost nothing)."""
    ds = EvalData(data)
    split = next((s for s in dict.fromkeys((wanted, "test", "val", "train")) if len(ds.rows(s)) >= 2), None)
    if split is None:
        raise ConfigError(f"{data}: fewer than 2 models with a program in every split; a sweep needs a held-out set")
    rows = ds.rows(split)[:n]
    return split, [ds.images.ids[r] for r in rows], [np.asarray(ds.images.row(r)["points"], np.float32) for r in rows]


def heldout_chamfer(reconstructor, clouds: list[np.ndarray], candidates: int, invalid_chamfer: float,
                    seed: int = 0, seeds: int = 1) -> dict:
    """{"chamfer": mean over the clouds (and `seeds` independent draws of candidates each)
    of the best valid candidate's Chamfer to its cloud, where a draw with no valid candidate
    counts as invalid_chamfer; "valid_rate" (the share of draws with a valid candidate),
    "chamfer_valid" (the mean over those), "heldout_models", "seconds_per_model"}."""
    t0 = time.time()
    cds, valid = [], []
    for i, cloud in enumerate(clouds):
        for j in range(seeds):
            best = reconstructor.reconstruct_points(cloud, candidates, seed + 1000 * j + i).best
            if best is not None:
                valid.append(best.chamfer)
            cds.append(best.chamfer if best is not None else invalid_chamfer)
    n = max(1, len(cds))
    return {"chamfer": float(np.mean(cds)), "valid_rate": len(valid) / n,
            "chamfer_valid": float(np.mean(valid)) if valid else None, "heldout_models": len(clouds),
            "seconds_per_model": (time.time() - t0) / max(1, len(clouds))}
