"""The prepare job: items -> records in parquet shards, on Ray Data.

Output folder:

    plan.json              the items, their splits and their shard (fixed on the first run)
    shards/shard-00000.parquet       records (see data/shards.py)
    shards/shard-00000.done.json     written last: ids built, errors, timings, host and Ray node
    errors.parquet         one row per failed model: id, source, path, error_type, reason
    manifest.json          counts, failures by reason, splits, config, package versions
    curation.json          (abc with curate) the CAD-220K tiers and the chosen ids

Each Ray Data row is one shard; a pool of `ShardBuilder` actors (persistent processes,
so OpenCascade never runs in a forked child) builds its records and writes the shard.
`resources.executor = "actors"` feeds the same actors with plain Ray calls instead,
which skips Ray Data's fixed start-up (docs/data.md has the measured difference).
A model that fails becomes an error row and the shard goes on. A shard counts as
finished when its `.done.json` exists, so a rerun on the same folder skips finished
shards and builds the rest.

Faults:
- a model that hangs (OpenCascade stuck on a bad program): each worker builds its models
  in one persistent child process (`data/model_worker.py`) under
  `resources.model_timeout_s`; past it the child is killed and replaced, the model
  becomes a `Timeout` error row and the shard goes on;
- a worker that dies on every try of a shard (native code crashing the worker itself):
  the shard is left unfinished (`ShardNotFinished` error rows; the CLI exits 1) and a
  rerun builds it;
- a node lost mid-job (a machine that crashes or is preempted: its workers cannot be
  reached): its shards are built again on the other nodes, within the same run (the
  actors executor resubmits each one, Ray Data gets one more pass over what it lost);
- a writer killed mid-write leaves only a hidden `.tmp` beside the shard (shards.py),
  never a file under the shard's name; a rerun removes it and rebuilds the shard;
- a shard that cannot be written (a full disk) stops the job with one line
  (`PrepareError`); finished shards are kept and a rerun resumes.

Test hooks (environment variables, forwarded to the job's Ray workers, never set in
production): `IMG2CADSEQ_TEST_HANG_IDS` (records.py), `IMG2CADSEQ_TEST_KILL_SHARD=<k>`
(the worker SIGKILLs itself on shard k, every try) and `IMG2CADSEQ_TEST_WORKER_FSIZE=
<bytes>` (the workers' RLIMIT_FSIZE from their first shard write on: Ray itself does not
start under one).

Here: `prepare` (the job) and the check of its time limit. The plan is `data.plan`, the
per-shard work and the `ShardBuilder` actor `data.shard_work`, the two executors
`data.executors`, the manifest and the errors table `data.manifest`.
"""
from __future__ import annotations

import contextlib
import math
import time
from pathlib import Path

from img2cadseq.config import ConfigError, PrepareConfig
from img2cadseq.data.executors import EXECUTORS, PrepareError, stderr_log
from img2cadseq.data.manifest import ERRORS_FILE, MANIFEST_FILE, write_manifest
from img2cadseq.data.plan import PLAN_FILE, load_plan, make_plan, pending_shards, remove_leftovers
from img2cadseq.data.shard_work import describe_os_error
from img2cadseq.data.shards import temporary_leftovers
from img2cadseq.ray_session import ray_session


def check_model_timeout(cfg: PrepareConfig) -> None:
    t = cfg.resources.model_timeout_s
    if t is not None and (isinstance(t, bool) or not isinstance(t, (int, float)) or not math.isfinite(t) or t <= 0):
        raise ConfigError(f"resources.model_timeout_s must be a positive number of seconds "
                          f"(or null: no limit), got {t!r}")


def prepare(cfg: PrepareConfig, log=stderr_log) -> dict:
    """Run (or resume) the job; returns the manifest."""
    check_model_timeout(cfg)
    out = Path(cfg.output)
    out.mkdir(parents=True, exist_ok=True)
    for name in (PLAN_FILE, MANIFEST_FILE, ERRORS_FILE):  # what a driver killed mid-write left
        for stale in temporary_leftovers(out, name):
            stale.unlink(missing_ok=True)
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
            removed = remove_leftovers(pending, out)
            if removed:
                log(f"removed {removed} partial file(s) of unfinished shards (a writer stopped mid-write)")
            ray_up.enter_context(ray_session(cfg.resources.num_cpus))  # no-op when already up
            EXECUTORS[cfg.resources.executor](plan, pending, cfg, out, log)
    try:
        manifest = write_manifest(cfg, plan, out, time.perf_counter() - t0,
                                  resumed=len(plan["shards"]) - len(pending))
    except OSError as e:
        raise PrepareError(f"cannot write the manifest in {out}: {describe_os_error(e)}; "
                           "the shards are kept: free disk space and rerun the same command") from None
    log(f"wrote {out / MANIFEST_FILE}: {manifest['counts']['records']} records, "
        f"{manifest['counts']['failed']} failed ({', '.join(f'{k}: {v}' for k, v in manifest['failures_by_reason'].items()) or 'none'})")
    return manifest
