"""The paper's evaluation metrics (appendix A, "Evaluation Metrics"), in numpy/scipy.

Nearest neighbours always come from `scipy.spatial.cKDTree`, never from an all-pairs
distance matrix, so 10,000-point clouds cost O(N log N) memory-light queries.

Settings and what the paper prints (see `PAPER_SCALE`):

| setting | metric | points | distance | printed |
|---|---|---|---|---|
| image-conditioned | CD | 10,000 per shape | Euclidean, not squared (*) | x10^2 |
| image-conditioned | HF (hanging faces) | - | share of BRep faces | % |
| image-conditioned | Seg Acc | 10,000 | nearest-point label match | % |
| point-cloud-conditioned | Acc Err, Comp Err | 10,000 (*) | one-way mean, not squared | x10^3 |
| point-cloud-conditioned | Precision, Recall | 10,000 (*) | threshold 0.1 | fraction |
| unconditional | MMD (Chamfer), COV | 2,000 | squared Chamfer (DeepCAD) | MMD x10^2 (*), COV % |
| unconditional | JSD | 2,000 | 28^3 grid over [-1, 1]^3 | x10^2 |
| unconditional | IR, Nov, Uniq | - | - | % |

(*) marks a choice where the paper is silent or ambiguous; each function says why.

What is known of the reference code (DeepCAD `evaluation/evaluate_ae_cd.py` and
`evaluate_gen_torch.py`, BrepGen `pc_metric.py` / `sample_points.py`):
- DeepCAD's reconstruction CD: 2,000 points, `cKDTree`, squared distances, the *sum*
  of the two one-way means; it reports the median x10^3.
- DeepCAD/BrepGen unconditional: 2,000 points per shape (BrepGen: trimesh surface
  samples of the STL), each cloud rescaled to max|coord| = 1 (DeepCAD divides by
  max|coord|; BrepGen first subtracts the mean); Chamfer = sum of the two one-way means
  of *squared* distances (brute force on the GPU there); MMD = mean over *reference*
  shapes of the distance to the nearest generated one; COV = share of reference shapes
  that are the nearest reference of at least one generated shape; JSD = Jensen-Shannon
  divergence (log base 2) of the histograms of *all* points of each set over the 28^3
  grid points spaced 2/27 on [-1, 1]^3 (nearest grid point; `in_unit_sphere=False`).
  Protocol: 1,000 reference shapes vs 3 x 1,000 generated, repeated (DeepCAD 3 times,
  BrepGen 10 times) and averaged. The paper follows BrepGen: 3,000 valid generated
  models, 1,000 test shapes drawn 10 times (`repeated_subset_protocol`).

Frames: `labelled_surface_points(normalize=True)` puts a shape in the project's (DeepCAD's)
normalised frame, its bounding box centred at the origin with the largest half-extent
0.75, and the conditioned metrics (and the 0.1 threshold) are measured there (a choice:
the paper does not name its frame). For the unconditional metrics pass clouds through
`fit_unit_cube` first to match DeepCAD/BrepGen's max|coord| = 1 (their Chamfer values
are about (1/0.75)^2 = 1.78 times the 0.75-frame ones).
"""
from __future__ import annotations

import math
from collections import Counter
from typing import Hashable, Iterable, NamedTuple, Sequence

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree

from img2cadseq.cad import kernel
from img2cadseq.cad.errors import CADError
from img2cadseq.geometry.distance import as_cloud, chamfer_distance, nearest_distances, one_way_distance  # noqa: F401  (the metrics API)
from img2cadseq.geometry.sampling import sample_surface

# The factor each metric is multiplied by in the paper's tables. CD (Tab. 1 and the
# ablation: "x10^2"), Acc/Comp Err (Tab. 2: "x10^3") and JSD (Tab. 3: "x10^2") are
# stated. MMD's factor is not stated: 1e2 is inferred from its magnitude (0.958; a
# squared 2,000-point Chamfer between good matches in [-1, 1]^3 is ~1e-2) and from
# BrepGen, whose table the paper's follows. HF, Seg Acc, COV, Nov, Uniq and IR are
# printed as percentages (IR without a % sign; HF is "%" in the ablation);
# precision and recall as fractions.
PAPER_SCALE = {
    "cd": 1e2,
    "hf": 1e2,
    "seg_acc": 1e2,
    "acc_err": 1e3,
    "comp_err": 1e3,
    "precision": 1.0,
    "recall": 1.0,
    "mmd": 1e2,
    "cov": 1e2,
    "jsd": 1e2,
    "nov": 1e2,
    "uniq": 1e2,
    "ir": 1e2,
}

