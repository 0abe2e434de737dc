"""Ranking an image's candidates by the picture (pipeline.picture): the score, the order it
gives, the options that turn it off, and the picture's evidence taken from a framed render."""
import numpy as np
import pytest

import shapes
from img2cadseq.cad import kernel
from img2cadseq.config import ConfigError
from img2cadseq.geometry.render import Camera, MeshRenderer
from img2cadseq.geometry.framing import frame_image
from img2cadseq.pipeline.candidates import Candidate, rank
from img2cadseq.pipeline.options import ReconstructOptions
from img2cadseq.pipeline.picture import PictureWeights, combined_score, measure_picture, picture_view


def _mesh_of(shape):
    tess = kernel.tessellate(shape, 0.005, 0.3)
    return tess.vertices, tess.triangles


def test_the_score_adds_the_pictures_terms_to_the_chamfer():
    picture = {"iou": 0.8, "outline": 0.01}
    assert combined_score(0.1, picture, PictureWeights(0.5, 2.0)) == pytest.approx(0.1 + 0.5 * 0.2 + 2.0 * 0.01)
    assert combined_score(0.1, picture, PictureWeights()) == 0.1      # off: the Chamfer alone
    assert combined_score(0.1, None, PictureWeights(1.0, 1.0)) == 0.1  # no picture (a point file)


def test_a_candidate_that_matches_the_picture_outranks_a_closer_one_to_the_cloud():
    near_cloud = Candidate(0, 0, [], True, chamfer=0.10, score=combined_score(0.10, {"iou": 0.6, "outline": 0.0},
                                                                              PictureWeights(1.0, 0.0)))
    near_picture = Candidate(0, 1, [], True, chamfer=0.12, score=combined_score(0.12, {"iou": 0.95, "outline": 0.0},
                                                                                PictureWeights(1.0, 0.0)))
    invalid = Candidate(0, 2, [], False, "no solid")
    assert [c.sample for c in rank([near_cloud, invalid, near_picture])] == [1, 0, 2]
    # without scores, the Chamfer ranks as before
    near_cloud.score = near_picture.score = None
    assert [c.sample for c in rank([near_picture, near_cloud, invalid])] == [0, 1, 2]


def test_the_weights_are_options_and_may_not_be_negative():
    opts = ReconstructOptions.build({"picture_iou_weight": 0.5, "picture_outline_weight": 2}, "cfg")
    assert opts.picture_weights == PictureWeights(0.5, 2.0)
    with pytest.raises(ConfigError, match="picture_iou_weight must be at least 0"):
        ReconstructOptions.build({"picture_iou_weight": -1}, "cfg")


def test_a_part_measured_against_its_own_render_covers_it_and_its_outline_lands_on_it():
    shape, _ = kernel.compile_valid(shapes.tilted_boss())
    shape, _, _ = kernel.normalized_shape(shape)
    tess = kernel.tessellate(shape, 0.005, 0.3)
    tess.vertices[:] *= 0.5  # well inside the render
    image = MeshRenderer(224).render(tess.vertices, tess.triangles, [Camera(60.0, 30.0, 2.5, 40.0, 224)],
                                     normals=tess.normals)[0]
    framed, framing = frame_image(image, 224)
    assert framing.framed
    view = picture_view(image, framed, framing)
    scaled = kernel.affine_shape(shape, 0.5, (0.0, 0.0, 0.0))
    got = measure_picture(scaled, [view])
    assert got["iou"] > 0.9
    seg = np.array(got["views"][0]["segments"])
    x0, y0, x1, y1 = framing.part_box
    # the outline, in the given picture's pixels, spans the part's box there (within 3 px)
    assert abs(seg[:, [0, 2]].min() - x0) < 3 and abs(seg[:, [0, 2]].max() - x1) < 3
    assert abs(seg[:, [1, 3]].min() - y0) < 3 and abs(seg[:, [1, 3]].max() - y1) < 3
    # several views of one part: each gets its own camera, and every view counts
    second = MeshRenderer(224).render(tess.vertices, tess.triangles, [Camera(200.0, 10.0, 2.5, 40.0, 224)],
                                      normals=tess.normals)[0]
    framed2, framing2 = frame_image(second, 224)
    view2 = picture_view(second, framed2, framing2)
    both = measure_picture(scaled, [view, view2])
    assert len(both["views"]) == 2 and both["views"][1]["iou"] > 0.9
    assert both["iou"] == pytest.approx((both["views"][0]["iou"] + both["views"][1]["iou"]) / 2)
    assert both["views"][0]["camera"] != both["views"][1]["camera"]
    # a wrong part covers it worse
    other, _ = kernel.compile_valid(shapes.rounded_slot())
    other, _, _ = kernel.normalized_shape(other)
    assert measure_picture(kernel.affine_shape(other, 0.5, (0.0, 0.0, 0.0)), [view])["iou"] < got["iou"] - 0.05


