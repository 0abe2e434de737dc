"""The random (CAD-Recode-style) part generator: validity, seed stability, statistics,
the near-duplicate filter, and its options in `cad synth` and `data prepare`."""
import json
import subprocess
import sys

import pytest
from conftest import REPO, main_in_process

from img2cadseq.cad import kernel
from img2cadseq.cad.part_stats import program_stats
from img2cadseq.cad.program import Arc, CADProgram, Circle, Extent, ExtentType, Extrude, Operation, Profile
from img2cadseq.cli import main as cli_main
from img2cadseq.synth import families
from img2cadseq.synth.families import rect_loop
from img2cadseq.synth.generators import generate, generate_part, generator_of, part_name
from img2cadseq.synth.random_parts import (drop_near_duplicates, generate_random_part, signature)

N = 50  # seed 0: enough parts for every kind of feature, an off-axis plane included (part 41)


@pytest.fixture(scope="module")
def batch():
    return [generate_random_part(i, seed=0) for i in range(N)]


def test_every_random_part_compiles_to_one_valid_solid(batch):
    for program in batch:
        info = kernel.solid_info(kernel.compile_program(program))
        assert info.valid and info.solids == 1, program.name
        assert program.extrudes[0].operation is Operation.NEW
        assert program.meta["generator"] == "random" and program.meta["signature"] == signature(program, info)


def test_a_part_does_not_depend_on_n_or_on_the_call(batch):
    assert generate_random_part(3, seed=0) == batch[3]
    short, _ = generate(3, seed=0, generator="random")
    longer, _ = generate(6, seed=0, generator="random")
    assert [p.extrudes for p in short] == [p.extrudes for p in longer[:len(short)]]
    assert generate_random_part(3, seed=1) != batch[3]


def test_names_and_the_mix_interleave():
    assert part_name(7, 2, "random") == "random_2_00007" and generator_of("random_2_00007") == "random"
    assert families.family_of("random_2_00007") == "random" and generator_of("00000007") is None
    assert part_name(4, 2, "mix") == families.part_name(4, 2) and part_name(5, 2, "mix") == "random_2_00005"
    assert generate_part(0, 2, "mix") == families.generate_part(0, 2)
    assert generator_of(part_name(0, 2, "families")) == "families"


def test_batch_statistics_are_in_range(batch):
    stats = program_stats(batch, compile_parts=False)
    assert all(1 <= len(p.extrudes) <= 8 for p in batch)
    loops = [len(e.loops) for p in batch for e in p.extrudes]
    assert min(loops) >= 1 and max(loops) <= 5 and max(loops) >= 3
    curves = [c for p in batch for e in p.extrudes for lp in e.loops for c in lp.curves]
    assert any(isinstance(c, Arc) for c in curves) and any(isinstance(c, Circle) for c in curves)
    assert max(len(lp.curves) for p in batch for e in p.extrudes for lp in e.loops) < 30
    assert stats["ops"]["Join"] > 0 and stats["ops"]["Cut"] > 0 and stats["ops"]["Intersect"] == 0
    assert stats["off_axis_share"] > 0
    assert {e.extent.type for p in batch for e in p.extrudes} == set(ExtentType)
    assert stats["extrudes_dist"][1] > 0.3 and stats["extrudes_mean"] < 3


def _plate(w, h, t, name):
    plane = families.plane_from_normal((0, 0, 0), (0, 0, 1))
    return CADProgram((Extrude(plane, (Profile((rect_loop(0, 0, w, h),)),), Extent(ExtentType.ONE_SIDE, t),
                               Operation.NEW),), name)


def test_a_scaled_copy_is_a_near_duplicate_and_the_first_is_kept():
    parts = []
    for w, h, t, name in [(0.1, 0.05, 0.01, "a"), (0.2, 0.1, 0.02, "b"), (0.1, 0.05, 0.03, "c")]:
        p = _plate(w, h, t, name)
        parts.append(CADProgram(p.extrudes, name, {"signature": signature(p, kernel.solid_info(kernel.compile_program(p)))}))
    kept, dropped = drop_near_duplicates(parts)
    assert [p.name for p in kept] == ["a", "c"]
    assert [(p.name, first) for p, first in dropped] == [("b", "a")]
    # as summary.json stores it (a list), the signature still matches
    kept, dropped = drop_near_duplicates(parts, key=lambda p: json.loads(json.dumps(p.meta["signature"])))
    assert len(dropped) == 1


