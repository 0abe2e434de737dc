"""Surface points of a tessellated solid, with the labels the point stages train on.

Each point carries its unit outward normal (interpolated from the exact surface normals
at the triangle's vertices, so points on a cylinder get radial normals, not facet
normals), the BRep face it lies on, that face's primitive type (an index into
`kernel.FACE_TYPES`, the Seg Acc label) and its distance to the nearest sharp edge
(an edge whose two faces meet at more than `sharp_angle_deg`, or a free/non-manifold
edge), which supervises the UA-DGCNN importance score.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from img2cadseq.cad.kernel import FACE_TYPES, Tessellation

PRIMITIVE_INDEX = {name: i for i, name in enumerate(FACE_TYPES)}


@dataclass
class SurfaceSample:
    """points (N, 3) float32, normals (N, 3) float32 unit, face_id (N,) int32,
    primitive (N,) int8 index into FACE_TYPES, sharp_distance (N,) float32."""
    points: np.ndarray
    normals: np.ndarray
    face_id: np.ndarray
    primitive: np.ndarray
    sharp_distance: np.ndarray


def triangle_areas(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


def sample_surface(tess: Tessellation, n: int, rng: np.random.Generator,
                   sharp_angle_deg: float = 30.0) -> SurfaceSample:
    """n points uniformly over the mesh area (triangles drawn by area, uniform inside)."""
    areas = triangle_areas(tess.vertices, tess.triangles)
    total = areas.sum()
    if not len(areas) or not total > 0:
        raise ValueError("the solid has no surface to sample")
    tri = rng.choice(len(areas), size=n, p=areas / total)
    r1, r2 = np.sqrt(rng.random(n)), rng.random(n)
    w = np.stack([1.0 - r1, r1 * (1.0 - r2), r1 * r2], axis=1)  # uniform barycentric weights
    corners = tess.triangles[tri]
    points = np.einsum("nk,nkd->nd", w, tess.vertices[corners])
    normals = _unit(np.einsum("nk,nkd->nd", w, tess.normals[corners]), fallback=_facet_normals(tess, tri))
    face_id = tess.face_id[tri]
    return SurfaceSample(points.astype(np.float32), normals.astype(np.float32), face_id.astype(np.int32),
                         face_primitives(tess)[face_id], sharp_edge_distance(points, sharp_edges(tess, sharp_angle_deg)))


def face_primitives(tess: Tessellation) -> np.ndarray:
    """(F,) int8: the primitive type index of each BRep face."""
    return np.array([PRIMITIVE_INDEX[t] for t in tess.face_types], dtype=np.int8)


def _facet_normals(tess: Tessellation, tri: np.ndarray) -> np.ndarray:
    a, b, c = (tess.vertices[tess.triangles[tri, k]] for k in range(3))
    return _unit(np.cross(b - a, c - a))


def _unit(v: np.ndarray, fallback: np.ndarray | None = None) -> np.ndarray:
    norm = np.linalg.norm(v, axis=1, keepdims=True)
    if fallback is None:
        return v / np.where(norm > 0, norm, 1.0)
    return np.where(norm > 1e-12, v / np.where(norm > 0, norm, 1.0), fallback)


def _merged_vertex_ids(vertices: np.ndarray) -> np.ndarray:
    """One id per distinct position: faces are meshed separately but share the edge
    discretisation, so coincident vertices across a BRep edge are the same point."""
    extent = float(np.ptp(vertices, axis=0).max()) if len(vertices) else 1.0
    keys = np.round(vertices / (extent * 1e-9 + 1e-300)).astype(np.int64)
    return np.unique(keys, axis=0, return_inverse=True)[1].reshape(-1)


def sharp_edges(tess: Tessellation, sharp_angle_deg: float = 30.0) -> np.ndarray:
    """Mesh segments (S, 2, 3) along sharp BRep edges.

    A mesh edge between two faces is sharp when the exact normals of the two faces at
    either endpoint differ by more than the angle; an edge with one triangle (a free
    edge) or more than two (non-manifold) counts as sharp too. Edges inside one face
    (and tangent joins, such as a cylinder's seam) are not.
    """
    tris = tess.triangles
    if not len(tris):
        return np.zeros((0, 2, 3))
    merged = _merged_vertex_ids(tess.vertices)
    local = np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]])  # (3T, 2) vertex indices
    tri_of = np.tile(np.arange(len(tris)), 3)
    a, b = merged[local[:, 0]], merged[local[:, 1]]
    swap = a > b
    local[swap] = local[swap][:, ::-1]  # orient every copy of an edge the same way
    key = np.minimum(a, b) * (merged.max() + 1) + np.maximum(a, b)
    order = np.argsort(key, kind="stable")
    key, local, tri_of = key[order], local[order], tri_of[order]
    starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    counts = np.diff(np.r_[starts, len(key)])
    face = tess.face_id[tri_of]
    sharp = counts != 2
    two = starts[counts == 2]
    across = face[two] != face[two + 1]
    cos_limit = np.cos(np.radians(sharp_angle_deg))
    n = tess.normals
    cos_p = np.einsum("ij,ij->i", n[local[two, 0]], n[local[two + 1, 0]])
    cos_q = np.einsum("ij,ij->i", n[local[two, 1]], n[local[two + 1, 1]])
    sharp[counts == 2] = across & (np.minimum(cos_p, cos_q) < cos_limit)
    edges = local[starts[sharp]]
    return tess.vertices[edges]


def sharp_edge_distance(points: np.ndarray, segments: np.ndarray, spacing: float = 0.01,
                        candidates: int = 4) -> np.ndarray:
    """Distance (N,) float32 from each point to the nearest segment; inf when there are none.

    Segments are indexed by sample points at most `spacing` apart along them (in the
    points' units: normalised, where a part is 1.5 across); the exact point-segment distance is then taken over the
    segments of the `candidates` nearest samples, which is exact unless the nearest
    segment has no sample among them (then off by at most spacing / 2).
    """
    if not len(segments):
        return np.full(len(points), np.inf, dtype=np.float32)
    p0, p1 = segments[:, 0], segments[:, 1]
    length = np.linalg.norm(p1 - p0, axis=1)
    per = np.maximum(1, np.ceil(length / spacing).astype(np.int64)) + 1
    seg = np.repeat(np.arange(len(segments)), per)
    first = np.repeat(np.cumsum(per) - per, per)
    t = (np.arange(len(seg)) - first) / (per[seg] - 1)
    samples = p0[seg] + t[:, None] * (p1 - p0)[seg]
    k = min(candidates, len(samples))
    _, idx = cKDTree(samples).query(points, k=k)
    idx = idx.reshape(len(points), k)
    cand = seg[idx]  # (N, k) segment ids
    a, d = p0[cand], (p1 - p0)[cand]
    rel = points[:, None, :] - a
    denom = np.einsum("nkd,nkd->nk", d, d)
    s = np.clip(np.einsum("nkd,nkd->nk", rel, d) / np.where(denom > 0, denom, 1.0), 0.0, 1.0)
    dist = np.linalg.norm(rel - s[..., None] * d, axis=2).min(axis=1)
    return dist.astype(np.float32)


def point_mesh_distance(points: np.ndarray, vertices: np.ndarray, triangles: np.ndarray,
                        chunk: int = 2_000_000) -> np.ndarray:
    """Exact distance (N,) from each point to the mesh (brute force over all triangles,
    in chunks of about `chunk` point-triangle pairs: meant for checks, not hot loops)."""
    tri = vertices[triangles]
    best = np.full(len(points), np.inf)
    step = max(1, chunk // max(len(points), 1))
    for lo in range(0, len(tri), step):
        t = tri[lo:lo + step]
        p = np.repeat(points, len(t), axis=0)
        d = _point_triangle_distance(p, np.tile(t, (len(points), 1, 1))).reshape(len(points), len(t))
        best = np.minimum(best, d.min(axis=1))
    return best


def _point_triangle_distance(p: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Exact distance (N,) from points (N, 3) to triangles (N, 3, 3), one to one."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    n = _unit(np.cross(b - a, c - a))
    plane = np.einsum("nd,nd->n", p - a, n)
    foot = p - plane[:, None] * n
    inside = np.ones(len(p), dtype=bool)
    for u, v in ((a, b), (b, c), (c, a)):
        inside &= np.einsum("nd,nd->n", np.cross(v - u, foot - u), n) >= 0
    edge = np.full(len(p), np.inf)
    for u, v in ((a, b), (b, c), (c, a)):
        d = v - u
        s = np.clip(np.einsum("nd,nd->n", p - u, d) / np.maximum(np.einsum("nd,nd->n", d, d), 1e-300), 0, 1)
        edge = np.minimum(edge, np.linalg.norm(p - u - s[:, None] * d, axis=1))
    return np.where(inside, np.abs(plane), edge)
