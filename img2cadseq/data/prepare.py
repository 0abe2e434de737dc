"""The prepare job: items -> records in parquet shards, on Ray Data.

Output folder:

    plan.json              the items, their splits and their shard (fixed on the first run)
    shards/shard-00000.parquet       records (see data/shards.py)
    shards/shard-00000.done.json     written last: ids built, errors, timings
    errors.parquet         one row per failed model: id, source, path, error_type, reason
    manifest.json          counts, failures by reason, splits, config, package versions
    curation.json          (abc with curate) the CAD-220K tiers and the chosen ids

Each Ray Data row is one shard; a pool of `ShardBuilder` actors (persistent processes,
so OpenCascade never runs in a forked child) builds its records and writes the shard.
`resources.executor = "actors"` feeds the same actors with plain Ray calls instead,
which skips Ray Data's fixed start-up (see the README for the measured difference).
A model that fails becomes an error row and the shard goes on. A shard counts as
finished when its `.done.json` exists, so a rerun on the same folder skips finished
shards and builds the rest.
"""
from __future__ import annotations

import contextlib
import dataclasses
import json
import sys
import time
import warnings
from collections import Counter
from datetime import datetime, timezone
from pathlib import Path

from ..config import ConfigError, PrepareConfig, RecordConfig, from_dict, to_dict
from . import splits as split_lib
from .shards import error_row, errors_to_table, write_atomically, write_shard
from .sources import SPLIT_FILE_NAME, list_items

PLAN_FILE, MANIFEST_FILE, ERRORS_FILE = "plan.json", "manifest.json", "errors.parquet"
SHARD_DIR = "shards"
SHARD_RETRIES = 2  # reruns of a shard whose worker died, before it is left for a rerun


def shard_stem(k: int) -> str:
    return f"shard-{k:05d}"


def marker_path(out: Path, k: int) -> Path:
    """The `.done.json` of shard k: written last, so its presence means the shard is finished."""
    return out / SHARD_DIR / f"{shard_stem(k)}.done.json"


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# --- the per-shard work (runs in Ray actors, or in any process) ----------------------

def build_shard(k: int, items: list[dict], cfg: RecordConfig, out: Path, renderer=None) -> dict:
    """Build and write shard k; returns (and writes) its done marker."""
    from .records import try_build_record  # OpenCascade: only where records are built, not in the driver
    t0 = time.perf_counter()
    rows, errors, timing = [], [], Counter()
    for item in items:
        record, error = try_build_record(item, cfg, renderer)
        if record is None:
            errors.append(error)
            continue
        rows.append(record)
        timing.update({key[2:]: value for key, value in record.items() if key.startswith("t_")})
    file = None
    if rows:
        file = f"{SHARD_DIR}/{shard_stem(k)}.parquet"
        write_shard(rows, out / file, cfg)
    marker = {"shard": k, "file": file, "ids": [r["id"] for r in rows],
              "splits": [r["split"] for r in rows], "has_program": [bool(r["program_json"]) for r in rows],
              "errors": errors,
              "timing_ms": {key: round(v, 2) for key, v in timing.items()},
              "seconds": round(time.perf_counter() - t0, 3)}
    marker_path(out, k).parent.mkdir(parents=True, exist_ok=True)
    write_json(marker_path(out, k), marker)
    return marker


class ShardBuilder:
    """The record-building actor of both executors: one renderer (one offscreen GL
    context) per process, made on the first shard that needs it."""

    def __init__(self, record_config: dict, output: str):
        self.cfg = from_dict(RecordConfig, record_config)
        self.out = Path(output)
        self._renderer = None

    def renderer(self, items: list[dict]):
        if self._renderer is None and self.cfg.render and any(i["source"] != "printcad" for i in items):
            from ..geometry.render import MeshRenderer
            self._renderer = MeshRenderer(self.cfg.image_size)
        return self._renderer

    def __call__(self, batch: dict) -> dict:
        out = {"shard": [], "ok": [], "failed": [], "seconds": []}
        for k, items_json in zip(batch["shard"], batch["items"]):
            items = json.loads(str(items_json))
            marker = build_shard(int(k), items, self.cfg, self.out, self.renderer(items))
            out["shard"].append(int(k))
            out["ok"].append(len(marker["ids"]))
            out["failed"].append(len(marker["errors"]))
            out["seconds"].append(marker["seconds"])
        return out


# --- plan -----------------------------------------------------------------------------

def _fingerprint(cfg: PrepareConfig) -> dict:
    """What decides the content of the shards (resources do not)."""
    d = to_dict(cfg)
    d.pop("resources")
    d.pop("output")
    if d["input"]:
        d["input"] = str(Path(d["input"]).resolve())
    return d


def _split_file(cfg: PrepareConfig) -> Path | None:
    if cfg.split_file:
        path = Path(cfg.split_file)
        if not path.is_file():
            raise ConfigError(f"{path}: no such split file")
        return path
    if cfg.input and (Path(cfg.input) / SPLIT_FILE_NAME).is_file():
        return Path(cfg.input) / SPLIT_FILE_NAME
    return None


def make_plan(cfg: PrepareConfig, out: Path) -> dict:
    items = list_items(cfg.source, cfg.input, cfg.synth_n, cfg.synth_seed, None if cfg.curate else cfg.limit)
    curation = None
    if cfg.curate:
        if cfg.source != "abc":
            raise ConfigError("--curate applies to --source abc only")
        from .curate import curate_cad220k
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


def write_json(path: Path, data) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=1))
    tmp.replace(path)


# --- the job ---------------------------------------------------------------------------

def pending_shards(plan: dict, out: Path) -> list[int]:
    return [k for k in range(len(plan["shards"])) if not marker_path(out, k).is_file()]


