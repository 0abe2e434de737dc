"""The plain torch file format every checkpoint and export uses: tensors and plain data
only, written atomically, read with weights_only=True (a pickled object is refused)."""
from __future__ import annotations

import warnings
from pathlib import Path

import torch

from img2cadseq.atomic import replacing
from img2cadseq.config import ConfigError
from img2cadseq.reasons import names_a_python_exception


def save_plain(obj: dict, path: str | Path) -> None:
    """torch.save to a temporary name beside `path`, then rename: a writer killed mid-write
    (or a full disk) leaves the previous file, never a truncated one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with replacing(path) as tmp:
        torch.save(obj, tmp)


def _load_failure(e: Exception) -> str:
    """The informative part of torch's refusal (its message is mostly advice to load with
    weights_only=False, which is wrong advice for a file from someone else)."""
    text = " ".join(str(e).split())
    if "WeightsUnpickler error:" in text:
        text = "a pickled object or instruction: " + text.split("WeightsUnpickler error:", 1)[1].split(" Check the")[0]
    text = text.strip()[:160]
    return "not a torch file we can read" if names_a_python_exception(text) else text


def load_plain(path: str | Path) -> dict:
    """A torch file of tensors and plain data only (weights_only=True: a pickled object in
    it is refused with one line, and never runs)."""
    try:
        with warnings.catch_warnings():  # torch warns about a foreign pickle protocol: the error says enough
            warnings.simplefilter("ignore")
            return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises UnpicklingError, RuntimeError, EOFError, ... for what it refuses
        reason = _load_failure(e)
        raise ConfigError(f"{path}: not a plain torch export (loaded with weights_only=True, so only tensors "
                          f"and plain data are accepted; refused {reason})") from None


def load_export(path: Path, kind: str, what: str) -> dict:
    if not path.is_file():
        raise ConfigError(f"{path}: no {what}")
    state = load_plain(path)
    if not isinstance(state, dict) or state.get("kind") != kind:
        raise ConfigError(f"{path}: not a {what} export")
    return state