IMAGE_POINTS = 10_000       # appendix A: CD on 10,000 uniformly sampled points
UNCONDITIONAL_POINTS = 2_000  # DeepCAD / BrepGen N_POINTS for MMD, COV, JSD
JSD_RESOLUTION = 28


def scaled(name: str, value: float) -> float:
    """`value` as the paper prints metric `name` (a key of `PAPER_SCALE`)."""
    try:
        return float(value) * PAPER_SCALE[name]
    except KeyError:
        raise KeyError(f"unknown metric {name!r}; known: {', '.join(PAPER_SCALE)}") from None


# --- point sets ------------------------------------------------------------------------


def _labels(x, n: int, name: str) -> np.ndarray:
    lab = np.asarray(x).reshape(-1)
    if len(lab) != n:
        raise ValueError(f"{name} has {len(lab)} entries for {n} points")
    return lab



def accuracy_error(pred, gt, workers: int = 1) -> float:
    """Acc Err: mean distance (not squared) from each predicted point to its nearest
    ground-truth point; 0 when every predicted point lies on the ground truth. Printed
    x10^3 (Tab. 2). Point counts: 10,000 each in `reconstruction_metrics` (the paper
    gives no count for this setting; a choice)."""
    return one_way_distance(pred, gt, squared=False, workers=workers)


def completeness_error(pred, gt, workers: int = 1) -> float:
    """Comp Err: mean distance (not squared) from each ground-truth point to its nearest
    predicted point; 0 when the prediction covers the ground truth. Printed x10^3."""
    return one_way_distance(gt, pred, squared=False, workers=workers)


def fit_unit_cube(points, center: str | None = "mean") -> np.ndarray:
    """A cloud rescaled so that max|coord| = 1, as the unconditional reference code does
    before MMD/COV/JSD: center="mean" subtracts the centroid first (BrepGen's
    `normalize_pc`), center=None only divides (DeepCAD's, whose clouds come from
    already centred shapes), center="bbox" centres the bounding box (this project's
    `normalized_shape` convention)."""
    p = as_cloud(points)
    if center == "mean":
        p = p - p.mean(axis=0)
    elif center == "bbox":
        p = p - (p.min(axis=0) + p.max(axis=0)) / 2.0
    elif center is not None:
        raise ValueError(f"center must be 'mean', 'bbox' or None, not {center!r}")
    s = np.abs(p).max()
    if not s > 0:
        raise ValueError("the cloud is a single point")
    return p / s


# --- shapes ----------------------------------------------------------------------------

class SurfacePoints(NamedTuple):
    """points (N, 3) float64; labels (N,) int64, each point's primitive type as an index
    into `kernel.FACE_TYPES` (the Seg Acc label); faces (N,) int64, its BRep face."""
    points: np.ndarray
    labels: np.ndarray
    faces: np.ndarray


def labelled_surface_points(shape, n: int, seed=0, normalize: bool = True) -> SurfacePoints:
    """n points uniformly (by area) on the solid's surface, with their primitive labels.

    The common sampling path of all point metrics: `kernel.normalized_shape` (if
    normalize: bounding box centred at 0, largest half-extent 0.75, DeepCAD's frame),
    `kernel.tessellate` with the paper's deflections (0.001 normalised units, 0.1 rad),
    then `sampling.sample_surface` (triangles by area, uniform barycentric). Use n =
    10,000 (`IMAGE_POINTS`) for the conditioned metrics and 2,000
    (`UNCONDITIONAL_POINTS`) for the unconditional ones. `seed` is anything
    `np.random.default_rng` takes (int, SeedSequence, Generator). Sampling is
    deterministic for a given shape and seed. Points lie on the tessellation, within
    the chord error of the exact surface.
    """
    if n <= 0:
        raise ValueError("n must be positive")
    if normalize:
        shape = kernel.normalized_shape(shape)[0]
    s = sample_surface(kernel.tessellate(shape), n, np.random.default_rng(seed))
    return SurfacePoints(s.points.astype(np.float64), s.primitive.astype(np.int64), s.face_id.astype(np.int64))


