"""The cadprompt held-out split file, and a training mix of generated and real parts that
keeps every held-out real part out of its training split (`data merge`)."""
import json
import shutil

import pytest
from conftest import SHARED_DATA

from img2cadseq.cli import main as cli_main
from img2cadseq.config import ConfigError, PrepareConfig, RecordConfig
from img2cadseq.data.datasets import load_program_features
from img2cadseq.data.merge import merge_prepared
from img2cadseq.data.prepare import prepare
from img2cadseq.data.splits import CADPROMPT_SPLIT, load_official_split

CADPROMPT = SHARED_DATA / "cadprompt"
needs_cadprompt = pytest.mark.skipif(not CADPROMPT.is_dir(), reason=f"no real cadprompt models at {CADPROMPT}")
SMALL = RecordConfig(n_points=256, n_views=1, image_size=32, render=False)


def _split() -> dict:
    return json.loads(CADPROMPT_SPLIT.read_text())


def test_the_split_file_holds_out_a_named_half():
    split = _split()
    assert split["name"] == "cadprompt-heldout-v1"
    test, train, val = set(split["test"]), set(split["train"]), set(split["validation"])
    assert len(test) == 100 and len(train) + len(val) == 100
    assert not (test & train) and not (test & val) and not (train & val)
    table = load_official_split(CADPROMPT_SPLIT)
    assert all(table[i] == "test" for i in test)


@needs_cadprompt
def test_the_split_file_names_the_cadprompt_models():
    split = _split()
    on_disk = {p.stem for p in CADPROMPT.glob("*.json")}
    assert set(split["test"]) | set(split["train"]) | set(split["validation"]) == on_disk


@pytest.fixture(scope="module")
def mix(tmp_path_factory, ray_local):
    """(merged folder, real folder, synth folder): 3 held-out and 3 training cadprompt
    models (copied into a temporary folder) prepared with the split file, merged with
    four generated parts."""
    if not CADPROMPT.is_dir():
        pytest.skip(f"no real cadprompt models at {CADPROMPT}")
    root = tmp_path_factory.mktemp("mix")
    split = _split()
    picked = sorted(split["test"])[:3] + sorted(split["train"])[:3]
    (root / "cadprompt").mkdir()
    for model_id in picked:
        shutil.copy(CADPROMPT / f"{model_id}.json", root / "cadprompt" / f"{model_id}.json")
    log = lambda m: None  # noqa: E731
    prepare(PrepareConfig(source="deepcad", input=str(root / "cadprompt"), split_file="cadprompt",
                          output=str(root / "real"), record=SMALL), log=log)
    prepare(PrepareConfig(source="synth", synth_n=4, synth_generator="mix", output=str(root / "synth"),
                          record=SMALL), log=log)
    merge_prepared([root / "real", root / "synth"], root / "merged")
    return root / "merged", root / "real", root / "synth"


def test_no_held_out_real_part_is_in_a_training_shard(mix):
    merged, real, synth = mix
    held_out = set(_split()["test"])
    manifest = json.loads((merged / "manifest.json").read_text())
    train_ids = {i for shard in manifest["shards"] for i, s in zip(shard["ids"], shard["splits"]) if s == "train"}
    assert train_ids and not train_ids & held_out
    programs = load_program_features(merged)
    assert {p["id"] for p in programs if p["split"] == "test"} >= held_out & {p["id"] for p in programs}
    assert not {p["id"] for p in load_program_features(merged, "train")} & held_out
    # the mix holds every model of both folders, each with its own folder's split
    own = {p["id"]: p["split"] for folder in (real, synth) for p in load_program_features(folder)}
    assert {p["id"]: p["split"] for p in programs} == own


def test_merge_refuses_folders_prepared_differently(mix, tmp_path):
    merged, real, synth = mix
    other = tmp_path / "other"
    shutil.copytree(synth, other)
    manifest = json.loads((other / "manifest.json").read_text())
    manifest["record_config"]["n_points"] = 512
    (other / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ConfigError, match="other record settings"):
        merge_prepared([real, other], tmp_path / "m1")
    with pytest.raises(ConfigError, match="is in both"):
        merge_prepared([real, real], tmp_path / "m2")


def test_merge_cli_gives_one_line_errors(tmp_path, capsys):
    assert cli_main(["data", "merge", str(tmp_path), str(tmp_path), "-o", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no manifest.json" in err[0]
