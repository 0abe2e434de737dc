"""Residual codebooks (the continuous part of each row), the token layout that carries
them, and DeepCAD's parameter accuracy on known cases."""
import numpy as np
import pytest
import torch

from img2cadseq.cad.normalize import normalize
from img2cadseq.models.level_sequences import fit_codec
from img2cadseq.encoding.hierarchy import encode_program
from img2cadseq.encoding.tokens import END, ProgramCodes, TokenError, TokenLayout, assemble, parse
from img2cadseq.models.tokenizer import HierarchicalTokenizer
from img2cadseq.models.residual_codebooks import ResidualCodebooks, kmeans
from img2cadseq.models.vqvae import LevelVQVAE, VQVAEConfig
from img2cadseq.models.fidelity import accuracy_by_stages, fit_residuals
from img2cadseq.synth.families import generate_part


def _features(program) -> dict:
    f = encode_program(normalize(program)[0])
    return {"eb": f.eb, "sp": f.sp, "sp_block": f.sp_block, "cc": f.cc, "cc_loop": f.cc_loop}


def test_kmeans_finds_three_separated_clusters():
    rng = np.random.default_rng(0)
    centres = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]])
    x = np.concatenate([c + 0.1 * rng.standard_normal((50, 2)) for c in centres])
    found = kmeans(x, 3, np.random.default_rng(1))
    assert np.sort(np.round(found).astype(int), axis=0).tolist() == np.sort(centres.astype(int), axis=0).tolist()


def test_each_stage_lowers_the_error_and_any_prefix_decodes():
    rng = np.random.default_rng(0)
    x = rng.standard_normal((2000, 5))
    rc = ResidualCodebooks.fit(x, np.zeros(5), stages=3, size=32)
    codes = rc.encode(x)
    assert codes.shape == (2000, 3) and codes.max() < 32
    errors = [np.abs(x - rc.decode(codes[:, :r])).mean() for r in range(4)]
    assert errors[0] > errors[1] > errors[2] > errors[3]
    missing = codes.copy()
    missing[:, 2] = -1  # a stage left out adds nothing
    assert np.allclose(rc.decode(missing), rc.decode(codes[:, :2]))
    back = ResidualCodebooks.from_state_dict(rc.state_dict())
    assert np.array_equal(back.encode(x), codes)


def test_angle_residuals_wrap_on_their_period():
    period = 2.0
    rc = ResidualCodebooks([np.array([[0.0], [0.5]])], np.array([period]))
    # +0.95 of the period is -0.05: the nearest code is 0, not 0.5
    assert rc.encode(np.array([[0.95 * period]])).tolist() == [[0]]
    assert rc.encode(np.array([[0.45]])).tolist() == [[1]]


def test_layout_places_residual_stages_after_the_codes():
    layout = TokenLayout(eb_size=4, sp_size=5, cc_size=6, seq_len=32, residual_size=3, eb_stages=2, cc_stages=1)
    assert layout.offsets == TokenLayout(4, 5, 6, 32).offsets  # the paper's ranges do not move
    assert layout.vocab_size == 17 + 3 * 3
    assert [layout.residual_offset("eb", 1), layout.residual_offset("eb", 2), layout.residual_offset("cc", 1)] == \
        [17, 20, 23]
    assert [layout.role(t) for t in (2, 16, 17, 19, 20, 23, 25)] == \
        [("eb", 0), ("cc", 0), ("eb", 1), ("eb", 1), ("eb", 2), ("cc", 1), ("cc", 1)]
    with pytest.raises(TokenError):
        layout.role(26)


def test_residual_codes_round_trip_and_stray_ones_are_left_out():
    layout = TokenLayout(eb_size=4, sp_size=5, cc_size=6, seq_len=40, residual_size=3, eb_stages=2, sp_stages=1,
                         cc_stages=1)
    codes = ProgramCodes(eb=[3], sp=[1], sp_block=[0], cc=[[0, 5]], eb_res=[[2, 1]], sp_res=[[0]],
                         cc_res=[[[2], []]])
    seq = assemble(codes, layout, pad=False)
    assert len(seq) == 1 + 2 + 1 + 1 + 1 + 1 + 1 + 1  # EB + 2, SP + 1, curve + 1, EOS, END
    assert parse(seq, layout) == codes
    eb2 = layout.residual_offset("eb", 2)
    bad = seq[:1] + [eb2] + seq[1:]  # stage 2 before stage 1
    with pytest.raises(TokenError, match="residual eb code out of place"):
        parse(bad, layout)
    lenient = parse(bad, layout, strict=False)
    assert lenient.skipped == 1 and lenient == codes.__class__(**{**codes.__dict__, "skipped": 1})


def _tiny_tokenizer(programs, stages: int, size: int = 64, base: str = "decoder"):
    torch.manual_seed(0)
    models, residuals = {}, {}
    for level in ("eb", "sp", "cc"):
        model = LevelVQVAE(VQVAEConfig(level=level, width=16, depth=1, heads=2, codebook_size=8, code_dim=4)).eval()
        codec = fit_codec(level, programs)
        models[level] = (model, codec)
        if stages:
            residuals[level] = fit_residuals(model, codec, programs, stages, size, base=base)
    return HierarchicalTokenizer(models, residuals=residuals)