def hanging_face_ratio(shape) -> float:
    """HF: the share (0..1) of the shape's BRep faces that have at least one edge no
    other face shares (`kernel.hanging_face_count`: seam edges count as shared,
    degenerate edges are ignored). 0 for a closed valid solid. Printed as a
    percentage. Over a dataset the paper does not say how ratios are pooled: averaging
    the per-shape ratio is the choice here (`reconstruction_metrics` gives one per
    pair); pooled sum(hanging) / sum(faces) weights large parts more."""
    faces = kernel.face_count(shape)
    if faces == 0:
        raise ValueError("the shape has no faces")
    return kernel.hanging_face_count(shape) / faces


def is_valid_program(program) -> bool:
    """Whether a program compiles to a valid BRep solid: `compile_program` raises no
    `CADError`, the result holds at least one solid and `BRepCheck_Analyzer` accepts it.
    The flag `invalid_rate` counts."""
    try:
        kernel.compile_valid(program)
    except CADError:
        return False
    return True


# --- primitive labels ------------------------------------------------------------------

def segmentation_accuracy(pred_points, pred_labels, gt_points, gt_labels, workers: int = 1) -> float:
    """Seg Acc: the share (0..1) of predicted points whose primitive label equals the
    label of the nearest ground-truth point.

    The paper's "percentage of surface points whose primitive type labels correctly
    match the ground truth" does not say which surface's points are counted; the
    predicted surface is the choice (a transfer from the ground truth by nearest
    neighbour), so a prediction is judged where it has geometry. Labels are any
    comparable values (here indices into `kernel.FACE_TYPES`).
    """
    pred, gt = as_cloud(pred_points, "pred_points"), as_cloud(gt_points, "gt_points")
    pl = _labels(pred_labels, len(pred), "pred_labels")
    gl = _labels(gt_labels, len(gt), "gt_labels")
    _, idx = cKDTree(gt).query(pred, k=1, workers=workers)
    return float(np.mean(pl == gl[idx]))


class PrecisionRecall(NamedTuple):
    precision: float
    recall: float


def _within_same_label(q, ql, ref, rl, threshold, workers) -> np.ndarray:
    """(len q,) bool: a point of ref with the same label lies within threshold of q."""
    hit = np.zeros(len(q), dtype=bool)
    for lab in np.unique(ql):
        sel = ql == lab
        pts = ref[rl == lab]
        if not len(pts):
            continue
        d, _ = cKDTree(pts).query(q[sel], k=1, distance_upper_bound=threshold * (1 + 1e-12), workers=workers)
        hit[sel] = d <= threshold
    return hit


def _face_groups(points, labels, faces):
    """[(points of face, label)] for each distinct face id; a face's label is the most
    common label of its points (they are all the same for `labelled_surface_points`)."""
    out = []
    for f in np.unique(faces):
        sel = faces == f
        labs, counts = np.unique(labels[sel], return_counts=True)
        out.append((points[sel], labs[np.argmax(counts)]))
    return out


