"""One token sequence per program over the three codebooks, and back.

Layout (ids):

    0            PAD   fills the sequence after END
    1            END   ends the program
    2 ..         EB codes  (eb_size of them): one per extrude
    .. ..        SP codes  (sp_size): one per loop
    .. ..        CC codes  (cc_size): one per curve, and one for each loop's EOS row

A program reads block by block: EB, then for each of its loops (in the SP sort order) SP
followed by the loop's CC tokens (its curves, then its EOS row), then the next EB; END
after the last loop, PAD up to `seq_len`. The level of a token is given by its id range,
so the structure needs no separators: an SP token opens a loop in the current block, a
CC token extends the current loop. `seq_len` is the longest program of the data the
layout was built from, plus END.

`HierarchicalTokenizer` holds the three trained VQ-VAEs (`models.vqvae`) and turns
program features into sequences (`encode`) and sequences into features and programs
(`decode`); decoding is lenient where a lossy code makes a program almost valid (loops
snapped closed, near-zero chords read as circles) and reports what it cannot read. The
tokenizer's `encoding` ("hierarchical", or the ablation's "flat", `encoding.flat`) is
the one its codecs were trained on; it picks the decoder.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from ..cad.errors import CADError, InvalidProgramError
from ..cad.program import CADProgram
from ..config import ConfigError
from .flat import decoder_for
from .hierarchy import HierarchyConfig, ProgramFeatures

PAD, END = 0, 1
N_SPECIAL = 2
LEVEL_ORDER = ("eb", "sp", "cc")

# Decoding generated or reconstructed features: curve directions and arc sweeps within 2
# degrees of a multiple of 15 degrees snap to it, loops are closed (the gap spread over
# their vertices) when their end is within their own size (bounding-box diagonal) of the
# start, an arc row whose chord is under 0.2 radius is a circle, and arcs sweeping under
# ~0.6 degrees are lines. The closing tolerance was chosen on one set of 256 samples of
# the cpu-profile run (0.5 -> 1.0: 84.8% -> 88.7% valid) and checked on another (82.0%
# -> 86.7%); the solids are still held to BRepCheck.
LENIENT = HierarchyConfig(snap_tolerance=1.0, circle_chord_ratio=0.2, min_arc_sweep=0.01, angle_snap_deg=2.0)


class TokenError(ValueError):
    """A token sequence that does not describe a program."""


@dataclass(frozen=True)
class TokenLayout:
    """The vocabulary: PAD, END, then each level's VQ-VAE codes (eb_size, sp_size, cc_size),
    then the residual stages' codes (`models.residual_codebooks`): `residual_size` codes for
    each of a level's `<level>_stages` stages, EB's stages first, then SP's, then CC's.
    Layouts without residual stages are the paper's one token per row."""
    eb_size: int
    sp_size: int
    cc_size: int
    seq_len: int
    residual_size: int = 0
    eb_stages: int = 0
    sp_stages: int = 0
    cc_stages: int = 0

    @property
    def offsets(self) -> dict[str, int]:
        return {"eb": N_SPECIAL, "sp": N_SPECIAL + self.eb_size, "cc": N_SPECIAL + self.eb_size + self.sp_size}

    def stages(self, level: str) -> int:
        """Residual stages of a level (tokens per row after its VQ-VAE code)."""
        return getattr(self, f"{level}_stages")

    def residual_offset(self, level: str, stage: int) -> int:
        """The first token of residual stage `stage` (1-based) of a level."""
        before = sum(self.stages(lv) for lv in LEVEL_ORDER[:LEVEL_ORDER.index(level)]) + stage - 1
        return N_SPECIAL + self.eb_size + self.sp_size + self.cc_size + before * self.residual_size

    @property
    def vocab_size(self) -> int:
        stages = self.eb_stages + self.sp_stages + self.cc_stages
        return N_SPECIAL + self.eb_size + self.sp_size + self.cc_size + stages * self.residual_size

    def role(self, token: int) -> tuple[str, int]:
        """(level, stage): ('pad' | 'end', 0), or ('eb' | 'sp' | 'cc', 0) for a VQ-VAE code and
        (level, s) for residual stage s; raises TokenError outside the vocabulary."""
        if token == PAD:
            return "pad", 0
        if token == END:
            return "end", 0
        off = self.offsets
        if off["eb"] <= token < off["sp"]:
            return "eb", 0
        if off["sp"] <= token < off["cc"]:
            return "sp", 0
        if off["cc"] <= token < off["cc"] + self.cc_size:
            return "cc", 0
        if token < self.vocab_size and self.residual_size:
            k = (token - self.residual_offset("eb", 1)) // self.residual_size
            for level in LEVEL_ORDER:
                if k < self.stages(level):
                    return level, k + 1
                k -= self.stages(level)
        raise TokenError(f"token {token} is outside the vocabulary of {self.vocab_size}")

    def level_of(self, token: int) -> str:
        """'pad', 'end', 'eb', 'sp' or 'cc' (residual tokens count as their level)."""
        return self.role(token)[0]

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class ProgramCodes:
    """The codes of one program by level: eb (E,), sp (L,) with sp_block (L,), cc[j] the
    codes of loop j (its curves and its EOS row).

    Residual codes, where the layout has residual stages: eb_res[i] the residual codes of
    extrude i (at most the level's stages; fewer where a lenient parse found fewer),
    sp_res[j] of loop j, cc_res[j][k] of row k of loop j (none for EOS rows). Empty lists
    (the default) mean no residual codes.
    """
    eb: list[int] = field(default_factory=list)
    sp: list[int] = field(default_factory=list)
    sp_block: list[int] = field(default_factory=list)
    cc: list[list[int]] = field(default_factory=list)
    skipped: int = 0  # tokens a lenient parse left out
    eb_res: list[list[int]] = field(default_factory=list)
    sp_res: list[list[int]] = field(default_factory=list)
    cc_res: list[list[list[int]]] = field(default_factory=list)


