"""Candidates and what is done to one: compiled and measured against the cloud
(`evaluate_candidate`), snapped (`snap_candidate`), fitted (`fit_candidate`), ranked
(`ranking_key`, `rank`); and the `Reconstruction` that holds a ranked list. The chain
that runs these over k sampled programs, in isolated children, is `pipeline.chain`."""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field, replace

import numpy as np

from img2cadseq.cad.errors import CADError
from img2cadseq.cad.fit import FitSettings, fit_program
from img2cadseq.cad.snap import DEFAULT_TOLERANCE as SNAP_TOLERANCE
from img2cadseq.cad.snap import part_size, relations, snap_program
from img2cadseq.geometry.distance import chamfer_distance
from img2cadseq.pipeline.picture import (PictureView, PictureWeights, combined_score, measure_picture, picture_summary,
                                         picture_terms)
from img2cadseq.reasons import compose, plain_reason

log = logging.getLogger(__name__)

# a candidate's compile (and its Chamfer points) past this is a Timeout: far above any
# valid program's compile time (docs/reliability.md), so 20 s is only ever a hang
COMPILE_TIMEOUT_S = 20.0


# what a candidate that does not compile to a valid solid raises (OCC, the kernel's checks)
_FAILURES = (CADError, ValueError, RuntimeError)


# a snapped program is kept only if its Chamfer to the target is at most this times the
# unsnapped one's: snapping is meant to make exact what is nearly so, not to move the part
SNAP_CHAMFER_GUARD = 1.02


def ranking_points(shape, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) points uniformly over a solid's surface (`kernel.surface_samples`: a coarse
    mesh is enough to rank)."""
    from img2cadseq.cad import kernel  # OCC: loaded only where it is needed
    return kernel.surface_samples(shape, n, rng)


@dataclass(frozen=True)
class SnapSettings:
    """How the candidates are snapped (`snap_candidate`). The part's real size, for
    rounding radii, extents and offsets to whole millimetres: `size_mm` (its longest side,
    as --size-mm) or else `mm_per_unit` (a point file: 1 / its normalisation scale); with
    neither (an image without --size-mm) nothing is rounded."""
    tolerance: float = SNAP_TOLERANCE      # times the part's bounding-box diagonal
    mm_per_unit: float | None = None
    size_mm: float | None = None

    def part_mm(self, program) -> float | None:
        """The program's longest side in mm, or None when the scale is unknown."""
        if self.size_mm:
            return float(self.size_mm)
        if self.mm_per_unit:
            return part_size(program)[1] * float(self.mm_per_unit)
        return None


def ranking_key(valid: bool, score: float | None, sample: int) -> tuple:
    """How candidates rank, here and in the server: valid first, then by score (the Chamfer,
    with the picture's terms for an image: `picture.combined_score`; a candidate without
    one last), then in sampling order."""
    return (not valid, score if score is not None else float("inf"), sample)


@dataclass
class Candidate:
    rank: int                              # after ranking (0 = best)
    sample: int                            # order in which it was sampled
    tokens: list[int]
    valid: bool
    reason: str = ""
    chamfer: float | None = None          # to the condition cloud, normalised frame
    faces: int = 0
    program: object = None                 # CADProgram (normalised frame) when it decoded
    shape: object = None                   # TopoDS_Shape when valid and compiled here (see solid())
    snap: dict | None = None               # what snapping did (`snap_candidate`); None: not snapped
    fit: dict | None = None                # what fitting did (`fit_candidate`); None: not fitted
    picture: dict | None = None            # how it matches the input picture (`picture.measure_picture`); None: no picture
    score: float | None = None             # what it is ranked by (`picture.combined_score`); None: its Chamfer
    retrieved: str = ""                    # a retrieved training part's id (`chain.add_retrieved`); "": generated

    @property
    def ranking_score(self) -> float | None:
        return self.score if self.score is not None else self.chamfer

    def solid(self):
        """The valid candidate's TopoDS_Shape; one checked in a child process under the time
        limit is compiled again here on first use (it finished there, and compiling is
        deterministic)."""
        if self.shape is None and self.valid:
            from img2cadseq.cad import kernel  # OCC: loaded only where it is needed
            self.shape = kernel.compile_valid(self.program)[0]
        return self.shape

    def summary(self) -> dict:
        return {"rank": self.rank, "sample": self.sample, "valid": self.valid, "reason": self.reason, "chamfer": self.chamfer,
                "faces": self.faces, "tokens": self.tokens, **({"retrieved": self.retrieved} if self.retrieved else {}),
                **({"snap": self.snap} if self.snap is not None else {}),
                **({"fit": self.fit} if self.fit is not None else {}),
                **({"picture": picture_summary(self.picture), "score": self.score} if self.picture is not None else {})}


