"""The items (model descriptions) of each source, sorted by id.

- synth: parts `0..n-1` of a generator (families, random or mix) with a seed
  (`synth.generators.generate_part`); the item names its generator. Near-duplicate
  random parts are not dropped here: that needs every earlier part built first.
- deepcad: every `*.json` under the input folder except the split file; the id is the
  path relative to the folder without the suffix ("0000/00000007" in the DeepCAD
  layout, "00000007" in a flat folder).
- abc: every `*.step` / `*.stp` under the input folder, ids as for deepcad.
- printcad: one folder per model (its name is the id) holding exactly one CAD file
  (`*.json` DeepCAD program or `*.step`/`*.stp`) and one to four photos
  (`*.jpg`, `*.jpeg`, `*.png`, taken in name order):

      printcad/
        part_0001/
          part_0001.step        (or model.json, ...)
          view_0.jpg  view_1.jpg  view_2.jpg  view_3.jpg

  A folder that breaks the layout still becomes an item, carrying the reason, so that
  it ends up in the errors table instead of stopping the job.
"""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from img2cadseq.cad.errors import InvalidInputError
from img2cadseq.synth.generators import DEFAULT_GENERATOR, part_name

SOURCES = ("synth", "deepcad", "abc", "printcad")
PROGRAM_SUFFIXES = (".json",)
STEP_SUFFIXES = (".step", ".stp")
SPLIT_FILE_NAME = "train_val_test_split.json"
PHOTO_SUFFIXES = (".jpg", ".jpeg", ".png")
MAX_PHOTOS = 4


def _files(root: Path, suffixes: tuple[str, ...]) -> list[Path]:
    return sorted(p for p in root.rglob("*") if p.is_file() and p.suffix.lower() in suffixes
                  and p.name != SPLIT_FILE_NAME)


def _file_items(root: Path, suffixes: tuple[str, ...], source: str) -> list[dict]:
    return [{"id": p.relative_to(root).with_suffix("").as_posix(), "source": source, "path": str(p)}
            for p in _files(root, suffixes)]


def synth_items(n: int, seed: int, generator: str = DEFAULT_GENERATOR,
                family_names: Sequence[str] = ()) -> list[dict]:
    items = [{"id": part_name(i, seed, generator, family_names or None), "source": "synth", "index": i, "seed": seed}
             for i in range(n)]
    for item in items:  # the default's items stay as they were (their fingerprints too)
        if generator != DEFAULT_GENERATOR:
            item["generator"] = generator
        if family_names:
            item["families"] = list(family_names)
    return items


def printcad_item(folder: Path) -> dict:
    item = {"id": folder.name, "source": "printcad", "path": "", "photos": []}
    cad = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in PROGRAM_SUFFIXES + STEP_SUFFIXES)
    photos = sorted(p for p in folder.rglob("*") if p.is_file() and p.suffix.lower() in PHOTO_SUFFIXES)
    if len(cad) != 1:
        item["error"] = f"expected one CAD file (.json/.step) in {folder.name}, found {len(cad)}"
    elif not photos:
        item["error"] = f"no photos (.jpg/.jpeg/.png) in {folder.name}"
    elif len(photos) > MAX_PHOTOS:
        item["error"] = f"{len(photos)} photos in {folder.name}; at most {MAX_PHOTOS}"
    if cad:
        item["path"] = str(cad[0])
    item["photos"] = [str(p) for p in photos[:MAX_PHOTOS]]
    return item


def list_items(source: str, input_dir: str | None, synth_n: int = 0, synth_seed: int = 0,
               limit: int | None = None, synth_generator: str = DEFAULT_GENERATOR,
               synth_families: Sequence[str] = ()) -> list[dict]:
    if source not in SOURCES:
        raise InvalidInputError(f"unknown source {source!r}; choose one of {', '.join(SOURCES)}")
    if source == "synth":
        items = synth_items(synth_n, synth_seed, synth_generator, synth_families)
    else:
        if not input_dir:
            raise InvalidInputError(f"--source {source} needs --input FOLDER")
        root = Path(input_dir)
        if not root.is_dir():
            raise InvalidInputError(f"{root}: no such folder")
        if source == "deepcad":
            items = _file_items(root, PROGRAM_SUFFIXES, source)
        elif source == "abc":
            items = _file_items(root, STEP_SUFFIXES, source)
        else:
            items = [printcad_item(d) for d in sorted(root.iterdir()) if d.is_dir()]
    items.sort(key=lambda it: it["id"])
    if limit is not None:
        items = items[:limit]
    if not items:
        raise InvalidInputError(f"no {source} models found" + (f" in {input_dir}" if input_dir else ""))
    return items
