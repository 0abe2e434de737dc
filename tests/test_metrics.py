"""Known-answer tests for the evaluation metrics (img2cadseq/eval/metrics.py)."""
import math

import numpy as np
import pytest
import shapes
from scipy.spatial import cKDTree

from img2cadseq.cad import kernel
from img2cadseq.cad.program import XY_PLANE, CADProgram, Profile
from img2cadseq.eval import metrics as M
from img2cadseq.geometry.sampling import PRIMITIVE_INDEX

PLANE, CYLINDER = PRIMITIVE_INDEX["plane"], PRIMITIVE_INDEX["cylinder"]


def plane_grid(n=30, h=0.05):
    """An n x n grid of spacing h on z = 0."""
    u = np.arange(n) * h
    x, y = np.meshgrid(u, u, indexing="ij")
    return np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], axis=1)


@pytest.fixture(scope="module")
def cylinder():
    """shapes.cylinder() normalised: radius 0.6, height 1.5, three faces (side, two caps)."""
    shape = kernel.compile_program(shapes.cylinder())
    return shape, M.labelled_surface_points(shape, 2000, seed=1), M.labelled_surface_points(shape, 2000, seed=2)


@pytest.fixture(scope="module")
def unit_cube():
    return kernel.compile_program(shapes.box(1.0, 1.0, 1.0))


# --- Chamfer, accuracy, completeness -----------------------------------------------

def test_chamfer_of_a_set_with_itself_is_zero():
    a = np.random.default_rng(0).normal(size=(500, 3))
    assert M.chamfer_distance(a, a) == 0.0
    assert M.chamfer_distance(a, a, squared=False) == 0.0


def test_chamfer_of_two_points_is_twice_the_one_way_distance():
    d = 0.3
    a, b = np.array([[0.0, 0.0, 0.0]]), np.array([[d, 0.0, 0.0]])
    assert M.chamfer_distance(a, b) == pytest.approx(2 * d * d)
    assert M.chamfer_distance(a, b, squared=False) == pytest.approx(2 * d)


def test_chamfer_of_a_grid_and_its_offset_copy():
    # an offset d below the spacing: every nearest neighbour is the point's own copy
    d = 0.02
    a = plane_grid()
    b = a + [0.0, 0.0, d]
    assert M.chamfer_distance(a, b) == pytest.approx(2 * d * d, rel=1e-9)
    assert M.chamfer_distance(a, b, squared=False) == pytest.approx(2 * d, rel=1e-9)
    assert M.one_way_distance(a, b) == pytest.approx(d, rel=1e-9)


def test_unit_cube_against_a_copy_shifted_by_a_tenth(unit_cube):
    """Cube [0,1]^3 vs the cube shifted by d = 0.1 along x, over the continuous
    surfaces: per unit area, the x=0 face is d away, the x=1 face min(d, distance to the
    face border), the other four faces (d - x) for x < d. Mean over the area 6:
    squared (d^2 + d^2 - 8d^3/3 + 2d^4 + 4d^3/3) / 6, unsquared (d + (1 - (1-2d)^3)/6 +
    2d^2) / 6 per direction; the Chamfer distance is twice that. Sparse query points
    against a dense target keep the sampling bias small."""
    d = 0.1
    sq_one = (d ** 2 + (d ** 2 - 8 * d ** 3 / 3 + 2 * d ** 4) + 4 * d ** 3 / 3) / 6
    un_one = (d + (1 - (1 - 2 * d) ** 3) / 6 + 2 * d ** 2) / 6
    assert sq_one == pytest.approx(0.0031444, abs=1e-7) and un_one == pytest.approx(0.0335556, abs=1e-7)
    sparse = M.labelled_surface_points(unit_cube, 8000, seed=1, normalize=False).points
    dense = M.labelled_surface_points(unit_cube, 200_000, seed=2, normalize=False).points
    assert np.allclose(sparse.min(0), 0, atol=1e-9) and np.allclose(sparse.max(0), 1, atol=1e-9)
    shift = np.array([d, 0.0, 0.0])
    cd_sq = M.one_way_distance(sparse, dense + shift, squared=True) + M.one_way_distance(sparse + shift, dense,
                                                                                     squared=True)
    assert cd_sq == pytest.approx(2 * sq_one, rel=0.05)
    cd = M.one_way_distance(sparse, dense + shift) + M.one_way_distance(sparse + shift, dense)
    # the unsquared mean has a positive sampling bias (~0.5 / sqrt(density) where the
    # surfaces touch: ~5% here)
    assert 0.97 * 2 * un_one < cd < 1.10 * 2 * un_one


