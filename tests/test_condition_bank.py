"""The condition bank on a Ray Data actor pool (the session's private 2-CPU instance): it
equals a row-by-row reference with the same per-model seeds, does not depend on the
number of actors or the batch size, keeps the file format, and fails loudly, naming the
models, instead of writing a bank with rows missing.

The run holds untrained tiny models (an alignment export, an image -> points checkpoint)
and a tokens.npz naming which models to embed: the bank reads nothing else, and no
training keeps the module fast. The end-to-end consumers (run_all -> diffusion, the
align sweep's trials) are tests/test_run_all.py and tests/test_sweep.py."""
import dataclasses
import json
import shutil

import numpy as np
import pytest
import torch

from img2cadseq.config import DataResources, PrepareConfig, RecordConfig
from img2cadseq.data.datasets import ImagePointDataset, image_tensor
from img2cadseq.data.prepare import prepare
from img2cadseq.models.alignment import embed_points
from img2cadseq.models.image2points import ImageToPoints, ImageToPointsConfig, save_checkpoint
from img2cadseq.runs.layout import RunLayout
from img2cadseq.models.alignment import load_alignment
from img2cadseq.runs.stages import load_image2points
from img2cadseq.train.align_stage import _model, export_alignment
from img2cadseq.train.condition_bank import BankError, build_condition_bank, embed_model, row_seed
from img2cadseq.train.config import BankResources, align_profile

pytestmark = [pytest.mark.slow, pytest.mark.usefixtures("one_thread")]

DRAWS, VIEWS = 2, 4
# the global decoder without framing: the reference below feeds the renders as they are
I2P = ImageToPointsConfig(image_size=32, patch_size=8, width=32, depth=2, heads=2, n_points=64, n_queries=16,
                          decoder="global", framing=False)
quiet = lambda *a, **k: None  # noqa: E731


@pytest.fixture(scope="module")
def bank_data(tmp_path_factory, ray_local):
    out = tmp_path_factory.mktemp("bank_data")
    prepare(PrepareConfig(source="synth", synth_n=10, output=str(out), shard_size=4,
                          record=RecordConfig(n_points=128, n_views=VIEWS, image_size=32),
                          resources=DataResources(executor="actors")), log=quiet)
    return out


@pytest.fixture(scope="module")
def bank_run(bank_data, tmp_path_factory):
    """A run with untrained tiny models; tokens for every model but the second, so the
    bank must skip one."""
    run = RunLayout(tmp_path_factory.mktemp("bank_run"))
    torch.manual_seed(0)
    cfg = align_profile("tiny")
    config = {"point": dataclasses.asdict(cfg.point),
              "sequence": dataclasses.asdict(dataclasses.replace(cfg.sequence, vocab_size=16, seq_len=8,
                                                                 embed_dim=cfg.point.out_dim)),
              "importance_weight": 1.0, "jitter": 0.0}
    run.align.mkdir(parents=True)
    torch.save(export_alignment(_model(config), config, {}), run.align_model)
    run.image2points("base").mkdir(parents=True)
    save_checkpoint(run.image2points_model("base"), ImageToPoints(I2P), I2P)
    manifest = json.loads((bank_data / "manifest.json").read_text())
    ids = [m for s in manifest["shards"] for m in s["ids"]]
    splits = [x for s in manifest["shards"] for x in s["splits"]]
    keep = [i for i in range(len(ids)) if i != 1]
    run.tokens.mkdir(parents=True)
    np.savez(run.tokens_npz, ids=np.array([ids[i] for i in keep]), splits=np.array([splits[i] for i in keep]),
             tokens=np.zeros((len(keep), 8), np.int32))
    return run.root, [ids[i] for i in keep], [splits[i] for i in keep]


def _bank(path) -> dict:
    with np.load(path) as b:
        return {k: b[k] for k in b.files}


