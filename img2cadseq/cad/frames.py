"""Sketch-plane frames: a canonical frame per normal, and re-expressing an extrude in
another in-plane frame (the solid is unchanged)."""
from __future__ import annotations

import numpy as np

from img2cadseq.cad import geometry2d as g2
from img2cadseq.cad.program import Extrude, Loop, SketchPlane


def frame_from_hint(normal, x_hint) -> tuple[np.ndarray, np.ndarray]:
    """The right-handed in-plane (x, y) for a normal: x is `x_hint` made perpendicular to
    the normal and unit, y = n x x."""
    n = np.asarray(normal, dtype=float)
    n = n / np.linalg.norm(n)
    hint = np.asarray(x_hint, dtype=float)
    x = hint - np.dot(hint, n) * n
    x /= np.linalg.norm(x)
    return x, np.cross(n, x)


def canonical_frame(normal) -> tuple[np.ndarray, np.ndarray]:
    """A deterministic right-handed (x, y) for a normal: x from the world axis least
    aligned with it (lowest index on ties), y = n x x."""
    n = np.asarray(normal, dtype=float)
    n = n / np.linalg.norm(n)
    a = np.zeros(3)
    a[int(np.argmin(np.abs(n) + np.arange(3) * 1e-12))] = 1.0
    return frame_from_hint(n, a)


def block_in_frame(ext: Extrude, x_axis=None) -> tuple[SketchPlane, list[Loop], float]:
    """The extrude as (plane, loops, depth) in a right-handed frame with the given in-plane
    x axis (the canonical one when None), the origin moved to the start of the swept
    interval so that the extrude becomes one-sided with depth > 0."""
    n = np.asarray(ext.plane.normal, dtype=float)
    n = n / np.linalg.norm(n)
    cx, cy = canonical_frame(n) if x_axis is None else frame_from_hint(n, x_axis)
    lo, hi = ext.extent.interval()
    origin = np.asarray(ext.plane.origin, dtype=float) + lo * n
    X, Y = np.asarray(ext.plane.x_axis), np.asarray(ext.plane.y_axis)
    # local (u, v) -> world o + uX + vY -> new local (u', v'); the origin shift is along n.
    m = (float(X @ cx), float(Y @ cx), float(X @ cy), float(Y @ cy))
    loops = [g2.transform_loop(lp, m, (0.0, 0.0)) for lp in ext.loops]
    plane = SketchPlane(tuple(origin.tolist()), tuple(cx.tolist()), tuple(cy.tolist()), tuple(n.tolist()))
    return plane, loops, hi - lo
