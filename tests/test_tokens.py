"""Token layout, grammar and the tokenizer's round trip of program structure."""
import numpy as np
import pytest
import torch
from conftest import compilable_deepcad_files, needs_deepcad

from img2cadseq.cad.deepcad_json import read_deepcad_json
from img2cadseq.cad.normalize import normalize
from img2cadseq.models.level_sequences import fit_codec
from img2cadseq.encoding.hierarchy import decode_program, encode_program
from img2cadseq.encoding.tokens import (END, PAD, ProgramCodes, TokenError, TokenLayout, assemble, features_to_program, parse)
from img2cadseq.models.tokenizer import HierarchicalTokenizer
from img2cadseq.models.vqvae import LevelVQVAE, VQVAEConfig
from img2cadseq.synth.families import generate_part

LAYOUT = TokenLayout(eb_size=4, sp_size=5, cc_size=6, seq_len=16)


def _features(program) -> dict:
    f = encode_program(normalize(program)[0])
    return {"eb": f.eb, "sp": f.sp, "sp_block": f.sp_block, "cc": f.cc, "cc_loop": f.cc_loop}


def test_layout_ranges_do_not_overlap():
    off = LAYOUT.offsets
    assert (off["eb"], off["sp"], off["cc"], LAYOUT.vocab_size) == (2, 6, 11, 17)
    assert [LAYOUT.level_of(t) for t in (0, 1, 2, 5, 6, 10, 11, 16)] == \
        ["pad", "end", "eb", "eb", "sp", "sp", "cc", "cc"]
    with pytest.raises(TokenError):
        LAYOUT.level_of(17)


def test_assemble_and_parse_round_trip():
    codes = ProgramCodes(eb=[3, 0], sp=[1, 4, 2], sp_block=[0, 0, 1], cc=[[0, 5], [2, 2, 5], [1, 5]])
    seq = assemble(codes, LAYOUT)
    off = LAYOUT.offsets
    assert seq[:4] == [off["eb"] + 3, off["sp"] + 1, off["cc"] + 0, off["cc"] + 5]
    assert seq[len(seq) - seq[::-1].index(END) - 1] == END and seq[-1] == PAD and len(seq) == 16
    back = parse(seq, LAYOUT)
    assert back == codes


@pytest.mark.parametrize("tokens,reason", [
    ([6, 11, 1], "a loop before the first block"),
    ([2, 11, 1], "a curve before the first loop"),
    ([2, 2, 6, 11, 1], "block 1 has no loop"),
    ([2, 6, 6, 11, 1], "loop 0 has no curve"),
    ([1], "no extrude block"),
    ([2, 6, 11, 3, 1], "block 2 has no loop"),
])
def test_parse_rejects_sequences_that_are_not_programs(tokens, reason):
    with pytest.raises(TokenError, match=reason):
        parse(tokens, LAYOUT)


def _untrained_tokenizer(programs):
    torch.manual_seed(0)
    models = {}
    for level, k in (("eb", 8), ("sp", 8), ("cc", 8)):
        model = LevelVQVAE(VQVAEConfig(level=level, width=16, depth=1, heads=2, codebook_size=k, code_dim=4))
        models[level] = (model, fit_codec(level, programs))
    return HierarchicalTokenizer(models)


def test_tokenizer_keeps_the_structure_of_every_program():
    programs = [_features(generate_part(i, 0)) for i in range(8)]
    tok = _untrained_tokenizer(programs)
    seqs = tok.encode(programs, pad=False)
    tok.fit_length(seqs)
    assert tok.layout.seq_len == max(len(s) for s in seqs)
    for p, s in zip(programs, seqs):
        # one token per extrude, per loop, per curve and per EOS row, plus END
        assert len(s) == len(p["eb"]) + len(p["sp"]) + len(p["cc"]) + 1
        codes = parse(s, tok.layout)
        assert codes.sp_block == p["sp_block"].tolist()
        assert [len(c) for c in codes.cc] == np.bincount(p["cc_loop"]).tolist()
    feats = tok.decode_features([parse(s, tok.layout) for s in seqs])
    assert [f.eb.shape for f in feats] == [p["eb"].shape for p in programs]
    assert [f.cc.shape for f in feats] == [p["cc"].shape for p in programs]


def test_decode_reports_unreadable_sequences_instead_of_raising():
    programs = [_features(generate_part(i, 0)) for i in range(3)]
    tok = _untrained_tokenizer(programs)
    seqs = tok.encode(programs, pad=False)
    tok.fit_length(seqs)
    off = tok.layout.offsets
    out = tok.decode([seqs[0], [off["cc"], END], [END]])
    assert isinstance(out[1], TokenError) and isinstance(out[2], TokenError)
    assert not isinstance(out[0], TokenError)


def test_lenient_decoding_closes_a_slightly_open_loop():
    program = normalize(generate_part(0, 0))[0]
    f = encode_program(program)
    f.cc[0, 3] *= 1.02  # the first curve's chord 2% too long: the loop no longer closes
    fixed = features_to_program(f)
    from img2cadseq.cad import kernel
    assert kernel.solid_info(kernel.compile_program(fixed)).valid
    with pytest.raises(Exception):
        kernel.compile_program(decode_program(f))  # the exact decoder leaves it open


@needs_deepcad
def test_real_deepcad_programs_tokenize_and_parse():
    programs = [_features(read_deepcad_json(p)) for p in compilable_deepcad_files()]
    tok = _untrained_tokenizer(programs)
    seqs = tok.encode(programs, pad=False)
    for p, s in zip(programs, seqs):
        assert len(parse(s, tok.layout).eb) == len(p["eb"])


def test_lenient_parse_leaves_out_tokens_that_belong_to_nothing():
    off = LAYOUT.offsets
    eb, sp, cc = off["eb"], off["sp"], off["cc"]
    # a loop before any block, an empty block, an empty loop, a stray curve: all left out
    seq = [sp + 1, cc, eb + 0, eb + 1, cc + 2, sp + 2, sp + 3, cc + 4, cc + 5, END]
    codes = parse(seq, LAYOUT, strict=False)
    assert codes.eb == [1] and codes.sp == [3] and codes.cc == [[4, 5]] and codes.skipped == 5
    with pytest.raises(TokenError):
        parse(seq, LAYOUT)
    with pytest.raises(TokenError, match="no extrude block"):
        parse([eb, sp, END], LAYOUT, strict=False)
