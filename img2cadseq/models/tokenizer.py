"""The tokenizer: the three trained level VQ-VAEs (`models.vqvae`, and each level's
residual codebooks where the run has them) that turn program features into token
sequences (`encode`) and sequences back into features and programs (`decode`), over the
token grammar of `encoding.tokens`. Decoding is lenient where a lossy code makes a
program almost valid (loops snapped closed, near-zero chords read as circles) and
reports what it cannot read. The tokenizer's `encoding` ("hierarchical", or the
ablation's "flat", `encoding.flat`) is the one its codecs were trained on."""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from img2cadseq.cad.errors import CADError
from img2cadseq.cad.program import CADProgram
from img2cadseq.config import ConfigError
from img2cadseq.encoding.hierarchy import HierarchyConfig, ProgramFeatures
from img2cadseq.encoding.tokens import (
    LENIENT,
    LEVEL_ORDER,
    ProgramCodes,
    TokenError,
    TokenLayout,
    assemble,
    features_to_program,
    parse,
    row_at,
)
from img2cadseq.models.level_sequences import level_sequences, network_input
from img2cadseq.models.levels import CC_EOS_CLASS
from img2cadseq.models.residual_codebooks import ResidualCodebooks
from img2cadseq.models.vqvae import load_state


def _pad_batch(seqs: list[np.ndarray], value=0) -> tuple[torch.Tensor, torch.Tensor]:
    n = max(len(s) for s in seqs)
    first = np.asarray(seqs[0])
    out = np.full((len(seqs), n, *first.shape[1:]), value, dtype=first.dtype)
    mask = np.zeros((len(seqs), n), bool)
    for i, s in enumerate(seqs):
        out[i, :len(s)] = s
        mask[i, :len(s)] = True
    return torch.from_numpy(out), torch.from_numpy(mask)


def _group_batch(chunk: list, groups: list) -> torch.Tensor:
    return _pad_batch([np.asarray(g if g is not None else np.zeros(len(r)), np.int64)
                       for r, g in zip(chunk, groups)])[0]


def level_codes(model, codec, sequences: list[np.ndarray], groups: list, batch_size: int = 512,
                device="cpu") -> list[np.ndarray]:
    """Raw row sequences of one level -> their VQ-VAE codes, (n,) per sequence."""
    out = []
    for a in range(0, len(sequences), batch_size):
        chunk = sequences[a:a + batch_size]
        x, mask = _pad_batch([network_input(codec, r)[0] for r in chunk])
        g = _group_batch(chunk, groups[a:a + batch_size])
        codes = model.codes(x.to(device), mask.to(device), g.to(device)).cpu().numpy()
        out += [codes[i, :len(r)] for i, r in enumerate(chunk)]
    return out


def level_values(model, code_seqs: list, groups: list, batch_size: int = 512,
                 device="cpu") -> list[tuple[np.ndarray, np.ndarray]]:
    """VQ-VAE codes of one level -> (standardised continuous values (n, n_cont), classes
    (n,)) per sequence, as the decoder reads them."""
    out = []
    for a in range(0, len(code_seqs), batch_size):
        chunk = code_seqs[a:a + batch_size]
        codes, mask = _pad_batch([np.asarray(c, np.int64) for c in chunk])
        g = _group_batch(chunk, groups[a:a + batch_size])
        cont, logits = model.decode_codes(codes.to(device), mask.to(device), g.to(device))
        cont = cont.float().cpu().numpy()
        cls = logits.argmax(-1).cpu().numpy() if logits is not None else np.zeros(mask.shape, np.int64)
        out += [(cont[i, :len(c)].astype(np.float64), cls[i, :len(c)]) for i, c in enumerate(chunk)]
    return out


def parameter_rows(codec, classes: np.ndarray) -> np.ndarray:
    """(n,) bool: the rows that carry continuous parameters (all but CC's EOS rows)."""
    return classes != CC_EOS_CLASS if codec.spec.name == "cc" else np.ones(len(classes), bool)


