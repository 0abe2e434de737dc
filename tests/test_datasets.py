"""Torch datasets over prepared shards: without Ray, and inside Ray Train workers."""
import json
import pickle

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from img2cadseq.cad.deepcad_json import program_from_deepcad
from img2cadseq.cad.kernel import compile_program, solid_info
from img2cadseq.config import PrepareConfig, RecordConfig
from img2cadseq.data.datasets import ImagePointDataset, PointDataset, ProgramDataset, collate_programs
from img2cadseq.data.manifest import write_manifest
from img2cadseq.data.plan import make_plan
from img2cadseq.data.shard_work import build_shard
from img2cadseq.encoding.hierarchy import ProgramFeatures, decode_program, encode_program
from img2cadseq.geometry.render import MeshRenderer


@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
    """12 generated parts prepared in-process (the per-shard function, no Ray)."""
    out = tmp_path_factory.mktemp("prepared")
    cfg = PrepareConfig(source="synth", synth_n=12, shard_size=5, output=str(out),
                        record=RecordConfig(n_points=256, n_views=3, image_size=64))
    plan = make_plan(cfg, out)
    renderer = MeshRenderer(64)
    for k, items in enumerate(plan["shards"]):
        build_shard(k, items, cfg.record, out, renderer)
    write_manifest(cfg, plan, out, 0.0, 0)
    return out


def test_program_dataset_gives_back_the_programs_features(prepared):
    ds = ProgramDataset(prepared)
    assert len(ds) == 12
    item = ds[3]
    program = program_from_deepcad(json.loads(item["program_json"]))
    feats = encode_program(program)
    assert torch.allclose(item["eb"], torch.from_numpy(feats.eb).float(), atol=1e-6)
    assert torch.equal(item["cc_loop"], torch.from_numpy(feats.cc_loop).long())
    back = ProgramFeatures(item["eb"].double().numpy(), item["sp"].double().numpy(), item["sp_block"].numpy(),
                           item["cc"].double().numpy(), item["cc_loop"].numpy())
    assert solid_info(compile_program(decode_program(back))).valid


def test_collate_pads_each_level_with_masks(prepared):
    batch = collate_programs([ProgramDataset(prepared)[i] for i in range(4)])
    lengths = [len(ProgramDataset(prepared)[i]["cc"]) for i in range(4)]
    assert batch["cc"].shape == (4, max(lengths), 8)
    assert batch["cc_mask"].sum(1).tolist() == lengths
    assert (batch["cc_loop"][~batch["cc_mask"]] == -1).all()
    assert batch["eb"].shape[-1] == 10 and batch["sp"].shape[-1] == 4


def test_split_filter_and_point_subsets(prepared):
    full = PointDataset(prepared)
    parts = [PointDataset(prepared, split=s) for s in ("train", "val", "test")]
    assert sum(len(p) for p in parts) == len(full) == 12
    assert sorted(sum((p.ids for p in parts), [])) == sorted(full.ids)
    sub = PointDataset(prepared, n_points=100)[0]
    assert sub["points"].shape == (100, 3) and sub["primitive"].dtype == torch.int64
    row = full[0]
    assert torch.allclose(row["normals"].norm(dim=1), torch.ones(256), atol=1e-5)


def test_image_dataset_returns_a_real_view_and_its_camera(prepared):
    ds = ImagePointDataset(prepared, view=1)
    item = ds[2]
    assert item["image"].shape == (3, 64, 64) and 0.0 <= item["image"].min() and item["image"].max() <= 1.0
    assert item["image"].std() > 0.01
    K, E = item["intrinsics"].double(), item["extrinsics"].double()
    uv = (item["points"].double() @ E[:3, :3].T + E[:3, 3]) @ K.T
    uv = uv[:, :2] / uv[:, 2:]
    assert ((uv >= 0) & (uv < 64)).all()
    views = {ImagePointDataset(prepared)[0]["view"] for _ in range(30)}
    assert views == {0, 1, 2}


def test_datasets_pickle_and_work_in_a_dataloader(prepared):
    ds = pickle.loads(pickle.dumps(PointDataset(prepared)))
    batches = list(DataLoader(ds, batch_size=5))
    assert sum(len(b["id"]) for b in batches) == 12
    assert batches[0]["points"].shape == (5, 256, 3)


def test_a_folder_without_manifest_is_refused(tmp_path):
    with pytest.raises(FileNotFoundError, match="no manifest.json"):
        PointDataset(tmp_path)


def _train_loop(config):
    import ray.train
    import ray.train.torch
    ds = PointDataset(config["root"])
    loader = ray.train.torch.prepare_data_loader(DataLoader(ds, batch_size=2), move_to_device=False)
    model = ray.train.torch.prepare_model(torch.nn.Linear(3, 1))
    seen = []
    for batch in loader:
        loss = model(batch["points"]).mean()
        loss.backward()
        seen += batch["id"]
    rank = ray.train.get_context().get_world_rank()
    with open(f"{config['log']}/rank{rank}.json", "w") as f:
        json.dump(seen, f)
    ray.train.report({"seen": len(seen)})


@pytest.mark.slow
def test_point_dataset_feeds_ray_train_workers(prepared, tmp_path, ray_local):
    import sys

    from ray import cloudpickle
    from ray.train import RunConfig, ScalingConfig
    from ray.train.torch import TorchTrainer
    cloudpickle.register_pickle_by_value(sys.modules[__name__])  # workers cannot import a test module
    trainer = TorchTrainer(_train_loop, train_loop_config={"root": str(prepared), "log": str(tmp_path)},
                           scaling_config=ScalingConfig(num_workers=2, resources_per_worker={"CPU": 0.5}),
                           run_config=RunConfig(name="datasets-test", storage_path=str(tmp_path / "runs")))
    trainer.fit()
    seen = [json.loads((tmp_path / f"rank{r}.json").read_text()) for r in range(2)]
    assert sorted(seen[0] + seen[1]) == sorted(PointDataset(prepared).ids)
    assert not set(seen[0]) & set(seen[1])
    assert np.ptp([len(s) for s in seen]) <= 1
