"""A run's retrieval library: its training parts, each with its point embedding and its
program, for the retrieval baseline and for the product's retrieved candidates.

    <run>/align/retrieval.npz
        ids (T,) str           training model ids
        embeddings (T, D) f32  the mean of each model's ground-truth z_P draws in the
                               condition bank, L2-normalised
        program_bytes (B,) u8  each model's DeepCAD JSON (the normalised frame of the data),
        program_offsets (T+1,) UTF-8, one after another: program i is bytes [off[i], off[i+1])

Written next to the condition bank by the alignment stage (`train align`, also with
--bank-only), from the bank and the prepared data's programs; a plain npz read with
allow_pickle=False (bytes and offsets: a string array would be as wide as the longest
program, times T). The nearest parts to a query are those of highest cosine between its
z_P and the embeddings.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from img2cadseq.atomic import replacing
from img2cadseq.config import ConfigError
from img2cadseq.runs.layout import RunLayout


@dataclass
class RetrievalLibrary:
    ids: list[str]             # (T,)
    embeddings: torch.Tensor   # (T, D) float32, unit rows
    programs: list[str]        # (T,) DeepCAD JSON

    def __len__(self) -> int:
        return len(self.ids)

    @classmethod
    def from_bank(cls, bank_path: str | Path, programs: dict[str, str]) -> "RetrievalLibrary":
        """The training models of a condition bank that have a program (`programs`: {id:
        DeepCAD JSON}); their ground-truth draws averaged (every draw when the bank holds
        no ground-truth source)."""
        bank_path = Path(bank_path)
        if not bank_path.is_file():
            raise ConfigError(f"{bank_path}: no condition bank (jobs/train_align.py builds it)")
        with np.load(bank_path, allow_pickle=False) as b:
            ids, splits, z, sources = b["ids"].tolist(), b["splits"], b["z"], b["sources"].tolist()
        truth = [j for j, s in enumerate(sources) if s == "points"] or list(range(len(sources)))
        keep = [i for i, (m, s) in enumerate(zip(ids, splits)) if s == "train" and m in programs]
        if not keep:
            raise ConfigError(f"{bank_path}: no training model with a program to retrieve")
        emb = torch.from_numpy(z[keep][:, truth].mean(1).astype(np.float32))
        kept = [ids[i] for i in keep]
        return cls(kept, torch.nn.functional.normalize(emb, dim=-1), [programs[m] for m in kept])

    @classmethod
    def load(cls, path: str | Path) -> "RetrievalLibrary":
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as f:
                ids, emb = f["ids"].tolist(), f["embeddings"].astype(np.float32)
                blob, off = f["program_bytes"].tobytes(), f["program_offsets"].astype(np.int64)
            programs = [blob[a:b].decode("utf-8") for a, b in zip(off[:-1], off[1:])]
        except (OSError, ValueError, KeyError, UnicodeDecodeError) as e:
            raise ConfigError(f"{path}: not a retrieval library ({type(e).__name__}: {e})") from None
        if emb.ndim != 2 or len(ids) != len(emb) or len(programs) != len(ids) or not ids:
            raise ConfigError(f"{path}: not a retrieval library (ids, embeddings and programs disagree)")
        return cls(ids, torch.nn.functional.normalize(torch.from_numpy(emb), dim=-1), programs)

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        encoded = [p.encode("utf-8") for p in self.programs]
        offsets = np.concatenate([[0], np.cumsum([len(b) for b in encoded])]).astype(np.int64)
        with replacing(path) as tmp, open(tmp, "wb") as f:  # a file object: savez appends no suffix
            np.savez_compressed(f, ids=np.array(self.ids), embeddings=self.embeddings.numpy().astype(np.float32),
                                program_bytes=np.frombuffer(b"".join(encoded), np.uint8), program_offsets=offsets)
        return path

    def nearest(self, z: torch.Tensor, k: int = 1) -> list[tuple[int, float]]:
        """The k library rows nearest a query z_P (D,) or (1, D): [(row, cosine)], nearest first."""
        q = torch.nn.functional.normalize(z.detach().float().reshape(-1).cpu(), dim=0)
        sim = self.embeddings @ q
        top = torch.topk(sim, min(int(k), len(self.ids)))
        return [(int(j), float(s)) for s, j in zip(top.values, top.indices)]


def load_retrieval_library(run: str | Path) -> RetrievalLibrary | None:
    """The run's library (`<run>/align/retrieval.npz`), or None when it has none."""
    path = RunLayout(run).retrieval_library
    return RetrievalLibrary.load(path) if path.is_file() else None


__all__ = ["RetrievalLibrary", "load_retrieval_library"]
