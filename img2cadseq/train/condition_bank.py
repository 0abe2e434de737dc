"""The condition bank the conditional diffusion model trains on, built by a Ray Data
map over a pool of actors.

For every model with tokens (all splits), `build_condition_bank(run, data)` embeds with
the trained alignment model `draws` resamplings of its ground-truth cloud and, when the
run has an image -> points model, the predicted cloud of each of its rendered views:
<run>/align/condition_bank.npz with

    ids (n,) str, splits (n,) str, z (n, A, D) float32, sources (A,) str,
    points (n, A, P, 3) float16: the UA-DGCNN's resampled cloud each z came from (the
    point-token condition's input, `models.diffusion.pack_condition`),
    A = draws + views, sources = ["points"] * draws + ["view0", ...].

Beside it, `write_retrieval_library` writes <run>/align/retrieval.npz: the training
parts' mean ground-truth z_P and their programs (`runs.retrieval`), what the retrieval
baseline and the product's retrieved candidates search.

A model without view v keeps its first ground-truth draw in that slot. Training the
diffusion model on the predicted clouds too is what lets a photo's cloud, noisier than a
sampled one, steer it.

How it runs: the driver lists the rows (indices into the prepared folder's manifest) and
`ray.data.from_items` holds them in blocks of `batch`; `map_batches(BankEmbedder,
compute=ActorPoolStrategy(size=workers), num_cpus=cpus_per_worker)` reads each model's
row group from its parquet shard and embeds it in an actor that loaded both models once;
the driver puts each batch's rows back in their original order and writes the npz to a
temporary name, then renames it (a killed job leaves the previous bank). It joins the
Ray that is up (a sweep trial, a test) or a `ray job submit` cluster, or starts a
private one (`ray_session`). Sizes come from `BankResources` (AlignStageConfig.bank).

Determinism: every embedding has a generator of its own, seeded from (seed, model id,
slot) by `row_seed`, and each model goes through the networks by itself (its views as
one image batch), so the bank is the same for any number of actors and any batch size.
Not batching models costs nothing here: at the cpu profile, one model at a time through
the UA-DGCNN was no slower than one batch, and a model's views as one image batch cost
little more than many models' views at once (docs/training.md, Condition bank). The draws differ from the bank of the former driver loop (one generator walking
the batches), not in distribution.

Failures: a model that cannot be read or embedded (an unreadable shard, a missing view
image) is caught in its actor and returned as an error row; the driver then raises
`BankError` naming every such model and writes nothing. A bank with rows missing would
silently shift the models the diffusion stage pairs with their tokens, so there is no
partial bank. A dead actor (a lost node, a crash in native code) is replaced and its
batch rerun, with the same result, up to BATCH_RETRIES times; then the job fails.
"""
from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import time
import warnings
from pathlib import Path

import numpy as np
import torch

from img2cadseq.atomic import replacing
from img2cadseq.config import ConfigError
from img2cadseq.data.datasets import PreparedDataset, load_program_features
from img2cadseq.models.alignment import AlignmentModel, embed_points, load_alignment
from img2cadseq.models.image2points import predict_images
from img2cadseq.ray_session import ray_session
from img2cadseq.runs.layout import RunLayout
from img2cadseq.runs.retrieval import RetrievalLibrary
from img2cadseq.runs.stages import load_image2points
from img2cadseq.train.config import BankResources

BATCH_RETRIES = 2  # reruns of a batch whose actor died


class BankError(RuntimeError):
    """Models of the bank that failed; `failures` maps each model id to its error line."""

    def __init__(self, failures: dict[str, str]):
        self.failures = failures
        shown = "; ".join(f"{m}: {e}" for m, e in list(failures.items())[:5])
        more = f" (+{len(failures) - 5} more)" if len(failures) > 5 else ""
        super().__init__(f"condition bank: {len(failures)} model(s) failed, nothing written: {shown}{more}")


class BankRows(PreparedDataset):
    """Rows of a whole prepared folder with only what the bank reads: {"id", "points"
    (N, 3)} and, with `images`, {"images" (V, H, W, 3) uint8, "view_mask" (V,) bool}."""

    def __init__(self, root: str | Path, images: bool):
        super().__init__(root)
        self.columns = ("id", "points") + (("images", "view_mask") if images else ())


def row_seed(seed: int, model_id: str, slot: int) -> int:
    """The 63-bit generator seed of one embedding: slot k < draws is ground-truth draw k,
    slot draws + v is view v. Depends on nothing else (not the row's position)."""
    digest = hashlib.blake2b(f"{seed}/{model_id}/{slot}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little") & (2 ** 63 - 1)


def _generator(seed: int, model_id: str, slot: int) -> torch.Generator:
    return torch.Generator().manual_seed(row_seed(seed, model_id, slot))