def primitive_precision_recall(pred_points, pred_labels, gt_points, gt_labels, threshold: float = 0.1,
                               pred_faces=None, gt_faces=None, one_to_one: bool = True,
                               workers: int = 1) -> PrecisionRecall:
    """Precision and recall of primitives within a distance `threshold` (paper: 0.1, in
    the points' units: the normalised frame for `labelled_surface_points`).

    The paper: "the percentage of generated primitives that match ground truth
    primitives (Precision), and the percentage of ground truth primitives successfully
    recovered (Recall), within a distance threshold of 0.1". The rest is a choice:

    - With face ids (pred_faces, gt_faces: the BRep face of each point, as
      `labelled_surface_points` returns), a primitive is a face: its sample points and its type.
      A predicted face and a ground-truth face can match when their types are equal and
      the unsquared symmetric Chamfer distance between their points (`chamfer_distance`
      with squared=False: the sum of both one-way means) is <= threshold. one_to_one
      (default) pairs faces by a maximum-cardinality assignment (Hungarian, ties broken
      by least total distance), as patch-level metrics of ComplexGen-style evaluations
      do, so a ground-truth face split into two predicted faces counts once;
      one_to_one=False lets any number of faces match the same face. Precision =
      matched predicted faces / predicted faces; recall = matched ground-truth faces /
      ground-truth faces. A face with few sample points has a noisy Chamfer distance:
      sample densely (10,000 points).
    - Without face ids, point level: a predicted point is a true positive when a
      ground-truth point of the same label lies within threshold; precision is the share
      of such predicted points, recall the share of ground-truth points with a
      same-label predicted point within threshold.
    """
    pred, gt = as_cloud(pred_points, "pred_points"), as_cloud(gt_points, "gt_points")
    pl = _labels(pred_labels, len(pred), "pred_labels")
    gl = _labels(gt_labels, len(gt), "gt_labels")
    if threshold <= 0:
        raise ValueError("threshold must be positive")
    if (pred_faces is None) != (gt_faces is None):
        raise ValueError("pass face ids for both point sets or for neither")
    if pred_faces is None:
        precision = _within_same_label(pred, pl, gt, gl, threshold, workers).mean()
        recall = _within_same_label(gt, gl, pred, pl, threshold, workers).mean()
        return PrecisionRecall(float(precision), float(recall))
    pf = _face_groups(pred, pl, _labels(pred_faces, len(pred), "pred_faces"))
    gf = _face_groups(gt, gl, _labels(gt_faces, len(gt), "gt_faces"))
    gtrees = [cKDTree(p) for p, _ in gf]
    dist = np.full((len(pf), len(gf)), np.inf)
    for i, (p, lab) in enumerate(pf):
        ptree = cKDTree(p)
        for j, (g, glab) in enumerate(gf):
            if glab != lab:
                continue
            d_pg, _ = gtrees[j].query(p, k=1, workers=workers)
            d_gp, _ = ptree.query(g, k=1, workers=workers)
            dist[i, j] = d_pg.mean() + d_gp.mean()
    ok = dist <= threshold
    if one_to_one:
        m = min(len(pf), len(gf))
        penalty = threshold * (m + 1) + 1.0  # any infeasible pair costs more than all feasible ones
        rows, cols = linear_sum_assignment(np.where(ok, dist, penalty))
        matched = int(ok[rows, cols].sum())
        return PrecisionRecall(matched / len(pf), matched / len(gf))
    return PrecisionRecall(float(ok.any(axis=1).mean()), float(ok.any(axis=0).mean()))


def reconstruction_metrics(pred_shape, gt_shape, n_points: int = IMAGE_POINTS, seed=0,
                           threshold: float = 0.1, workers: int = 1) -> dict:
    """All conditioned metrics of one (prediction, ground truth) pair of valid shapes
    (pairs whose prediction fails to compile are excluded by the caller, as the paper
    does), both normalised and sampled with `labelled_surface_points` (n_points each, from two
    independent streams spawned from `seed`, an int or a SeedSequence):

    cd (unsquared Chamfer, sum of both one-way means), cd_squared (DeepCAD's), hf (of
    the prediction), seg_acc, acc_err, comp_err, precision, recall (face level). Raw
    values: multiply with `scaled` for the paper's figures; average over pairs.
    """
    root = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
    sp, sg = root.spawn(2)
    p = labelled_surface_points(pred_shape, n_points, sp)
    g = labelled_surface_points(gt_shape, n_points, sg)
    acc = accuracy_error(p.points, g.points, workers)
    comp = completeness_error(p.points, g.points, workers)
    pr = primitive_precision_recall(p.points, p.labels, g.points, g.labels, threshold, p.faces, g.faces,
                                    workers=workers)
    return {
        "cd": acc + comp,
        "cd_squared": chamfer_distance(p.points, g.points, squared=True, workers=workers),
        "hf": hanging_face_ratio(pred_shape),
        "seg_acc": segmentation_accuracy(p.points, p.labels, g.points, g.labels, workers),
        "acc_err": acc,
        "comp_err": comp,
        "precision": pr.precision,
        "recall": pr.recall,
    }


# --- unconditional generation ----------------------------------------------------------

def _clouds(clouds, name: str) -> list[np.ndarray]:
    out = [as_cloud(c, f"{name}[{i}]") for i, c in enumerate(clouds)]
    if not out:
        raise ValueError(f"{name} is empty")
    return out


