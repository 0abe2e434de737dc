"""DDP on real gloo process groups (two ranks spawned by the test): the global-batch
InfoNCE and gradient accumulation give the single-process loss and gradients on the
concatenated batch; and every trainable parameter of each stage's model gets a gradient
from one training step, which is why no stage needs find_unused_parameters."""
import os
import tempfile

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
import torch.nn as nn

from img2cadseq.models.contrastive import LearnableTemperature, gather_rows, info_nce
from img2cadseq.train.common import accumulate_gradients

WORLD = 2


class PairEncoders(nn.Module):
    """Two linear encoders and a learnable temperature: a (B, 6), b (B, 3) -> InfoNCE
    over all ranks' pairs (gather=True) or the local ones."""

    def __init__(self):
        super().__init__()
        self.seq, self.pts, self.tau = nn.Linear(6, 8), nn.Linear(3, 8), LearnableTemperature(0.1, 0.01)

    def forward(self, a, b, gather=True):
        z_s, z_p = self.seq(a), self.pts(b)
        if gather:
            z_s, z_p = gather_rows(z_s), gather_rows(z_p)
        return info_nce(z_s, z_p, self.tau())[0]


def _data(n=8):
    g = torch.Generator().manual_seed(1)
    return torch.randn(n, 6, generator=g), torch.randn(n, 3, generator=g)


def _fresh(cls):
    torch.manual_seed(0)
    return cls()


def _grads(module) -> dict:
    return {k: p.grad.clone() for k, p in module.named_parameters()}


def _rank_main(rank, init_file, out_dir, case):
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=WORLD)
    try:
        torch.set_num_threads(1)
        if case == "infonce":
            a, b = _data()
            net = nn.parallel.DistributedDataParallel(_fresh(PairEncoders))
            mine = slice(rank * 4, rank * 4 + 4)
            loss = net(a[mine], b[mine])
            loss.backward()
            local = PairEncoders.forward(net.module, a[mine], b[mine], gather=False)
            result = {"loss": loss.detach(), "local_loss": local.detach(), "grads": _grads(net.module)}
        else:  # accumulate: two micro-batches of 2 rows on each rank
            x, y = _regression()
            net = nn.parallel.DistributedDataParallel(_fresh(lambda: nn.Linear(4, 1)))
            rows = x[rank * 4:rank * 4 + 4], y[rank * 4:rank * 4 + 4]
            batches = [(rows[0][:2], rows[1][:2]), (rows[0][2:], rows[1][2:])]
            terms, seen = accumulate_gradients(net, batches, _mse_terms(net), torch.device("cpu"), amp=False)
            result = {"loss": terms["loss"], "seen": seen, "grads": _grads(net.module)}
        torch.save(result, os.path.join(out_dir, f"rank{rank}.pt"))
    finally:
        dist.destroy_process_group()


def _regression(n=8):
    g = torch.Generator().manual_seed(2)
    return torch.randn(n, 4, generator=g), torch.randn(n, 1, generator=g)


def _mse_terms(net):
    return lambda batch: ({"loss": ((net(batch[0]) - batch[1]) ** 2).mean()}, len(batch[0]))


def _run_ranks(case) -> list[dict]:
    with tempfile.TemporaryDirectory() as d:
        mp.start_processes(_rank_main, args=(os.path.join(d, "init"), d, case), nprocs=WORLD, join=True,
                           start_method="spawn")
        return [torch.load(os.path.join(d, f"rank{r}.pt"), weights_only=True) for r in range(WORLD)]


def _assert_same_grads(got: dict, want: dict):
    assert got.keys() == want.keys()
    for k in want:
        assert torch.allclose(got[k], want[k], atol=1e-6, rtol=1e-5), (k, got[k], want[k])


@pytest.mark.timeout(300)
def test_two_ranks_global_infonce_equals_one_process_on_the_concatenated_batch():
    ranks = _run_ranks("infonce")
    single = _fresh(PairEncoders)
    a, b = _data()
    loss = single(a, b)
    loss.backward()
    for r in ranks:
        assert torch.allclose(r["loss"], loss.detach(), atol=1e-6)
        _assert_same_grads(r["grads"], _grads(single))
    # the per-rank loss (3 negatives per anchor instead of 7) is a different objective
    assert not torch.allclose(ranks[0]["local_loss"], loss.detach(), atol=1e-4)


@pytest.mark.timeout(300)
def test_accumulated_micro_batches_on_two_ranks_equal_one_step_on_the_whole_batch():
    ranks = _run_ranks("accumulate")
    single = _fresh(lambda: nn.Linear(4, 1))
    x, y = _regression()
    loss = ((single(x) - y) ** 2).mean()
    loss.backward()
    for r in ranks:
        assert r["seen"] == 4
        _assert_same_grads(r["grads"], _grads(single))


# --- every trainable parameter is reached: find_unused_parameters=False is safe --------

def _unreached(module: nn.Module, loss: torch.Tensor) -> list[str]:
    loss.backward()
    return [k for k, p in module.named_parameters() if p.requires_grad and p.grad is None]


