"""Train / validation / test splits.

The official DeepCAD split file (keys train, validation, test; ids such as
"0000/00000007") is used for every id it knows; an id is matched by its full form or by
its last path component (a flat folder of 00000007.json files). Any other id gets a
deterministic 80/10/10 split from a hash of the id, so the same model always lands in
the same split whatever else is in the dataset.
"""
from __future__ import annotations

import hashlib
import json
from collections import Counter
from pathlib import Path

from img2cadseq.cad.errors import InvalidInputError

SPLITS = ("train", "val", "test")
# the held-out half of the 200 real cadprompt parts, kept out of every training set
# (`--split-file cadprompt`); NAMED_SPLITS maps such names to the files shipped here
CADPROMPT_SPLIT = Path(__file__).with_name("cadprompt_split.json")
NAMED_SPLITS = {"cadprompt": CADPROMPT_SPLIT}
_OFFICIAL_NAMES = {"train": "train", "validation": "val", "val": "val", "test": "test"}
HASHED_FRACTIONS = (0.8, 0.1, 0.1)


def hashed_split(model_id: str) -> str:
    u = int(hashlib.sha1(model_id.encode()).hexdigest()[:12], 16) / float(1 << 48)
    return "train" if u < HASHED_FRACTIONS[0] else "val" if u < HASHED_FRACTIONS[0] + HASHED_FRACTIONS[1] else "test"


def load_official_split(path: str | Path) -> dict[str, str]:
    """id -> split, with each id also reachable by its last path component."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError) as e:
        raise InvalidInputError(f"{path}: not a readable split file ({e})") from None
    if not isinstance(data, dict) or not set(data) & set(_OFFICIAL_NAMES):
        raise InvalidInputError(f"{path}: a split file needs keys train, validation, test")
    table: dict[str, str] = {}
    for key, ids in data.items():
        split = _OFFICIAL_NAMES.get(key)
        if split is None:
            continue
        for model_id in ids:
            table[model_id] = split
            table.setdefault(model_id.rsplit("/", 1)[-1], split)
    return table


def assign_splits(items: list[dict], official: dict[str, str] | None) -> dict:
    """Set item["split"] for every item; returns the summary stored in the manifest."""
    official = official or {}
    methods: Counter = Counter()
    for item in items:
        model_id = item["id"]
        split = official.get(model_id) or official.get(model_id.rsplit("/", 1)[-1])
        methods["official" if split else "hashed"] += 1
        item["split"] = split or hashed_split(model_id)
    counts = Counter(item["split"] for item in items)
    method = "official" if methods["official"] and not methods["hashed"] else \
        "hashed" if not methods["official"] else "official+hashed"
    return {"method": method, "official_matched": methods["official"], "hashed": methods["hashed"],
            "fractions_when_hashed": list(HASHED_FRACTIONS),
            "counts": {s: counts.get(s, 0) for s in SPLITS},
            "ids": {s: sorted(i["id"] for i in items if i["split"] == s) for s in SPLITS}}