def pairwise_chamfer(set_a: Sequence, set_b: Sequence, squared: bool = True, workers: int = 1) -> np.ndarray:
    """(len a, len b) matrix of `chamfer_distance(a_i, b_j, squared)`; clouds may differ in size.

    Exact, with KD-trees only: one tree per cloud, built once; for each a_i the b -> a_i
    terms of all b_j come from one query of a_i's tree with every point of b (split per
    cloud with `np.add.reduceat`), and the a_i -> b_j terms from b_j's trees. The cost is
    in the nearest-neighbour queries themselves, 2 * len(a) * len(b) * N of them (the
    same as a loop of `chamfer_distance`; merging the clouds into fewer, larger queries
    does not help): the full 3,000 x 1,000 protocol takes CPU-hours on one core
    (docs/evaluation.md, benchmarks/bench_metrics.py), so raise `workers` (cKDTree's
    threads), split the rows across processes, or use a GPU brute force as DeepCAD and
    BrepGen do for the full protocol.
    """
    A, B = _clouds(set_a, "set_a"), _clouds(set_b, "set_b")
    trees_b = [cKDTree(b) for b in B]
    sizes = np.array([len(b) for b in B])
    starts = np.r_[0, np.cumsum(sizes)[:-1]]
    all_b = np.concatenate(B)
    out = np.empty((len(A), len(B)))
    for i, a in enumerate(A):
        d_ba, _ = cKDTree(a).query(all_b, k=1, workers=workers)
        if squared:
            d_ba = d_ba * d_ba
        out[i] = np.add.reduceat(d_ba, starts) / sizes
        for j, tree in enumerate(trees_b):
            d_ab, _ = tree.query(a, k=1, workers=workers)
            out[i, j] += np.mean(d_ab * d_ab if squared else d_ab)
    return out


def _matrix(gen, ref, distances, squared) -> np.ndarray:
    if distances is not None:
        d = np.asarray(distances, dtype=np.float64)
        if d.ndim != 2 or not d.size:
            raise ValueError("distances must be a non-empty (len gen, len ref) matrix")
        return d
    return pairwise_chamfer(gen, ref, squared)


def mmd(gen=None, ref=None, *, distances=None, squared: bool = True, direction: str = "reference") -> float:
    """MMD (minimum matching distance, Achlioptas et al.): mean over the reference
    shapes of the Chamfer distance to the nearest generated shape.

    gen, ref: lists of (N, 3) clouds (2,000 points, `fit_unit_cube`d, for DeepCAD /
    BrepGen numbers), or pass `distances`, the (len gen, len ref) `pairwise_chamfer`
    matrix. Chamfer is squared, sum of both one-way means (DeepCAD/BrepGen).
    direction="reference" (default) is their code (`min over dim 0`, then mean over
    the reference set); the paper's wording, "average CD between generated samples and
    their nearest neighbors in the test set", reads as direction="generated" (mean over
    generated of the nearest reference): kept as an option, the code's is the default.
    Printed x10^2 (inferred, see `PAPER_SCALE`).
    """
    d = _matrix(gen, ref, distances, squared)
    if direction == "reference":
        return float(d.min(axis=0).mean())
    if direction == "generated":
        return float(d.min(axis=1).mean())
    raise ValueError(f"direction must be 'reference' or 'generated', not {direction!r}")


def coverage(gen=None, ref=None, *, distances=None, squared: bool = True) -> float:
    """COV: the share (0..1) of reference shapes that are the nearest reference (by
    Chamfer) of at least one generated shape, as DeepCAD/BrepGen compute it (argmin
    over the reference set per generated shape, first index on ties). 1 / len(ref) when
    all generated shapes match one reference; at most len(gen) / len(ref)."""
    d = _matrix(gen, ref, distances, squared)
    return len(np.unique(d.argmin(axis=1))) / d.shape[1]


def occupancy_histogram(clouds, resolution: int = JSD_RESOLUTION) -> np.ndarray:
    """(resolution^3,) counts of all points of all clouds at their nearest grid point.

    The grid is DeepCAD/BrepGen's `unit_cube_grid_point_cloud` without sphere clipping:
    `resolution` points per axis from -1 to 1, spacing 2 / (resolution - 1) (so the
    cells are centred on the grid points, the outermost half as wide inside [-1, 1]);
    a point outside [-1, 1]^3 goes to the nearest border cell, as their nearest-neighbour
    search does. Every point counts (their `grid_counters`), not one per cloud.
    """
    if resolution < 2:
        raise ValueError("resolution must be at least 2")
    if isinstance(clouds, np.ndarray) and clouds.ndim == 2:
        pts = as_cloud(clouds)  # one cloud
    else:
        pts = np.concatenate(_clouds(clouds, "clouds"))  # (S, N, 3) array or list of clouds
    spacing = 2.0 / (resolution - 1)
    idx = np.clip(np.rint((pts + 1.0) / spacing), 0, resolution - 1).astype(np.int64)
    flat = (idx[:, 0] * resolution + idx[:, 1]) * resolution + idx[:, 2]
    return np.bincount(flat, minlength=resolution ** 3).astype(np.float64)