def _at(rows: list, i: int) -> list:
    return rows[i] if i < len(rows) else []


def _row_tokens(layout: TokenLayout, level: str, code: int, residual: list[int]) -> list[int]:
    return [layout.offsets[level] + code] + [layout.residual_offset(level, s + 1) + c
                                             for s, c in enumerate(residual[:layout.stages(level)])]


def assemble(codes: ProgramCodes, layout: TokenLayout, pad: bool = True) -> list[int]:
    """Tokens in program order: each extrude's code, then each of its loops' code and the
    loop's curve codes; every row's residual codes right after its own code; then END."""
    seq = []
    for b, eb in enumerate(codes.eb):
        seq += _row_tokens(layout, "eb", eb, _at(codes.eb_res, b))
        for j in (j for j, blk in enumerate(codes.sp_block) if blk == b):
            seq += _row_tokens(layout, "sp", codes.sp[j], _at(codes.sp_res, j))
            loop_res = _at(codes.cc_res, j)
            for k, c in enumerate(codes.cc[j]):
                seq += _row_tokens(layout, "cc", c, _at(loop_res, k))
    seq.append(END)
    if pad:
        if len(seq) > layout.seq_len:
            raise TokenError(f"program needs {len(seq)} tokens; the layout holds {layout.seq_len}")
        seq += [PAD] * (layout.seq_len - len(seq))
    return seq


