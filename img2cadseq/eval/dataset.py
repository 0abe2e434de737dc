"""What the evaluation reads from a prepared folder: the split of each model, its program
(DeepCAD JSON) and, for the held-out models, the render and the ground-truth points."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from img2cadseq.config import ConfigError
from img2cadseq.data.datasets import ImagePointDataset, load_program_features

SPLITS = ("train", "val", "test")
# auto: test, else val, else train; heldout: val and test together; all: every model
EVAL_SPLITS = ("auto", "test", "val", "train", "heldout", "all")


class EvalData:
    """A prepared folder seen by model id.

    programs: {id: DeepCAD JSON string} of every model with a program; split_of: {id: split}.
    `rows(split)` lists the dataset rows of a split's models that have a program, in
    manifest order; `item(row)` is that model's view-0 render (H, W, 3) uint8 and its
    ground-truth points (N, 3) float32.
    """

    def __init__(self, data: str | Path):
        self.root = Path(data)
        if not (self.root / "manifest.json").is_file():
            raise ConfigError(f"{self.root}: no manifest.json (not a prepared data folder: jobs/prepare_data.py)")
        self.programs = {p["id"]: p["program_json"] for p in load_program_features(self.root)}
        self.images = ImagePointDataset(self.root, view=0)
        self.split_of = {m: s for sh in self.images.manifest["shards"] for m, s in zip(sh["ids"], sh["splits"])}

    def rows(self, split: str) -> list[int]:
        return [i for i, m in enumerate(self.images.ids) if self.split_of[m] == split and m in self.programs]

    def ids(self, split: str) -> list[str]:
        return [self.images.ids[i] for i in self.rows(split)]

    def heldout_rows(self, split: str = "auto") -> tuple[str, list[int]]:
        """(split, rows). "auto": the test split, else val, else train (a tiny set may hold
        out nothing); "heldout": val and test; "all": every model with a program (a folder
        of out-of-distribution parts, say); or one named split."""
        if split not in EVAL_SPLITS:
            raise ConfigError(f"unknown split {split!r}; known: {', '.join(EVAL_SPLITS)}")
        if split in ("all", "heldout"):
            keep = ("val", "test") if split == "heldout" else SPLITS
            rows = [i for i, m in enumerate(self.images.ids) if m in self.programs and self.split_of[m] in keep]
            if rows:
                return split, rows
        for name in ("test", "val", "train") if split == "auto" else (split,) if split in SPLITS else ():
            rows = self.rows(name)
            if rows:
                return name, rows
        raise ConfigError(f"{self.root}: no models with a program to evaluate"
                          + ("" if split == "auto" else f" in the {split} split"))

    def item(self, row: int) -> dict:
        """{"id", "image" (H, W, 3) uint8, "points" (N, 3) float32}."""
        it = self.images[row]
        return {"id": it["id"], "image": (it["image"].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8),
                "points": it["points"].numpy()}