def score_picture(cand: Candidate, views: list[PictureView] | None, weights: PictureWeights) -> Candidate:
    """A valid candidate measured against the input's picture views (`picture.measure_picture`)
    and its ranking score set (`picture.combined_score`); unchanged without views, or when
    neither the ranking nor the fit uses the picture (then only the best is measured, by
    `outputs.write_result`)."""
    if cand.valid and views and weights.measured:
        try:
            cand.picture = measure_picture(cand.solid(), views)
        except _FAILURES as e:  # the candidate stays valid, ranked by its Chamfer alone
            cand.picture = None
            log.warning("candidate %d: not measured against the picture: %s: %s", cand.sample, type(e).__name__, e)
        cand.score = combined_score(cand.chamfer, cand.picture, weights)
    return cand


def evaluate_candidate(index: int, seq: list[int], program, target: np.ndarray | None, seed: int,
                       rank_points: int = 2048, snap: SnapSettings | None = None) -> Candidate:
    """One decoded candidate compiled and, with a target cloud (N, 3), its Chamfer distance
    to it (surface points drawn from a stream of its own: `seed` and its sampling index);
    program is a CADProgram or the Exception that stood in its way. With `snap`, the
    candidate is snapped after it is measured (`snap_candidate`). An invalid one's reason
    is in plain words (`reasons.plain_reason`)."""
    if isinstance(program, Exception):
        return Candidate(0, index, seq, False, plain_reason(program, f"candidate {index}"))
    cand = Candidate(0, index, seq, False, program=program)
    try:
        cand.shape, cand.faces, cand.chamfer = _measure(program, target, seed, index, rank_points)
        cand.valid = True
    except _FAILURES as e:
        cand.reason = plain_reason(e, f"candidate {index}")
    return snap_candidate(cand, target, seed, rank_points, snap) if snap is not None else cand


def _measure(program, target: np.ndarray | None, seed: int, index: int, rank_points: int) -> tuple:
    """(shape, faces, Chamfer to target or None) of a program; raises one of _FAILURES when
    it does not compile to a valid solid (or has no surface). The surface points come from
    the candidate's own stream, so a program and its snapped version are measured alike."""
    from img2cadseq.cad import kernel  # OCC: loaded only where it is needed
    shape, info = kernel.compile_valid(program)
    if target is None:
        return shape, info.faces, None
    pts = ranking_points(shape, rank_points, np.random.default_rng([seed, index]))
    return shape, info.faces, float(chamfer_distance(pts, target, squared=False))


def snap_candidate(cand: Candidate, target: np.ndarray | None, seed: int, rank_points: int,
                   settings: SnapSettings) -> Candidate:
    """The candidate snapped (`cad.snap.snap_program`, validated in this process) when the
    snapped solid is valid and, with a target, its Chamfer is at most SNAP_CHAMFER_GUARD
    times the unsnapped one's (an invalid candidate made valid is always kept); else the
    candidate as it was. Either way `cand.snap` says what happened: applied, the number of
    snaps and their relations, the Chamfer before and after, and why it was reverted."""
    summary = {"applied": False, "snaps": 0, "relations": [], "chamfer_before": cand.chamfer, "chamfer_after": None,
               "reverted": None}
    cand.snap = summary
    try:
        snapped, report = snap_program(cand.program, tolerance=settings.tolerance,
                                       size_mm=settings.part_mm(cand.program), validate=True, compile_timeout_s=None)
    except _FAILURES + (ArithmeticError,) as e:  # a degenerate program the snapper cannot read
        summary["reverted"] = plain_reason(e, "the snapper could not read the program; kept as decoded")
        return cand
    summary["snaps"] = len(report["snaps"])
    summary["relations"] = [_short_record(r) for r in report["snaps"]]
    if report["dropped"]:
        summary["dropped"] = {g: reason[:200] for g, reason in report["dropped"].items()}
    if not report["changed"]:
        return cand
    try:
        shape, faces, chamfer = _measure(snapped, target, seed, cand.sample, rank_points)
    except _FAILURES as e:
        summary["reverted"] = plain_reason(e, "the snapped part is not valid; kept as decoded")
        return cand
    summary["chamfer_after"] = chamfer
    summary["reverted"] = _guard(cand, chamfer)
    if summary["reverted"] is None:
        summary["applied"] = True
        cand.program, cand.shape, cand.faces, cand.chamfer, cand.valid, cand.reason = \
            snapped, shape, faces, chamfer, True, ""
    return cand