def parse(tokens, layout: TokenLayout, strict: bool = True) -> ProgramCodes:
    """Read a sequence up to END (or the first PAD).

    strict: raise TokenError when the order is not EB (SP CC+)+ ..., a block or loop is
    empty, or a residual code does not follow its row (its own code and the stages before
    it). Otherwise (for generated sequences) leave out what belongs to nothing: loops
    before the first block, curves before their block's first loop, loops with no curve,
    blocks with no loop and residual codes out of place; `codes.skipped` counts the tokens
    left out, and TokenError is raised only when no block with a loop remains.
    """
    off = layout.offsets
    # blocks: [[eb, eb_res, [[sp, sp_res, [[cc, cc_res], ...]], ...]], ...]
    blocks: list[list] = []
    skipped = 0
    last: tuple[str, list] | None = None  # (level, residual list) of the row read last

    def fail(message: str):
        nonlocal skipped
        if strict:
            raise TokenError(message)
        skipped += 1

    for pos, tok in enumerate(int(t) for t in tokens):
        level, stage = layout.role(tok)
        if level in ("end", "pad"):
            break
        if stage:
            if last is None or last[0] != level or len(last[1]) != stage - 1:
                fail(f"a residual {level} code out of place (position {pos})")
                continue
            last[1].append(tok - layout.residual_offset(level, stage))
            continue
        last = None
        if level == "eb":
            if blocks and not blocks[-1][2]:
                fail(f"block {len(blocks)} has no loop (position {pos})")
                blocks.pop()
            elif blocks and not blocks[-1][2][-1][2]:
                fail(f"loop {sum(len(b[2]) for b in blocks) - 1} has no curve (position {pos})")
                blocks[-1][2].pop()
                if not blocks[-1][2]:
                    blocks.pop()
            blocks.append([tok - off["eb"], [], []])
            last = ("eb", blocks[-1][1])
        elif level == "sp":
            if not blocks:
                fail(f"a loop before the first block (position {pos})")
                continue
            loops = blocks[-1][2]
            if loops and not loops[-1][2]:
                fail(f"loop {sum(len(b[2]) for b in blocks) - 1} has no curve (position {pos})")
                loops.pop()
            loops.append([tok - off["sp"], [], []])
            last = ("sp", loops[-1][1])
        else:
            if not blocks or not blocks[-1][2]:
                fail(f"a curve before the first loop (position {pos})")
                continue
            blocks[-1][2][-1][2].append([tok - off["cc"], []])
            last = ("cc", blocks[-1][2][-1][2][-1][1])
    if blocks and blocks[-1][2] and not blocks[-1][2][-1][2]:
        fail(f"loop {sum(len(b[2]) for b in blocks) - 1} has no curve")
        blocks[-1][2].pop()
    if blocks and not blocks[-1][2]:
        fail(f"block {len(blocks)} has no loop")
        blocks.pop()
    if not blocks:
        raise TokenError("no block")
    codes = ProgramCodes(skipped=skipped)
    residual = any(layout.stages(lv) for lv in LEVEL_ORDER)
    for b, (eb, eb_res, loops) in enumerate(blocks):
        codes.eb.append(eb)
        for sp, sp_res, curves in loops:
            codes.sp.append(sp)
            codes.sp_block.append(b)
            codes.cc.append([c for c, _ in curves])
            if residual:
                codes.sp_res.append(sp_res)
                codes.cc_res.append([r for _, r in curves])
        if residual:
            codes.eb_res.append(eb_res)
    return codes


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
    from ..data.level_datasets import network_input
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
    from ..models.levels import CC_EOS_CLASS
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
        from ..models.residual_codebooks import ResidualCodebooks
        from ..models.vqvae import load_state
        models, residuals = {}, {}
        for level in LEVEL_ORDER:
            path = Path(vqvae_dir) / level / "model.pt"
            if not path.is_file():
                raise FileNotFoundError(f"{path}: no trained {level} VQ-VAE (run jobs/train_vqvae.py --level {level})")
            try:  # tensors and plain data only: a pickled object in a shared run folder never runs
                state = torch.load(path, map_location="cpu", weights_only=True)
            except Exception as e:
                raise ConfigError(f"{path}: not a plain torch export (loaded with weights_only=True: "
                                 f"{type(e).__name__})") from None
            models[level] = load_state(state)
            residuals[level] = ResidualCodebooks.from_state_dict(state.get("residual"))
        return cls(models, seq_len, device, residuals=residuals)

    # --- per level, batched -------------------------------------------------------------

    def _level_codes(self, level: str, sequences: list[np.ndarray], groups: list) -> list[tuple[np.ndarray, list]]:
        """(VQ-VAE codes (n,), residual codes per row) per sequence; EOS rows have none."""
        from ..data.level_datasets import network_input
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
        from ..data.level_datasets import level_sequences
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
        loop_res = [_at(c.cc_res, j) for c in codes for j in range(len(c.cc))]
        cc = self._level_rows("cc", loops, [None] * len(loops), loop_res)
        out, k = [], 0
        for i, c in enumerate(codes):
            rows = cc[k:k + len(c.cc)]
            k += len(c.cc)
            out.append(ProgramFeatures(eb[i], sp[i], np.asarray(c.sp_block, np.int64),
                                       np.concatenate(rows).reshape(-1, 8),
                                       np.concatenate([np.full(len(r), j) for j, r in enumerate(rows)]).astype(np.int64)))
        return out

    def decode(self, sequences, name_prefix: str = "sample", strict: bool = False) -> list[CADProgram | Exception]:
        """Token sequences -> programs; an entry is the exception when a sequence cannot
        be read (TokenError) or its features do not form a program. Not strict: tokens
        that belong to nothing are left out (see `parse`)."""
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
                out.append(features_to_program(next(feats), f"{name_prefix}_{i:05d}", encoding=self.encoding))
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


def features_to_program(feats: ProgramFeatures, name: str = "", cfg: HierarchyConfig = LENIENT,
                        encoding: str = "hierarchical") -> CADProgram:
    """Decoded (lossy) features -> program with the encoding's decoder: normals
    renormalised, depths made positive."""
    decode = decoder_for(encoding)
    eb = np.array(feats.eb, float)
    if cfg.angle_snap_deg > 0:
        # a normal within the snap angle of an axis plane lies on it: the canonical in-plane
        # frame (`cad.frames.canonical_frame`) picks its x axis by the smallest component, so
        # (0.003, 1, 0.001) would turn the sketch a quarter turn against (0, 1, 0)
        n = eb[:, 0:3]
        eb[:, 0:3] = np.where(np.abs(n) < math.sin(math.radians(cfg.angle_snap_deg)), 0.0, n)
    if np.any(np.linalg.norm(eb[:, 0:3], axis=1) < 1e-6):
        raise InvalidProgramError("a sketch normal is zero")
    eb[:, 6] = np.maximum(np.abs(eb[:, 6]), 1e-3)
    program = decode(ProgramFeatures(eb, feats.sp, feats.sp_block, feats.cc, feats.cc_loop), cfg, name)
    if not program.extrudes or any(not e.profiles for e in program.extrudes):
        raise InvalidProgramError("an extrude has no closed profile")
    return program
