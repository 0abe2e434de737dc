"""Point-cloud operations shared by the point models: k nearest neighbours and Chamfer.

Both work in chunks of query points, so a 4,096-point cloud never holds a 4,096 x 4,096
distance matrix at once; `knn` also runs without gradients (the neighbour indices are
not differentiable anyway), so nothing of it stays alive for the backward pass.
"""
from __future__ import annotations

import numpy as np
import torch


@torch.no_grad()
def knn(x: torch.Tensor, k: int, chunk: int = 1024) -> torch.Tensor:
    """Indices of the k nearest neighbours of every point, itself included.

    x: (B, N, C) features (the coordinates for the first layer) -> (B, N, k) long.
    """
    B, N, _ = x.shape
    k = min(k, N)
    x = x.float()
    out = torch.empty(B, N, k, dtype=torch.long, device=x.device)
    sq = (x * x).sum(-1)  # (B, N)
    for start in range(0, N, chunk):
        q = x[:, start:start + chunk]
        # squared distances without the sqrt: ranking is all that matters
        d = sq[:, start:start + chunk, None] - 2 * q @ x.transpose(1, 2) + sq[:, None, :]
        out[:, start:start + chunk] = d.topk(k, dim=-1, largest=False).indices
    return out


def gather_neighbours(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """x (B, N, C), idx (B, N, k) -> (B, N, k, C): the features of each point's neighbours."""
    B, N, k = idx.shape
    flat = idx.reshape(B, N * k, 1).expand(-1, -1, x.shape[-1])
    return x.gather(1, flat).reshape(B, N, k, x.shape[-1])


def _nearest_sq(a: torch.Tensor, b: torch.Tensor, chunk: int) -> torch.Tensor:
    """For each point of a (B, N, 3): the squared distance to its nearest point of b (B, M, 3)."""
    parts = []
    for start in range(0, a.shape[1], chunk):
        d = torch.cdist(a[:, start:start + chunk], b)  # (B, n, M), differentiable
        parts.append(d.min(dim=-1).values.pow(2))
    return torch.cat(parts, dim=1)


def batched_chamfer_distance(a: torch.Tensor, b: torch.Tensor, chunk: int = 1024) -> torch.Tensor:
    """Symmetric Chamfer distance per cloud of a batch: mean squared nearest distance a->b
    plus b->a.

    a (B, N, 3), b (B, M, 3) -> (B,). Differentiable in both clouds. The same definition
    (squared distances, sum of the two means) as `img2cadseq.geometry.distance.chamfer_distance`
    (numpy, one pair of clouds, no gradient).
    """
    return _nearest_sq(a, b, chunk).mean(1) + _nearest_sq(b, a, chunk).mean(1)


def _fps_one(xyz: np.ndarray, n: int) -> np.ndarray:
    """FPS over one cloud's (3, N) float32 coordinates (structure of arrays: faster
    than (N, 3) rows in numpy and torch alike) -> (n,) indices; with N < n, the FPS order
    of all N repeated cyclically."""
    N = xyz.shape[1]
    if N < n:
        return np.resize(_fps_one(xyz, N), n)
    x, y, z = xyz
    centroid = xyz.mean(1)
    cur = int(((x - centroid[0]) ** 2 + (y - centroid[1]) ** 2 + (z - centroid[2]) ** 2).argmin())
    out = np.empty(n, np.int64)
    dist = np.full(xyz.shape[1], np.inf, np.float32)
    for i in range(n):
        out[i] = cur
        np.minimum(dist, (x - x[cur]) ** 2 + (y - y[cur]) ** 2 + (z - z[cur]) ** 2, out=dist)
        cur = int(dist.argmax())
    return out


@torch.no_grad()
def farthest_point_sample(points: torch.Tensor, valid: torch.Tensor, n: int) -> torch.Tensor:
    """Indices of n points chosen by farthest-point sampling among the valid ones.

    points (B, N, 3), valid (B, N) bool -> (B, n) long. The first pick is each cloud's
    valid point nearest its valid centroid (deterministic). A cloud with fewer than n
    valid points repeats them in their FPS order; one with none gets index 0 throughout.
    """
    pts = points.detach().float().cpu().numpy()
    ok = valid.detach().cpu().numpy()
    out = np.zeros((len(pts), n), np.int64)
    for b in range(len(pts)):
        keep = np.flatnonzero(ok[b])
        if len(keep):
            out[b] = keep[_fps_one(np.ascontiguousarray(pts[b, keep].T), n)]
    return torch.from_numpy(out).to(points.device)


__all__ = ["knn", "gather_neighbours", "batched_chamfer_distance", "farthest_point_sample"]