def test_residual_stages_bring_an_untrained_tokenizer_close_to_the_rows():
    programs = [_features(generate_part(i, 0)) for i in range(12)]
    plain, fine = _tiny_tokenizer(programs, 0), _tiny_tokenizer(programs, 3)
    seqs = fine.encode(programs, pad=False)
    fine.fit_length(seqs)  # keeps the residual stages of the layout
    assert fine.layout.cc_stages == 3 and fine.layout.seq_len == max(len(s) for s in seqs)
    for p, s in zip(programs, seqs):
        curves = int((np.asarray(p["cc"])[:, 7] < 0.5).sum())  # EOS rows carry no residual
        rows = len(p["eb"]) + len(p["sp"]) + len(p["cc"])
        assert len(s) == rows + 3 * (len(p["eb"]) + len(p["sp"]) + curves) + 1
    err = {}
    for name, tok in (("plain", plain), ("fine", fine)):
        s = tok.encode(programs, pad=False)
        feats = tok.decode_features([parse(x, tok.layout) for x in s])
        err[name] = np.mean([np.abs(f.eb[:, :7] - p["eb"][:, :7]).mean() for f, p in zip(feats, programs)])
    assert err["fine"] < 0.2 * err["plain"]
    model, codec = fine.models["eb"]
    by_stages = accuracy_by_stages(model, codec, fine.residuals["eb"], programs)
    assert len(by_stages) == 4 and by_stages[-1] > by_stages[0] and by_stages[-1] > 0.9


def test_parameter_accuracy_counts_three_of_256_levels():
    programs = [_features(generate_part(i, 0)) for i in range(6)]
    codec = fit_codec("sp", programs)
    true = np.zeros((1, 4))
    step = codec.tolerance() / 3  # one of 256 levels of each column's fixed range, raw units
    assert np.allclose(step[:3], 2.0 / 256) and np.isclose(step[3], 2 * np.pi / 256)
    raw_true = codec.to_raw_continuous(true)

    def standardised(raw):
        return (raw - codec.mean) / codec.std  # SP has no transform
    inside = standardised(raw_true + 2.99 * step)
    outside = standardised(raw_true + 3.01 * step)
    assert codec.within_tolerance(inside, true).all()
    assert not codec.within_tolerance(outside, true)[..., :3].any()
    # theta_0 (column 3) is an angle: a value 2 pi away is the same direction
    turned = raw_true.copy()
    turned[0, 3] += 2 * np.pi
    assert codec.within_tolerance(standardised(turned), true)[0, 3]


def test_layouts_written_before_residual_stages_still_load():
    old = {"eb_size": 4, "sp_size": 5, "cc_size": 6, "seq_len": 16}
    layout = TokenLayout(**old)
    assert layout.vocab_size == 17 and layout.stages("cc") == 0
    assert parse([2, 6, 11, END], layout).eb_res == []


def test_a_curvature_counts_by_how_far_the_curve_moves():
    programs = [_features(generate_part(i, 0)) for i in range(6)]
    codec = fit_codec("cc", programs)
    tol = codec.tolerance()[0]

    def row(l, kappa):  # an arc of chord l and curvature kappa (its sweep follows), standardised
        sweep = 2 * np.arcsin(np.clip(kappa * l / 2, -1, 1))
        raw = np.array([[l, 0.0, kappa, l * np.cos(sweep / 2), l * np.sin(sweep / 2)]])
        cont, _ = codec.encode(np.concatenate([raw, [[0.0, 1.0, 0.0]]], 1))
        return cont
    # a 1-long chord: the sagitta moves by dkappa / 8; a 0.01-long one barely moves at all
    assert codec.within_tolerance(row(1.0, 8 * 0.9 * tol), row(1.0, 0.0))[0, 2]
    assert not codec.within_tolerance(row(1.0, 8 * 1.1 * tol), row(1.0, 0.0))[0, 2]
    assert codec.within_tolerance(row(0.01, 50.0), row(0.01, 0.0))[0, 2]
    # full circles (chord 0) compare radii
    circle = lambda r: codec.encode(np.array([[0.0, 0.0, 1 / r, 0.0, 0.0, 0.0, 1.0, 0.0]]))[0]  # noqa: E731
    assert codec.within_tolerance(circle(0.3 + 0.9 * tol), circle(0.3))[0, 2]
    assert not codec.within_tolerance(circle(0.3 + 1.1 * tol), circle(0.3))[0, 2]


def test_residual_codes_on_the_values_fix_the_class_too():
    programs = [_features(generate_part(i, 0)) for i in range(12)]
    plain, fine = _tiny_tokenizer(programs, 0), _tiny_tokenizer(programs, 2, base="values")
    assert fine.residuals["eb"].classes == 4 and fine.residuals["eb"].base == "values"

    def ops(tok):
        feats = tok.decode_features([parse(s, tok.layout) for s in tok.encode(programs, pad=False)])
        return [np.where(f.eb[:, 7:10].max(1) < 0.5, 3, f.eb[:, 7:10].argmax(1)).tolist() for f in feats]
    truth = [np.where(p["eb"][:, 7:10].max(1) < 0.5, 3, p["eb"][:, 7:10].argmax(1)).tolist() for p in programs]
    assert ops(fine) == truth  # the untrained class head alone gets them wrong
    assert ops(plain) != truth
