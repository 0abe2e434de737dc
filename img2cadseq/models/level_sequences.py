"""The row sequences each VQ-VAE level trains on, cut from program features.

- eb: one sequence per program (its extrudes);
- sp: one sequence per program (its loops), with the block index of each loop as group;
- cc: one sequence per loop (its curves and the closing EOS row).

The rows are those of either encoding (`encoding.flat.ENCODINGS`): the cut is the same,
the codec's spec says how to read them. `LevelDataset` turns them into network inputs
with a fitted `FeatureCodec`; `collate_level` pads a batch.
"""
from __future__ import annotations

import numpy as np
import torch
from torch.utils.data import Dataset

from img2cadseq.models.levels import CC_ARC_CLASS, CC_EOS_CLASS, FeatureCodec, level_spec


def level_sequences(level: str, programs: list[dict]) -> tuple[list[np.ndarray], list[np.ndarray | None]]:
    """(rows per sequence, group ids per sequence or None) for one level."""
    rows, groups = [], []
    for p in programs:
        if level == "eb":
            rows.append(np.asarray(p["eb"], np.float64))
            groups.append(None)
        elif level == "sp":
            rows.append(np.asarray(p["sp"], np.float64))
            groups.append(np.asarray(p["sp_block"], np.int64))
        elif level == "cc":
            cc, cc_loop = np.asarray(p["cc"], np.float64), np.asarray(p["cc_loop"])
            for j in range(len(p["sp"])):
                rows.append(cc[cc_loop == j])
                groups.append(None)
        else:
            raise ValueError(f"unknown level {level!r}; known: eb, sp, cc")
    return rows, groups


def fit_codec(level: str, programs: list[dict], encoding: str = "hierarchical") -> FeatureCodec:
    """The level's codec fitted on programs whose features are in `encoding`."""
    rows, _ = level_sequences(level, programs)
    return FeatureCodec.fit(level_spec(level, encoding), np.concatenate(rows))


def circle_rows(codec: FeatureCodec, rows: np.ndarray, cls: np.ndarray) -> np.ndarray:
    """(N,) bool: the full circles among one loop's CC rows (whose sweep the closure loss
    cannot read from a chord). Hierarchical: Arc/Circle rows of zero length; flat: the
    Arc/Circle row of a one-curve loop."""
    if codec.spec.encoding == "flat":
        return (cls == CC_ARC_CLASS) & (np.sum(cls != CC_EOS_CLASS) == 1)
    return (cls == CC_ARC_CLASS) & (np.abs(rows[:, 0]) < 1e-12)


def network_input(codec: FeatureCodec, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Raw rows (N, raw_dim) -> x (N, input_dim), continuous target (N, n_cont), classes (N,)."""
    cont, cls = codec.encode(rows)
    onehot = np.eye(codec.spec.n_classes, dtype=np.float32)[cls] if codec.spec.n_classes else \
        np.zeros((len(rows), 0), np.float32)
    return np.concatenate([cont, onehot], 1), cont, cls


class LevelDataset(Dataset):
    """Item: {"x" (N, input_dim), "cont" (N, n_cont), "cls" (N,), "groups" (N,), "circle" (N,) bool}."""

    def __init__(self, level: str, programs: list[dict], codec: FeatureCodec, max_len: int | None = None):
        self.level, self.codec = level, codec
        rows, groups = level_sequences(level, programs)
        keep = [i for i, r in enumerate(rows) if len(r) and (max_len is None or len(r) <= max_len)]
        self.dropped = len(rows) - len(keep)  # sequences longer than the model's max_len
        self.rows = [rows[i] for i in keep]
        self.groups = [groups[i] for i in keep]

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, i: int) -> dict:
        rows = self.rows[i]
        x, cont, cls = network_input(self.codec, rows)
        groups = self.groups[i] if self.groups[i] is not None else np.zeros(len(rows), np.int64)
        circle = circle_rows(self.codec, rows, cls) if self.level == "cc" else np.zeros(len(rows), bool)
        return {"x": torch.from_numpy(x), "cont": torch.from_numpy(cont), "cls": torch.from_numpy(cls),
                "groups": torch.from_numpy(groups), "circle": torch.from_numpy(circle)}


def collate_level(batch: list[dict]) -> dict:
    """Pad to the longest sequence: every key (B, N, ...) plus "mask" (B, N) bool."""
    n = max(len(b["x"]) for b in batch)
    out = {}
    for key in batch[0]:
        first = batch[0][key]
        t = torch.zeros((len(batch), n, *first.shape[1:]), dtype=first.dtype)
        for i, b in enumerate(batch):
            t[i, :len(b[key])] = b[key]
        out[key] = t
    out["mask"] = torch.zeros(len(batch), n, dtype=torch.bool)
    for i, b in enumerate(batch):
        out["mask"][i, :len(b["x"])] = True
    return out
