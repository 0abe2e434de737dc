"""The ablation's flat encoding ("Model 1"): known-answer rows, the exact inverse on
synthetic and real programs, program-order loops, absolute curve rows, the codec state,
and the three VQ-VAEs trained, tokenized and decoded with it end to end (real Ray)."""
import math
from pathlib import Path

import numpy as np
import pytest
import torch

import shapes
from conftest import compilable_deepcad_files, needs_deepcad
from img2cadseq.cad import kernel
from img2cadseq.cad.deepcad_json import read_deepcad_json
from img2cadseq.cad.normalize import normalize
from img2cadseq.cad.program import Arc, CADProgram, Circle, Line, Loop
from img2cadseq.config import ConfigError, PrepareConfig, RecordConfig
from img2cadseq.data.datasets import load_program_features
from img2cadseq.models.level_sequences import LevelDataset, fit_codec, level_sequences
from img2cadseq.encoding.flat import (decode_loop_flat, decode_program_flat, encode_loop_flat,
                                      encode_program_flat)
from img2cadseq.encoding.hierarchy import canonicalize_loop, encode_program
from img2cadseq.encoding.tokens import LENIENT, features_to_program
from img2cadseq.models.tokenizer import HierarchicalTokenizer
from img2cadseq.models.levels import LEVELS, FeatureCodec, level_spec
from img2cadseq.models.vqvae import LevelVQVAE, VQVAEConfig
from img2cadseq.synth.families import generate_part

pytestmark = pytest.mark.usefixtures("one_thread")

KNOWN_SHAPES = [shapes.box, shapes.cylinder, shapes.plate_with_hole, shapes.block_with_cut, shapes.tilted_boss,
                shapes.rounded_slot]


def _as_dict(f) -> dict:
    return {"eb": f.eb, "sp": f.sp, "sp_block": f.sp_block, "cc": f.cc, "cc_loop": f.cc_loop}


def _flat_dicts(n: int) -> list[dict]:
    return [_as_dict(encode_program_flat(normalize(generate_part(i, 0))[0])) for i in range(n)]


# --- rows --------------------------------------------------------------------------------

def test_rectangle_rows_are_absolute_end_and_mid_points():
    sp, rows = encode_loop_flat(canonicalize_loop(shapes.rect_loop(0, 0, 2, 1)))
    assert sp == pytest.approx([math.hypot(2, 1), 0, 0, 0])  # [d, x0, y0, theta0]
    assert np.array(rows) == pytest.approx(np.array([
        [2, 0, 1, 0, 0, 1, 0, 0],      # [x, y, x_m, y_m, sweep] + [Line, Arc, EOS]
        [2, 1, 2, 0.5, 0, 1, 0, 0],
        [0, 1, 1, 1, 0, 1, 0, 0],
        [0, 0, 0, 0.5, 0, 1, 0, 0],    # the last curve ends on the loop's start
        [0, 0, 0, 0, 0, 0, 0, 1]]))


def test_arc_and_circle_rows_carry_mid_point_and_sweep():
    r, length = 0.006, 0.04
    _, rows = encode_loop_flat(canonicalize_loop(shapes.rounded_slot(length, r).extrudes[0].loops[0]))
    arcs = [row for row in rows if row[6] == 1]
    assert arcs[0] == pytest.approx([length, r, length + r, 0, math.pi, 0, 1, 0], abs=1e-15)
    assert arcs[1] == pytest.approx([0, -r, -r, 0, math.pi, 0, 1, 0], abs=1e-15)
    sp, rows = encode_loop_flat(Loop((Circle((1.0, 2.0), 0.5),)))
    assert sp == pytest.approx([math.sqrt(2), 0.5, 2.0, -math.pi / 2])
    assert rows[0] == pytest.approx([0.5, 2.0, 1.5, 2.0, 2 * math.pi, 0, 1, 0])
    circle = decode_loop_flat(sp, np.array(rows)).curves[0]
    assert isinstance(circle, Circle) and circle.ccw
    assert circle.center == pytest.approx((1.0, 2.0)) and circle.radius == pytest.approx(0.5)


@pytest.mark.parametrize("sweep", [0.3, 2.5, 4.0, 6.0, -0.3, -4.0])
def test_major_and_minor_arcs_decode_to_themselves(sweep):
    arc = Arc((1.0, 0.0), (math.cos(sweep), math.sin(sweep)), sweep)
    sp, rows = encode_loop_flat(Loop((arc, Line(arc.end, arc.start))))
    back = decode_loop_flat(sp, np.array(rows)).curves[0]
    assert back.sweep == sweep and back.end == arc.end