def test_accuracy_and_completeness_of_a_subset():
    gt = np.stack([np.arange(101) * 0.01, np.zeros(101), np.zeros(101)], axis=1)  # x = 0 .. 1
    pred = gt[:51]  # x <= 0.5
    assert M.accuracy_error(pred, gt) == 0.0
    # gt points x = 0.5 + 0.01 k (k = 1..50) are 0.01 k from the prediction
    assert M.completeness_error(pred, gt) == pytest.approx(0.01 * (50 * 51 / 2) / 101, rel=1e-9)
    assert M.chamfer_distance(pred, gt, squared=False) == pytest.approx(M.completeness_error(pred, gt))


def test_bad_point_sets_are_rejected():
    with pytest.raises(ValueError):
        M.chamfer_distance(np.zeros((0, 3)), np.zeros((3, 3)))
    with pytest.raises(ValueError):
        M.chamfer_distance(np.zeros((4, 2)), np.zeros((3, 3)))
    with pytest.raises(ValueError):
        M.chamfer_distance(np.array([[np.nan, 0, 0]]), np.zeros((3, 3)))


# --- sampled shapes: CD, labels, precision / recall, HF -------------------------------

def test_cylinder_against_itself(cylinder):
    shape, s1, s2 = cylinder
    r = np.hypot(s1.points[:, 0], s1.points[:, 1])
    assert 0.6 - kernel.PAPER_LINEAR_DEFLECTION < r.max() <= 0.6 + 1e-6  # on the chords of the side
    assert np.abs(s1.points[:, 2]).max() == pytest.approx(0.75, abs=1e-9)
    assert set(np.unique(s1.labels)) == {PLANE, CYLINDER}
    assert M.chamfer_distance(s1.points, s1.points) == 0.0
    # two independent samples: ~2 / (pi * density), density = 2000 / area (7.92)
    cd = M.chamfer_distance(s1.points, s2.points)
    assert 0.0 < cd < 0.005
    assert M.segmentation_accuracy(s1.points, s1.labels, s1.points, s1.labels) == 1.0
    assert M.segmentation_accuracy(s1.points, s1.labels, s2.points, s2.labels) > 0.95
    assert M.primitive_precision_recall(s1.points, s1.labels, s1.points, s1.labels) == (1.0, 1.0)
    # faces (side, two caps) of two independent samples all match
    pr = M.primitive_precision_recall(s1.points, s1.labels, s2.points, s2.labels, 0.1, s1.faces, s2.faces)
    assert pr == (1.0, 1.0)


def test_wrong_labels_give_no_matches(cylinder):
    _, s1, s2 = cylinder
    pred_labels = np.full(len(s1.points), CYLINDER)
    gt_labels = np.full(len(s2.points), PLANE)
    assert M.segmentation_accuracy(s1.points, pred_labels, s2.points, gt_labels) == 0.0
    assert M.primitive_precision_recall(s1.points, pred_labels, s2.points, gt_labels) == (0.0, 0.0)


def test_face_level_precision_and_recall_count_faces():
    box = kernel.compile_program(shapes.box())
    pred = M.labelled_surface_points(box, 3000, seed=3)
    gt = M.labelled_surface_points(box, 3000, seed=4)
    assert len(np.unique(pred.faces)) == 6
    keep = gt.faces != 0  # the ground truth without one face
    args = (pred.points, pred.labels, gt.points[keep], gt.labels[keep], 0.1, pred.faces, gt.faces[keep])
    assert M.primitive_precision_recall(*args) == pytest.approx((5 / 6, 1.0))
    assert M.primitive_precision_recall(*args, one_to_one=False) == pytest.approx((5 / 6, 1.0))
    # point level: the predicted points on the missing face (not within 0.1 of the rest) are false positives
    p, r = M.primitive_precision_recall(pred.points, pred.labels, gt.points[keep], gt.labels[keep])
    assert r == 1.0 and p < 1.0


