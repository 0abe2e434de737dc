"""Torch datasets over a prepared folder (manifest.json + parquet shards).

One dataset per later stage, each reading only the columns it needs, one row group
(= one model) at a time:

- `ProgramDataset`: the EB/SP/CC features for the codebooks (models with a program);
  `collate_programs` pads a batch level by level, with masks.
- `PointDataset`: points with normals and labels for the point stages.
- `ImagePointDataset`: one view (random among the real ones, or a fixed index) with
  its camera, plus the points, for the image stage.

They hold paths, not open files, so they pickle into DataLoader workers and Ray Train
workers; inside Ray Train wrap the DataLoader with `ray.train.torch.prepare_data_loader`
(which adds a DistributedSampler). No Ray is needed to use them.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from img2cadseq.cad.deepcad_json import program_from_deepcad
from img2cadseq.cad.errors import CADError
from img2cadseq.config import ConfigError
from img2cadseq.data.augment import training_view
from img2cadseq.data.shards import ShardFile
from img2cadseq.encoding.flat import check_encoding, encoder_for


def image_tensor(image: np.ndarray) -> torch.Tensor:
    """(H, W, 3) uint8 -> (3, H, W) float in [0, 1], the image models' input."""
    return torch.from_numpy(np.array(image, np.uint8)).permute(2, 0, 1).float() / 255.0


class PreparedDataset(Dataset):
    """Rows of a prepared folder, optionally one split ("train", "val", "test")."""
    columns: tuple[str, ...] = ("id",)
    needs_program = False

    def __init__(self, root: str | Path, split: str | None = None):
        self.root = Path(root)
        manifest_path = self.root / "manifest.json"
        if not manifest_path.is_file():
            raise FileNotFoundError(f"{self.root}: no manifest.json (not a prepared data folder)")
        self.manifest = json.loads(manifest_path.read_text())
        self.index: list[tuple[str, int, str]] = []  # (shard file, row, id)
        for shard in self.manifest["shards"]:
            for row, (model_id, model_split, has_program) in enumerate(
                    zip(shard["ids"], shard["splits"], shard["has_program"])):
                if (split is None or model_split == split) and (has_program or not self.needs_program):
                    self.index.append((shard["file"], row, model_id))
        self._open: dict[str, ShardFile] = {}

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_open"] = {}
        return state

    def __len__(self) -> int:
        return len(self.index)

    @property
    def ids(self) -> list[str]:
        return [model_id for _, _, model_id in self.index]

    def row(self, i: int) -> dict:
        file, row, _ = self.index[i]
        shard = self._open.get(file)
        if shard is None:
            shard = self._open[file] = ShardFile(self.root / file)
        return shard.row(row, list(self.columns))

    def __getitem__(self, i: int) -> dict:
        return self.row(i)


class ProgramDataset(PreparedDataset):
    """{"id", "program_json", "eb" (E, 10), "sp" (L, 4), "sp_block" (L,), "cc" (C, 8), "cc_loop" (C,)}."""
    columns = ("id", "program_json", "eb", "sp", "sp_block", "cc", "cc_loop")
    needs_program = True

    def __getitem__(self, i: int) -> dict:
        r = self.row(i)
        out = {k: r[k] for k in ("id", "program_json")}
        for k in ("eb", "sp", "cc"):
            out[k] = torch.from_numpy(np.array(r[k], np.float32))
        for k in ("sp_block", "cc_loop"):
            out[k] = torch.from_numpy(r[k].astype(np.int64))
        return out


def _pad(seqs: list[torch.Tensor], fill=0) -> tuple[torch.Tensor, torch.Tensor]:
    n = max((len(s) for s in seqs), default=0)
    out = torch.full((len(seqs), n, *seqs[0].shape[1:]), fill, dtype=seqs[0].dtype)
    mask = torch.zeros(len(seqs), n, dtype=torch.bool)
    for b, s in enumerate(seqs):
        out[b, :len(s)] = s
        mask[b, :len(s)] = True
    return out, mask


def collate_programs(batch: list[dict]) -> dict:
    """Pad each level: eb (B, E, 10) + eb_mask (B, E); sp (B, L, 4), sp_block (B, L) (-1 when
    padding) + sp_mask; cc (B, C, 8), cc_loop (B, C) (-1 when padding) + cc_mask."""
    out = {"id": [b["id"] for b in batch], "program_json": [b["program_json"] for b in batch]}
    for level, index in (("eb", None), ("sp", "sp_block"), ("cc", "cc_loop")):
        out[level], out[f"{level}_mask"] = _pad([b[level] for b in batch])
        if index:
            out[index] = _pad([b[index] for b in batch], fill=-1)[0]
    return out


class PointDataset(PreparedDataset):
    """{"id", "points" (N, 3), "normals" (N, 3), "primitive" (N,) long, "face_id" (N,) long,
    "sharp_distance" (N,)}; with `n_points`, a random subset of that many points."""
    columns = ("id", "points", "normals", "primitive", "face_id", "sharp_distance")

    def __init__(self, root: str | Path, split: str | None = None, n_points: int | None = None):
        super().__init__(root, split)
        self.n_points = n_points

    def __getitem__(self, i: int) -> dict:
        r = self.row(i)
        keep = slice(None)
        if self.n_points is not None and self.n_points < len(r["points"]):
            keep = torch.randperm(len(r["points"]))[:self.n_points].numpy()
        out = {"id": r["id"]}
        for k in ("points", "normals", "sharp_distance"):
            out[k] = torch.from_numpy(np.array(r[k][keep], np.float32))
        for k in ("primitive", "face_id"):
            out[k] = torch.from_numpy(r[k][keep].astype(np.int64))
        return out


