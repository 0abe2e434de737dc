"""Residual codebooks for the continuous part of a level's rows.

A level's VQ-VAE gives each row one code (the paper's token); its decoder turns the codes
back into the rows' standardised continuous values ŷ, to within what one code of a few
hundred can say about a row of several continuous numbers. `ResidualCodebooks` quantise
what is left, e = y - ŷ (or, with base "values", the values y themselves), in the same
standardised parameter space, one stage after the other (residual vector
quantisation): stage 1 picks the nearest of its K vectors to e,
stage 2 the nearest to what stage 1 left, and so on. A row's tokens are then its VQ-VAE
code followed by R residual codes, coarse to fine; any prefix decodes to a coarser row.

The codebooks are k-means centroids of the training rows' residuals (stage r fitted on
what stages < r left), so they are fitted once after the VQ-VAE has trained, in seconds,
and they quantise a low-dimensional vector rather than memorising training rows. Angle
columns are residuals on the circle: wrapped to half their period in standardised units.
"""
from __future__ import annotations

import numpy as np


def with_classes(values: np.ndarray, classes: np.ndarray, n_classes: int) -> np.ndarray:
    """Rows of standardised values (M, n_cont) and classes (M,) -> (M, n_cont + n_classes):
    the values, then the class one-hot x CLASS_SCALE (the values as they are for 0 classes)."""
    if not n_classes:
        return values
    return np.concatenate([values, CLASS_SCALE * np.eye(n_classes)[np.asarray(classes, np.int64)]], 1)


def _wrap(x: np.ndarray, periods: np.ndarray) -> np.ndarray:
    """Columns with a period p > 0 wrapped to [-p/2, p/2); the others as they are."""
    p = np.where(periods > 0, periods, 1.0)
    wrapped = x - p * np.floor(x / p + 0.5)
    return np.where(periods > 0, wrapped, x)


def _nearest(x: np.ndarray, centres: np.ndarray, chunk: int = 8192) -> np.ndarray:
    """(M, D) rows -> (M,) index of the nearest of (K, D) centres (squared Euclidean)."""
    c2 = (centres ** 2).sum(1)
    out = np.empty(len(x), np.int64)
    for a in range(0, len(x), chunk):
        xa = x[a:a + chunk]
        out[a:a + chunk] = (c2[None] - 2.0 * xa @ centres.T).argmin(1)
    return out


def kmeans(x: np.ndarray, k: int, rng: np.random.Generator, iters: int = 25) -> np.ndarray:
    """(min(k, M), D) centroids of (M, D) rows: k-means++ seeding, then Lloyd iterations;
    a cluster left empty is re-seeded on the row farthest from its centre."""
    x = np.asarray(x, np.float64)
    k = min(k, len(x))
    centres = np.empty((k, x.shape[1]))
    centres[0] = x[rng.integers(len(x))]
    d2 = ((x - centres[0]) ** 2).sum(1)
    for j in range(1, k):
        total = d2.sum()
        pick = rng.integers(len(x)) if total <= 0 else rng.choice(len(x), p=d2 / total)
        centres[j] = x[pick]
        d2 = np.minimum(d2, ((x - centres[j]) ** 2).sum(1))
    for _ in range(iters):
        assign = _nearest(x, centres)
        counts = np.bincount(assign, minlength=k)
        sums = np.zeros_like(centres)
        np.add.at(sums, assign, x)
        moved = sums / np.maximum(counts, 1)[:, None]
        empty = counts == 0
        if empty.any():
            far = ((x - centres[assign]) ** 2).sum(1).argsort()[::-1][:int(empty.sum())]
            moved[empty] = x[far]
        if np.allclose(moved, centres):
            break
        centres = moved
    return centres


BASES = ("decoder", "values")
# base "values": a level's class (EB's boolean operation, CC's curve type) is quantised
# with its values, as a one-hot this many standard deviations long, so a row's residual
# codes fix its class too (the decoder's class head misreads rare rows)
CLASS_SCALE = 4.0


