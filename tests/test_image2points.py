"""Tests for the image -> point-cloud model and its peft LoRA fine-tuning (img2cadseq/models/image2points.py)."""
import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F

from img2cadseq.models.image2points import (ImageToPoints, ImageToPointsConfig, LoRAConfig, add_lora,
                                            has_lora, load_base_for_finetune, load_checkpoint, lora_state_dict,
                                            merge_lora, point_loss, save_checkpoint, trainable_parameter_names)
from img2cadseq.models.point_ops import batched_chamfer_distance

# the global (point-query) decoder; tests/test_dense_image2points.py covers the dense one
TINY = dict(image_size=32, patch_size=8, width=32, depth=2, heads=2, n_points=64, n_queries=16, decoder_depth=2,
            decoder="global", framing=False)


pytestmark = pytest.mark.usefixtures("one_thread")


def tiny_model(seed=0, **kw) -> ImageToPoints:
    torch.manual_seed(seed)
    return ImageToPoints(ImageToPointsConfig(**{**TINY, **kw})).eval()


def images(B=2, H=32, W=32, seed=1):
    return torch.rand(B, 3, H, W, generator=torch.Generator().manual_seed(seed))


def target_cloud(B=2, M=64, seed=2):
    return (torch.rand(B, M, 3, generator=torch.Generator().manual_seed(seed)) * 1.5 - 0.75)


def train_steps(model, image, target, steps, lr):
    """AdamW on the trainable parameters only; returns the loss before each step plus the final one."""
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=lr, weight_decay=0.0)
    losses = []
    for _ in range(steps):
        loss = point_loss(model(image), target)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    with torch.no_grad():
        losses.append(point_loss(model(image), target).item())
    return losses


