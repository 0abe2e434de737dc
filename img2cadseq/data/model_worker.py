"""The per-model time limit of the prepare job: what runs in the isolated child.

Each record-building worker (`shard_work.ShardBuilder`) keeps one persistent child process
(`isolated.IsolatedWorker`) and builds every model in it with `build`, under
`resources.model_timeout_s`. A model that hangs in OpenCascade is killed with its child
after the limit, becomes a `Timeout` error row, and the next model gets a fresh child;
the child otherwise lives as long as its worker, so the limit costs one pickled record
through a socket per model, not a process start.

The child keeps its RecordConfig and its renderer (one offscreen GL context) between
calls; it dies with its parent (isolated.py), so a worker SIGKILLed while its child is
stuck in native code leaves nothing behind.
"""
from __future__ import annotations

import importlib
import os

from img2cadseq.config import RecordConfig, from_dict

_state: dict = {}


def _setup(record_config: dict):
    if _state.get("config") != record_config:
        _state.update(config=record_config, cfg=from_dict(RecordConfig, record_config), renderer=None)
    return _state["cfg"]


def _renderer(item: dict):
    cfg = _state["cfg"]
    if _state["renderer"] is None and cfg.render and item["source"] != "printcad":
        from img2cadseq.geometry.render import MeshRenderer  # VTK: loaded only where it is needed
        _state["renderer"] = MeshRenderer(cfg.image_size)
    return _state["renderer"]


def start(record_config: dict, renderer: bool) -> int:
    """Warm a fresh child up (imports, the renderer) so that a model's time limit
    counts the model alone; returns the child's pid."""
    importlib.import_module("img2cadseq.data.records")  # OpenCascade: the slow imports
    _setup(record_config)
    if renderer:
        _renderer({"source": ""})
    return os.getpid()


def build(item: dict, record_config: dict) -> tuple[dict | None, dict | None]:
    """(record, None) or (None, error row) of one model, as `records.try_build_record`."""
    from img2cadseq.data.records import try_build_record  # OCC: loaded only where it is needed
    cfg = _setup(record_config)
    return try_build_record(item, cfg, _renderer(item))