class ImagePointDataset(PreparedDataset):
    """{"id", "image" (3, H, W) float in [0, 1], "view" index, "intrinsics" (3, 3),
    "extrinsics" (4, 4) (NaN for photos without a camera), "points" (N, 3), "normals" (N, 3)}."""
    columns = ("id", "images", "view_mask", "camera_intrinsics", "camera_extrinsics", "points", "normals")

    def __init__(self, root: str | Path, split: str | None = None, view: int | str = "random"):
        super().__init__(root, split)
        self.view = view

    def __getitem__(self, i: int) -> dict:
        r = self.row(i)
        valid = np.flatnonzero(r["view_mask"])
        if not len(valid):
            raise ValueError(f"model {r['id']} has no views")
        if self.view == "random":
            v = int(valid[torch.randint(len(valid), (1,)).item()])
        else:
            v = int(self.view)
            if not r["view_mask"][v]:
                raise IndexError(f"model {r['id']} has no view {v}")
        image = image_tensor(r["images"][v])
        return {"id": r["id"], "image": image, "view": v,
                "intrinsics": torch.from_numpy(r["camera_intrinsics"][v].astype(np.float32)),
                "extrinsics": torch.from_numpy(r["camera_extrinsics"][v].astype(np.float32)),
                "points": torch.from_numpy(np.array(r["points"], np.float32)),
                "normals": torch.from_numpy(np.array(r["normals"], np.float32))}


def require_layers(root: str | Path, manifest: dict) -> None:
    """A one-line error for a data folder prepared before the dense targets existed."""
    if not manifest.get("record_config", {}).get("layer_size"):
        raise ConfigError(f"{root}: prepared without the per-pixel ray layers the dense image -> points model "
                          f"trains on; re-run img2cadseq data prepare into a new folder")


class DenseViewDataset(PreparedDataset):
    """One view per model, framed (and with `augment`, repainted) as `data.augment.
    training_view` does: {"id", "image" (3, input_size, input_size) in [0, 1], "hit"
    (grid, grid) bool, "targets" (N_LAYERS, grid, grid, 3), "rotation" (3, 3), "known" bool, "points" (N, 3)}.

    view: "random" (among the model's views) or a fixed index. Each item's random draws
    come from torch's generator, so DataLoader seeding governs them.
    """
    columns = ("id", "images", "view_mask", "camera_intrinsics", "camera_extrinsics", "layer_depth", "points")

    def __init__(self, root: str | Path, split: str | None = None, input_size: int = 224, grid: int = 56,
                 view: int | str = "random", augment=None):
        super().__init__(root, split)
        require_layers(self.root, self.manifest)
        self.input_size, self.grid, self.view, self.augment = input_size, grid, view, augment
        self.image_size = int(self.manifest["record_config"]["image_size"])

    def __getitem__(self, i: int) -> dict:
        r = self.row(i)
        valid = np.flatnonzero(r["view_mask"])
        if not len(valid):
            raise ValueError(f"model {r['id']} has no views")
        v = int(valid[torch.randint(len(valid), (1,)).item()]) if self.view == "random" else int(self.view)
        rng = np.random.default_rng(int(torch.randint(2 ** 62, (1,)).item()))
        out = training_view(np.asarray(r["images"][v]), r["layer_depth"][v], r["camera_intrinsics"][v],
                            r["camera_extrinsics"][v], self.input_size, self.grid, rng, self.augment)
        out.update(id=r["id"], points=torch.from_numpy(np.array(r["points"], np.float32)))
        return out


def load_program_features(root: str | Path, split: str | None = None,
                          encoding: str = "hierarchical") -> list[dict]:
    """Every program of a prepared folder (optionally one split) in memory, read column by
    column: [{"id", "split", "program_json", "eb", "sp", "sp_block", "cc", "cc_loop"}].

    The features are small (tens of rows per model), so the codebook stages hold them all
    instead of reading a row group per item. "hierarchical" reads the features stored at
    preparation time; any other encoding (`encoding.flat.ENCODINGS`) computes them from
    each model's program_json.
    """
    check_encoding(encoding)
    stored = encoding == "hierarchical"
    columns = list(ProgramDataset.columns) if stored else ["id", "program_json"]
    root = Path(root)
    manifest_path = root / "manifest.json"
    if not manifest_path.is_file():
        raise FileNotFoundError(f"{root}: no manifest.json (not a prepared data folder)")
    manifest = json.loads(manifest_path.read_text())
    out = []
    for shard in manifest["shards"]:
        wanted = [r for r, (s, has) in enumerate(zip(shard["splits"], shard["has_program"]))
                  if has and (split is None or s == split)]
        if not wanted:
            continue
        cols = ShardFile(root / shard["file"]).read_columns(columns)
        for r in wanted:
            item = {k: cols[k][r] for k in columns}
            item["split"] = shard["splits"][r]
            if not stored:
                item.update(program_features(item["program_json"], encoding, item["id"]))
            out.append(item)
    return out


def program_features(program_json: str, encoding: str, model_id: str = "") -> dict:
    """{"eb", "sp", "sp_block", "cc", "cc_loop"} of a DeepCAD program JSON in an encoding,
    with the dtypes of the stored columns (float32 rows, int32 indices)."""
    try:
        feats = encoder_for(encoding)(program_from_deepcad(json.loads(program_json), model_id))
    except (CADError, ValueError) as e:
        raise ValueError(f"model {model_id}: its program_json cannot be encoded ({encoding}): "
                         f"{str(e).splitlines()[0] if str(e) else type(e).__name__}") from None
    return {"eb": feats.eb.astype(np.float32), "sp": feats.sp.astype(np.float32),
            "sp_block": feats.sp_block.astype(np.int32), "cc": feats.cc.astype(np.float32),
            "cc_loop": feats.cc_loop.astype(np.int32)}
