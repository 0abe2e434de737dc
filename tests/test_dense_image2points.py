"""The dense image -> points model: per-cell ray layers, its loss, the cloud it gives, LoRA and
checkpoints (img2cadseq/models/image2points.py, decoder "dense")."""
import numpy as np
import pytest
import torch

from img2cadseq.models.image2points import (ImageToPoints, ImageToPointsConfig, LoRAConfig, add_lora, dense_loss,
                                            load_checkpoint, maps_to_points, predict_images, save_checkpoint,
                                            trainable_parameter_names)

TINY = dict(image_size=32, patch_size=8, width=32, depth=2, heads=2, n_points=64, n_queries=16, dense_size=16,
            dense_channels=8)

pytestmark = pytest.mark.usefixtures("one_thread")


def tiny(seed=0, **kw) -> ImageToPoints:
    torch.manual_seed(seed)
    return ImageToPoints(ImageToPointsConfig(**{**TINY, **kw})).eval()


def test_shapes_and_the_cloud():
    model = tiny()
    x = torch.rand(3, 3, 32, 32)
    maps = model(x, maps=True)
    assert maps["logits"].shape == (3, 16, 16) and maps["layers"].shape == (3, 2, 16, 16, 3)
    cloud = model(x)
    assert cloud.shape == (3, 64, 3)
    # every output point is a layer of a foreground cell, or of the 64 / 2 most probable ones
    kth = maps["logits"].flatten(1).topk(32, dim=1).values[:, -1]
    fg = (maps["logits"] > 0) | (maps["logits"] >= kth[:, None, None])
    for b in range(3):
        allowed = maps["layers"][b][:, fg[b]].reshape(-1, 3)
        if len(allowed):
            assert torch.cdist(cloud[b], allowed).min(1).values.max() < 1e-3  # cdist rounds


def test_config_checks_the_grid():
    with pytest.raises(ValueError, match="power of 2"):
        ImageToPointsConfig(**{**TINY, "dense_size": 24})
    with pytest.raises(ValueError, match="decoder must be"):
        ImageToPointsConfig(**{**TINY, "decoder": "nope"})


def test_maps_to_points_known_answer():
    """Two foreground cells, 2 layers: 4 candidate points; 8 asked -> each twice."""
    logits = torch.full((1, 4, 4), -5.0)
    logits[0, 1, 2] = logits[0, 3, 0] = 5.0
    logits[0, 0, 0] = -1.0  # the most probable background cell
    layers = torch.zeros(1, 2, 4, 4, 3)
    layers[0, 0, 1, 2] = torch.tensor([1.0, 0, 0])
    layers[0, 1, 1, 2] = torch.tensor([-1.0, 0, 0])
    layers[0, 0, 3, 0] = torch.tensor([0, 1.0, 0])
    layers[0, 1, 3, 0] = torch.tensor([0, -1.0, 0])
    layers[0, :, 0, 0] = torch.tensor([0, 0, 1.0])
    pts = maps_to_points({"logits": logits, "layers": layers}, 4)[0]
    assert {tuple(p) for p in pts.tolist()} == {(1.0, 0, 0), (-1.0, 0, 0), (0, 1.0, 0), (0, -1.0, 0)}
    # 8 points need 4 cells: the two foreground ones and the two most probable others
    pts = maps_to_points({"logits": logits, "layers": layers}, 8)[0]
    uniq, counts = torch.unique(pts, dim=0, return_counts=True)
    assert (0.0, 0.0, 1.0) in {tuple(p) for p in uniq.tolist()} and counts.sum() == 8
    # no foreground at all: the most probable cells still give distinct points
    logits[:] = -5.0
    logits[0, 3, 0], logits[0, 1, 2] = -1.0, -2.0
    pts = maps_to_points({"logits": logits, "layers": layers}, 4)[0]
    assert {tuple(p) for p in pts.tolist()} == {(1.0, 0, 0), (-1.0, 0, 0), (0, 1.0, 0), (0, -1.0, 0)}


def test_dense_loss_known_answer():
    hit = torch.zeros(2, 4, 4, dtype=torch.bool)
    hit[:, :2] = True
    targets = torch.rand(2, 2, 4, 4, 3)
    surface = targets[:, :, :2].reshape(2, -1, 3)  # the surface is exactly the hit cells' layers
    perfect = {"logits": torch.where(hit, 30.0, -30.0), "layers": targets.clone()}
    out = dense_loss(perfect, hit, targets, surface)
    assert out["mask"] < 1e-6 and out["cells"] < 1e-6 and out["chamfer"] < 1e-3  # cdist rounds near 0
    shift = torch.tensor([0.1, -0.2, 0.0])
    off = {"logits": perfect["logits"], "layers": targets + shift}
    cells = dense_loss(off, hit, targets, surface)["cells"].item()
    assert 0.05 < cells <= 0.3 + 1e-5  # L1 summed over xyz; no pose does better than by a little
    # a symmetric pose (a quarter turn about z) costs nothing per cell: the Chamfer tells it apart
    quarter = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    turned = {"logits": perfect["logits"], "layers": targets @ quarter.T}
    turned_out = dense_loss(turned, hit, targets, surface)
    assert turned_out["cells"] < 1e-5 and turned_out["chamfer"] > 0.05
    # a set loss: the same points in other cells cost no Chamfer
    swapped = {"logits": perfect["logits"], "layers": targets.flip(1).clone()}
    assert dense_loss(swapped, hit, targets, surface)["chamfer"] < 1e-3
    # a row without targets (a photo without a camera) does not count
    known = torch.tensor([True, False])
    bad = {"logits": perfect["logits"].clone(), "layers": off["layers"].clone()}
    bad["layers"][0] = targets[0]
    assert dense_loss(bad, hit, targets, surface, known)["cells"] < 1e-5
    assert dense_loss(bad, hit, targets, surface, torch.tensor([False, False]))["loss"] == 0


