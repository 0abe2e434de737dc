"""Parquet shards of records: the schema, the atomic writer and a row reader.

Fixed-size arrays (points, images, cameras) are stored flat as fixed-size lists and
variable ones (the EB/SP/CC features, per-face primitive types) as lists; the schema's
metadata keeps each array column's shape (`-1` for the variable axis), so readers get
numpy arrays back without copying through Python lists. Each row is its own row group,
so a reader can fetch one model without decoding the whole shard.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from img2cadseq.atomic import replacing
from img2cadseq.config import RecordConfig
from img2cadseq.geometry.raycast import N_LAYERS

STRING_COLUMNS = ("id", "source", "split", "tier", "program_json")
TIMING_COLUMNS = ("t_load", "t_compile", "t_tessellate", "t_sample", "t_encode", "t_render", "t_layers")
ERROR_COLUMNS = ("id", "source", "path", "error_type", "reason")


def array_shapes(cfg: RecordConfig) -> dict[str, tuple[tuple, str]]:
    """Array column -> (shape, numpy dtype); -1 marks a variable-length leading axis."""
    n, v, s, g = cfg.n_points, cfg.n_views, cfg.image_size, cfg.layer_size
    return {
        "translate": ((3,), "float64"),
        "points": ((n, 3), "float32"), "normals": ((n, 3), "float32"),
        "face_id": ((n,), "int32"), "primitive": ((n,), "int8"), "sharp_distance": ((n,), "float32"),
        "face_primitive": ((-1,), "int8"),
        "eb": ((-1, 10), "float32"), "sp": ((-1, 4), "float32"), "cc": ((-1, 8), "float32"),
        "sp_block": ((-1,), "int32"), "cc_loop": ((-1,), "int32"),
        "images": ((v, s, s, 3), "uint8"), "view_mask": ((v,), "bool"),
        "camera_intrinsics": ((v, 3, 3), "float32"), "camera_extrinsics": ((v, 4, 4), "float32"),
        "camera_angles": ((v, 2), "float32"),
        "layer_depth": ((v, N_LAYERS, g, g), "float16"),  # distances 2-4.3: float16 steps of at most 0.004
    }


def _array_column(rows: list[dict], name: str, shape: tuple, dtype: str) -> pa.Array:
    values = [np.asarray(r[name], dtype=dtype).reshape(-1) for r in rows]
    flat = pa.array(np.concatenate(values) if values else np.zeros(0, dtype))
    if shape[0] != -1:
        return pa.FixedSizeListArray.from_arrays(flat, int(np.prod(shape)))
    offsets = np.concatenate([[0], np.cumsum([len(x) for x in values])]).astype(np.int32)
    return pa.ListArray.from_arrays(pa.array(offsets), flat)


def records_to_table(rows: list[dict], cfg: RecordConfig) -> pa.Table:
    shapes = array_shapes(cfg)
    columns = {c: pa.array([r[c] for r in rows], pa.string()) for c in STRING_COLUMNS}
    columns["scale"] = pa.array([r["scale"] for r in rows], pa.float64())
    columns["n_faces"] = pa.array([r["n_faces"] for r in rows], pa.int32())
    for name, (shape, dtype) in shapes.items():
        columns[name] = _array_column(rows, name, shape, dtype)
    for c in TIMING_COLUMNS:
        columns[c] = pa.array([float(r.get(c, 0.0)) for r in rows], pa.float64())
    meta = {"img2cadseq.shapes": json.dumps({k: [list(s), d] for k, (s, d) in shapes.items()})}
    return pa.table(columns).replace_schema_metadata(meta)


def temporary_leftovers(folder: Path, name: str) -> list[Path]:
    """The temporaries of `folder/name` that writers killed mid-write left behind."""
    return sorted(folder.glob(f".{name}.*.tmp"))


def write_atomically(table: pa.Table, path: Path, row_group_size: int | None = None) -> None:
    """A parquet file written through `replacing` (its folder made first)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with replacing(path) as tmp:
        pq.write_table(table, tmp, row_group_size=row_group_size, compression="zstd", compression_level=1)


def write_text_atomically(text: str, path: Path) -> None:
    """A small text file (the JSON markers, plan and manifest) written through `replacing`."""
    with replacing(path) as tmp:
        tmp.write_text(text)


def write_shard(rows: list[dict], path: Path, cfg: RecordConfig) -> None:
    write_atomically(records_to_table(rows, cfg), path, row_group_size=1)


def error_row(item: dict, error_type: str, reason: str) -> dict:
    """One row of the errors table (ERROR_COLUMNS) for a model that has no record."""
    return {"id": item["id"], "source": item["source"], "path": str(item.get("path", "")),
            "error_type": error_type, "reason": reason}


def errors_to_table(errors: list[dict]) -> pa.Table:
    return pa.table({c: pa.array([e[c] for e in errors], pa.string()) for c in ERROR_COLUMNS})


def column_shapes(schema: pa.Schema) -> dict[str, tuple[tuple, str]]:
    meta = json.loads(schema.metadata[b"img2cadseq.shapes"])
    return {k: (tuple(s), d) for k, (s, d) in meta.items()}


def column_to_numpy(column: pa.ChunkedArray | pa.Array, shape: tuple, dtype: str) -> list[np.ndarray] | np.ndarray:
    """Fixed-size columns come back as one (rows, *shape) array; variable ones as a list."""
    arr = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    flat = arr.flatten().to_numpy(zero_copy_only=False)
    if shape[0] != -1:
        return flat.astype(dtype, copy=False).reshape((len(arr), *shape))
    offsets = arr.offsets.to_numpy()
    inner = shape[1:]
    return [flat[a:b].astype(dtype, copy=False).reshape((-1, *inner)) for a, b in zip(offsets[:-1], offsets[1:])]


class ShardFile:
    """Random access to the rows of one shard, by row group (one row each)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._file = pq.ParquetFile(self.path)
        self.shapes = column_shapes(self._file.schema_arrow)
        self.num_rows = self._file.metadata.num_rows

    def column(self, name: str) -> list:
        return self._file.read(columns=[name]).column(name).to_pylist()

    def row(self, index: int, columns: list[str]) -> dict:
        return {k: v[0] for k, v in self._decode(self._file.read_row_group(index, columns=columns), columns).items()}

    def read_columns(self, columns: list[str]) -> dict[str, list]:
        """Whole columns, one entry per row (arrays for array columns)."""
        return {k: list(v) for k, v in self._decode(self._file.read(columns=columns), columns).items()}

    def _decode(self, table: pa.Table, columns: list[str]) -> dict:
        out = {}
        for name in columns:
            if name in self.shapes:
                shape, dtype = self.shapes[name]
                out[name] = column_to_numpy(table.column(name), shape, dtype)
            else:
                out[name] = table.column(name).to_pylist()
        return out
