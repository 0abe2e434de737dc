"""Tests for the procedural part generator (img2cadseq.synth.families)."""
from __future__ import annotations

import itertools
import math
from collections import Counter

import numpy as np
import pytest

from img2cadseq.cad import kernel
from img2cadseq.cad.errors import CADError
from img2cadseq.cad.program import Circle, ExtentType, Operation
from img2cadseq.synth import families

REQUIRED_FAMILIES = {"plate_holes", "flange", "l_bracket", "t_bracket", "stepped_shaft", "ring_washer",
                     "slotted_block", "pocketed_housing", "ribbed_part", "multi_extrude", "tilted_plane"}


def _info(program):
    return kernel.solid_info(kernel.compile_program(program))


def _dims(info) -> list[float]:
    lo, hi = info.bbox
    return [b - a for a, b in zip(lo, hi)]


def _sig3(x: float) -> float:
    return float(f"{x:.3g}")


@pytest.fixture(scope="module")
def sample(seed0_parts):
    """300 parts from seed 0 with their solid infos, compiled once for several tests (the
    first 300 of the session's 1,000: conftest.seed0_parts)."""
    programs = families.generate(300, seed=0)
    assert programs == [p for p, _ in seed0_parts[:300]]
    infos = [info for _, info in seed0_parts[:300]]
    for info in infos:
        if isinstance(info, CADError):
            raise info
    return programs, infos


def test_families_cover_the_required_set():
    assert REQUIRED_FAMILIES <= set(families.FAMILIES)
    assert len(set(families.FAMILIES)) == len(families.FAMILIES)


@pytest.mark.parametrize("family", families.FAMILIES)
def test_every_family_compiles_to_one_valid_solid(family):
    for seed in range(4):
        program = families.generate_program(family, np.random.default_rng([99, seed]))
        assert program.extrudes[0].operation is Operation.NEW
        info = _info(program)
        assert info.valid and info.solids == 1, f"{family} seed {seed}: {info}"
        assert info.hanging_faces == 0


def test_sketch_planes_are_right_handed_and_loops_closed_exactly():
    for program in families.generate(110, seed=1):
        for ext in program.extrudes:
            p = ext.plane
            for v in (p.x_axis, p.y_axis, p.normal):
                assert math.isclose(math.hypot(*v), 1.0, abs_tol=1e-12)
            assert np.allclose(np.cross(p.normal, p.x_axis), p.y_axis, atol=1e-12)
            for loop in ext.loops:
                curves = loop.curves
                if len(curves) == 1:
                    assert isinstance(curves[0], Circle)
                    continue
                for a, b in zip(curves, curves[1:] + curves[:1]):
                    assert a.end == b.start
                    assert 0 < abs(getattr(a, "sweep", 1.0)) < 2 * math.pi


def test_same_seed_same_programs_different_seed_different():
    a, b = families.generate(22, seed=3), families.generate(22, seed=3)
    assert a == b
    other = families.generate(22, seed=4)
    assert all(x != y for x, y in zip(a, other))
    assert families.generate(5, 3)[2] == families.generate(10, 3)[2]
    for family in families.FAMILIES:
        one = families.generate_program(family, np.random.default_rng(7))
        assert one == families.generate_program(family, np.random.default_rng(7))
        assert one != families.generate_program(family, np.random.default_rng(8))


def test_generate_names_and_cycles_families():
    programs = families.generate(13, seed=2)
    for i, p in enumerate(programs):
        family = families.FAMILIES[i % len(families.FAMILIES)]
        assert p.name == f"{family}_2_{i:05d}"
        assert p.meta["family"] == family
    chosen = families.generate(5, seed=1, families=["flange", "ring_washer"])
    assert [p.meta["family"] for p in chosen] == ["flange", "ring_washer", "flange", "ring_washer", "flange"]
    assert chosen[2] == families.generate(3, seed=1, families=["flange", "ring_washer"])[2]


@pytest.mark.slow
def test_validity_rate_over_1000_parts(seed0_parts):
    assert [p for p, _ in seed0_parts] == families.generate(1000, seed=0)
    # one valid solid each (a CADError counts as invalid), from the session's compiles (conftest.seed0_parts)
    valid = sum(not isinstance(info, CADError) and info.valid and info.solids == 1 for _, info in seed0_parts)
    assert valid >= 980, f"only {valid}/1000 compile to one valid solid"


def test_near_duplicates_are_rare(sample):
    _, infos = sample
    signatures = Counter((_sig3(i.volume), i.faces, tuple(_sig3(d) for d in _dims(i))) for i in infos)
    same = sum(n * (n - 1) // 2 for n in signatures.values())
    pairs = len(infos) * (len(infos) - 1) // 2
    assert same / pairs < 0.01


def test_sizes_extents_and_operations(sample):
    programs, infos = sample[0][:200], sample[1][:200]
    for program, info in zip(programs, infos):
        assert info.valid and info.solids == 1, program.name
        for d in _dims(info):
            assert 0.001 <= d <= 0.4, f"{program.name}: bbox dimension {d * 1000:.1f} mm"
    extrudes = [e for p in programs for e in p.extrudes]
    assert {e.extent.type for e in extrudes} == set(ExtentType)
    assert {Operation.NEW, Operation.JOIN, Operation.CUT} <= {e.operation for e in extrudes}


def test_hole_diameters_are_standard_clearance_sizes():
    names = ("bolt holes", "base holes", "upright holes", "web holes",
             "mounting holes", "floor holes", "lid holes")
    with_holes = ["flange", "l_bracket", "t_bracket", "pocketed_housing"]
    holes = [2 * c.radius for p in families.generate(80, seed=5, families=with_holes)
             for e in p.extrudes if e.name in names for loop in e.loops for c in loop.curves]
    assert holes
    assert all(any(math.isclose(d, s) for s in families.HOLE_DIAMETERS) for d in holes)


def test_holes_in_one_pattern_are_a_diameter_apart():
    for program in families.generate(220, seed=6):
        for ext in program.extrudes:
            if ext.name == "counterbores":  # wider heads over holes that are 2 d apart
                continue
            circles = [c for loop in ext.loops for c in loop.curves if isinstance(c, Circle)]
            for a, b in itertools.combinations(circles, 2):
                if math.isclose(a.radius, b.radius):
                    assert math.dist(a.center, b.center) >= 4 * a.radius * (1 - 1e-9), program.name


def test_tilted_plane_parts_use_an_inclined_sketch_plane():
    def inclined(normal):
        return max(abs(c) for c in normal) < 1 - 1e-6
    parts = families.generate(60, seed=0, families=["tilted_plane"])
    assert all(any(inclined(e.plane.normal) for e in p.extrudes) for p in parts)


def test_unknown_family_raises_value_error():
    with pytest.raises(ValueError, match="gear") as err:
        families.generate_program("gear", np.random.default_rng(0))
    assert "\n" not in str(err.value)
    with pytest.raises(ValueError):
        families.generate(3, families=["flange", "sprocket"])
    with pytest.raises(ValueError):
        families.generate(3, families=[])


def test_family_of_reads_a_generated_parts_name():
    from img2cadseq.synth.families import FAMILIES, family_of, part_name
    for i in range(len(FAMILIES)):
        assert family_of(part_name(i, seed=7)) == FAMILIES[i]
    assert family_of("00000007") is None and family_of("flange_x_00001") is None and family_of("gear_0_00001") is None
