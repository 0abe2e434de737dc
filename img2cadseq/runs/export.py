"""Export a trained run's inference files into a folder that ships: weights and
metadata only (`runs.layout.SHIPPED_FILES`, and the retrieval library when the run has one),
no optimiser state, no Ray checkpoints, no data.

Every model file is loaded with weights_only=True and written again holding only its
exported keys, so what ships is plain data whatever the run folder held. The evaluation
report (eval/: report.md, metrics.json, grid.png; change.md, the comparison with the model it
replaces; latency.json; settings evaluated apart in eval_points/ and eval_unconditional/, the
latter with the protocol's ceiling, benchmarks/cov_ceiling.py), the real held-out half's
report (eval_cadprompt/) and its meshes as scans (eval_scans/), the diagnostics
(jobs/diagnose.py) and the real parts' table (jobs/eval_real_parts.py) come along when the
run has them, and
MANIFEST.json lists each file's size and sha256.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

import torch

from img2cadseq.config import ConfigError
from img2cadseq.plainfile import load_plain
from img2cadseq.runs.layout import SHIPPED_FILES, portable_name, portable_paths

# the keys each export may hold (anything else, an optimiser's state for one, stays behind)
# (residual: a VQ-VAE's residual codebooks, part of its tokenizer's vocabulary)
EXPORT_KEYS = {"kind", "config", "codec", "state_dict", "metrics", "condition", "layout", "point_config",
               "sequence_config", "lora", "model", "extra", "residual"}
# what the model uses when the run has it: the training parts the product's retrieved
# candidates come from (a plain npz of ids, embeddings and programs: `runs.retrieval`)
OPTIONAL_FILES = ("align/retrieval.npz",)
# per_model.json: a later evaluation on the same held-out models compares with the shipped
# model model by model (jobs/compare_reports.py)
REPORT_FILES = ("eval/report.md", "eval/metrics.json", "eval/per_model.json", "eval/grid.png", "eval/distributions.png",
                "eval/change.md", "eval/latency.json",
                "eval_unconditional/report.md", "eval_unconditional/metrics.json", "eval_unconditional/ceiling.json",
                "eval_unconditional/distributions.png",
                "eval_points/report.md", "eval_points/metrics.json", "eval_points/per_model.json",
                "eval_points/distributions.png",
                "eval_cadprompt/report.md", "eval_cadprompt/metrics.json", "eval_cadprompt/per_model.json",
                "eval_cadprompt/grid.png",
                "eval_cadprompt/parts.md", "eval_cadprompt/change.md",
                "eval_scans/scans.md", "eval_scans/scans.json",
                "diagnostics/diagnostics.md", "diagnostics/diagnostics.json", "diagnostics_flat/diagnostics.md",
                "eval_real_parts/real_parts.md", "eval_real_parts/metrics.json")


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def export_run(run: str | Path, out: str | Path, extra: dict | None = None) -> dict:
    """Copy `run`'s inference files (and its evaluation report) into `out`; returns the manifest."""
    run, out = Path(run), Path(out)
    missing = [name for name in SHIPPED_FILES if not (run / name).is_file()]
    if missing:
        raise ConfigError(f"{run}: not a fully trained run (missing {', '.join(missing)})")
    # built beside `out` and swapped in at the end: an export killed midway (or a full disk)
    # leaves the previous one whole, never a folder that looks complete and is not
    tmp = out.with_name(f".{out.name}.tmp{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        manifest = _write_export(run, tmp, extra)
        old = out.with_name(f".{out.name}.old{os.getpid()}")
        if out.exists():
            os.replace(out, old)
        os.replace(tmp, out)
        shutil.rmtree(old, ignore_errors=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return manifest


def _write_export(run: Path, out: Path, extra: dict | None) -> dict:
    files = {}
    for name in SHIPPED_FILES + tuple(n for n in OPTIONAL_FILES + REPORT_FILES if (run / n).is_file()):
        src, dst = run / name, out / name
        dst.parent.mkdir(parents=True, exist_ok=True)
        if name.endswith(".pt"):
            state = load_plain(src)
            # weights as trained; the metadata without this machine's paths
            torch.save({k: v if k == "state_dict" else portable_paths(v, run) for k, v in state.items()
                        if k in EXPORT_KEYS}, dst)
        elif name in SHIPPED_FILES and name.endswith(".json"):
            # metadata too (tokens/layout.json names the data it was encoded from)
            dst.write_text(json.dumps(portable_paths(json.loads(src.read_text()), run), indent=1))
        else:
            shutil.copyfile(src, dst)
        files[name] = {"bytes": dst.stat().st_size, "sha256": _sha256(dst)}
    manifest = {"source_run": portable_name(run), "files": files,
                "total_bytes": sum(f["bytes"] for f in files.values()), **(extra or {})}
    (out / "MANIFEST.json").write_text(json.dumps(manifest, indent=1))
    return manifest
