"""The prepare job's plan (`plan.json`): the items of a source, their splits and their
shards, fixed on the first run; a rerun with another config is refused. And what a rerun
finds: the shards still to build, and what a stopped run left of them.
"""
from __future__ import annotations

import json
from pathlib import Path

from img2cadseq.config import ConfigError, PrepareConfig, to_dict
from img2cadseq.data import splits as split_lib
from img2cadseq.data.curate import curate_cad220k
from img2cadseq.data.shard_work import SHARD_DIR, marker_path, shard_stem, write_json
from img2cadseq.data.shards import temporary_leftovers
from img2cadseq.data.sources import SPLIT_FILE_NAME, list_items

PLAN_FILE = "plan.json"


def _fingerprint(cfg: PrepareConfig) -> dict:
    """What decides the content of the shards (resources do not)."""
    d = to_dict(cfg)
    d.pop("resources")
    d.pop("output")
    if d["synth_generator"] == "families":  # plans made before the option existed lack it
        d.pop("synth_generator")
    if not d["synth_families"]:
        d.pop("synth_families")
    if d["input"]:
        d["input"] = str(Path(d["input"]).resolve())
    return d


def _split_file(cfg: PrepareConfig) -> Path | None:
    if cfg.split_file:
        path = split_lib.NAMED_SPLITS.get(cfg.split_file, Path(cfg.split_file))
        if not path.is_file():
            raise ConfigError(f"{path}: no such split file")
        return path
    if cfg.input and (Path(cfg.input) / SPLIT_FILE_NAME).is_file():
        return Path(cfg.input) / SPLIT_FILE_NAME
    return None


def make_plan(cfg: PrepareConfig, out: Path) -> dict:
    items = list_items(cfg.source, cfg.input, cfg.synth_n, cfg.synth_seed, None if cfg.curate else cfg.limit,
                       cfg.synth_generator, cfg.synth_families)
    curation = None
    if cfg.curate:
        if cfg.source != "abc":
            raise ConfigError("--curate applies to --source abc only")
        curation = curate_cad220k(items, cfg.curation, cfg.resources, out)
        items = curation.pop("items")
        if cfg.limit is not None:
            items = items[:cfg.limit]
    split_path = _split_file(cfg)
    official = split_lib.load_official_split(split_path) if split_path else None
    split_summary = split_lib.assign_splits(items, official)
    split_summary["official_file"] = str(split_path) if split_path else None
    size = max(1, cfg.shard_size)
    shards = [items[i:i + size] for i in range(0, len(items), size)]
    plan = {"fingerprint": _fingerprint(cfg), "n_items": len(items), "splits": split_summary,
            "curation": curation, "shards": shards}
    write_json(out / PLAN_FILE, plan)
    return plan


def load_plan(cfg: PrepareConfig, out: Path) -> dict | None:
    path = out / PLAN_FILE
    if not path.is_file():
        return None
    plan = json.loads(path.read_text())
    mine = _fingerprint(cfg)
    if plan["fingerprint"] != mine:
        keys = sorted(k for k in mine if mine[k] != plan["fingerprint"].get(k))
        raise ConfigError(f"{out} was prepared with another config (differs in: {', '.join(keys)}); "
                          "use a new --output folder or delete this one")
    return plan


def pending_shards(plan: dict, out: Path) -> list[int]:
    return [k for k in range(len(plan["shards"])) if not marker_path(out, k).is_file()]


def remove_leftovers(pending: list[int], out: Path) -> int:
    """Delete what a stopped run left of the pending shards: the `.tmp` files of writers
    killed mid-write, and a shard file whose marker was never written (complete, but not
    counted: the shard is built again); returns the count."""
    folder, removed = out / SHARD_DIR, 0
    for k in pending:
        stale = [folder / f"{shard_stem(k)}.parquet"]
        for name in (f"{shard_stem(k)}.parquet", marker_path(out, k).name):
            stale += temporary_leftovers(folder, name) + sorted(folder.glob(f"{name}.tmp*"))  # .tmp*: older names
        for path in stale:
            if path.is_file():
                path.unlink()
                removed += 1
    return removed
