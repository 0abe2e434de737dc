"""Normalisation into the unit cube and n-bit quantisation."""
import numpy as np
import pytest

import shapes
from conftest import compilable_deepcad_files, needs_deepcad
from img2cadseq.cad import kernel
from img2cadseq.cad.deepcad_json import read_deepcad_json
from img2cadseq.cad.program import Circle
from img2cadseq.cad.normalize import NORM_FACTOR, normalize, program_bbox, quantize


def test_box_normalises_to_the_deepcad_cube():
    program, scale, translate = normalize(shapes.box(0.04, 0.03, 0.01))
    assert scale == pytest.approx(0.75 / 0.02)
    bbox = np.array(kernel.solid_info(kernel.compile_program(program)).bbox)
    assert np.allclose(bbox, [[-0.75, -0.5625, -0.1875], [0.75, 0.5625, 0.1875]], atol=1e-12)


@needs_deepcad
@pytest.mark.parametrize("path", compilable_deepcad_files(), ids=lambda p: p.stem)
def test_real_programs_fit_the_cube(path):
    program = read_deepcad_json(path)
    exact = kernel.solid_info(kernel.compile_program(program)).bbox
    normed, scale, translate = normalize(program, bbox=exact)
    bbox = np.array(kernel.solid_info(kernel.compile_program(normed)).bbox)
    assert np.abs(bbox).max() == pytest.approx(NORM_FACTOR, abs=1e-9)
    assert np.allclose(bbox, scale * np.array(exact) + np.array(translate), atol=1e-9)
    # the additive box contains the solid
    lo, hi = program_bbox(program)
    assert np.all(np.array(exact[0]) >= np.array(lo) - 1e-12) and np.all(np.array(exact[1]) <= np.array(hi) + 1e-12)


def test_quantize_snaps_to_the_grid_and_keeps_loops_closed():
    program = normalize(shapes.plate_with_hole())[0]
    q = quantize(program, bits=8)
    for ext in q.extrudes:
        for v in ext.plane.origin:
            assert (v + 1) / 2 * 256 == pytest.approx(round((v + 1) / 2 * 256), abs=1e-9)
        assert ext.plane.normal == (0.0, 0.0, 1.0)  # 0 is on the angle grid
        for loop in ext.loops:
            for c in loop.curves:
                for v in (c.center if isinstance(c, Circle) else c.start + c.end):
                    k = (v / 2 + 1) / 2 * 256
                    assert k == pytest.approx(round(k), abs=1e-9)
    info = kernel.solid_info(kernel.compile_program(q))
    assert info.valid and info.solids == 1
    exact = kernel.solid_info(kernel.compile_program(program))
    assert info.volume == pytest.approx(exact.volume, rel=0.05)


def test_quantize_rejects_silly_bits():
    with pytest.raises(ValueError):
        quantize(shapes.box(), bits=1)
