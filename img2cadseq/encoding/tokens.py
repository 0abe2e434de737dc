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

The networks that produce and read these codes are the tokenizer, `models.tokenizer`;
this module is the grammar only (layout, assemble, parse, features -> program).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from img2cadseq.cad.errors import InvalidProgramError
from img2cadseq.cad.program import CADProgram
from img2cadseq.encoding.flat import decoder_for
from img2cadseq.encoding.hierarchy import HierarchyConfig, ProgramFeatures

PAD, END = 0, 1
N_SPECIAL = 2
LEVEL_ORDER = ("eb", "sp", "cc")

# Decoding generated or reconstructed features: curve directions and arc sweeps within 2
# degrees of a multiple of 15 degrees snap to it, loops are closed (the gap spread over
# their vertices) when their end is within their own size (bounding-box diagonal) of the
# start, an arc row whose chord is under 0.2 radius is a circle, and arcs sweeping under
# ~0.6 degrees are lines. The closing tolerance was chosen on one set of samples of a
# cpu-profile run and checked on another (docs/training.md, Tokens); the solids are still
# held to BRepCheck. Loops that cross (a decode moved loops that nearly touch) are separated
# (`cad.loop_repair`).
LENIENT = HierarchyConfig(snap_tolerance=1.0, circle_chord_ratio=0.2, min_arc_sweep=0.01, angle_snap_deg=2.0,
                          separate_crossing=True)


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


def row_at(rows: list, i: int) -> list:
    return rows[i] if i < len(rows) else []


def _row_tokens(layout: TokenLayout, level: str, code: int, residual: list[int]) -> list[int]:
    return [layout.offsets[level] + code] + [layout.residual_offset(level, s + 1) + c
                                             for s, c in enumerate(residual[:layout.stages(level)])]


def assemble(codes: ProgramCodes, layout: TokenLayout, pad: bool = True) -> list[int]:
    """Tokens in program order: each extrude's code, then each of its loops' code and the
    loop's curve codes; every row's residual codes right after its own code; then END."""
    seq = []
    for b, eb in enumerate(codes.eb):
        seq += _row_tokens(layout, "eb", eb, row_at(codes.eb_res, b))
        for j in (j for j, blk in enumerate(codes.sp_block) if blk == b):
            seq += _row_tokens(layout, "sp", codes.sp[j], row_at(codes.sp_res, j))
            loop_res = row_at(codes.cc_res, j)
            for k, c in enumerate(codes.cc[j]):
                seq += _row_tokens(layout, "cc", c, row_at(loop_res, k))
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
        raise TokenError("no extrude block with a sketch loop in the sequence")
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
