"""The prepare job's outputs over all its shards: `manifest.json` (counts, failures by
reason, splits, the shards, timings, config, package versions) and `errors.parquet` (one
row per failed model; a shard that did not finish counts each of its models).
"""
from __future__ import annotations

import dataclasses
import json
import sys
from collections import Counter
from datetime import datetime, timezone
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

from img2cadseq.config import PrepareConfig, to_dict
from img2cadseq.data import splits as split_lib
from img2cadseq.data.shard_work import marker_path, write_json
from img2cadseq.data.shards import error_row, errors_to_table, write_atomically

MANIFEST_FILE, ERRORS_FILE = "manifest.json", "errors.parquet"


def package_versions() -> dict:
    out = {"python": sys.version.split()[0]}
    for name in ("img2cadseq", "ray", "torch", "cadquery", "cadquery-ocp", "vtk", "numpy", "pyarrow", "scipy",
                 "trimesh", "pillow"):
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = None
    return out


def write_manifest(cfg: PrepareConfig, plan: dict, out: Path, seconds: float, resumed: int) -> dict:
    markers = []
    for k in range(len(plan["shards"])):
        path = marker_path(out, k)
        if path.is_file():
            markers.append(json.loads(path.read_text()))
        else:  # the job stopped before this shard finished (e.g. a worker died)
            markers.append({"shard": k, "file": None, "ids": [], "splits": [], "has_program": [],
                            "timing_ms": {}, "seconds": 0,
                            "errors": [error_row(i, "ShardNotFinished", f"shard {k} did not finish; rerun to resume")
                                       for i in plan["shards"][k]]})
    errors = [e for m in markers for e in m["errors"]]
    write_atomically(errors_to_table(errors), out / ERRORS_FILE)
    timing = Counter()
    for m in markers:
        timing.update(m["timing_ms"])
    records = sum(len(m["ids"]) for m in markers)
    by_split = Counter(s for m in markers for s in m["splits"])
    manifest = {
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "source": cfg.source, "input": cfg.input,
        "generator": cfg.synth_generator if cfg.source == "synth" else None,
        "families": list(cfg.synth_families) if cfg.source == "synth" and cfg.synth_families else None,
        "counts": {"models": plan["n_items"], "records": records, "failed": len(errors),
                   "by_split": {s: by_split.get(s, 0) for s in split_lib.SPLITS},
                   "shards": len(plan["shards"]), "shards_resumed": resumed},
        "failures_by_reason": dict(Counter(e["error_type"] for e in errors).most_common()),
        "errors_table": ERRORS_FILE,
        "splits": plan["splits"],
        "curation": plan["curation"] and {k: v for k, v in plan["curation"].items() if k not in ("ids", "faces")},
        "shards": [{"file": m["file"], "rows": len(m["ids"]), "ids": m["ids"], "splits": m["splits"],
                    "has_program": m["has_program"]} for m in markers if m["file"]],
        "timing_ms_total": {k: round(v, 1) for k, v in timing.items()},
        "seconds_this_run": round(seconds, 2),
        "config": to_dict(cfg),
        "record_config": dataclasses.asdict(cfg.record),
        "versions": package_versions(),
    }
    write_json(out / MANIFEST_FILE, manifest)
    return manifest