def _guard(cand: Candidate, chamfer_after: float | None) -> str | None:
    """Why a valid snapped version must not replace the candidate (None: it may)."""
    if not cand.valid or chamfer_after is None or cand.chamfer is None:
        return None
    if chamfer_after > SNAP_CHAMFER_GUARD * cand.chamfer:
        change = 100.0 * (chamfer_after / cand.chamfer - 1.0) if cand.chamfer > 0 else float("inf")
        return f"chamfer +{change:.1f}%"
    return None


def _short_record(record: dict) -> dict:
    """A snap record of the report with its lists cut to 4 items and its values to 6
    significant digits: group, relation, entities, before, after."""
    def short(v):
        if isinstance(v, (list, tuple)):
            return [short(x) for x in v[:4]]
        return float(f"{v:.6g}") if isinstance(v, float) else v
    return {"group": record.get("group"), "relation": record.get("relation"),
            "entities": short(record.get("entities")), "before": short(record.get("before")),
            "after": short(record.get("after"))}


def fit_candidate(cand: Candidate, target: np.ndarray, seed: int, rank_points: int, settings: FitSettings,
                  snap: SnapSettings | None = None, picture: list[PictureView] | None = None,
                  weights: PictureWeights = PictureWeights()) -> Candidate:
    """The valid candidate fitted to the target (`cad.fit.fit_program`), then snapped again
    when snapping is on (re-imposing the relations the shared variables do not hold
    exactly), measured as the ranking measures, and kept only when its solid is valid,
    every relation the candidate held still holds, and its Chamfer is lower; else the
    candidate as it was. When the scale is known, the snapped fit is also rounded to the
    design grid (`cad.design_grid.design_grid`), and the rounded one is kept when it is valid,
    holds the relations and its Chamfer is no worse than the unrounded one's. Either way
    `cand.fit` says what happened: applied, the Chamfer before and after, the fit's own
    record (variables, their values before and after, rounds, seconds), the rounding, and
    why it was reverted.

    For an image measured against its picture (`score_picture`), the fit also pulls the
    part's silhouette onto the picture's mask at the camera found (`picture.picture_terms`,
    with weights.fit > 0), and the fitted candidate is measured against the picture
    again and kept only when its ranking score (`picture.combined_score`) is lower."""
    t0 = time.perf_counter()
    summary = {"applied": False, "chamfer_before": cand.chamfer, "chamfer_after": None, "reverted": None}
    cand.fit = summary
    scored = cand.picture is not None and bool(picture) and weights.measured
    try:
        terms = picture_terms(cand.picture, picture, weights.fit, weights.cloud_camera) if scored else ()
        if terms:
            summary["picture_terms"] = len(terms)
        result = fit_program(cand.program, target, replace(settings, seed=int(seed) * 1000 + cand.sample),
                             shape=cand.shape, pictures=terms)
        summary["fit"] = result.summary()
        measured, reason, held = None, None, relations(cand.program)
        for label, program in _resnapped(result.program, snap, summary):
            try:
                lost = _lost_relations(held, program)
                if lost:
                    reason = reason or compose("relations lost", f"the fitted part loses {lost}; kept as it was")
                    if label == "rounded":
                        summary["rounding"]["kept"], summary["rounding"]["why_not"] = False, reason
                    continue
                shape, faces, chamfer = _measure(program, target, seed, cand.sample, rank_points)
            except _FAILURES + (ArithmeticError,) as e:
                reason = reason or plain_reason(e, "the fitted part; kept as it was")
                if label == "rounded":
                    summary["rounding"]["kept"], summary["rounding"]["why_not"] = False, reason
                continue
            if label == "rounded":
                summary["rounding"].update(chamfer=chamfer, kept=measured is None or chamfer <= measured[3])
                if not summary["rounding"]["kept"]:
                    summary["rounding"]["why_not"] = "worse"
                    continue
            measured = (program, shape, faces, chamfer)
        if measured is None:
            summary["reverted"] = reason or compose("not fitted", "no fitted version could be measured")
            return cand
    finally:
        summary["seconds"] = round(time.perf_counter() - t0, 3)
    program, shape, faces, chamfer = measured
    summary["chamfer_after"] = chamfer
    try:
        fitted_picture = measure_picture(shape, picture) if scored else None
    except _FAILURES as e:
        summary["reverted"] = plain_reason(e, "measuring the fitted part against the picture; kept as it was")
        return cand
    score = combined_score(chamfer, fitted_picture, weights) if scored else chamfer
    if scored:
        summary["score_before"], summary["score_after"] = cand.ranking_score, score
    before = cand.ranking_score if scored else cand.chamfer
    if before is not None and not score < before:
        summary["reverted"] = "no better"
        return cand
    summary["applied"] = True
    cand.program, cand.shape, cand.faces, cand.chamfer = program, shape, faces, chamfer
    if scored:
        cand.picture, cand.score = fitted_picture, score
    return cand


