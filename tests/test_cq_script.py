"""The exported CadQuery script rebuilds the same solid as the direct compile."""
import pytest

import shapes
from conftest import compilable_deepcad_files, needs_deepcad
from img2cadseq.cad import kernel
from img2cadseq.cad.cq_script import program_to_cadquery_script
from img2cadseq.cad.deepcad_json import read_deepcad_json


def _check_script(program):
    direct = kernel.solid_info(kernel.compile_program(program)).scaled(kernel.METRES_TO_MM)
    source = program_to_cadquery_script(program)
    namespace = {}
    exec(compile(source, f"<{program.name} script>", "exec"), namespace)
    rebuilt = kernel.solid_info(namespace["result"].val().wrapped)
    assert rebuilt.valid and rebuilt.solids == direct.solids
    assert rebuilt.volume == pytest.approx(direct.volume, rel=1e-6)
    assert kernel.bbox_rel_error(direct.bbox, rebuilt.bbox) < 1e-6
    return source


@needs_deepcad
@pytest.mark.parametrize("path", compilable_deepcad_files(), ids=lambda p: p.stem)
def test_script_of_every_real_sample_rebuilds_it(path):
    _check_script(read_deepcad_json(path))


@pytest.mark.parametrize("build", [shapes.plate_with_hole, shapes.block_with_cut, shapes.tilted_boss,
                                   shapes.rounded_slot])
def test_script_of_known_shapes(build):
    source = _check_script(build())
    assert "import cadquery as cq" in source and "result = " in source
    assert ".extrude(" in source