def test_hanging_face_ratio(unit_cube):
    assert M.hanging_face_ratio(unit_cube) == 0.0
    assert kernel.solid_info(unit_cube).faces == 6
    # a lone planar face: all its edges are free
    face = kernel.profile_face(Profile((shapes.rect_loop(0, 0, 1, 1),)), XY_PLANE, "test")
    assert M.hanging_face_ratio(face) == 1.0


def test_reconstruction_metrics_of_a_shape_with_itself():
    shape = kernel.compile_program(shapes.plate_with_hole())
    m = M.reconstruction_metrics(shape, shape, n_points=3000, seed=0)
    assert m["hf"] == 0.0
    assert 0.0 < m["cd"] < 0.06 and 0.0 < m["cd_squared"] < 0.005
    assert m["cd"] == pytest.approx(m["acc_err"] + m["comp_err"])
    assert m["seg_acc"] > 0.95
    assert (m["precision"], m["recall"]) == (1.0, 1.0)
    assert M.reconstruction_metrics(shape, shape, n_points=3000, seed=0) == m  # deterministic


# --- unconditional ------------------------------------------------------------------------

def clouds(k, n=150, seed=0, sizes=None):
    rng = np.random.default_rng(seed)
    sizes = sizes or [n] * k
    return [rng.uniform(-0.5, 0.5, size=(m, 3)) * (1 + 0.2 * i) + 0.05 * i for i, m in enumerate(sizes)]


def test_pairwise_chamfer_matches_the_one_pair_function():
    a = clouds(3, sizes=[120, 80, 150], seed=1)
    b = clouds(5, sizes=[90, 150, 60, 130, 100], seed=2)
    for squared in (True, False):
        want = np.array([[M.chamfer_distance(x, y, squared) for y in b] for x in a])
        got = M.pairwise_chamfer(a, b, squared)
        assert np.allclose(got, want, rtol=1e-9, atol=1e-12)


def test_mmd_and_coverage_of_known_sets():
    ref = clouds(5)
    assert M.mmd(ref, ref) == 0.0
    assert M.coverage(ref, ref) == 1.0
    one = [ref[0]] * 3
    assert M.coverage(one, ref) == pytest.approx(1 / 5)
    want = np.mean([M.chamfer_distance(ref[0], r) for r in ref])
    assert M.mmd(one, ref) == pytest.approx(want)
    assert M.mmd(one, ref, direction="generated") == 0.0
    d = M.pairwise_chamfer(one, ref)
    assert M.mmd(distances=d) == pytest.approx(want) and M.coverage(distances=d) == pytest.approx(0.2)


def test_occupancy_grid_is_deepcads_nearest_grid_point():
    r = 28
    spacing = 2.0 / (r - 1)
    i, j, k = np.meshgrid(*[np.arange(r)] * 3, indexing="ij")
    grid = np.stack([i.ravel(), j.ravel(), k.ravel()], axis=1) * spacing - 1.0  # DeepCAD's order
    pts = np.random.default_rng(5).uniform(-1.2, 1.2, size=(4000, 3))
    _, nearest = cKDTree(grid).query(pts)
    assert np.array_equal(M.occupancy_histogram(pts, r), np.bincount(nearest, minlength=r ** 3))


def test_jsd_known_values():
    a = clouds(4, seed=3)
    assert M.jsd(a, a) == 0.0
    lo = [np.full((10, 3), -0.9)]  # all in one corner cell
    hi = [np.full((10, 3), 0.9)]
    assert M.jsd(lo, hi) == pytest.approx(1.0)
    assert M.jsd(lo, hi, base=math.e) == pytest.approx(math.log(2))
    # P = (1/2, 1/2, 0), Q = (0, 1/2, 1/2) over three cells: JSD = 1/2 bit
    p0, p1, p2 = (np.full((1, 3), v) for v in (-0.9, 0.0, 0.9))
    assert M.jsd([p0, p1], [p1, p2]) == pytest.approx(0.5)


