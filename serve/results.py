"""The folder of request results: one sub-folder per request id, kept until it is older
than `max_age_s` or the folder holds more than `max_bytes` (oldest deleted first)."""
from __future__ import annotations

import re
import shutil
import time
import uuid
from pathlib import Path

ID_PATTERN = re.compile(r"^[0-9a-f]{32}$")
NAME_PATTERN = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,80}$")
MEDIA_TYPES = {".step": "application/step", ".json": "application/json", ".py": "text/x-python",
               ".png": "image/png", ".stl": "model/stl", ".jpg": "image/jpeg",
               ".ply": "application/octet-stream", ".glb": "model/gltf-binary"}


class ResultStore:
    def __init__(self, root: str | Path, max_age_s: float, max_bytes: int):
        self.root = Path(root).resolve()
        self.root.mkdir(parents=True, exist_ok=True)
        self.max_age_s, self.max_bytes = max_age_s, max_bytes

    def new(self) -> tuple[str, Path]:
        """A fresh (id, folder)."""
        rid = uuid.uuid4().hex
        folder = self.root / rid
        folder.mkdir()
        return rid, folder

    def path(self, rid: str, name: str) -> Path | None:
        """The file `name` of request `rid`, or None (also for any name that is not a plain file name)."""
        if not ID_PATTERN.match(rid) or not NAME_PATTERN.match(name):
            return None
        path = self.root / rid / name
        return path if path.is_file() else None

    def prune(self, now: float | None = None) -> int:
        """Delete what is too old, then the oldest until under max_bytes; returns how many went."""
        now = time.time() if now is None else now
        entries = []
        for folder in self.root.iterdir():
            if not (folder.is_dir() and ID_PATTERN.match(folder.name)):
                continue
            try:
                stat = folder.stat()
                size = sum(f.stat().st_size for f in folder.iterdir() if f.is_file())
            except FileNotFoundError:  # another replica pruned it meanwhile
                continue
            entries.append((stat.st_mtime, size, folder))
        entries.sort()
        total = sum(size for _, size, _ in entries)
        removed = 0
        for mtime, size, folder in entries:
            if now - mtime <= self.max_age_s and total <= self.max_bytes:
                break
            shutil.rmtree(folder, ignore_errors=True)
            total -= size
            removed += 1
        return removed
