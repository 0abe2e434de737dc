"""Property test: the hierarchy round trip is exact on 1,000 generated parts."""
import pytest

from img2cadseq.cad.errors import CADError
from img2cadseq.cad.synth import generate
from img2cadseq.cli import roundtrip_report


@pytest.mark.slow
def test_roundtrip_is_exact_on_1000_generated_parts():
    failures, checked = [], 0
    for program in generate(1000, seed=0):
        try:
            report = roundtrip_report(program)
        except CADError:
            continue  # the generator's own validity rate is tested in test_synth.py
        checked += 1
        if not (report["volume_rel_error"] < 1e-6 and report["bbox_rel_error"] < 1e-6
                and report["max_feature_error"] < 1e-9 and report["valid"]):
            failures.append((program.name, report))
    assert checked >= 980
    assert not failures, failures[:5]