def jensen_shannon(p, q, base: float = 2.0) -> float:
    """JS divergence of two histograms (normalised here), 0.5 KL(P||M) + 0.5 KL(Q||M)
    with M = (P + Q) / 2, in log `base` (2: DeepCAD's; in [0, 1], 1 for disjoint
    supports; base e gives ln 2 there)."""
    p, q = np.asarray(p, dtype=np.float64), np.asarray(q, dtype=np.float64)
    if p.shape != q.shape or np.any(p < 0) or np.any(q < 0) or not p.sum() > 0 or not q.sum() > 0:
        raise ValueError("histograms must be non-negative, non-empty and of equal shape")
    P, Q = p / p.sum(), q / q.sum()
    M = 0.5 * (P + Q)

    def kl(a):
        s = a > 0
        return float(np.sum(a[s] * np.log(a[s] / M[s])))

    return max(0.0, 0.5 * (kl(P) + kl(Q)) / math.log(base))


def jsd(gen, ref, resolution: int = JSD_RESOLUTION, base: float = 2.0) -> float:
    """JSD of the point distributions of two sets of clouds (Achlioptas et al.; DeepCAD,
    BrepGen): the histograms of all points of each set on the 28^3 grid over [-1, 1]^3
    (`occupancy_histogram`), each normalised to a distribution, their JS divergence in
    log base 2 (as DeepCAD's `jensen_shannon_divergence`). Pass `fit_unit_cube`d
    clouds; printed x10^2."""
    return jensen_shannon(occupancy_histogram(gen, resolution), occupancy_histogram(ref, resolution), base)


def invalid_rate(valid_flags: Iterable[bool]) -> float:
    """IR: the share (0..1) of generated sequences that do not give a valid BRep (flags
    from e.g. `is_valid_program`; a sequence that does not even decode counts as
    invalid: pass False). Printed as a percentage."""
    flags = np.asarray(list(valid_flags), dtype=bool)
    if not len(flags):
        raise ValueError("no flags")
    return float(1.0 - flags.mean())


def novelty(gen_keys: Sequence[Hashable], train_keys: Iterable[Hashable]) -> float:
    """Nov: the share (0..1) of generated samples whose key is not among the training
    keys. A key is any hashable canonical form the caller chooses: a token tuple
    (`tuple(tokens)`, SkexGen/HNC-CAD's hashing of quantised sequences), or a geometry
    signature (`geometry_key`; BrepGen hashes quantised geometry). The paper says
    "geometrically distinct" without giving the test: the key decides what is distinct."""
    keys = list(gen_keys)
    if not keys:
        raise ValueError("no generated keys")
    train = set(train_keys)
    return sum(k not in train for k in keys) / len(keys)


def uniqueness(gen_keys: Sequence[Hashable], mode: str = "once") -> float:
    """Uniq: the share (0..1) of non-duplicate samples within the generated batch.

    mode="once" (default, SkexGen's "percentage of data that appears only once in the
    generated set"): samples whose key occurs exactly once; mode="distinct": distinct
    keys / samples (every first copy counts). For [a, a, b]: once 1/3, distinct 2/3.
    """
    keys = list(gen_keys)
    if not keys:
        raise ValueError("no generated keys")
    counts = Counter(keys)
    if mode == "once":
        return sum(1 for k in keys if counts[k] == 1) / len(keys)
    if mode == "distinct":
        return len(counts) / len(keys)
    raise ValueError(f"mode must be 'once' or 'distinct', not {mode!r}")


def geometry_key(points_or_shape, digits: int = 3, bits: int = 6) -> Hashable:
    """A hashable geometric signature for `novelty` / `uniqueness`.

    - A shape: normalised (`kernel.normalized_shape`), then (solids, faces, face-type
      counts in `FACE_TYPES` order, volume and the three box extents rounded to
      `digits` decimals). Invariant to translation and uniform scale; equal for the same
      program compiled twice. Values near a rounding boundary can split equal shapes.
    - An (N, 3) array: the frozenset of occupied cells of a 2^bits grid over [-1, 1]^3
      (BrepGen-style quantisation). Only stable for deterministic points (the same
      shape sampled with the same seed), not for independent random samples.
    """
    if isinstance(points_or_shape, np.ndarray):
        p = as_cloud(points_or_shape)
        r = 2 ** bits
        idx = np.clip(np.floor((p + 1.0) / 2.0 * r), 0, r - 1).astype(np.int64)
        return frozenset(((idx[:, 0] * r + idx[:, 1]) * r + idx[:, 2]).tolist())
    shape = kernel.normalized_shape(points_or_shape)[0]
    info = kernel.solid_info(shape)
    lo, hi = np.asarray(info.bbox)
    ext = tuple(round(float(v), digits) + 0.0 for v in hi - lo)
    return (info.solids, info.faces, tuple(info.face_types[t] for t in kernel.FACE_TYPES),
            round(info.volume, digits) + 0.0, ext)


