"""The three-level encoding: known-answer rows, the exact inverse, the closure residual."""
import math

import numpy as np
import pytest
import torch

import shapes
from conftest import compilable_deepcad_files, needs_deepcad
from img2cadseq.cad.deepcad_json import read_deepcad_json
from img2cadseq.cad.program import Arc, CADProgram, Circle, ExtentType, Line, Loop, Operation
from img2cadseq.commands.cad import roundtrip_report
from img2cadseq.encoding.hierarchy import (HierarchyConfig, canonicalize_loop, decode_loop, decode_program,
                                           encode_loop, encode_program, loop_closure_residual, loop_score)


def test_square_rows():
    loop = canonicalize_loop(shapes.rect_loop(0, 0, 2, 1))
    sp, rows = encode_loop(loop, HierarchyConfig(alpha=1.0, beta=0.01))
    assert sp == pytest.approx([2 * 1 + math.hypot(2, 1) - 0.01 * 0, 0, 0, 0])
    rows = np.array(rows)
    assert rows.shape == (5, 8)
    # [l, dtheta, kappa, dx, dy] + [Line, Arc, EOS]: four left turns of 90 degrees
    assert rows[0] == pytest.approx([2, 0, 0, 2, 0, 1, 0, 0])
    assert rows[1] == pytest.approx([1, math.pi / 2, 0, 1, 0, 1, 0, 0])
    assert rows[2] == pytest.approx([2, math.pi / 2, 0, 2, 0, 1, 0, 0])
    assert rows[3] == pytest.approx([1, math.pi / 2, 0, 1, 0, 1, 0, 0])
    assert rows[4] == pytest.approx([0, 0, 0, 0, 0, 0, 0, 1])


def test_arc_and_circle_rows_are_exact():
    slot = shapes.rounded_slot(0.04, 0.006).extrudes[0].loops[0]
    loop = canonicalize_loop(slot)
    _, rows = encode_loop(loop, HierarchyConfig())
    arc_rows = [r for r in rows if r[6] == 1]
    assert len(arc_rows) == 2
    for r in arc_rows:
        assert r[0] == pytest.approx(0.012)             # chord = diameter
        assert r[2] == pytest.approx(1 / 0.006)          # curvature, turning left
        assert r[3] == pytest.approx(0.0, abs=1e-15)     # a half circle's chord is normal to its tangent
        assert r[4] == pytest.approx(0.012)
    sp, rows = encode_loop(Loop((Circle((1.0, 2.0), 0.5),)), HierarchyConfig())
    assert sp[1:] == pytest.approx([0.5, 2.0, -math.pi / 2])
    assert rows[0] == pytest.approx([0, 0, 2.0, 0, 0, 0, 1, 0])


def test_major_and_minor_arcs_decode_to_themselves():
    for sweep in (0.3, 2.5, 4.0, 6.0, -0.3, -4.0):
        arc = Arc((1.0, 0.0), (math.cos(sweep), math.sin(sweep)) if sweep > 0 else (math.cos(sweep), math.sin(sweep)), sweep)
        loop = Loop((arc, Line(arc.end, arc.start)))
        sp, rows = encode_loop(loop, HierarchyConfig())
        back = decode_loop(sp, np.array(rows))
        assert back.curves[0].sweep == pytest.approx(sweep, abs=1e-12)
        assert back.curves[0].end == pytest.approx(arc.end, abs=1e-12)


def test_loops_are_sorted_by_descending_score():
    program = shapes.plate_with_hole()
    feats = encode_program(program)
    assert feats.sp[0, 0] > feats.sp[1, 0]
    big, small = shapes.rect_loop(0, 0, 1, 1), shapes.rect_loop(0, 0, 0.5, 0.5)
    assert loop_score(big, 1.0, 0.01) > loop_score(small, 1.0, 0.01)
    # equal size: position breaks the tie, lower-left first
    assert loop_score(shapes.rect_loop(0, 0, 1, 1), 1.0, 0.01) > loop_score(shapes.rect_loop(1, 1, 2, 2), 1.0, 0.01)


def test_extents_become_an_origin_shift_and_intersect_a_zero_onehot():
    ext = shapes.one_extrude([shapes.rect_loop(0, 0, 1, 1)], depth=0.3, extent_type=ExtentType.TWO_SIDES, d2=0.2)
    eb = encode_program(CADProgram((ext,))).eb[0]
    assert eb[:3] == pytest.approx([0, 0, 1]) and eb[3:6] == pytest.approx([0, 0, -0.2])
    assert eb[6] == pytest.approx(0.5) and list(eb[7:]) == [1, 0, 0]
    program = CADProgram((ext, shapes.one_extrude([shapes.rect_loop(0.2, 0.2, 0.8, 0.8)], 0.1,
                                                  op=Operation.INTERSECT)))
    feats = encode_program(program)
    assert list(feats.eb[1, 7:]) == [0, 0, 0]
    assert decode_program(feats).extrudes[1].operation is Operation.INTERSECT


def _assert_roundtrip(program):
    report = roundtrip_report(program)
    assert report["max_feature_error"] < 1e-9
    assert report["volume_rel_error"] < 1e-6
    assert report["bbox_rel_error"] < 1e-6


@needs_deepcad
@pytest.mark.parametrize("path", compilable_deepcad_files(), ids=lambda p: p.stem)
def test_roundtrip_on_real_programs(path):
    _assert_roundtrip(read_deepcad_json(path))


@pytest.mark.parametrize("build", [shapes.box, shapes.cylinder, shapes.plate_with_hole, shapes.block_with_cut,
                                   shapes.tilted_boss, shapes.rounded_slot])
def test_roundtrip_on_known_shapes(build):
    _assert_roundtrip(build())


def test_closure_residual_zero_for_closed_and_not_for_open_loops():
    feats = encode_program(shapes.rounded_slot())
    rows = feats.loop_rows(0)
    assert np.linalg.norm(loop_closure_residual(rows)) < 1e-15
    opened = rows.copy()
    line = int(np.flatnonzero(rows[:, 5] == 1)[0])
    opened[line, 3] += 0.01  # stretch a line by 1 cm
    assert np.linalg.norm(loop_closure_residual(opened)) == pytest.approx(0.01, rel=1e-6)
    padded = np.vstack([rows, np.zeros((3, 8))])  # rows after EOS add nothing
    assert np.allclose(loop_closure_residual(padded), loop_closure_residual(rows))


def test_closure_residual_is_differentiable_in_torch():
    rows = torch.tensor(encode_program(shapes.plate_with_hole()).loop_rows(0), requires_grad=True)
    noisy = rows + torch.randn_like(rows) * 1e-3 * torch.tensor([0, 1, 0, 1, 1, 0, 0, 0.0])
    loss = (loop_closure_residual(noisy) ** 2).sum()
    loss.backward()
    assert torch.isfinite(rows.grad).all() and rows.grad.abs().sum() > 0
    batch = torch.stack([rows.detach(), rows.detach()])  # (B, n, 8) -> (B, 2)
    assert loop_closure_residual(batch).shape == (2, 2)