def test_loops_keep_the_program_order_not_the_score_order():
    program = shapes.plate_with_hole()  # the hole comes first in the program, the plate is larger
    flat, hierarchical = encode_program_flat(program), encode_program(program)
    w, h, r = 0.06, 0.04, 0.006
    assert flat.sp[:, 1:3] == pytest.approx(np.array([[w / 2 - r, h / 2], [0, 0]]))
    assert hierarchical.sp[:, 1:3] == pytest.approx(np.array([[0, 0], [w / 2 - r, h / 2]]))  # sorted: plate first
    assert flat.sp[:, 0] == pytest.approx([2 * r * math.sqrt(2), math.hypot(w, h)])  # a size, not a sort key
    reordered = CADProgram((shapes.one_extrude([shapes.rect_loop(0, 0, 0.06, 0.04),
                                                shapes.circle_loop(0.03, 0.02, 0.006)], 0.008),))
    assert encode_program_flat(reordered).sp[:, 1:3] == pytest.approx(flat.sp[::-1, 1:3])


def test_translating_a_loop_changes_its_flat_rows_but_not_its_hierarchical_ones():
    dx, dy = 0.3, 0.2
    program = shapes.rounded_slot()
    loop = Loop(tuple(_shifted(c, dx, dy) for c in program.extrudes[0].loops[0].curves))
    moved = CADProgram((shapes.one_extrude([loop], 0.005),))
    a, b = encode_program_flat(program), encode_program_flat(moved)
    curves = a.cc[:, 7] == 0
    assert b.cc[curves][:, [0, 2]] == pytest.approx(a.cc[curves][:, [0, 2]] + dx)
    assert b.cc[curves][:, [1, 3]] == pytest.approx(a.cc[curves][:, [1, 3]] + dy)
    assert np.array_equal(b.cc[:, 4:], a.cc[:, 4:])  # sweeps and types do not move
    assert encode_program(moved).cc == pytest.approx(encode_program(program).cc)


def _shifted(c, dx, dy):
    move = lambda p: (p[0] + dx, p[1] + dy)  # noqa: E731
    return Line(move(c.start), move(c.end)) if isinstance(c, Line) else Arc(move(c.start), move(c.end), c.sweep)


@pytest.mark.parametrize("build", KNOWN_SHAPES)
def test_extrude_rows_are_the_hierarchical_ones(build):
    program = build()
    flat, hierarchical = encode_program_flat(program), encode_program(program)
    assert np.array_equal(flat.eb, hierarchical.eb)
    assert len(flat.sp) == len(hierarchical.sp) and len(flat.cc) == len(hierarchical.cc)


# --- the exact inverse -------------------------------------------------------------------

def _loops(feats) -> list:
    """Each loop as (block, SP row, CC rows), in a fixed order (the decoder regroups loops
    into profiles, which may change their order)."""
    loops = [(int(feats.sp_block[i]), feats.sp[i], feats.loop_rows(i)) for i in range(len(feats.sp))]
    return sorted(loops, key=lambda t: (t[0], *np.round(t[1][1:3], 9), len(t[2])))


def _assert_roundtrip(program):
    feats = encode_program_flat(program)
    decoded = decode_program_flat(feats)
    again = _loops(encode_program_flat(decoded))
    assert np.allclose(encode_program_flat(decoded).eb, feats.eb, atol=1e-12)
    for (b0, sp0, cc0), (b1, sp1, cc1) in zip(_loops(feats), again, strict=True):
        assert b0 == b1 and np.allclose(sp0, sp1, atol=1e-12) and np.allclose(cc0, cc1, atol=1e-12)
    a = kernel.solid_info(kernel.compile_program(program))
    b = kernel.solid_info(kernel.compile_program(decoded))
    assert b.valid
    assert abs(a.volume - b.volume) / abs(a.volume) < 1e-6
    assert kernel.bbox_rel_error(a.bbox, b.bbox) < 1e-6


@pytest.mark.parametrize("build", KNOWN_SHAPES)
def test_roundtrip_on_known_shapes(build):
    _assert_roundtrip(build())


@pytest.mark.parametrize("index", range(24))
def test_roundtrip_on_synthetic_parts(index):
    _assert_roundtrip(generate_part(index, 0))


@needs_deepcad
@pytest.mark.parametrize("path", compilable_deepcad_files(), ids=lambda p: p.stem)
def test_roundtrip_on_real_programs(path):
    program = read_deepcad_json(path)
    _assert_roundtrip(program)
    _assert_roundtrip(normalize(program)[0])  # the frame the data is prepared in