def _resnapped(fitted, snap: SnapSettings | None, summary: dict):
    """The fitted program's versions to measure, in order: ("fitted", snapped again without
    rounding, or as fitted without snapping), then ("rounded", to the design grid) when
    the scale is known and rounding moves something. Records the snaps in summary."""
    if snap is None:
        yield "fitted", fitted
        return
    size_mm = snap.part_mm(fitted)
    plain, report = snap_program(fitted, tolerance=snap.tolerance, size_mm=size_mm, validate=True,
                                 compile_timeout_s=None, round_values=False)
    summary["resnapped"] = len(report["snaps"])
    yield "fitted", plain
    if size_mm:
        rounded, report = snap_program(plain, tolerance=snap.tolerance, size_mm=size_mm, validate=True,
                                       compile_timeout_s=None)
        moved = [r for r in report["snaps"] if r["relation"].startswith("round")]
        summary["rounding"] = {"units": report.get("units"), "values": len(moved), "kept": False}
        if moved:
            yield "rounded", rounded


def _lost_relations(held: dict, after) -> str:
    """"" when `after` holds every relation of `held` (`snap.relations` of the candidate),
    else which kinds it lost."""
    now = relations(after)
    return ", ".join(f"{k} {len(held[k] - now[k])}" for k in held if held[k] - now[k])


def rank(cands: list[Candidate]) -> list[Candidate]:
    """Valid first, then by score (the Chamfer, with the picture's terms when measured), then in
    sampling order (`ranking_key`); sets each rank."""
    cands = sorted(cands, key=lambda c: ranking_key(c.valid, c.ranking_score, c.sample))
    for r, c in enumerate(cands):
        c.rank = r
    return cands


def rank_by_picture(cands: list[Candidate], weights: PictureWeights) -> list[Candidate]:
    """Copies of the candidates with their scores taken again at these weights
    (`picture.combined_score`) and ranked: the same candidates ranked another way."""
    out = [replace(c, score=combined_score(c.chamfer, c.picture, weights)) for c in cands]
    return rank(out)


@dataclass
class Reconstruction:
    """What the chain gives for one input (`pipeline.chain`)."""
    candidates: list[Candidate]             # ranked: valid first, then by score
    coarse_points: np.ndarray               # (N, 3) the predicted (or given, normalised) cloud
    refined_points: np.ndarray              # (M, 3) after the importance resampling
    scores: np.ndarray                      # (N,) importance of each coarse point
    input_kind: str                         # "image" | "points"
    scale: float = 1.0                      # normalised = scale * input + translate (points)
    translate: np.ndarray = field(default_factory=lambda: np.zeros(3))
    framing: list[dict] = field(default_factory=list)  # images: how each was framed (`Framing.to_dict`)
    notes: dict = field(default_factory=dict)          # more facts for the report (a scan's cleaning)
    picture: list[PictureView] | None = None           # images: the views the best is measured against

    @property
    def candidates_in_order(self) -> list[Candidate]:
        return sorted(self.candidates, key=lambda c: c.sample)

    @property
    def best(self) -> Candidate | None:
        return self.candidates[0] if self.candidates and self.candidates[0].valid else None
