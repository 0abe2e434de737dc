"""Files that are whole or absent: write to a hidden temporary beside the target, then
rename it into place (`os.replace` is atomic on one file system).

Used by the prepared shards and markers (`data/shards.py`), every exported model and
checkpoint (`plainfile.save_plain`) and the condition bank (`train/condition_bank.py`).
"""
from __future__ import annotations

import contextlib
import os
from pathlib import Path


def temporary_path(path: Path) -> Path:
    """Where `path` is written before it is renamed into place: a hidden `.tmp` beside it
    (`.shard-00003.parquet.<pid>.tmp`), which neither a `*.parquet` glob nor pyarrow's
    dataset discovery (it skips names starting with ".") takes for a finished file."""
    return path.with_name(f".{path.name}.{os.getpid()}.tmp")


@contextlib.contextmanager
def replacing(path: Path):
    """Yield `temporary_path(path)` to write; rename it into place when the block ends,
    remove it when the block fails (a full disk), so a file on disk under its own name is
    always complete and a writer killed mid-write leaves only its temporary."""
    tmp = temporary_path(path)
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