def test_lenient_decoding_closes_a_slightly_open_loop():
    feats = encode_program_flat(normalize(shapes.box())[0])
    last = int(np.flatnonzero(feats.cc[:, 7] == 1)[0]) - 1
    feats.cc[last, 0] += 0.02  # the last curve ends 0.02 beside the start (a vertex moved alone keeps it closed)
    with pytest.raises(Exception):
        kernel.compile_program(decode_program_flat(feats))  # the exact decoder leaves it open
    fixed = features_to_program(feats, encoding="flat")
    assert kernel.solid_info(kernel.compile_program(fixed)).valid


def test_a_decoded_one_curve_loop_is_a_circle_however_far_its_end_lands():
    # a hole of radius 0.05 whose decoded end misses its start by 0.03 (well over the 0.2 x
    # radius chord ratio): as an arc it would be closed onto itself, a zero-length arc
    sp, rows = encode_loop_flat(canonicalize_loop(Loop((Circle((0.3, 0.2), 0.05),))))
    rows[0][0] += 0.03
    loop = decode_loop_flat(sp, rows, LENIENT)
    (circle,) = loop.curves
    assert isinstance(circle, Circle) and circle.radius == pytest.approx(0.05)
    assert circle.center == pytest.approx((0.3, 0.2))


# --- specs, codecs, config ---------------------------------------------------------------

def test_flat_specs_have_the_shapes_of_the_hierarchical_ones():
    for level in ("eb", "sp", "cc"):
        flat, hierarchical = level_spec(level, "flat"), level_spec(level)
        assert flat.encoding == "flat" and hierarchical.encoding == "hierarchical" and flat.name == level
        assert (flat.raw_dim, flat.input_dim, len(flat.continuous), flat.n_classes, flat.group_ids) == \
            (hierarchical.raw_dim, hierarchical.input_dim, len(hierarchical.continuous), hierarchical.n_classes,
             hierarchical.group_ids)
    assert LEVELS["cc_flat"].transform == "none" and LEVELS["cc_flat"].angles == ()
    with pytest.raises(ConfigError, match="unknown encoding 'relative'"):
        level_spec("cc", "relative")


def test_codec_state_restores_the_flat_spec_and_rows():
    programs = _flat_dicts(6)
    for level in ("eb", "sp", "cc"):
        rows = np.concatenate(level_sequences(level, programs)[0])
        codec = fit_codec(level, programs, "flat")
        state = codec.state_dict()
        assert (state["level"], state["encoding"]) == (level, "flat")
        again = FeatureCodec.from_state_dict(state)
        assert again.spec == LEVELS[f"{level}_flat"]
        assert np.allclose(again.decode(*again.encode(rows)), rows, atol=1e-5), level  # float32 inputs
    legacy = {k: v for k, v in fit_codec("cc", [_as_dict(encode_program(shapes.box()))]).state_dict().items()
              if k != "encoding"}  # written before codecs recorded their encoding
    assert FeatureCodec.from_state_dict(legacy).spec == LEVELS["cc"]


def test_flat_circle_rows_are_the_one_curve_arc_loops():
    programs = [_as_dict(encode_program_flat(shapes.plate_with_hole()))]
    ds = LevelDataset("cc", programs, fit_codec("cc", programs, "flat"))
    circles = [ds[i]["circle"].tolist() for i in range(len(ds))]
    assert circles == [[True, False], [False] * 5]  # the hole, then the plate's four lines and EOS


def test_stage_config_takes_the_encoding_and_refuses_others():
    from img2cadseq.train.config import apply_overrides, vqvae_profile
    from img2cadseq.train.vqvae_stage import level_model_config
    cfg = apply_overrides(vqvae_profile("tiny", "cc"), {"encoding": "flat"})
    assert cfg.encoding == "flat" and vqvae_profile("tiny", "cc").encoding == "hierarchical"
    assert level_model_config(cfg, 3).lambda_closure == 0  # the closure loss reads relative rows
    assert level_model_config(vqvae_profile("tiny", "cc"), 3).lambda_closure == 1.0
    with pytest.raises(ConfigError, match="unknown encoding 'HNC'; known: hierarchical, flat"):
        apply_overrides(cfg, {"encoding": "HNC"})


def test_cli_passes_the_encoding_option():
    from img2cadseq.cli import build_parser
    args = build_parser().parse_args(["train", "vqvae", "--data", "d", "--run", "r", "--encoding", "flat"])
    assert args.encoding == "flat"
    with pytest.raises(SystemExit):
        build_parser().parse_args(["train", "vqvae", "--data", "d", "--run", "r", "--encoding", "HNC"])


# --- tokenizer ---------------------------------------------------------------------------

