"""How well a level's tokens keep its rows: the residual codebooks fitted on what the
VQ-VAE's codes leave, and DeepCAD's parameter accuracy with 0..R residual stages."""
from __future__ import annotations

import numpy as np

from ..data.level_datasets import level_sequences, network_input
from ..models.levels import FeatureCodec
from ..models.residual_codebooks import ResidualCodebooks
from .tokens import level_codes, level_values, parameter_rows


def _decoded_parameters(model, codec: FeatureCodec, programs: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """(truth (M, n_cont), VQ-VAE decoding (M, n_cont)), standardised, over every row of
    `programs` that carries parameters (CC's EOS rows left out), through the codes only."""
    seqs, groups = level_sequences(model.cfg.level, programs)
    keep = [i for i, r in enumerate(seqs) if len(r) and len(r) <= model.cfg.max_len]
    seqs, groups = [seqs[i] for i in keep], [groups[i] for i in keep]
    model.eval()
    values = level_values(model, level_codes(model, codec, seqs, groups), groups)
    truth, decoded = [], []
    for rows, (cont, _) in zip(seqs, values):
        _, target, cls = network_input(codec, rows)
        real = parameter_rows(codec, cls)
        truth.append(target[real])
        decoded.append(cont[real])
    n = len(codec.spec.continuous)
    return (np.concatenate(truth).reshape(-1, n).astype(np.float64) if truth else np.zeros((0, n)),
            np.concatenate(decoded).reshape(-1, n) if decoded else np.zeros((0, n)))


def fit_residuals(model, codec: FeatureCodec, programs: list[dict], stages: int, size: int,
                  seed: int = 0) -> ResidualCodebooks:
    """The level's residual codebooks, fitted on what the VQ-VAE's codes leave of the
    training rows (`models.residual_codebooks`)."""
    truth, decoded = _decoded_parameters(model, codec, programs)
    return ResidualCodebooks.fit(truth - decoded, codec.periods(), stages, size, seed)


def accuracy_by_stages(model, codec: FeatureCodec, residual: ResidualCodebooks | None,
                       programs: list[dict]) -> list[float]:
    """DeepCAD's parameter accuracy of the tokens with 0, 1, ..., R residual stages (0: the
    VQ-VAE code alone), on `programs`."""
    truth, decoded = _decoded_parameters(model, codec, programs)
    if not len(truth):
        return []
    stages = residual.stages if residual is not None else 0
    codes = residual.encode(truth - decoded) if stages else np.zeros((len(truth), 0), np.int64)
    return [float(codec.within_tolerance(decoded + (residual.decode(codes[:, :r]) if r else 0.0), truth).mean())
            for r in range(stages + 1)]