def test_a_family_subset_draws_part_i_from_its_own_family_and_seed():
    import numpy as np
    from img2cadseq.data.records import load_item
    from img2cadseq.data.sources import synth_items
    subset = ("ring_washer", "l_bracket")
    assert [part_name(i, 3, "families", subset) for i in range(3)] == \
        ["ring_washer_3_00000", "l_bracket_3_00001", "ring_washer_3_00002"]
    part = generate_part(1, 3, "families", subset)
    assert part == families.generate_program("l_bracket", np.random.default_rng([3, 1]), "l_bracket_3_00001")
    # the prepared items carry the subset, and a record rebuilds the same part from its item
    items = synth_items(2, 3, "families", subset)
    assert items[1] == {"id": "l_bracket_3_00001", "source": "synth", "index": 1, "seed": 3, "families": list(subset)}
    assert load_item(items[1])[0].name == "l_bracket_3_00001"
    assert "families" not in synth_items(1, 3)[0]  # the default's items (and fingerprints) are as before


def test_cad_synth_writes_a_mix_batch(tmp_path, capsys):
    out = tmp_path / "mix"
    result = main_in_process(cli_main, ["cad", "synth", "--n", "3", "--seed", "0", "--generator", "mix",
                                        "-o", str(out), "--quiet"], capsys)
    assert result.returncode == 0, result.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["generator"] == "mix" and summary["failed"] == 0 and summary["duplicates"] == []
    assert sorted(p.stem for p in out.glob("*.json") if p.name != "summary.json") == \
        sorted([families.part_name(0, 0), "random_0_00001", families.part_name(2, 0)])


@pytest.mark.parametrize("argv, words", [
    (["cad", "synth", "--n", "2", "--generator", "bogus", "-o", "x"], "invalid choice: 'bogus'"),
    (["cad", "synth", "--n", "0", "--generator", "random", "-o", "x"], "--n must be at least 1"),
    (["cad", "synth", "--n", "2", "--seed", "-1", "--generator", "random", "-o", "x"], "--seed must not be negative"),
    (["data", "prepare", "--source", "synth", "--generator", "bogus", "-o", "x"], "invalid choice: 'bogus'"),
    (["data", "prepare", "--source", "synth", "--generator", "random", "--n", "0", "-o", "x"], "synth_n must be at least 1"),
    (["data", "prepare", "--source", "synth", "--families", "ring_washer,gear", "-o", "x"],
     "synth_families: unknown part family 'gear'; known: plate_holes"),
])
def test_bad_generator_options_are_one_line_errors(argv, words, capsys, tmp_path):
    argv = [str(tmp_path / a) if a == "x" else a for a in argv]
    result = main_in_process(cli_main, argv, capsys)
    assert result.returncode == 2 and words in result.stderr
    assert "Traceback" not in result.stderr and len(result.stderr.strip().splitlines()) == 1


def test_bad_generator_as_a_user_runs_it(tmp_path):
    result = subprocess.run([sys.executable, "-m", "img2cadseq.cli", "cad", "synth", "--n", "2", "--generator",
                             "nope", "-o", str(tmp_path)], capture_output=True, text=True, cwd=REPO, timeout=120)
    assert result.returncode == 2 and "invalid choice: 'nope'" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1


def test_prepare_records_the_generator(tmp_path, ray_local):
    from img2cadseq.config import PrepareConfig, RecordConfig
    from img2cadseq.data.prepare import prepare
    cfg = PrepareConfig(output=str(tmp_path / "out"), source="synth", synth_n=4, synth_seed=0,
                        synth_generator="random", shard_size=4,
                        record=RecordConfig(n_points=256, n_views=1, image_size=32, render=False))
    cfg.resources.executor = "actors"
    manifest = prepare(cfg, log=lambda m: None)
    assert manifest["generator"] == "random" and manifest["config"]["synth_generator"] == "random"
    assert manifest["counts"]["records"] == 4 and manifest["counts"]["failed"] == 0
    assert sorted(i for s in manifest["shards"] for i in s["ids"]) == [f"random_0_{i:05d}" for i in range(4)]