def _embed(model: AlignmentModel, cloud: torch.Tensor, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """cloud (1, N, 3) -> (z_P (D,), the resampled cloud it was computed from (P, 3))."""
    out, _ = embed_points(model, cloud, generator)
    return out["z"][0].float(), out["refined"][0].float()


@torch.inference_mode()
def embed_model(model: AlignmentModel, i2p, record: dict, draws: int, n_views: int, seed: int
                ) -> tuple[np.ndarray, np.ndarray]:
    """One model's bank rows: record {"id", "points" (N, 3)[, "images" (V, H, W, 3) uint8,
    "view_mask" (V,)]} -> (z (draws + n_views, D) float32, points (draws + n_views, P, 3)
    float32). `i2p`: the image -> points model, used when n_views > 0 (each render framed
    as the product frames a photo)."""
    model_id = record["id"]
    cloud = torch.from_numpy(np.array(record["points"], np.float32))[None]  # (1, N, 3)
    rows = [_embed(model, cloud, _generator(seed, model_id, k)) for k in range(draws)]
    if n_views:
        mask = np.asarray(record["view_mask"], bool)
        if mask.shape != (n_views,):
            raise ValueError(f"{mask.shape[0] if mask.ndim else 0} views, the bank has {n_views}")
        valid = np.flatnonzero(mask)
        if len(valid):
            predicted, _ = predict_images(i2p, [np.asarray(record["images"][v]) for v in valid])  # (V', N', 3)
            by_view = dict(zip(valid.tolist(), torch.from_numpy(predicted)))
        for v in range(n_views):
            rows.append(_embed(model, by_view[v][None], _generator(seed, model_id, draws + v))
                        if mask[v] else rows[0])
    return torch.stack([z for z, _ in rows]).numpy(), torch.stack([p for _, p in rows]).numpy()


class BankEmbedder:
    """Ray Data actor: loads the alignment model (and the image -> points model when
    n_views > 0) once, then embeds batches of rows one model at a time.

    __call__({"pos" (b,) int64, "row" (b,) int64}) -> {"pos" (b,), "z" (b, A, D) float32,
    "points" (b, A, P, 3) float16, "error" (b,) str ("" when the row succeeded; zeros in z
    and points otherwise)}.
    """

    def __init__(self, run: str, data: str, draws: int, n_views: int, seed: int, threads: int = 1):
        torch.set_num_threads(threads)
        self.model, export = load_alignment(RunLayout(run).align_model)
        self.i2p = load_image2points(run, required=False) if n_views else None
        if n_views and self.i2p is None:
            raise ConfigError(f"{run}: the bank expects {n_views} views but the run has no image -> points model")
        self.rows = BankRows(data, images=n_views > 0)
        self.draws, self.n_views, self.seed = draws, n_views, seed
        self.dim = self.model.point.cfg.out_dim
        self.n_points = refined_points(export)

    def __call__(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        rows = batch["row"]
        z = np.zeros((len(rows), self.draws + self.n_views, self.dim), np.float32)
        points = np.zeros((len(rows), self.draws + self.n_views, self.n_points, 3), np.float16)
        errors = []
        for j, row in enumerate(rows.tolist()):
            try:
                z[j], points[j] = embed_model(self.model, self.i2p, self.rows.row(row), self.draws, self.n_views,
                                              self.seed)
                errors.append("")
            except Exception as e:  # noqa: BLE001 - reported per model; the driver raises
                line = str(e).strip().splitlines()[0] if str(e).strip() else ""
                errors.append(f"{type(e).__name__}: {line}" if line else type(e).__name__)
        return {"pos": batch["pos"], "z": z, "points": points, "error": np.array(errors, dtype=str)}


def refined_points(align_export: dict) -> int:
    """P, the points of the cloud UA-DGCNN resamples from a bootstrap (min(n_out, bootstrap))."""
    return min(int(align_export["point_config"]["n_out"]), int(align_export["sequence_config"]["bootstrap_points"]))


def _write_npz(path: Path, **arrays) -> None:
    """np.savez to a temporary name beside `path`, then rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with replacing(path) as tmp, open(tmp, "wb") as f:  # a file object: savez appends no suffix
        np.savez(f, **arrays)


@contextlib.contextmanager
def _no_progress_bars(context):
    """Ray Data's progress off while the bank runs (it logs its own lines), then restored."""
    ctx = context.get_current()
    before = ctx.enable_progress_bars
    ctx.enable_progress_bars = False
    try:
        yield
    finally:
        ctx.enable_progress_bars = before


def _embed_on_ray(run: Path, data: Path, rows: list[int], draws: int, n_views: int, dim: int, n_points: int,
                  seed: int, res: BankResources, log) -> tuple[np.ndarray, np.ndarray, dict[int, str]]:
    """z (len(rows), draws + n_views, dim) and points (len(rows), draws + n_views, n_points,
    3) in the order of `rows`, and {position: error}."""
    import ray  # Ray: loaded only where it is needed
    from ray.data import ActorPoolStrategy, DataContext  # Ray: loaded only where it is needed

    n = len(rows)
    blocks = -(-n // res.batch)
    z = np.zeros((n, draws + n_views, dim), np.float32)
    points = np.zeros((n, draws + n_views, n_points, 3), np.float16)
    seen = np.zeros(n, bool)
    errors: dict[int, str] = {}
    with ray_session(), _no_progress_bars(DataContext):
        ds = ray.data.from_items([{"pos": p, "row": r} for p, r in enumerate(rows)], override_num_blocks=blocks)
        with warnings.catch_warnings():
            # Ray 2.61 has no named parameter for actor retries yet (ray is pinned)
            warnings.filterwarnings("ignore", message="`ray_remote_args` is deprecated")
            ds = ds.map_batches(
                BankEmbedder, batch_size=res.batch, batch_format="numpy", num_cpus=res.cpus_per_worker,
                fn_constructor_kwargs={"run": str(run), "data": str(data), "draws": draws, "n_views": n_views,
                                       "seed": seed, "threads": max(1, round(res.cpus_per_worker))},
                compute=ActorPoolStrategy(size=max(1, min(res.workers, blocks))),
                # a dead actor (a lost node) is replaced and its batch rerun, but not forever:
                # a batch that keeps killing its actor fails the job (Ray Data's default is -1)
                max_restarts=-1, max_task_retries=BATCH_RETRIES)
        t0, next_log = time.time(), max(1, n // 10)
        for out in ds.iter_batches(batch_size=None, batch_format="numpy"):
            pos = out["pos"].astype(np.int64)
            z[pos] = out["z"]
            points[pos] = out["points"]
            seen[pos] = True
            errors.update({int(p): str(e) for p, e in zip(pos, out["error"]) if e})
            if seen.sum() >= next_log:
                log(f"  condition bank: {int(seen.sum())}/{n} models, {seen.sum() / (time.time() - t0):.1f} models/s")
                next_log += max(1, n // 10)
    if not seen.all():  # Ray Data lost a block without raising: never write a bank with holes
        raise RuntimeError(f"condition bank: {int((~seen).sum())} of {n} rows never came back from Ray Data")
    return z, points, errors


def build_condition_bank(run: str | Path, data: str | Path, draws: int = 2, batch: int | None = None, seed: int = 0,
                         log=print, resources: BankResources | None = None) -> Path:
    """Embed every model with tokens (all splits) into <run>/align/condition_bank.npz on a
    Ray Data actor pool; see the module docstring. batch overrides resources.batch.
    Raises BankError (nothing written) when any model fails. Returns the path."""
    res = resources or BankResources()
    if batch is not None:
        res = dataclasses.replace(res, batch=batch)
    if draws < 1:
        raise ConfigError(f"bank_draws must be >= 1, got {draws}")
    run, data = Path(run).resolve(), Path(data).resolve()
    paths = RunLayout(run)
    _, export = load_alignment(paths.align_model)
    dim = int(export["point_config"]["out_dim"])
    n_points = refined_points(export)
    with np.load(paths.tokens_npz) as t:
        wanted = dict(zip(t["ids"].tolist(), t["splits"].tolist()))
    has_i2p = paths.latest_image2points() is not None
    listing = BankRows(data, images=has_i2p)
    ids_all = listing.ids
    rows = [i for i, m in enumerate(ids_all) if m in wanted]
    n_views = 0
    if has_i2p and rows:
        first_mask = listing.row(rows[0])["view_mask"]
        n_views = int(first_mask.shape[0]) if first_mask.any() else 0
    t0 = time.time()
    if rows:
        z, points, errors = _embed_on_ray(run, data, rows, draws, n_views, dim, n_points, seed, res, log)
        if errors:
            raise BankError({ids_all[rows[p]]: e for p, e in sorted(errors.items())})
    else:
        z = np.zeros((0, draws + n_views, dim), np.float32)
        points = np.zeros((0, draws + n_views, n_points, 3), np.float16)
    ids = [ids_all[i] for i in rows]
    sources = ["points"] * draws + [f"view{v}" for v in range(n_views)]
    path = paths.condition_bank
    _write_npz(path, ids=np.array(ids), splits=np.array([wanted[m] for m in ids]), z=z, points=points,
               sources=np.array(sources))
    log(f"condition bank: {len(ids)} models x {len(sources)} embeddings ({', '.join(sources)}) in "
        f"{time.time() - t0:.0f} s ({res.workers} actor(s) x {res.cpus_per_worker:g} CPU, batch {res.batch}) -> {path}")
    write_retrieval_library(run, data, log)
    return path


def write_retrieval_library(run: str | Path, data: str | Path, log=print) -> Path | None:
    """<run>/align/retrieval.npz from the run's condition bank and the data's programs
    (`runs.retrieval`); None (nothing written) when no training model has a program."""
    paths = RunLayout(run)
    programs = {p["id"]: p["program_json"] for p in load_program_features(data, split="train")}
    try:
        library = RetrievalLibrary.from_bank(paths.condition_bank, programs)
    except ConfigError as e:
        log(f"retrieval library: not written ({e})")
        return None
    path = library.save(paths.retrieval_library)
    log(f"retrieval library: {len(library)} training parts -> {path}")
    return path


__all__ = ["BankEmbedder", "BankError", "BankRows", "build_condition_bank", "embed_model", "row_seed",
           "write_retrieval_library"]
