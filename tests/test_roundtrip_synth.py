"""Property test: the hierarchy round trip is exact on 1,000 generated parts."""
import pytest

from conftest import in_spawned_pool
from img2cadseq.cad.errors import CADError
from img2cadseq.synth.families import generate


class _Compiled:
    """Stands for an original part's solid, compiled once a session (conftest.seed0_parts)."""
    def __init__(self, info):
        self.info = info


def roundtrip_failures(pairs: list) -> list:
    """[(name, what failed)] of `pairs` [(program, its original's SolidInfo | CADError)], and
    one ("checked", n) row: the CLI's roundtrip_report on each part whose original compiles,
    in this process (a pool worker's), the original's solid the one the session computed."""
    from img2cadseq.cad import kernel
    from img2cadseq.commands.cad import roundtrip_report
    # roundtrip_report compiles the original and the decoded program: the original's
    # solid_info(compile_program(...)) is the one the session already computed
    compile_program, solid_info = kernel.compile_program, kernel.solid_info
    current = {}

    def compiled(program, *args, **kwargs):
        if program is current.get("program"):
            if isinstance(current["info"], CADError):
                raise current["info"]
            return _Compiled(current["info"])
        return compile_program(program, *args, **kwargs)

    kernel.compile_program = compiled
    kernel.solid_info = lambda s: s.info if isinstance(s, _Compiled) else solid_info(s)
    failures, checked = [], 0
    try:
        for program, info in pairs:
            if isinstance(info, CADError):
                continue  # an original the kernel refuses: the generator's own validity rate is tested in test_synth.py
            current.update(program=program, info=info)
            checked += 1
            try:
                report = roundtrip_report(program)
            except CADError as e:  # the original compiles, so a decoded program the kernel refuses is a failure
                failures.append((program.name, f"{type(e).__name__}: {e}"))
                continue
            if not (report["volume_rel_error"] < 1e-6 and report["bbox_rel_error"] < 1e-6
                    and report["max_feature_error"] < 1e-9 and report["valid"]):
                failures.append((program.name, report))
    finally:
        kernel.compile_program, kernel.solid_info = compile_program, solid_info
    return [*failures, ("checked", checked)]


@pytest.mark.slow
def test_roundtrip_is_exact_on_1000_generated_parts(seed0_parts):
    assert [p for p, _ in seed0_parts] == generate(1000, seed=0)
    rows = in_spawned_pool(roundtrip_failures, seed0_parts)
    checked = sum(n for name, n in rows if name == "checked")
    failures = [row for row in rows if row[0] != "checked"]
    assert checked >= 980
    assert not failures, failures[:5]
