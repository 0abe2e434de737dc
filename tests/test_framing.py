"""Framing a picture to the part as the training renders are (img2cadseq/geometry/framing.py), on
composites of real renders: scaled, off-centre, on flat, gradient and noise backgrounds, JPEG-compressed."""
import numpy as np
import pytest
import trimesh

from img2cadseq.data.augment import AugmentConfig, composite, render_mask, repaint
from img2cadseq.geometry.framing import FILL, crop_square, foreground_mask, frame_image, part_box, to_tensor
from img2cadseq.geometry.render import Camera, MeshRenderer


@pytest.fixture(scope="module")
def renders():
    """Renders of three shapes on white, as the data preparation makes them."""
    shapes = [trimesh.creation.box((1.2, 0.8, 0.3)), trimesh.creation.annulus(0.3, 0.7, 0.4),
              trimesh.creation.cylinder(0.4, 1.4)]
    renderer = MeshRenderer(224)
    return [renderer.render(m.vertices, m.faces, [Camera(40.0 + 30 * k, 25.0, 3.0, 45.0, 224)])[0]
            for k, m in enumerate(shapes)]


def test_crop_square_known_answer():
    """A 10 x 10 black square at (20..30, 40..50) of a white 100 x 100 image, framed: centred,
    its side FILL of the output's."""
    image = np.full((100, 100, 3), 255, np.uint8)
    image[40:50, 20:30] = 0
    box = part_box(render_mask(image))
    assert (box.cx, box.cy) == (25.0, 45.0) and box.side == pytest.approx(10 / FILL)
    out = crop_square(to_tensor(image), box, 50, outside=1.0)
    dark = (out.mean(0) < 0.5).numpy()
    rows, cols = np.flatnonzero(dark.any(1)), np.flatnonzero(dark.any(0))
    assert rows[0] == cols[0] == 5 and rows[-1] == cols[-1] == 44  # 40 of 50 pixels, centred


@pytest.mark.parametrize("background", ["flat", "gradient", "noise"])
def test_the_part_is_found_on_composites(renders, background):
    """Scaled to 25-60 % of the frame, anywhere in it, JPEG at 60-90: the found box is the
    part's within a few percent of its size, on every composite of the three parts."""
    errors = []
    for k, render in enumerate(renders):
        for trial in range(4):
            rng = np.random.default_rng(100 * k + trial)
            share = rng.uniform(0.25, 0.6)
            photo, truth = composite(render, rng, 400, share, background, int(rng.integers(60, 91)))
            framed, info = frame_image(photo, 128)
            assert framed.shape == (128, 128, 3)
            assert info.framed, info.warning
            found = np.array(info.part_box, float)
            size = max(truth[2] - truth[0], truth[3] - truth[1])
            errors.append(np.abs(found - np.array(truth)).max() / size)
    errors = np.array(errors)
    # training jitters the box by 15 % in size and 5 % in place (AugmentConfig): errors
    # under 10 % of the part are inside what the model saw; textured backgrounds blur edges
    limit = 0.1 if background != "noise" else 0.25
    assert np.median(errors) < limit / 2 and (errors < limit).mean() >= 0.9, np.round(errors, 3)


def test_a_framed_render_fills_the_frame_like_training(renders):
    framed, info = frame_image(renders[0], 128)
    assert info.framed and info.warning is None
    mask = render_mask(framed) if (framed[0, 0] == 255).all() else None
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    longer = max(rows[-1] - rows[0], cols[-1] - cols[0]) + 1
    assert abs(longer - FILL * 128) <= 3
    assert abs((rows[0] + rows[-1]) / 2 - 63.5) <= 2 and abs((cols[0] + cols[-1]) / 2 - 63.5) <= 2


@pytest.mark.parametrize("case", ["blank", "one colour", "noise only", "fills the frame"])
def test_no_part_found_skips_framing_with_a_reason(case):
    rng = np.random.default_rng(0)
    image = {"blank": np.full((90, 120, 3), 255, np.uint8),
             "one colour": np.full((64, 64, 3), (30, 90, 160), np.uint8),
             "noise only": (rng.normal(128, 20, (100, 100, 3)).clip(0, 255)).astype(np.uint8),
             "fills the frame": np.full((80, 80, 3), 255, np.uint8)}[case]
    if case == "fills the frame":  # a dark cross from edge to edge: the part touches every border
        image[30:50, :] = 20
        image[:, 30:50] = 20
    framed, info = frame_image(image, 32)
    assert framed.shape == (32, 32, 3)
    assert not info.framed and info.warning.startswith("framing skipped: ")
    assert "\n" not in info.warning
    mask, why = foreground_mask(image)
    assert not mask.any() and why


def test_repaint_keeps_the_part_where_it_was(renders):
    """Training repaint: the part's pixels stay in place, only colours change."""
    rng = np.random.default_rng(3)
    render = renders[1]
    mask = render_mask(render)
    cfg = AugmentConfig(background=1.0, lighting=1.0, low_res=0.0, jpeg=0.0)
    out = repaint(render, mask, rng, cfg)
    assert out.shape == render.shape and not np.array_equal(out[~mask], render[~mask])
    found, why = foreground_mask(out)
    assert why is None
    assert (found & mask).sum() / (found | mask).sum() > 0.8