class HierarchicalTokenizer:
    """Program features <-> token sequences through the three level VQ-VAEs and, where the
    run has them, each level's residual codebooks.

    models: {"eb"|"sp"|"cc": (LevelVQVAE, FeatureCodec)}, all three on one encoding
    (ConfigError otherwise); residuals: {level: ResidualCodebooks} (levels without one
    have no residual stage); layout defaults to the models' codebook sizes and `seq_len`
    (set it with `fit_length`).
    """

    def __init__(self, models: dict, seq_len: int = 0, device: str | torch.device = "cpu", batch_size: int = 512,
                 residuals: dict | None = None):
        self.encoding = shared_encoding({k: c for k, (_, c) in models.items()})
        self.models = {k: (m.eval().to(device), c) for k, (m, c) in models.items()}
        self.residuals = {k: r for k, r in (residuals or {}).items() if r is not None and r.stages}
        sizes = {k: m.cfg.codebook_size for k, (m, _) in self.models.items()}
        stages = {f"{k}_stages": r.stages for k, r in self.residuals.items()}
        residual_size = max((r.size for r in self.residuals.values()), default=0)
        self.layout = TokenLayout(sizes["eb"], sizes["sp"], sizes["cc"], seq_len, residual_size, **stages)
        self.device, self.batch_size = torch.device(device), batch_size

    @classmethod
    def load(cls, vqvae_dir: str | Path, seq_len: int = 0, device="cpu") -> "HierarchicalTokenizer":
        """From `<run>/vqvae/{eb,sp,cc}/model.pt`."""
        models, residuals = {}, {}
        for level in LEVEL_ORDER:
            path = Path(vqvae_dir) / level / "model.pt"
            if not path.is_file():
                raise FileNotFoundError(f"{path}: no trained {level} VQ-VAE (run jobs/train_vqvae.py --level {level})")
            try:  # tensors and plain data only: a pickled object in a shared run folder never runs
                state = torch.load(path, map_location="cpu", weights_only=True)
            except Exception as e:
                raise ConfigError(f"{path}: not a plain torch export (loaded with weights_only=True; "
                                  f"retrain or re-export it)") from e
            models[level] = load_state(state)
            residuals[level] = ResidualCodebooks.from_state_dict(state.get("residual"))
        return cls(models, seq_len, device, residuals=residuals)

    # --- per level, batched -------------------------------------------------------------

    def _level_codes(self, level: str, sequences: list[np.ndarray], groups: list) -> list[tuple[np.ndarray, list]]:
        """(VQ-VAE codes (n,), residual codes per row) per sequence; EOS rows have none."""
        model, codec = self.models[level]
        codes = level_codes(model, codec, sequences, groups, self.batch_size, self.device)
        residual = self.residuals.get(level)
        if residual is None:
            return [(c, []) for c in codes]
        out = []
        for rows, c, (cont, _) in zip(sequences, codes, level_values(model, codes, groups, self.batch_size,
                                                                    self.device)):
            _, target, cls = network_input(codec, rows)
            res = residual.encode(residual.vectors(target, cls) - residual.origin(cont))
            keep = parameter_rows(codec, cls)
            out.append((c, [res[k].tolist() if keep[k] else [] for k in range(len(rows))]))
        return out

    def _level_rows(self, level: str, code_seqs: list[list[int]], groups: list,
                    residual_seqs: list | None = None) -> list[np.ndarray]:
        model, codec = self.models[level]
        residual = self.residuals.get(level)
        out = []
        for i, (cont, cls) in enumerate(level_values(model, code_seqs, groups, self.batch_size, self.device)):
            rows = residual_seqs[i] if residual_seqs is not None and i < len(residual_seqs) else []
            if residual is not None and rows:
                res = np.full((len(cont), residual.stages), -1, np.int64)
                for k, r in enumerate(rows[:len(cont)]):
                    res[k, :min(len(r), residual.stages)] = r[:residual.stages]
                values, classes = residual.split(residual.origin(cont) + residual.decode(res))
                # a row without residual codes (an EOS row, or a lenient parse's) keeps the decoder's reading
                coded = (res >= 0).any(1)
                cont = np.where(coded[:, None], values, cont)
                if classes is not None:
                    cls = np.where(coded, classes, cls)
            out.append(codec.decode(cont, cls))
        return out

    # --- programs -----------------------------------------------------------------------

    def encode_codes(self, programs: list[dict]) -> list[ProgramCodes]:
        """Feature dicts ({"eb", "sp", "sp_block", "cc", "cc_loop"}) -> codes per program."""
        per_level = {}
        for level in LEVEL_ORDER:
            seqs, groups = level_sequences(level, programs)
            per_level[level] = self._level_codes(level, seqs, groups)
        result, loop = [], 0
        for i, p in enumerate(programs):
            n_loops = len(p["sp"])
            eb, eb_res = per_level["eb"][i]
            sp, sp_res = per_level["sp"][i]
            loops = per_level["cc"][loop:loop + n_loops]
            codes = ProgramCodes(eb.tolist(), sp.tolist(), np.asarray(p["sp_block"]).tolist(),
                                 [c.tolist() for c, _ in loops])
            if self.residuals:
                codes.eb_res = eb_res or [[] for _ in codes.eb]
                codes.sp_res = sp_res or [[] for _ in codes.sp]
                codes.cc_res = [r or [[] for _ in c] for c, r in loops]
            result.append(codes)
            loop += n_loops
        return result

    def encode(self, programs: list[dict], pad: bool = True) -> list[list[int]]:
        return [assemble(c, self.layout, pad) for c in self.encode_codes(programs)]

    def fit_length(self, sequences: list[list[int]]) -> None:
        """Set seq_len to the longest unpadded sequence (END included)."""
        self.layout = replace(self.layout, seq_len=max(len(s) for s in sequences))

    def decode_features(self, codes: list[ProgramCodes]) -> list[ProgramFeatures]:
        eb = self._level_rows("eb", [c.eb for c in codes], [None] * len(codes), [c.eb_res for c in codes])
        sp = self._level_rows("sp", [c.sp for c in codes], [c.sp_block for c in codes], [c.sp_res for c in codes])
        loops = [lp for c in codes for lp in c.cc]
        loop_res = [row_at(c.cc_res, j) for c in codes for j in range(len(c.cc))]
        cc = self._level_rows("cc", loops, [None] * len(loops), loop_res)
        out, k = [], 0
        for i, c in enumerate(codes):
            rows = cc[k:k + len(c.cc)]
            k += len(c.cc)
            out.append(ProgramFeatures(eb[i], sp[i], np.asarray(c.sp_block, np.int64),
                                       np.concatenate(rows).reshape(-1, 8),
                                       np.concatenate([np.full(len(r), j) for j, r in enumerate(rows)]).astype(np.int64)))
        return out

    def decode(self, sequences, name_prefix: str = "sample", strict: bool = False,
               cfg: HierarchyConfig = LENIENT) -> list[CADProgram | Exception]:
        """Token sequences -> programs; an entry is the exception when a sequence cannot
        be read (TokenError) or its features do not form a program. Not strict: tokens
        that belong to nothing are left out (see `parse`). cfg: the lossy decoding's
        leniency (`encoding.tokens.LENIENT`: gaps closed, crossing loops separated)."""
        parsed: list[ProgramCodes | Exception] = []
        for seq in sequences:
            try:
                codes = parse(seq, self.layout, strict=strict)
                self._check_lengths(codes)
                parsed.append(codes)
            except TokenError as e:
                parsed.append(e)
        good = [p for p in parsed if isinstance(p, ProgramCodes)]
        feats = iter(self.decode_features(good) if good else [])
        out = []
        for i, p in enumerate(parsed):
            if isinstance(p, Exception):
                out.append(p)
                continue
            try:
                out.append(features_to_program(next(feats), f"{name_prefix}_{i:05d}", cfg, encoding=self.encoding))
            except (CADError, ValueError, ZeroDivisionError) as e:
                out.append(e)
        return out

    def _check_lengths(self, codes: ProgramCodes) -> None:
        for level, seqs in (("eb", [codes.eb]), ("sp", [codes.sp]), ("cc", codes.cc)):
            limit = self.models[level][0].cfg.max_len
            if max(len(s) for s in seqs) > limit:
                raise TokenError(f"{level}: more than {limit} rows in one sequence")


def shared_encoding(codecs: dict) -> str:
    """The one encoding of a tokenizer's codecs ({level: FeatureCodec}); ConfigError on a mix."""
    found = {level: codec.spec.encoding for level, codec in codecs.items()}
    if len(set(found.values())) != 1:
        raise ConfigError("the VQ-VAE levels were trained on different encodings: "
                          + ", ".join(f"{level} {enc}" for level, enc in sorted(found.items())))
    return next(iter(found.values()))
