"""One prepared folder made of several (`img2cadseq data merge A B -o OUT`): a training mix
of generated and real parts.

Every model keeps the split its own folder gave it, so a held-out real part (the test
half of a split file) stays held out in the mix. The shards are hard-linked into OUT
(copied across file systems); the folders must have been prepared with the same record
settings (points, views, image size...), and a model id may appear in one of them only.
"""
from __future__ import annotations

import json
import os
import shutil
from collections import Counter
from datetime import datetime, timezone
from pathlib import Path

from img2cadseq.config import ConfigError
from img2cadseq.data.splits import SPLITS

MANIFEST = "manifest.json"


def _manifest(folder: Path) -> dict:
    path = folder / MANIFEST
    if not path.is_file():
        raise ConfigError(f"{folder}: no {MANIFEST} (not a prepared data folder)")
    try:
        return json.loads(path.read_text())
    except ValueError as e:
        raise ConfigError(f"{path}: not readable ({e})") from None


def _link(src: Path, dst: Path) -> None:
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def merge_prepared(inputs: list[str | Path], output: str | Path) -> dict:
    """Write OUT/manifest.json and OUT/shards/ from the prepared folders `inputs`; returns
    the manifest."""
    folders = [Path(p) for p in inputs]
    if len(folders) < 2:
        raise ConfigError("data merge needs at least two prepared folders")
    out = Path(output)
    if (out / MANIFEST).exists():
        raise ConfigError(f"{out}: already holds a prepared dataset; merge into a new folder")
    manifests = [_manifest(f) for f in folders]
    record = manifests[0]["record_config"]
    for folder, m in zip(folders[1:], manifests[1:]):
        differ = sorted(k for k in set(record) | set(m["record_config"]) if record.get(k) != m["record_config"].get(k))
        if differ:
            raise ConfigError(f"{folder}: prepared with other record settings than {folders[0]} "
                              f"({', '.join(differ)}); prepare them alike")
    seen: dict[str, Path] = {}
    for folder, m in zip(folders, manifests):
        for shard in m["shards"]:
            for model_id in shard["ids"]:
                if model_id in seen:
                    raise ConfigError(f"model {model_id!r} is in both {seen[model_id]} and {folder}")
                seen[model_id] = folder
    (out / "shards").mkdir(parents=True, exist_ok=True)
    shards, failures, by_split, ids = [], Counter(), Counter(), {s: [] for s in SPLITS}
    for folder, m in zip(folders, manifests):
        failures.update(m.get("failures_by_reason", {}))
        for shard in m["shards"]:
            name = f"shards/shard-{len(shards):05d}.parquet"
            _link(folder / shard["file"], out / name)
            shards.append({**shard, "file": name})
            for model_id, split in zip(shard["ids"], shard["splits"]):
                by_split[split] += 1
                ids.setdefault(split, []).append(model_id)
    records = sum(s["rows"] for s in shards)
    manifest = {
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "source": "merge",
        "input": None,
        "inputs": [{"folder": str(f.resolve()), "source": m.get("source"), "counts": m.get("counts")}
                   for f, m in zip(folders, manifests)],
        "counts": {"models": records + sum(failures.values()), "records": records, "failed": sum(failures.values()),
                   "by_split": {s: by_split.get(s, 0) for s in SPLITS}, "shards": len(shards), "shards_resumed": 0},
        "failures_by_reason": dict(failures),
        "errors_table": None,
        "splits": {"method": "merged", "counts": {s: by_split.get(s, 0) for s in SPLITS},
                   "ids": {s: sorted(v) for s, v in ids.items()}},
        "curation": None,
        "shards": shards,
        "record_config": record,
        "versions": manifests[0].get("versions", {}),
        "config": {"merged": [str(f.resolve()) for f in folders]},
    }
    (out / MANIFEST).write_text(json.dumps(manifest, indent=1))
    return manifest
