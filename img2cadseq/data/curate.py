"""CAD-220K curation: ABC STEP files binned by face count, downsampled per tier.

The paper's tiers are 1-10, 11-50, 51-100 and >100 faces with 40K / 120K / 30K / 30K
models. For a folder of another size the targets are scaled to `total` (default: all
the models that read, capped at 220K) in the same proportions, rounded so they add up
to `total`; a tier with fewer models than its target gives all it has (the shortfall
is reported, not moved to other tiers). Within a tier the models are chosen by a
seeded hash of their id, so the choice is deterministic and stable when the folder grows.
Face counting runs as Ray Data tasks (every STEP file is read, and ABC has a million).
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from img2cadseq.cad.errors import CADError
from img2cadseq.config import CurationConfig, DataResources

CURATION_FILE = "curation.json"


def tier_names(edges: tuple) -> list[str]:
    names, lo = [], 1
    for hi in edges:
        names.append(f"{lo}-{hi}")
        lo = hi + 1
    return names + [f">{edges[-1]}"]


def tier_of(faces: int, edges: tuple) -> int:
    return int(np.searchsorted(np.asarray(edges), faces, side="left"))


def scaled_targets(targets: tuple, total: int) -> list[int]:
    """Targets in the same proportions, adding up to `total` (largest remainder)."""
    raw = np.asarray(targets, float) * total / float(sum(targets))
    out = np.floor(raw).astype(int)
    for i in np.argsort(-(raw - out), kind="stable")[: total - out.sum()]:
        out[i] += 1
    return out.tolist()


def count_faces_batch(batch: dict) -> dict:
    """Ray Data map: STEP path -> face count, or -1 and the reason."""
    from img2cadseq.cad import kernel  # OCC: loaded only where it is needed
    faces, errors = [], []
    for path in batch["path"]:
        try:
            faces.append(kernel.face_count(kernel.read_step(str(path))))
            errors.append("")
        except CADError as e:
            faces.append(-1)
            errors.append(f"{type(e).__name__}: {e}")
        except Exception as e:  # OCC failing on a broken file must not end the scan
            faces.append(-1)
            errors.append(f"internal:{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}")
    return {"id": batch["id"], "faces": np.asarray(faces, np.int64), "error": errors}


def count_faces(items: list[dict], resources: DataResources) -> dict[str, tuple[int, str]]:
    import ray  # Ray: loaded only where it is needed
    ds = ray.data.from_items([{"id": i["id"], "path": i["path"]} for i in items])
    ds = ds.map_batches(count_faces_batch, batch_size=8, num_cpus=resources.cpus_per_worker)
    return {r["id"]: (int(r["faces"]), r["error"]) for r in ds.iter_rows()}


def select_tiers(faces: dict[str, int], cfg: CurationConfig) -> dict:
    """The chosen ids per tier and the figures of the choice."""
    names = tier_names(tuple(cfg.tier_edges))
    if len(cfg.tier_targets) != len(names):
        raise ValueError(f"{len(names)} tiers need {len(names)} targets, got {len(cfg.tier_targets)}")
    total = cfg.total if cfg.total is not None else min(sum(cfg.tier_targets), len(faces))
    targets = scaled_targets(tuple(cfg.tier_targets), total)
    members: list[list[str]] = [[] for _ in names]
    for model_id, n in faces.items():
        members[tier_of(n, tuple(cfg.tier_edges))].append(model_id)

    def key(model_id: str) -> str:
        return hashlib.sha1(f"{cfg.seed}:{model_id}".encode()).hexdigest()

    chosen = [sorted(ids, key=key)[:target] for ids, target in zip(members, targets)]
    return {"tiers": [{"tier": name, "available": len(ids), "target": target, "chosen": len(pick),
                       "shortfall": target - len(pick)}
                      for name, ids, target, pick in zip(names, members, targets, chosen)],
            "total_target": total, "chosen": sum(len(c) for c in chosen),
            "ids": {name: sorted(pick) for name, pick in zip(names, chosen)}}


def curate_cad220k(items: list[dict], cfg: CurationConfig, resources: DataResources, out: Path) -> dict:
    """Count faces (on Ray), select the tiers, write curation.json; returns the summary
    with "items": the chosen items (sorted by id), each with its "tier"."""
    counted = count_faces(items, resources)
    faces = {i: n for i, (n, err) in counted.items() if not err}
    unreadable = {i: err for i, (n, err) in counted.items() if err}
    summary = select_tiers(faces, cfg)
    summary.update({"scanned": len(items), "unreadable": unreadable, "faces": faces, "config": {
        "tier_edges": list(cfg.tier_edges), "tier_targets": list(cfg.tier_targets), "total": cfg.total,
        "seed": cfg.seed}})
    (out / CURATION_FILE).write_text(json.dumps(summary, indent=1))
    tier = {model_id: name for name, ids in summary["ids"].items() for model_id in ids}
    chosen = [dict(item, tier=tier[item["id"]]) for item in items if item["id"] in tier]
    return dict(summary, items=sorted(chosen, key=lambda i: i["id"]))