def test_the_fits_picture_term_is_least_at_the_part_that_casts_the_mask():
    import torch

    from img2cadseq.cad.fit import picture_loss
    from img2cadseq.pipeline.picture import picture_terms
    shape, _ = kernel.compile_valid(shapes.tilted_boss())
    shape, _, _ = kernel.normalized_shape(shape)
    shape = kernel.affine_shape(shape, 0.5, (0.0, 0.0, 0.0))
    tess = kernel.tessellate(shape, 0.005, 0.3)
    image = MeshRenderer(224).render(tess.vertices, tess.triangles, [Camera(60.0, 30.0, 2.5, 40.0, 224)],
                                     normals=tess.normals)[0]
    framed, framing = frame_image(image, 224)
    view = picture_view(image, framed, framing)
    (term,) = picture_terms(measure_picture(shape, [view]), [view], weight=1.0)
    points = torch.from_numpy(kernel.surface_samples(shape, 3000, np.random.default_rng(0)))
    at = {s: float(picture_loss(points * s, term)) for s in (0.8, 0.9, 1.0, 1.1, 1.2)}
    assert at[1.0] < 0.02  # about a pixel from the outline, over the mask's side of 128
    assert min(at, key=at.get) == 1.0 and at[0.8] > at[0.9] > at[1.0] < at[1.1] < at[1.2]
    # its gradient says which way: a shrunken part is pulled back out
    scale = torch.tensor(0.85, dtype=torch.float64, requires_grad=True)
    picture_loss(points * scale, term).backward()
    assert scale.grad < 0
    assert picture_terms(None, [view], 1.0) == () and picture_terms(measure_picture(shape, [view]), [view], 0.0) == ()


def test_the_same_candidates_ranked_again_by_the_cloud_alone_are_copies():
    from img2cadseq.pipeline.candidates import rank_by_picture
    w = PictureWeights(1.0, 0.0)
    a = Candidate(0, 0, [], True, chamfer=0.10, picture={"iou": 0.5, "outline": 0.0})
    b = Candidate(0, 1, [], True, chamfer=0.12, picture={"iou": 0.99, "outline": 0.0})
    by_picture = rank_by_picture([a, b], w)
    assert [c.sample for c in by_picture] == [1, 0]
    by_cloud = rank_by_picture(by_picture, PictureWeights())
    assert [c.sample for c in by_cloud] == [0, 1]
    assert [c.sample for c in by_picture] == [1, 0] and a.score is None  # the lists given are left as they were


def test_a_view_that_cannot_be_measured_leaves_the_part_valid_and_written(tmp_path):
    from img2cadseq.pipeline.candidates import Reconstruction, score_picture
    from img2cadseq.pipeline.outputs import write_result
    from img2cadseq.pipeline.picture import PictureView
    # a view whose mask no candidate can be measured against (empty): the part stays valid
    program = shapes.plate_with_hole()
    shape, info = kernel.compile_valid(program)
    broken = [PictureView(np.zeros((128, 128), bool), (112.0, 112.0, 224.0), (224, 224))]
    cand = score_picture(Candidate(0, 0, [], True, chamfer=0.1, program=program, shape=shape), broken,
                         PictureWeights(1.0, 0.0))
    assert cand.valid and cand.picture is None and cand.score == 0.1
    # the fit's weight alone measures the candidates too (the fit needs each one's camera),
    # and the ranking stays the Chamfer's
    plate = kernel.affine_shape(kernel.normalized_shape(shape)[0], 0.5, (0.0, 0.0, 0.0))
    image = MeshRenderer(224).render(*_mesh_of(plate), [Camera(60.0, 30.0, 2.5, 40.0, 224)])[0]
    framed, framing = frame_image(image, 224)
    views = [picture_view(image, framed, framing)]
    fit_only = score_picture(Candidate(0, 0, [], True, chamfer=0.1, program=program, shape=plate), views,
                             PictureWeights(fit=1.0))
    assert fit_only.picture is not None and fit_only.picture["iou"] > 0.9 and fit_only.score == 0.1
    rec = Reconstruction([cand], np.zeros((8, 3)), np.zeros((8, 3)), np.zeros(8), "image", picture=broken)
    report = write_result(rec, tmp_path / "part")
    assert (tmp_path / "part.step").is_file() and "picture" not in report
    assert "measuring the part against the picture" in report["picture_error"]


def test_the_outline_is_clipped_to_the_picture():
    from img2cadseq.pipeline.picture import _in_picture
    # the framed view (128 px) is a 256-px square centred at (100, 100) of a 200 x 150 picture
    got = _in_picture([[64, 64, 100, 64], [64, 10, 64, 120], [120, 60, 128, 60], [0, 0, 128, 0]],
                      (100.0, 100.0, 256.0), (200, 150))
    assert got == [[100.0, 100.0, 172.0, 100.0], [100.0, 0.0, 100.0, 150.0]]