def nudge_lora(model, seed=3):
    """Give every lora_B a non-zero value, so LoRA actually changes the output."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if "lora_B" in name:
                p.copy_(torch.randn(p.shape, generator=g) * 0.05)


class TinyUserBackbone(nn.Module):
    """A stand-in "pretrained" backbone: (B, 3, 32, 32) -> (B, 16, 24), its own q_proj / v_proj names."""

    def __init__(self, dim=24, q_name="q_proj", v_name="v_proj"):
        super().__init__()
        self.patch = nn.Conv2d(3, dim, kernel_size=8, stride=8)
        self.norm = nn.LayerNorm(dim)
        setattr(self, q_name, nn.Linear(dim, dim))
        self.k_proj = nn.Linear(dim, dim)
        setattr(self, v_name, nn.Linear(dim, dim))
        self.names = (q_name, v_name)

    def forward(self, x):
        x = self.norm(self.patch(x).flatten(2).transpose(1, 2))
        q, v = getattr(self, self.names[0])(x), getattr(self, self.names[1])(x)
        return x + F.scaled_dot_product_attention(q, self.k_proj(x), v)


def user_model(seed=0, **kw):
    torch.manual_seed(seed)
    cfg = ImageToPointsConfig(**{**TINY, "backbone_dim": 24})
    return ImageToPoints(cfg, TinyUserBackbone(**kw)).eval()


# ---------------------------------------------------------------------------------------


def test_output_shape_and_resize():
    model = tiny_model()
    with torch.no_grad():
        assert model(images()).shape == (2, 64, 3)
        odd = images(H=40, W=24)
        out = model(odd)
        assert out.shape == (2, 64, 3)
        resized = F.interpolate(odd, size=(32, 32), mode="bilinear", antialias=True)
        torch.testing.assert_close(out, model(resized), atol=1e-5, rtol=0)
        assert torch.isfinite(out).all()
    assert model.backbone(images()).shape == (2, 16, 32)


def test_config_validation():
    with pytest.raises(ValueError, match="n_queries"):
        ImageToPointsConfig(**{**TINY, "n_points": 65})
    with pytest.raises(ValueError, match="heads"):
        ImageToPointsConfig(**{**TINY, "heads": 3})
    with pytest.raises(ValueError, match="backbone_dim"):
        ImageToPoints(ImageToPointsConfig(**{**TINY, "backbone_dim": 24}))


def test_point_loss_is_batch_mean_chamfer():
    a, b = target_cloud(seed=5), target_cloud(M=40, seed=6)
    torch.testing.assert_close(point_loss(a, b), batched_chamfer_distance(a, b).mean())
    assert point_loss(a, a).item() < 1e-6  # cdist's matmul path is not exactly 0


@pytest.mark.parametrize("train_decoder", [True, False])
def test_lora_trainable_parameters(train_decoder):
    model = add_lora(tiny_model(), LoRAConfig(r=4, alpha=8, train_decoder=train_decoder))
    names = trainable_parameter_names(model)
    backbone = [n for n in names if n.startswith("backbone.")]
    rest = [n for n in names if not n.startswith("backbone.")]
    assert backbone and all("lora_" in n for n in backbone)
    assert all(".q_proj." in n or ".v_proj." in n for n in backbone)
    assert not any(s in n for n in backbone for s in ("k_proj", "out_proj", "patch_embed", "pos_emb"))
    # A and B on q_proj and v_proj of each of the 2 blocks
    assert len(backbone) == 2 * 2 * 2
    if train_decoder:
        assert set(rest) == {n for n, _ in model.named_parameters() if n.startswith("decoder.")}
    else:
        assert rest == []
    assert not any("lora_" in n for n, _ in model.decoder.named_parameters())
    assert set(lora_state_dict(model)) == set(backbone)


def test_injection_keeps_output():
    model = tiny_model()
    x = images()
    with torch.no_grad():
        before = model(x)
        add_lora(model, LoRAConfig())
        after = model(x)
    assert torch.equal(before, after)
    with pytest.raises(ValueError, match="already has LoRA"):
        add_lora(model, LoRAConfig())


@pytest.mark.parametrize("train_decoder", [True, False])
def test_lora_training_leaves_backbone_frozen(train_decoder):
    model = add_lora(tiny_model(), LoRAConfig(r=4, alpha=8, train_decoder=train_decoder)).train()
    frozen = {n: p.detach().clone() for n, p in model.backbone.named_parameters() if "lora_" not in n}
    lora_b = {n: p.detach().clone() for n, p in model.backbone.named_parameters() if "lora_B" in n}
    decoder = {n: p.detach().clone() for n, p in model.decoder.named_parameters()}
    x, y = images(), target_cloud()
    losses = train_steps(model, x, y, steps=8, lr=1e-2)
    assert losses[-1] < losses[0]
    for n, p in model.backbone.named_parameters():
        if n in frozen:
            assert torch.equal(p, frozen[n]), n
    assert all(not torch.equal(model.backbone.get_parameter(n), v) for n, v in lora_b.items())
    decoder_moved = any(not torch.equal(p, decoder[n]) for n, p in model.decoder.named_parameters())
    assert decoder_moved == train_decoder


def test_user_backbone_with_lora():
    model = user_model()
    assert isinstance(model.adapter, nn.Linear) and model.adapter.in_features == 24
    x = images()
    with torch.no_grad():
        before = model(x)
        add_lora(model, LoRAConfig(r=2, alpha=4))
        assert torch.equal(model(x), before)
    names = trainable_parameter_names(model)
    assert {n for n in names if n.startswith("backbone.")} == {
        f"backbone.{m}.lora_{ab}.default.weight" for m in ("q_proj", "v_proj") for ab in "AB"}
    assert {n for n in names if not n.startswith("backbone.")} == {
        n for n, _ in model.named_parameters() if n.startswith(("decoder.", "adapter."))}
    losses = train_steps(model.train(), x, target_cloud(), steps=3, lr=1e-2)
    assert losses[-1] < losses[0]

    other = user_model(q_name="query", v_name="value")
    with pytest.raises(ValueError, match="no backbone module matches"):
        add_lora(other, LoRAConfig())
    add_lora(other, LoRAConfig(target_modules=("query", "value")))
    assert has_lora(other)


def test_bad_backbone_token_size_is_reported():
    cfg = ImageToPointsConfig(**{**TINY, "backbone_dim": 20})
    with pytest.raises(ValueError, match="backbone_dim"):
        ImageToPoints(cfg, TinyUserBackbone())(images())


def test_checkpoint_round_trip(tmp_path):
    x = images()
    base = tiny_model()
    save_checkpoint(tmp_path / "base.pt", base, base.cfg, extra={"step": 7})
    loaded, cfg, lora, extra = load_checkpoint(tmp_path / "base.pt")
    assert cfg == base.cfg and lora is None and extra == {"step": 7} and not has_lora(loaded)
    with torch.no_grad():
        assert torch.equal(loaded(x), base(x))

    lcfg = LoRAConfig(r=4, alpha=8, train_decoder=False)
    tuned = add_lora(tiny_model(), lcfg)
    nudge_lora(tuned)
    with pytest.raises(ValueError, match="lora="):
        save_checkpoint(tmp_path / "bad.pt", tuned, tuned.cfg)
    save_checkpoint(tmp_path / "lora.pt", tuned, tuned.cfg, lcfg)
    loaded, _, lora, _ = load_checkpoint(tmp_path / "lora.pt")
    assert lora == lcfg and has_lora(loaded)
    assert trainable_parameter_names(loaded) == trainable_parameter_names(tuned)
    with torch.no_grad():
        assert torch.equal(loaded(x), tuned.eval()(x))
        assert not torch.equal(loaded(x), tiny_model()(x))

    user = add_lora(user_model(), LoRAConfig(r=2, alpha=4))
    nudge_lora(user)
    save_checkpoint(tmp_path / "user.pt", user, user.cfg, LoRAConfig(r=2, alpha=4))
    loaded, *_ = load_checkpoint(tmp_path / "user.pt", backbone=TinyUserBackbone())
    with torch.no_grad():
        assert torch.equal(loaded(x), user.eval()(x))
    with pytest.raises(ValueError, match="user.pt"):
        load_checkpoint(tmp_path / "user.pt")  # saved with a user backbone: the built-in one cannot take it


def test_load_errors_name_the_path(tmp_path):
    missing = tmp_path / "nope.pt"
    with pytest.raises(ValueError, match="nope.pt"):
        load_checkpoint(missing)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(torch.randint(0, 256, (512,), generator=torch.Generator().manual_seed(0),
                                   dtype=torch.uint8).numpy().tobytes())
    with pytest.raises(ValueError, match="junk.pt"):
        load_checkpoint(junk)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, other)
    with pytest.raises(ValueError, match="other.pt.*not an ImageToPoints checkpoint"):
        load_checkpoint(other)


def test_merge_lora_keeps_output():
    x = images()
    model = add_lora(tiny_model(), LoRAConfig(r=4, alpha=8))
    nudge_lora(model)
    with torch.no_grad():
        before = model(x)
        assert not torch.equal(before, tiny_model()(x))
        merge_lora(model)
        torch.testing.assert_close(model(x), before, atol=1e-5, rtol=0)
    assert not has_lora(model) and not lora_state_dict(model)
    assert set(model.state_dict()) == set(tiny_model().state_dict())


def test_load_base_for_finetune(tmp_path):
    x = images()
    base = tiny_model()
    save_checkpoint(tmp_path / "base.pt", base, base.cfg)
    ft = load_base_for_finetune(tmp_path / "base.pt", LoRAConfig(r=2, alpha=4, train_decoder=False))
    assert has_lora(ft) and ft.training and all("lora_" in n for n in trainable_parameter_names(ft))
    with torch.no_grad():
        assert torch.equal(ft.eval()(x), base(x))

    # a LoRA checkpoint: its adapters are merged in, fresh (zero-B) ones added on top
    tuned = add_lora(tiny_model(), LoRAConfig(r=4, alpha=8))
    nudge_lora(tuned)
    save_checkpoint(tmp_path / "lora.pt", tuned, tuned.cfg, LoRAConfig(r=4, alpha=8))
    ft = load_base_for_finetune(tmp_path / "lora.pt", LoRAConfig(r=2, alpha=4))
    assert all(p.shape[0] == 2 for n, p in ft.named_parameters() if "lora_A" in n)
    with torch.no_grad():
        torch.testing.assert_close(ft.eval()(x), tuned.eval()(x), atol=1e-5, rtol=0)


def test_overfits_one_pair():
    model = tiny_model().train()
    x, y = images(B=1), target_cloud(B=1)
    losses = train_steps(model, x, y, steps=60, lr=3e-3)
    assert losses[-1] < 0.5 * losses[0], losses[::10]
