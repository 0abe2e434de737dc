"""Real meshes as scans through the reconstructor, part by part (`jobs/eval_scans.py`).

Each mesh is read as `reconstruct SCAN.stl` reads it (`geometry.scan.load_scan`: cleaned,
Poisson-disk sampled, its units mm), its candidates are sampled, snapped and ranked as the
product does, and the best is recorded twice: as ranked ("full") and after the K best
were fitted to the scan's cloud and ranked again ("full_fit"). A part counts as valid when
its best candidate is a valid solid that writes a STEP file which reads back valid.

Scoring follows the evaluation's convention (`eval.metrics`): the predicted solid and the
ground-truth mesh are each normalised by their own bounding box (centred, largest
half-extent 0.75) and compared by the unsquared Chamfer distance over 10,000 surface
points each. The ground truth is the mesh itself, not a program: the scan is all a user
has.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import trimesh

from img2cadseq.config import ConfigError
from img2cadseq.data.splits import NAMED_SPLITS
from img2cadseq.eval import metrics as M
from img2cadseq.eval.intervals import bootstrap_mean_ci, paired_difference, wilson_interval
from img2cadseq.geometry.scan import load_scan
from img2cadseq.reasons import kind_of

METHODS = ("full", "full_fit")


def heldout_meshes(folder: Path, split: str = "cadprompt") -> list[Path]:
    """The test half of a named split (default the cadprompt one) that has a mesh in folder."""
    if split not in NAMED_SPLITS:
        raise ConfigError(f"unknown split {split!r}; known: {', '.join(NAMED_SPLITS)}")
    ids = json.loads(NAMED_SPLITS[split].read_text())["test"]
    return [folder / f"{i}.stl" for i in ids if (folder / f"{i}.stl").is_file()]


def mesh_points(path: Path, n: int, seed: int) -> np.ndarray:
    """(n, 3) area-uniform points of a mesh, normalised as `metrics.labelled_surface_points` does."""
    mesh = trimesh.load(path, force="mesh")
    pts, _ = trimesh.sample.sample_surface(mesh, n, seed=seed)
    lo, hi = pts.min(0), pts.max(0)
    return (pts - 0.5 * (lo + hi)) * (0.75 / (0.5 * float((hi - lo).max())))


def _score(cand, truth: np.ndarray, seed: int, tmp: Path) -> dict:
    """valid (a STEP written and read back valid) and the CD of the best candidate."""
    from img2cadseq.cad import kernel  # OCC: loaded only where it is needed
    if cand is None:
        return {"valid": False}
    shape = cand.solid()
    step = tmp / "best.step"
    kernel.export_step(shape, step)
    if not kernel.solid_info(kernel.read_step(step)).valid:
        return {"valid": False, "reason": "the STEP file does not read back valid"}
    pred = M.labelled_surface_points(shape, M.IMAGE_POINTS, seed).points
    return {"valid": True, "cd": float(M.chamfer_distance(pred, truth, squared=False)), "faces": cand.faces}


def reconstruct_scan(rec, path: Path, k: int, fit: int, seed: int, tmp: Path) -> dict:
    """One mesh -> {"id", "scan" (its summary), "full": {...}, "full_fit": {...}, seconds}."""
    row = {"id": path.stem}
    t0 = time.perf_counter()
    try:
        scan = load_scan(path, seed=seed)
    except ConfigError as e:
        return {**row, "error": str(e)}
    row["scan"] = scan.summary()
    result = rec.reconstruct_points(scan.points * scan.mm_per_unit, k, seed)
    truth = mesh_points(path, M.IMAGE_POINTS, seed)
    reasons = sorted({kind_of(c.reason) for c in result.candidates if not c.valid})
    row["full"] = {**_score(result.best, truth, seed, tmp), "valid_candidates": sum(c.valid for c in result.candidates),
                   "reasons": reasons}
    row["sample_s"] = round(time.perf_counter() - t0, 3)
    t1 = time.perf_counter()
    snap = rec.sampler.snap_settings(mm_per_unit=1.0 / result.scale)
    ranked = rec.sampler.fit_ranked(result.candidates, result.coarse_points, seed, k=fit,
                                    mm_per_unit=snap.mm_per_unit if snap else None)
    result.candidates = ranked
    best = result.best
    row["full_fit"] = {**_score(best, truth, seed, tmp), "fitted": bool(best is not None and best.fit
                                                                        and best.fit["applied"]),
                       "fits": [c.fit for c in ranked if c.fit is not None]}
    row["fit_s"] = round(time.perf_counter() - t1, 3)
    row["seconds"] = round(time.perf_counter() - t0, 3)
    return row


def summarise(rows: list[dict]) -> dict:
    """Valid rate (Wilson interval), mean CD (bootstrap interval) per method, and the
    paired fit - no fit difference."""
    out = {"parts": len(rows), "unreadable": sum("error" in r for r in rows)}
    scored = [r for r in rows if "error" not in r]
    for m in METHODS:
        valid = [r for r in scored if r[m]["valid"]]
        cds = [r[m]["cd"] for r in valid]
        out[m] = {"valid": len(valid), "valid_rate": len(valid) / len(rows) if rows else None,
                  "valid_ci": wilson_interval(len(valid), len(rows)),
                  "cd": float(np.mean(cds)) if cds else None, "cd_median": float(np.median(cds)) if cds else None,
                  "cd_ci": bootstrap_mean_ci(cds)}
    per = {m: {r["id"]: r[m]["cd"] for r in scored if r[m]["valid"]} for m in METHODS}
    out["fit_minus_full"] = paired_difference(per["full_fit"], per["full"])
    both = sorted(set(per["full"]) & set(per["full_fit"]))
    out["fit_ratio"] = (float(np.mean([per["full_fit"][i] for i in both])) /
                        float(np.mean([per["full"][i] for i in both]))) if both else None
    out["fit_seconds_mean"] = float(np.mean([r["fit_s"] for r in scored])) if scored else None
    out["fit_seconds_max"] = float(np.max([r["fit_s"] for r in scored])) if scored else None
    return out


def per_part_table(rows: list[dict]) -> str:
    """Markdown: one row per part, CD x10^2 without and with the fit."""
    scale = M.PAPER_SCALE["cd"]

    def cell(r):
        return f"{r['cd'] * scale:.2f}" if r.get("valid") else "no valid STEP"
    lines = ["| part | triangles | valid candidates | CD x10^2 | CD x10^2 + fit | fit kept | seconds |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['id']} | unreadable: {r['error']} | | | | | |")
            continue
        lines.append(f"| {r['id']} | {r['scan']['triangles']} | {r['full']['valid_candidates']} | {cell(r['full'])} "
                     f"| {cell(r['full_fit'])} | {'yes' if r['full_fit'].get('fitted') else 'no'} | {r['seconds']:.1f} |")
    return "\n".join(lines)