class ResidualCodebooks:
    """R stages of (K, n_cont) codebooks over standardised residuals (module docstring).

    periods (n_cont,): each column's period in standardised units (0: not an angle).
    base: what the stages refine. "decoder": the VQ-VAE decoder's values ŷ (the stages
    quantise y - ŷ); "values": nothing (the stages quantise y itself, and the decoder's
    values are used only for a row whose residual codes are missing). A decoder that
    misreads rows unlike its training rows (a tilted plane, a real part's odd extent)
    leaves residuals no training residual resembled; quantising the values themselves
    does not depend on it.
    """

    def __init__(self, codebooks: list[np.ndarray], periods: np.ndarray, base: str = "decoder", classes: int = 0):
        if base not in BASES:
            raise ValueError(f"unknown residual base {base!r}; known: {', '.join(BASES)}")
        self.codebooks = [np.asarray(c, np.float64) for c in codebooks]
        self.periods = np.asarray(periods, np.float64)  # (n_cont + classes,): the class columns are 0
        self.base = base
        self.classes = classes  # base "values": the last `classes` columns are the class one-hot x CLASS_SCALE

    def vectors(self, values: np.ndarray, classes: np.ndarray) -> np.ndarray:
        """What the stages quantise for rows of standardised values (M, n_cont) and classes (M,)."""
        return with_classes(values, classes, self.classes)

    def split(self, vectors: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """Decoded vectors -> (values (M, n_cont), classes (M,) or None without class columns)."""
        if not self.classes:
            return vectors, None
        return vectors[:, :-self.classes], vectors[:, -self.classes:].argmax(1)

    def origin(self, decoded: np.ndarray) -> np.ndarray:
        """What the stages' sum is added to, given the decoder's vectors (M, D)."""
        return decoded if self.base == "decoder" else np.zeros((len(decoded), len(self.periods)))

    @property
    def stages(self) -> int:
        return len(self.codebooks)

    @property
    def size(self) -> int:
        """Codes per stage (the largest stage's; a stage fitted on fewer rows has fewer)."""
        return max((len(c) for c in self.codebooks), default=0)

    @classmethod
    def fit(cls, residuals: np.ndarray, periods: np.ndarray, stages: int, size: int, seed: int = 0,
            iters: int = 25, base: str = "decoder", classes: int = 0) -> "ResidualCodebooks":
        """Fit on (M, D) training residuals, y - origin(ŷ) (standardised), with `classes`
        class columns at the end (base "values", `vectors`)."""
        rng = np.random.default_rng(seed)
        r = _wrap(np.asarray(residuals, np.float64), np.asarray(periods, np.float64))
        books = []
        for _ in range(stages):
            if not len(r):
                break
            cb = kmeans(r, size, rng, iters)
            books.append(cb)
            r = _wrap(r - cb[_nearest(r, cb)], periods)
        return cls(books, periods, base, classes)

    def encode(self, residuals: np.ndarray) -> np.ndarray:
        """(M, n_cont) residuals -> (M, R) codes, greedily stage by stage."""
        r = _wrap(np.asarray(residuals, np.float64).reshape(len(residuals), -1), self.periods)
        codes = np.zeros((len(r), self.stages), np.int64)
        for s, cb in enumerate(self.codebooks):
            codes[:, s] = _nearest(r, cb)
            r = _wrap(r - cb[codes[:, s]], self.periods)
        return codes

    def decode(self, codes: np.ndarray) -> np.ndarray:
        """(M, R') codes, R' <= R (a code < 0 is a stage left out) -> (M, n_cont) the sum."""
        codes = np.asarray(codes, np.int64).reshape(len(codes), -1)
        out = np.zeros((len(codes), len(self.periods)))
        for s in range(min(codes.shape[1], self.stages)):
            cb = self.codebooks[s]
            c = codes[:, s]
            ok = (c >= 0) & (c < len(cb))
            out[ok] += cb[c[ok]]
        return out

    def state_dict(self) -> dict:
        return {"codebooks": [c.tolist() for c in self.codebooks], "periods": self.periods.tolist(), "base": self.base,
                "classes": self.classes}

    @classmethod
    def from_state_dict(cls, state: dict | None) -> "ResidualCodebooks | None":
        if not state:
            return None
        return cls([np.asarray(c, np.float64).reshape(len(c), -1) for c in state["codebooks"]], state["periods"],
                   state.get("base", "decoder"), int(state.get("classes", 0)))