def test_every_trainable_parameter_of_the_diffusion_model_is_reached():
    from img2cadseq.models.diffusion import DiffusionConfig, VQDiffusion
    from img2cadseq.train.diffusion_stage import DiffusionLoss, freeze_unreached

    def model(**kw):
        torch.manual_seed(0)
        return VQDiffusion(DiffusionConfig(vocab_size=12, seq_len=10, width=16, depth=1, heads=2, cond_dim=8, **kw))

    x0 = torch.randint(12, (6, 10))
    for kw in ({}, {"cond_tokens": 2, "cond_adaln": True}):
        conditional = model(**kw)
        assert freeze_unreached(conditional, conditional=True) == []
        assert _unreached(conditional, DiffusionLoss(conditional).train()(x0, torch.randn(6, 8))["loss"]) == []
    # unconditional training never reaches the condition projection: frozen, nothing is left
    plain = model()
    assert "denoiser.cond_proj.weight" in _unreached(plain, DiffusionLoss(plain).train()(x0)["loss"])
    uncond = model(cond_tokens=2, cond_adaln=True)
    assert freeze_unreached(uncond, conditional=False) == ["cond_pos", "cond_proj"]
    assert _unreached(uncond, DiffusionLoss(uncond).train()(x0)["loss"]) == []
    # no condition dropout: the null condition is never used
    no_drop = model(cond_drop_prob=0.0)
    assert freeze_unreached(no_drop, conditional=True) == ["null_cond"]
    assert _unreached(no_drop, DiffusionLoss(no_drop).train()(x0, torch.randn(6, 8))["loss"]) == []


def test_every_trainable_parameter_of_the_alignment_model_is_reached():
    from img2cadseq.train.config import align_profile
    from img2cadseq.models.alignment import AlignmentModel
    import dataclasses
    cfg = align_profile("tiny")
    torch.manual_seed(0)
    model = AlignmentModel(cfg.point, dataclasses.replace(cfg.sequence, vocab_size=20, seq_len=12,
                                                         embed_dim=cfg.point.out_dim), global_negatives=True)
    tokens = torch.randint(2, 20, (4, 12))
    tokens[:, 8], tokens[:, 9:] = 1, 0  # END, then PAD
    out = model.train()(tokens, torch.rand(4, 256, 3), torch.rand(4, 256))
    assert _unreached(model, out["loss"]) == []


@pytest.mark.parametrize("level", ["eb", "sp", "cc"])
def test_every_trainable_parameter_of_each_level_vqvae_is_reached(level):
    from test_vqvae import _programs, _tiny
    from img2cadseq.models.level_sequences import LevelDataset, collate_level, fit_codec
    from img2cadseq.models.vqvae import vqvae_loss
    programs = _programs(6)
    codec = fit_codec(level, programs)
    ds = LevelDataset(level, programs, codec)
    batch = collate_level([ds[i] for i in range(len(ds))])
    torch.manual_seed(0)
    model = _tiny(level).train()
    out = model(batch["x"], batch["mask"], batch["groups"])
    loss = vqvae_loss(model, out, batch["cont"], batch["cls"], batch["mask"], codec, batch["circle"])["loss"]
    assert _unreached(model, loss) == []


def test_every_trainable_parameter_of_image_to_points_is_reached(tmp_path):
    import dataclasses

    from img2cadseq.models.image2points import (ImageToPoints, dense_loss, load_base_for_finetune, point_loss,
                                                save_checkpoint)
    from img2cadseq.train.config import image2points_profile
    cfg = image2points_profile("tiny", "lora")
    assert cfg.model.decoder == "dense"
    torch.manual_seed(0)
    G = cfg.model.dense_size
    image, gt = torch.rand(2, 3, cfg.model.image_size, cfg.model.image_size), torch.rand(2, 64, 3)
    hit, targets = torch.rand(2, G, G) > 0.5, torch.rand(2, 2, G, G, 3)

    def loss(model):
        return dense_loss(model(image, maps=True), hit, targets, gt)["loss"]

    base = ImageToPoints(cfg.model).train()
    assert _unreached(base, loss(base)) == []
    save_checkpoint(tmp_path / "base.pt", base, cfg.model)
    lora = load_base_for_finetune(tmp_path / "base.pt", cfg.lora)
    assert _unreached(lora, loss(lora)) == []
    # the global decoder, kept for comparison, trains by Chamfer
    global_cfg = dataclasses.replace(cfg.model, decoder="global", framing=False)
    flat = ImageToPoints(global_cfg).train()
    assert _unreached(flat, point_loss(flat(image), gt)) == []


def test_every_trainable_parameter_of_the_view_decoder_is_reached():
    import dataclasses

    from img2cadseq.models.image2points import ImageToPoints, view_loss
    from img2cadseq.train.config import image2points_profile
    model_cfg = dataclasses.replace(image2points_profile("tiny", "base").model, decoder="view")
    torch.manual_seed(0)
    G = model_cfg.dense_size
    image, gt = torch.rand(2, 3, model_cfg.image_size, model_cfg.image_size), torch.rand(2, 64, 3)
    hit, targets = torch.rand(2, G, G) > 0.5, torch.rand(2, 2, G, G, 3)
    model = ImageToPoints(model_cfg).train()
    loss = view_loss(model(image, maps=True), hit, targets, torch.eye(3).expand(2, 3, 3), gt)["loss"]
    assert _unreached(model, loss) == []