def reference_subset_size(samples: int, references: int, cap: int = 1000) -> int:
    """The protocol's reference draw for `samples` generated sequences: a third of them
    (BrepGen: 3,000 samples against 1,000 test shapes), at most `cap` and the reference
    set. COV is at most len(gen) / len(ref), so a reference draw larger than the samples
    would cap it below 1 whatever the model."""
    if samples < 1 or references < 1:
        raise ValueError("samples and references must be at least 1")
    return max(1, min(cap, references, samples // 3))


def repeated_subset_protocol(gen: Sequence, ref: Sequence, subset_size: int = 1000, repeats: int = 10,
                             seed: int = 0, gen_subset_size: int | None = None, squared: bool = True,
                             resolution: int = JSD_RESOLUTION, workers: int = 1, distances=None) -> dict:
    """MMD, COV and JSD averaged over random reference subsets (appendix A, after
    BrepGen: 3,000 valid generated models against 1,000 test shapes drawn 10 times).

    Each repeat draws `subset_size` reference clouds without replacement (and, if
    gen_subset_size is given, that many generated clouds, as BrepGen's script draws 3 x
    n_test from a larger pool; by default all of gen is used every time) and computes
    `mmd` (reference direction), `coverage` and `jsd` on them. The Chamfer matrix is
    computed once, against the union of the drawn reference clouds, and sliced.
    Returns {"mean": {mmd, cov, jsd}, "std": {...}, "runs": [per-repeat dicts]}; std is
    the sample standard deviation (ddof=1; 0 for one repeat). Pass clouds already in
    the evaluation frame (`fit_unit_cube`, 2,000 points each). `distances`: the full
    (len gen, len ref) Chamfer matrix when the caller has it (the evaluation job computes
    it on Ray); otherwise it is computed here with `pairwise_chamfer(squared, workers)`.
    """
    gen, ref = _clouds(gen, "gen"), _clouds(ref, "ref")
    if not 0 < subset_size <= len(ref):
        raise ValueError(f"subset_size must be in 1..{len(ref)}")
    if gen_subset_size is not None and not 0 < gen_subset_size <= len(gen):
        raise ValueError(f"gen_subset_size must be in 1..{len(gen)}")
    if repeats < 1:
        raise ValueError("repeats must be at least 1")
    rng = np.random.default_rng(seed)
    draws = []
    for _ in range(repeats):
        r = np.sort(rng.choice(len(ref), subset_size, replace=False))
        g = (np.arange(len(gen)) if gen_subset_size is None
             else np.sort(rng.choice(len(gen), gen_subset_size, replace=False)))
        draws.append((g, r))
    if distances is not None:
        full = np.asarray(distances, dtype=np.float64)
        if full.shape != (len(gen), len(ref)):
            raise ValueError(f"distances must be ({len(gen)}, {len(ref)}), not {full.shape}")
        column = np.arange(len(ref))
    else:
        used = np.unique(np.concatenate([r for _, r in draws]))
        column = np.full(len(ref), -1)
        column[used] = np.arange(len(used))
        full = pairwise_chamfer(gen, [ref[k] for k in used], squared, workers=workers)
    runs = []
    for g, r in draws:
        d = full[np.ix_(g, column[r])]
        runs.append({"mmd": mmd(distances=d), "cov": coverage(distances=d),
                     "jsd": jsd([gen[k] for k in g], [ref[k] for k in r], resolution)})
    names = ("mmd", "cov", "jsd")
    ddof = 1 if repeats > 1 else 0
    return {"mean": {k: float(np.mean([x[k] for x in runs])) for k in names},
            "std": {k: float(np.std([x[k] for x in runs], ddof=ddof)) for k in names},
            "runs": runs}