@torch.inference_mode()
def _reference(run, data, ids: list[str], seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Row by row in this process, one image at a time: z (n, DRAWS + VIEWS, D) and the
    resampled clouds (n, DRAWS + VIEWS, P, 3)."""
    model, _ = load_alignment(RunLayout(run).align_model)
    i2p = load_image2points(run)
    images = ImagePointDataset(data)
    rows = {m: i for i, m in enumerate(images.ids)}
    zs, clouds = [], []
    for m in ids:
        r = images.row(rows[m])
        inputs = [torch.from_numpy(np.array(r["points"], np.float32))[None]] * DRAWS
        inputs += [i2p(image_tensor(r["images"][v])[None]) for v in range(VIEWS)]
        outs = [embed_points(model, cloud, torch.Generator().manual_seed(row_seed(seed, m, k)))[0]
                for k, cloud in enumerate(inputs)]
        zs.append(torch.stack([o["z"][0] for o in outs]).numpy())
        clouds.append(torch.stack([o["refined"][0] for o in outs]).numpy())
    return np.stack(zs), np.stack(clouds)


def test_bank_matches_the_row_by_row_reference_and_keeps_the_format(bank_run, bank_data):
    run, ids, splits = bank_run
    path = build_condition_bank(run, bank_data, draws=DRAWS, log=quiet,
                                resources=BankResources(workers=2, cpus_per_worker=0.5, batch=3))
    assert path == RunLayout(run).condition_bank
    bank = _bank(path)
    assert set(bank) == {"ids", "splits", "z", "points", "sources"}
    assert bank["ids"].tolist() == ids and bank["splits"].tolist() == splits  # manifest order, the skipped one out
    assert bank["sources"].tolist() == ["points"] * DRAWS + [f"view{v}" for v in range(VIEWS)]
    dim = align_profile("tiny").point.out_dim
    assert bank["z"].dtype == np.float32 and bank["z"].shape == (len(ids), DRAWS + VIEWS, dim)
    z, clouds = _reference(run, bank_data, ids)
    np.testing.assert_allclose(bank["z"], z, rtol=1e-5, atol=1e-6)
    n_out = align_profile("tiny").point.n_out
    assert bank["points"].dtype == np.float16 and bank["points"].shape == (len(ids), DRAWS + VIEWS, n_out, 3)
    np.testing.assert_allclose(bank["points"], clouds, atol=1e-3)  # float16 of coordinates within 0.75
    # the slots are different draws, not copies
    assert not np.allclose(bank["z"][:, 0], bank["z"][:, 1]) and not np.allclose(bank["z"][:, 0], bank["z"][:, 2])
    assert [p.name for p in RunLayout(run).align.iterdir() if p.name.startswith(".")] == []  # no temporary left


def test_one_actor_and_two_actors_give_the_identical_bank(bank_run, bank_data, tmp_path):
    from img2cadseq.train import align_stage
    assert align_stage.build_condition_bank is build_condition_bank  # the old import path still works
    run = bank_run[0]
    banks = []
    for res in (BankResources(workers=1, cpus_per_worker=1.0, batch=5), BankResources(workers=2, batch=2)):
        banks.append(_bank(build_condition_bank(run, bank_data, draws=DRAWS, log=quiet, resources=res)))
    assert banks[0]["ids"].tolist() == banks[1]["ids"].tolist()
    assert np.array_equal(banks[0]["z"], banks[1]["z"])
    # another seed, other draws
    other = _bank(build_condition_bank(run, bank_data, draws=DRAWS, seed=1, log=quiet, batch=9))
    assert not np.allclose(other["z"], banks[0]["z"])


def test_a_missing_view_keeps_the_first_draw_and_leaves_the_other_slots_alone(bank_run, bank_data):
    run = bank_run[0]
    model, _ = load_alignment(RunLayout(run).align_model)
    i2p = load_image2points(run)
    record = dict(ImagePointDataset(bank_data).row(0))
    full, full_points = embed_model(model, i2p, record, DRAWS, VIEWS, seed=0)
    record["view_mask"] = np.array([True, False, True, True])
    masked, masked_points = embed_model(model, i2p, record, DRAWS, VIEWS, seed=0)
    assert np.array_equal(masked[DRAWS + 1], masked[0])
    assert np.array_equal(masked_points[DRAWS + 1], masked_points[0])
    keep = [k for k in range(DRAWS + VIEWS) if k != DRAWS + 1]
    assert np.array_equal(masked[keep], full[keep])
    assert np.array_equal(masked_points[keep], full_points[keep])


def test_an_unreadable_shard_fails_naming_its_models_and_keeps_the_previous_bank(bank_run, bank_data, tmp_path):
    run, ids, _ = bank_run
    data = tmp_path / "data"
    shutil.copytree(bank_data, data)
    manifest = json.loads((data / "manifest.json").read_text())
    broken = manifest["shards"][1]
    (data / broken["file"]).write_bytes(b"not a parquet file")
    bank = RunLayout(run).condition_bank
    bank.write_bytes(b"previous bank")
    with pytest.raises(BankError) as e:
        build_condition_bank(run, data, draws=DRAWS, log=quiet, resources=BankResources(workers=2, batch=3))
    assert set(e.value.failures) == set(broken["ids"]) & set(ids)
    assert all(m in str(e.value) for m in e.value.failures) and "nothing written" in str(e.value)
    assert bank.read_bytes() == b"previous bank"
    bank.unlink()


def test_bank_resources_come_from_the_align_config_and_are_checked():
    from img2cadseq.config import ConfigError
    from img2cadseq.train.config import apply_overrides
    cfg = apply_overrides(align_profile("cpu"), {"bank": {"workers": 8, "cpus_per_worker": 0.25}})
    assert (cfg.bank.workers, cfg.bank.cpus_per_worker, cfg.bank.batch) == (8, 0.25, 16)
    for bad, message in (({"workers": 0}, "workers and batch must be >= 1"),
                         ({"cpus_per_worker": 0.0}, "cpus_per_worker must be positive")):
        with pytest.raises(ConfigError, match=message):
            apply_overrides(align_profile("cpu"), {"bank": bad})