def _untrained_models(programs, encodings: dict) -> dict:
    torch.manual_seed(0)
    return {level: (LevelVQVAE(VQVAEConfig(level=level, width=16, depth=1, heads=2, codebook_size=8, code_dim=4)),
                    fit_codec(level, programs, encodings[level])) for level in ("eb", "sp", "cc")}


def test_tokenizer_knows_its_encoding_and_decodes_flat_features():
    programs = _flat_dicts(4)
    tok = HierarchicalTokenizer(_untrained_models(programs, dict.fromkeys(("eb", "sp", "cc"), "flat")))
    assert tok.encoding == "flat"
    seqs = tok.encode(programs, pad=False)
    tok.fit_length(seqs)
    out = tok.decode(seqs)
    assert len(out) == len(programs) and all(isinstance(p, (CADProgram, Exception)) for p in out)


def test_tokenizer_refuses_levels_on_different_encodings():
    programs = _flat_dicts(2)
    with pytest.raises(ConfigError, match="different encodings: cc hierarchical, eb flat, sp flat"):
        HierarchicalTokenizer(_untrained_models(programs, {"eb": "flat", "sp": "flat", "cc": "hierarchical"}))


# --- end to end --------------------------------------------------------------------------

@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory) -> Path:
    """12 generated parts prepared in-process (the per-shard function, no Ray), no renders."""
    from img2cadseq.data.manifest import write_manifest
    from img2cadseq.data.plan import make_plan
    from img2cadseq.data.shard_work import build_shard
    out = tmp_path_factory.mktemp("flat_data")
    cfg = PrepareConfig(source="synth", synth_n=12, shard_size=6, output=str(out),
                        record=RecordConfig(n_points=64, render=False))
    plan = make_plan(cfg, out)
    for k, items in enumerate(plan["shards"]):
        build_shard(k, items, cfg.record, out, None)
    write_manifest(cfg, plan, out, 0.0, 0)
    return out


def test_load_program_features_computes_flat_features_from_the_program_json(tiny_data):
    import json

    from img2cadseq.cad.deepcad_json import program_from_deepcad
    stored, flat = load_program_features(tiny_data), load_program_features(tiny_data, encoding="flat")
    assert [p["id"] for p in flat] == [p["id"] for p in stored]
    for s, f in zip(stored, flat):
        expected = encode_program_flat(program_from_deepcad(json.loads(s["program_json"])))
        assert np.allclose(f["cc"], expected.cc, atol=1e-6) and np.array_equal(f["cc_loop"], expected.cc_loop)
        assert np.allclose(f["eb"], s["eb"], atol=1e-6) and f["split"] == s["split"]
        assert f["sp"].dtype == s["sp"].dtype and f["sp_block"].dtype == s["sp_block"].dtype
    with pytest.raises(ConfigError, match="unknown encoding"):
        load_program_features(tiny_data, encoding="absolute")


@pytest.mark.slow
def test_flat_vqvaes_train_tokenize_and_decode(tiny_data, tmp_path, ray_local):
    from img2cadseq.train.config import apply_overrides, vqvae_profile
    from img2cadseq.runs.stages import load_tokens
    from img2cadseq.train.tokens_stage import encode_tokens, evaluate_autoencoding
    from img2cadseq.train.vqvae_stage import train_vqvae
    run = tmp_path / "run"
    overrides = {"run": str(run), "data": str(tiny_data), "encoding": "flat",
                 "schedule": {"max_steps": 6, "checkpoint_every": 6, "log_every": 3}}
    cfgs = [apply_overrides(vqvae_profile("tiny", level), overrides) for level in ("eb", "sp", "cc")]
    metrics = train_vqvae(cfgs, log=lambda *a: None)
    for level in ("eb", "sp", "cc"):
        state = torch.load(run / "vqvae" / level / "model.pt", map_location="cpu", weights_only=True)
        assert state["codec"]["encoding"] == "flat" and state["codec"]["level"] == level
        assert 0 <= metrics[level]["type_accuracy"] <= 1
    autoencode = evaluate_autoencoding(run, tiny_data, log=lambda *a: None)  # held-out programs, flat features
    assert autoencode["programs"] >= 1 and 0 <= autoencode["compile_rate"] <= 1
    summary = encode_tokens(run, tiny_data, log=lambda *a: None)
    assert summary["encoding"] == "flat"
    arrays, layout = load_tokens(run)
    tokenizer = HierarchicalTokenizer.load(run / "vqvae", seq_len=layout.seq_len)
    assert tokenizer.encoding == "flat"
    decoded = tokenizer.decode(arrays["tokens"])
    assert len(decoded) == len(arrays["ids"]) == 12
    assert all(isinstance(p, (CADProgram, Exception)) for p in decoded)