class _Progress:
    """One line per finished shard, with the running totals."""

    def __init__(self, shards: int, log):
        self.shards, self.log = shards, log
        self.t0, self.done, self.models, self.failed = time.perf_counter(), 0, 0, 0

    def shard_done(self, shard: int, ok: int, failed: int) -> None:
        self.done += 1
        self.models += ok + failed
        self.failed += failed
        rate = self.models / max(time.perf_counter() - self.t0, 1e-9)
        self.log(f"  shard {shard:5d} done ({ok} ok, {failed} failed) | {self.done}/{self.shards} shards, "
                 f"{self.models} models, {self.failed} failed, {rate:.2f} models/s")


def _shard_rows(plan: dict, pending: list[int]) -> list[dict]:
    return [{"shard": k, "items": json.dumps(plan["shards"][k])} for k in pending]


def run_shards_on_ray_data(plan: dict, pending: list[int], cfg: PrepareConfig, out: Path, log=_log) -> None:
    """Ray Data: one row per shard, mapped by a fixed pool of ShardBuilder actors."""
    import ray
    from ray.data import ActorPoolStrategy, DataContext
    res = cfg.resources
    ctx = DataContext.get_current()
    ctx.enable_progress_bars = False  # one line per shard instead
    # A shard whose worker keeps dying (a model crashing native code) must not stop the
    # job or be retried forever: it is retried SHARD_RETRIES times, then skipped, and
    # the manifest lists it as unfinished. Read when the dataset is created.
    ctx.max_errored_blocks = len(pending)
    rows = _shard_rows(plan, pending)
    ds = ray.data.from_items(rows, override_num_blocks=len(rows))
    with warnings.catch_warnings():
        # Ray 2.61 has no named parameter for actor retries yet (ray is pinned).
        warnings.filterwarnings("ignore", message="`ray_remote_args` is deprecated")
        ds = ds.map_batches(
            ShardBuilder, batch_size=1, num_cpus=res.cpus_per_worker,
            max_restarts=-1, max_task_retries=SHARD_RETRIES,
            fn_constructor_kwargs={"record_config": to_dict(cfg.record), "output": str(out.resolve())},
            compute=ActorPoolStrategy(size=max(1, min(res.workers, len(rows))),
                                      max_tasks_in_flight_per_actor=res.batches_in_flight))
    progress = _Progress(len(rows), log)
    for row in ds.iter_rows():
        progress.shard_done(row["shard"], row["ok"], row["failed"])


def run_shards_on_actors(plan: dict, pending: list[int], cfg: PrepareConfig, out: Path, log=_log) -> None:
    """Plain Ray actors fed one shard at a time with `ray.wait`: none of Ray Data's
    start-up (its stats, autoscaling and location actors) and no queued tail, which
    matters on a small machine. A dead actor (a crash in native code) is replaced and
    its shard left unfinished, so the manifest lists it and a rerun retries it."""
    import ray
    from ray.exceptions import RayActorError
    res = cfg.resources
    builder = ray.remote(num_cpus=res.cpus_per_worker, max_restarts=0)(ShardBuilder)
    args = (to_dict(cfg.record), str(out.resolve()))
    queue = _shard_rows(plan, pending)
    running: dict = {}
    progress = _Progress(len(queue), log)

    def submit(actor) -> None:
        if queue:
            row = queue.pop(0)
            running[actor.__call__.remote({"shard": [row["shard"]], "items": [row["items"]]})] = (actor, row)

    actors = [builder.remote(*args) for _ in range(max(1, min(res.workers, len(queue))))]
    for actor in actors:
        submit(actor)
    while running:
        [ref], _ = ray.wait(list(running), num_returns=1)
        actor, row = running.pop(ref)
        try:
            result = ray.get(ref)
            progress.shard_done(result["shard"][0], result["ok"][0], result["failed"][0])
        except RayActorError as e:
            log(f"  shard {row['shard']:5d} lost: its worker died ({type(e).__name__}); left for a rerun")
            ray.kill(actor)
            actor = builder.remote(*args)
            actors.append(actor)
        submit(actor)
    for actor in actors:
        ray.kill(actor)


EXECUTORS = {"ray_data": run_shards_on_ray_data, "actors": run_shards_on_actors}


def prepare(cfg: PrepareConfig, log=_log) -> dict:
    """Run (or resume) the job; returns the manifest."""
    from ..ray_session import ray_session
    out = Path(cfg.output)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    plan = load_plan(cfg, out)
    with contextlib.ExitStack() as ray_up:  # Ray starts at most once, and only when needed
        if plan is None:
            if cfg.curate:  # curation counts faces on Ray
                ray_up.enter_context(ray_session(cfg.resources.num_cpus))
            plan = make_plan(cfg, out)
        pending = pending_shards(plan, out)
        log(f"prepare {cfg.source}: {plan['n_items']} models in {len(plan['shards'])} shards; "
            f"{len(plan['shards']) - len(pending)} already done, {len(pending)} to build")
        if pending:
            ray_up.enter_context(ray_session(cfg.resources.num_cpus))  # no-op when already up
            EXECUTORS[cfg.resources.executor](plan, pending, cfg, out, log)
    manifest = write_manifest(cfg, plan, out, time.perf_counter() - t0, resumed=len(plan["shards"]) - len(pending))
    log(f"wrote {out / MANIFEST_FILE}: {manifest['counts']['records']} records, "
        f"{manifest['counts']['failed']} failed ({', '.join(f'{k}: {v}' for k, v in manifest['failures_by_reason'].items()) or 'none'})")
    return manifest


def package_versions() -> dict:
    from importlib.metadata import PackageNotFoundError, version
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
