"""How well a level's tokens keep its rows: the residual codebooks fitted on what the
VQ-VAE's codes leave, and DeepCAD's parameter accuracy with 0..R residual stages."""
from __future__ import annotations

import numpy as np

from img2cadseq.models.level_sequences import level_sequences, network_input
from img2cadseq.models.levels import FeatureCodec
from img2cadseq.models.residual_codebooks import ResidualCodebooks, with_classes
from img2cadseq.models.tokenizer import level_codes, level_values, parameter_rows


def _decoded_parameters(model, codec: FeatureCodec, programs: list[dict]) -> tuple[np.ndarray, ...]:
    """(truth (M, n_cont), VQ-VAE decoding (M, n_cont)) standardised, and the true classes
    (M,), over every row of `programs` that carries parameters (CC's EOS rows left out),
    through the codes only."""
    seqs, groups = level_sequences(model.cfg.level, programs)
    keep = [i for i, r in enumerate(seqs) if len(r) and len(r) <= model.cfg.max_len]
    seqs, groups = [seqs[i] for i in keep], [groups[i] for i in keep]
    model.eval()
    values = level_values(model, level_codes(model, codec, seqs, groups), groups)
    truth, decoded, classes = [], [], []
    for rows, (cont, _) in zip(seqs, values):
        _, target, cls = network_input(codec, rows)
        real = parameter_rows(codec, cls)
        truth.append(target[real])
        decoded.append(cont[real])
        classes.append(cls[real])
    n = len(codec.spec.continuous)
    if not truth:
        return np.zeros((0, n)), np.zeros((0, n)), np.zeros(0, np.int64)
    return (np.concatenate(truth).reshape(-1, n).astype(np.float64), np.concatenate(decoded).reshape(-1, n),
            np.concatenate(classes))


def fit_residuals(model, codec: FeatureCodec, programs: list[dict], stages: int, size: int,
                  seed: int = 0, base: str = "decoder") -> ResidualCodebooks:
    """The level's residual codebooks, fitted on what the VQ-VAE's codes leave of the
    training rows (base "decoder"), or on the rows' values (base "values")
    (`models.residual_codebooks`)."""
    truth, decoded, cls = _decoded_parameters(model, codec, programs)
    if base == "decoder":
        return ResidualCodebooks.fit(truth - decoded, codec.periods(), stages, size, seed, base=base)
    n_classes = codec.spec.n_classes
    periods = np.concatenate([codec.periods(), np.zeros(n_classes)])
    return ResidualCodebooks.fit(with_classes(truth, cls, n_classes), periods, stages, size, seed, base=base,
                                 classes=n_classes)


def accuracy_by_stages(model, codec: FeatureCodec, residual: ResidualCodebooks | None,
                       programs: list[dict]) -> list[float]:
    """DeepCAD's parameter accuracy of the tokens with 0, 1, ..., R residual stages (0: the
    VQ-VAE code alone), on `programs`."""
    truth, decoded, cls = _decoded_parameters(model, codec, programs)
    if not len(truth):
        return []
    stages = residual.stages if residual is not None else 0
    if not stages:
        return [float(codec.within_tolerance(decoded, truth).mean())]
    origin = residual.origin(residual.vectors(decoded, cls))
    codes = residual.encode(residual.vectors(truth, cls) - origin)
    values = [decoded] + [residual.split(origin + residual.decode(codes[:, :r]))[0] for r in range(1, stages + 1)]
    return [float(codec.within_tolerance(v, truth).mean()) for v in values]
