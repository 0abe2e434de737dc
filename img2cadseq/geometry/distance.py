"""Distances between point clouds: nearest neighbours and the Chamfer distance (what the
reconstructor ranks by and the evaluation reports)."""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def as_cloud(x, name: str = "points") -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), not {a.shape}")
    if not len(a):
        raise ValueError(f"{name} is empty")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} has non-finite coordinates")
    return a


def kd_tree(points, tree: cKDTree | None = None) -> cKDTree:
    return tree if tree is not None else cKDTree(points)


def nearest_distances(a, b, tree_b: cKDTree | None = None, workers: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """(distance, index) of each point of a to its nearest point of b (Euclidean)."""
    a, b = as_cloud(a, "a"), as_cloud(b, "b")
    return kd_tree(b, tree_b).query(a, k=1, workers=workers)


def one_way_distance(a, b, squared: bool = False, tree_b: cKDTree | None = None, workers: int = 1) -> float:
    """Mean over the points of a of the distance to the nearest point of b.

    Not squared by default (the paper's Acc/Comp Err are "mean one-way distances");
    `squared=True` averages squared distances (DeepCAD's one-way term).
    """
    d, _ = nearest_distances(a, b, tree_b, workers)
    return float(np.mean(d * d if squared else d))


def chamfer_distance(a, b, squared: bool = True, workers: int = 1) -> float:
    """Symmetric Chamfer distance: one_way(a, b) + one_way(b, a), the SUM of the two
    one-way means (as DeepCAD's `chamfer_dist` and the `dl.mean + dr.mean` of
    DeepCAD/BrepGen's `_pairwise_CD`), not their average.

    squared=True (default) averages squared Euclidean distances, DeepCAD's convention
    and the one for MMD/COV. The paper's image-conditioned CD is "the average minimum
    Euclidean distance", which reads as squared=False; its printed magnitude (1.21 x
    10^-2 for a good reconstruction) fits unsquared distances too, so
    `reconstruction_metrics` uses squared=False (a choice). Units: those of the points.
    """
    return one_way_distance(a, b, squared, workers=workers) + one_way_distance(b, a, squared, workers=workers)