def test_lora_lands_in_the_backbone_only():
    model = add_lora(tiny(), LoRAConfig(r=2))
    names = trainable_parameter_names(model)
    lora = [n for n in names if "lora_" in n]
    assert lora and all(n.startswith("backbone.") and ("q_proj" in n or "v_proj" in n) for n in lora)
    assert any(n.startswith("decoder.") for n in names)  # train_decoder: the dense decoder trains too
    assert not any("lora_" in n for n, _ in model.decoder.named_parameters())


def test_a_few_steps_fit_one_view():
    model = tiny().train()
    x = torch.rand(2, 3, 32, 32)
    hit = torch.zeros(2, 16, 16, dtype=torch.bool)
    hit[:, 4:12, 4:12] = True
    targets = torch.rand(2, 2, 16, 16, 3) - 0.5
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(40):
        loss = dense_loss(model(x, maps=True), hit, targets, targets[:, :, 4:12, 4:12].reshape(2, -1, 3))["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.6 * losses[0]


def test_checkpoints_keep_the_decoder(tmp_path):
    model = tiny(seed=3)
    save_checkpoint(tmp_path / "m.pt", model, model.cfg)
    back, cfg, _, _ = load_checkpoint(tmp_path / "m.pt")
    assert cfg.decoder == "dense" and cfg.framing
    x = torch.rand(1, 3, 32, 32)
    assert torch.allclose(back(x, maps=True)["layers"], model(x, maps=True)["layers"])


def test_a_checkpoint_from_before_the_dense_decoder_loads_as_global(tmp_path):
    cfg = ImageToPointsConfig(**{**TINY, "decoder": "global", "framing": False})
    model = ImageToPoints(cfg)
    save_checkpoint(tmp_path / "old.pt", model, cfg)
    ckpt = torch.load(tmp_path / "old.pt", weights_only=True)
    for key in ("decoder", "dense_size", "dense_channels", "framing"):
        del ckpt["config"][key]  # what a file written before them holds
    torch.save(ckpt, tmp_path / "old.pt")
    back, cfg, _, _ = load_checkpoint(tmp_path / "old.pt")
    assert cfg.decoder == "global" and not cfg.framing
    assert back(torch.rand(1, 3, 32, 32)).shape == (1, 64, 3)


def test_predict_images_frames_pictures_of_any_size():
    model = tiny()
    white = np.full((50, 70, 3), 255, np.uint8)
    part = white.copy()
    part[10:30, 20:45] = 90
    clouds, framings = predict_images(model, [part, white])
    assert clouds.shape == (2, 64, 3)
    assert framings[0].framed and not framings[1].framed and "framing skipped" in framings[1].warning


def test_part_symmetries_are_distinct_orthogonal_poses_about_z():
    from img2cadseq.models.image2points import part_symmetries
    sym = part_symmetries()
    assert sym.shape == (48, 3, 3)
    assert torch.allclose(sym @ sym.transpose(1, 2), torch.eye(3).expand(48, 3, 3), atol=1e-6)
    assert torch.allclose(sym[0], torch.eye(3))
    assert len({tuple(m.round(decimals=4).flatten().tolist()) for m in sym}) == 48
    assert torch.allclose(sym[:, 2, :2], torch.zeros(48, 2))  # z stays on z


# ---------------------------------------------------------------------------------------
# the view decoder: viewer-centred layers and one rotation


def test_rotation_from_6d_known_answers():
    from img2cadseq.models.image2points import rotation_from_6d
    eye = rotation_from_6d(torch.tensor([[1.0, 0, 0, 0, 1, 0], [2.0, 0, 0, 1, 3, 0]]))
    assert torch.allclose(eye, torch.eye(3).expand(2, 3, 3), atol=1e-6)
    r = rotation_from_6d(torch.randn(5, 6))
    assert torch.allclose(r @ r.transpose(1, 2), torch.eye(3).expand(5, 3, 3), atol=1e-5)
    assert torch.allclose(torch.linalg.det(r), torch.ones(5), atol=1e-5)


def test_view_decoder_turns_its_layers_into_the_part_frame():
    model = tiny(decoder="view")
    x = torch.rand(2, 3, 32, 32)
    maps = model(x, maps=True)
    assert maps["view_layers"].shape == maps["layers"].shape == (2, 2, 16, 16, 3)
    rot = maps["rotation"]
    assert rot.shape == (2, 3, 3) and torch.allclose(torch.linalg.det(rot), torch.ones(2), atol=1e-5)
    # part frame = rotation^T (camera axes): turning the layers back gives the view layers
    back = torch.einsum("bij,blhwj->blhwi", rot, maps["layers"])
    assert torch.allclose(back, maps["view_layers"], atol=1e-5)
    assert model(x).shape == (2, 64, 3)


def _turn(axis: str, degrees: float) -> torch.Tensor:
    import math
    c, s = math.cos(math.radians(degrees)), math.sin(math.radians(degrees))
    return {"x": torch.tensor([[1.0, 0, 0], [0, c, -s], [0, s, c]]),
            "z": torch.tensor([[c, -s, 0.0], [s, c, 0], [0, 0, 1]])}[axis]


def test_view_loss_known_answer():
    from img2cadseq.models.image2points import view_loss
    torch.manual_seed(0)
    hit = torch.zeros(2, 4, 4, dtype=torch.bool)
    hit[:, :2] = True
    targets = torch.rand(2, 2, 4, 4, 3) - 0.5
    surface = targets[:, :, :2].reshape(2, -1, 3)
    rot = torch.stack([_turn("x", 30.0), _turn("z", -50.0) @ _turn("x", 70.0)])
    view = torch.einsum("bij,blhwj->blhwi", rot, targets)  # the targets in the camera's axes
    logits = torch.where(hit, 30.0, -30.0)

    def maps(rotation, view_layers=view):
        return {"logits": logits, "view_layers": view_layers, "rotation": rotation,
                "layers": torch.einsum("bji,blhwj->blhwi", rotation, view_layers)}

    out = view_loss(maps(rot), hit, targets, rot, surface)
    assert out["mask"] < 1e-6 and out["cells"] < 1e-5 and out["pose"] < 1e-6 and out["chamfer"] < 1e-3
    # a symmetric pose (a quarter turn about the part's z) costs no pose: the Chamfer tells it apart
    turned = view_loss(maps(rot @ _turn("z", 90.0)), hit, targets, rot, surface)
    assert turned["pose"] < 1e-6 and turned["cells"] < 1e-5 and turned["chamfer"] > 0.05
    # 15 degrees off about x: ||R - R'||_F^2 = 4 (1 - cos 15), a third of it
    off = view_loss(maps(rot @ _turn("x", 15.0)), hit, targets, rot, surface)
    assert off["pose"].item() == pytest.approx(4 * (1 - np.cos(np.radians(15))) / 3, rel=1e-4)
    # the cell term is in the camera's axes: a shift of 0.1 in x costs 0.1
    shifted = view_loss(maps(rot, view + torch.tensor([0.1, 0, 0])), hit, targets, rot, surface)
    assert shifted["cells"].item() == pytest.approx(0.1, abs=1e-5)
    # a row without targets does not count
    known = torch.tensor([True, False])
    bad_rot = rot.clone()
    bad_rot[1] = torch.eye(3)
    assert view_loss(maps(bad_rot), hit, targets, rot, surface, known)["pose"] < 1e-6


def test_a_few_steps_fit_one_view_with_the_view_decoder():
    from img2cadseq.models.image2points import view_loss
    model = tiny(decoder="view").train()
    x = torch.rand(2, 3, 32, 32)
    hit = torch.zeros(2, 16, 16, dtype=torch.bool)
    hit[:, 4:12, 4:12] = True
    targets = torch.rand(2, 2, 16, 16, 3) - 0.5
    rot = torch.stack([_turn("x", 30.0), _turn("z", 60.0)])
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(40):
        loss = view_loss(model(x, maps=True), hit, targets, rot, targets[:, :, 4:12, 4:12].reshape(2, -1, 3))["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.6 * losses[0]


def test_view_checkpoints_and_fused_clouds(tmp_path):
    from img2cadseq.models.image2points import fuse_clouds
    model = tiny(seed=4, decoder="view")
    save_checkpoint(tmp_path / "v.pt", model, model.cfg)
    back, cfg, _, _ = load_checkpoint(tmp_path / "v.pt")
    assert cfg.decoder == "view" and back.dense
    x = torch.rand(2, 3, 32, 32)
    assert torch.allclose(back(x, maps=True)["layers"], model(x, maps=True)["layers"])
    a, b = back(x).numpy()
    fused = fuse_clouds(cfg, [a, b])  # surface samples: a subset of the union, not a mean
    union = np.concatenate([a, b])
    assert fused.shape == a.shape and np.abs(fused[:, None] - union[None]).sum(-1).min(1).max() < 1e-6
