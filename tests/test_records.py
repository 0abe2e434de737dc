"""One prepared model: content checks on real DeepCAD / ABC files and generated parts."""
import json

import numpy as np
import pytest
from conftest import ABC, DEEPCAD, needs_abc, needs_deepcad

from img2cadseq.cad.deepcad_json import program_from_deepcad
from img2cadseq.cad.kernel import FACE_TYPES, compile_program, solid_info
from img2cadseq.config import RecordConfig
from img2cadseq.data.printcad_fixture import write_printcad_fixture
from img2cadseq.data.records import build_record, load_photo, try_build_record
from img2cadseq.data.sources import list_items
from img2cadseq.encoding.hierarchy import decode_program, encode_program
from img2cadseq.geometry.render import MeshRenderer

CFG = RecordConfig(n_points=2048)


@pytest.fixture(scope="module")
def renderer():
    return MeshRenderer(CFG.image_size)


def part_pixels(image: np.ndarray) -> np.ndarray:
    return np.any(image < 250, axis=2)


def check_views(record):
    images = record["images"]
    assert images.shape == (4, 224, 224, 3) and record["view_mask"].all()
    for k in range(4):
        assert part_pixels(images[k]).sum() > 300, "a view is blank"
        for j in range(k):
            assert np.abs(images[k].astype(int) - images[j]).mean() > 1.0, "two views are the same"
        # the stored camera explains the image: every surface point projects onto the part
        K, E = record["camera_intrinsics"][k].astype(float), record["camera_extrinsics"][k].astype(float)
        cam = record["points"] @ E[:3, :3].T + E[:3, 3]
        uv = cam @ K.T
        uv = uv[:, :2] / uv[:, 2:]
        mask = part_pixels(images[k])
        grown = mask.copy()  # allow the one-pixel rim that antialiasing-free edges leave
        grown[1:] |= mask[:-1]
        grown[:-1] |= mask[1:]
        grown[:, 1:] |= mask[:, :-1]
        grown[:, :-1] |= mask[:, 1:]
        col, row = np.floor(uv).astype(int).T
        inside = (col >= 0) & (col < 224) & (row >= 0) & (row < 224)
        assert inside.all(), "the part leaves the frame"
        assert grown[row, col].mean() > 0.995


@needs_deepcad
def test_deepcad_record_has_points_program_and_views(renderer):
    item = {"id": "00000007", "source": "deepcad", "path": str(DEEPCAD / "00000007.json"), "split": "train"}
    r = build_record(item, CFG, renderer)
    assert r["points"].shape == (2048, 3) and r["normals"].shape == (2048, 3)
    assert np.abs(r["points"]).max() <= 0.75 + 1e-5 and np.abs(r["points"]).max() > 0.74
    program = program_from_deepcad(json.loads(r["program_json"]))
    feats = encode_program(program)
    assert np.allclose(r["eb"], feats.eb.reshape(-1), atol=1e-6)
    assert np.allclose(r["cc"], feats.cc.reshape(-1), atol=1e-6)
    assert solid_info(compile_program(decode_program(feats))).valid
    assert r["n_faces"] == len(r["face_primitive"]) and r["face_id"].max() < r["n_faces"]
    assert set(np.unique(r["primitive"])) <= set(range(len(FACE_TYPES)))
    assert np.isfinite(r["sharp_distance"]).all() and r["sharp_distance"].min() < 0.01
    assert all(r[f"t_{k}"] >= 0 for k in ("compile", "tessellate", "sample", "render"))
    check_views(r)


def test_generated_part_record_views_match_their_cameras(renderer):
    r = build_record({"id": "p", "source": "synth", "index": 5, "seed": 1}, CFG, renderer)
    check_views(r)
    again = build_record({"id": "p", "source": "synth", "index": 5, "seed": 1}, CFG, renderer)
    assert np.array_equal(r["points"], again["points"]) and np.array_equal(r["images"], again["images"])


@needs_deepcad
def test_empty_profile_model_becomes_an_error_row():
    item = {"id": "00000073", "source": "deepcad", "path": str(DEEPCAD / "00000073.json")}
    record, error = try_build_record(item, CFG)
    assert record is None
    assert error["error_type"] == "EmptyProfileError" and "no profiles" in error["reason"]


@needs_abc
def test_abc_step_record_is_normalised_and_has_no_program(renderer):
    path = next(ABC.glob("*.step"))
    r = build_record({"id": path.stem, "source": "abc", "path": str(path), "tier": "11-50"}, CFG, renderer)
    assert r["program_json"] == "" and r["eb"].size == 0 and r["tier"] == "11-50"
    assert r["n_faces"] == 43
    assert abs(np.abs(r["points"]).max() - 0.75) < 0.01 and r["scale"] > 0
    check_views(r)


def test_printcad_items_take_the_photos_and_report_broken_folders(tmp_path):
    write_printcad_fixture(tmp_path, 3, seed=4)
    (tmp_path / "no_cad").mkdir()
    (tmp_path / "no_cad" / "view_0.jpg").write_bytes(b"")
    items = {i["id"]: i for i in list_items("printcad", str(tmp_path))}
    assert len(items) == 4 and "error" in items["no_cad"]
    _, error = try_build_record(items["no_cad"], CFG)
    assert "expected one CAD file" in error["reason"]
    for model_id, item in items.items():
        if model_id == "no_cad":
            continue
        r = build_record(item, CFG)
        n = len(item["photos"])
        assert 1 <= n <= 4 and r["view_mask"].sum() == n
        for k, photo in enumerate(item["photos"]):
            assert np.array_equal(r["images"][k], load_photo(photo, 224))
        assert not r["images"][n:].any() and np.isnan(r["camera_intrinsics"]).all()
        # photos: a busy background, not a clean white render
        assert (r["images"][0] > 250).all(axis=2).mean() < 0.05


def test_a_bad_photo_is_an_input_error(tmp_path):
    bad = tmp_path / "x.jpg"
    bad.write_bytes(b"not an image")
    with pytest.raises(Exception, match="not a readable image"):
        load_photo(bad, 224)