def test_fit_unit_cube():
    p = np.random.default_rng(0).uniform(2, 5, size=(100, 3))
    q = M.fit_unit_cube(p)
    assert np.abs(q).max() == pytest.approx(1.0) and np.allclose(q.mean(0), 0, atol=1e-12)
    assert np.abs(M.fit_unit_cube(p, center=None)).max() == pytest.approx(1.0)


def test_reference_subset_size_keeps_three_samples_per_reference():
    assert M.reference_subset_size(3000, 5000) == 1000      # BrepGen: 3,000 against 1,000
    assert M.reference_subset_size(1803, 601) == 601        # the default 3 x held-out: all of it
    assert M.reference_subset_size(200, 601) == 66          # fewer samples: a smaller draw
    assert M.reference_subset_size(2, 601) == 1
    assert M.reference_subset_size(9000, 601) == 601
    with pytest.raises(ValueError):
        M.reference_subset_size(0, 10)


def test_repeated_subset_protocol():
    ref = clouds(6, n=60, seed=4)
    res = M.repeated_subset_protocol(ref, ref, subset_size=3, repeats=4, seed=0)
    assert res["mean"]["mmd"] == 0.0 and res["std"]["mmd"] == 0.0
    assert res["mean"]["cov"] == 1.0 and res["std"]["cov"] == 0.0
    assert len(res["runs"]) == 4 and all(run["jsd"] > 0 for run in res["runs"])
    assert M.repeated_subset_protocol(ref, ref, 3, 4, seed=0) == res
    # a single generated shape matches one reference of each subset
    single = M.repeated_subset_protocol(ref[:1], ref, subset_size=3, repeats=5, seed=1)
    assert single["mean"]["cov"] == pytest.approx(1 / 3) and single["std"]["cov"] == pytest.approx(0.0)
    with pytest.raises(ValueError):
        M.repeated_subset_protocol(ref, ref, subset_size=7, repeats=1)
    # a precomputed full matrix (as the evaluation job passes) gives the same figures
    gen = clouds(4, n=60, seed=5)
    full = M.pairwise_chamfer(gen, ref)
    assert M.repeated_subset_protocol(gen, ref, 3, 4, seed=2, distances=full) == \
        M.repeated_subset_protocol(gen, ref, 3, 4, seed=2)
    with pytest.raises(ValueError):
        M.repeated_subset_protocol(gen, ref, 3, 4, distances=full[:, :2])


def test_invalid_rate_and_program_validity():
    assert M.invalid_rate([True, False, True, True]) == 0.25
    assert M.is_valid_program(shapes.box())
    flat = CADProgram((shapes.one_extrude([shapes.rect_loop(0, 0, 1, 1)], depth=0.0),), "flat")
    assert not M.is_valid_program(flat)
    assert M.invalid_rate([M.is_valid_program(p) for p in (shapes.box(), flat)]) == 0.5


def test_novelty_and_uniqueness():
    gen = [(1, 2), (1, 2), (3,), (4, 5)]
    assert M.novelty(gen, [(3,), (9,)]) == 0.75
    assert M.uniqueness(gen) == 0.5  # (3,) and (4, 5) appear once
    assert M.uniqueness(gen, mode="distinct") == 0.75
    assert M.uniqueness(["a", "a", "b"]) == pytest.approx(1 / 3)


def test_geometry_keys():
    box = kernel.compile_program(shapes.box())
    assert M.geometry_key(box) == M.geometry_key(kernel.compile_program(shapes.box()))
    # normalised: the same box at twice the size has the same key
    assert M.geometry_key(kernel.compile_program(shapes.box(0.08, 0.06, 0.02))) == M.geometry_key(box)
    assert M.geometry_key(kernel.compile_program(shapes.cylinder())) != M.geometry_key(box)
    pts = M.labelled_surface_points(box, 500, seed=0).points
    assert M.geometry_key(pts) == M.geometry_key(M.labelled_surface_points(box, 500, seed=0).points)
    assert M.novelty([M.geometry_key(box)], [M.geometry_key(box)]) == 0.0


def test_paper_scale():
    assert M.scaled("cd", 0.0121) == pytest.approx(1.21)
    assert M.scaled("acc_err", 0.00649) == pytest.approx(6.49)
    assert M.scaled("jsd", 0.00839) == pytest.approx(0.839)
    with pytest.raises(KeyError):
        M.scaled("fid", 1.0)
