"""Candidates: sampling token sequences, decoding them to programs, compiling, snapping,
fitting and ranking them (each compile in an isolated child under a time limit)."""
from __future__ import annotations

import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from img2cadseq.cad.errors import CADError
from img2cadseq.cad.fit import FitSettings, fit_program
from img2cadseq.cad.snap import DEFAULT_TOLERANCE as SNAP_TOLERANCE
from img2cadseq.cad.snap import part_size, relations, snap_program
from img2cadseq.config import ConfigError
from img2cadseq.geometry.distance import chamfer_distance
from img2cadseq.isolated import failure_reason, process_worker
from img2cadseq.runs.stages import load_generator

# a candidate's compile (and its Chamfer points) past this is a Timeout: far above any
# valid program's compile time (docs/reliability.md), so 20 s is only ever a hang
COMPILE_TIMEOUT_S = 20.0


# what a candidate that does not compile to a valid solid raises (OCC, the kernel's checks)
_FAILURES = (CADError, ValueError, RuntimeError)


# a snapped program is kept only if its Chamfer to the target is at most this times the
# unsnapped one's: snapping is meant to make exact what is nearly so, not to move the part
SNAP_CHAMFER_GUARD = 1.02


def surface_points(shape, n: int, rng: np.random.Generator) -> np.ndarray:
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


def ranking_key(valid: bool, chamfer: float | None, sample: int) -> tuple:
    """How candidates rank, here and in the server: valid first, then by Chamfer (a
    candidate without one last), then in sampling order."""
    return (not valid, chamfer if chamfer is not None else float("inf"), sample)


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
                "faces": self.faces, "tokens": self.tokens, **({"snap": self.snap} if self.snap is not None else {}),
                **({"fit": self.fit} if self.fit is not None else {})}


class CandidateSampler:
    """A diffusion model and its tokenizer: k token sequences for one condition, decoded
    to programs, compiled, and ranked valid first, then by the Chamfer distance of each
    valid solid to `target` (a cloud in the normalised frame; without one, valid ones keep
    their sampling order). Used by the reconstructor, the evaluation baselines and, one
    step at a time (`sample_tokens`, `decode`, `evaluate`, `rank`), by the server.

    With `compile_timeout_s`, each candidate compiles in a child process of its own
    (`isolated.process_worker`) under that limit: one that OpenCascade never finishes is
    an invalid candidate with reason Timeout, and the child is replaced. None compiles
    in this process, with no limit. The limit covers the candidate's snapping too.

    With `snap`, every decoded program is snapped (`snap_candidate`, with
    `snap_tolerance`); the evaluation passes snap=False so that its figures stay
    comparable with those measured before snapping existed.

    With `fit` = K > 0 and a target, the K best valid candidates are then fitted to the
    target (`fit_candidate`, in the child under the time limit plus the fit's budget)
    and all are ranked again (`fit_ranked`).
    """

    def __init__(self, diffusion, tokenizer, steps: int | None = 50, truncation: float = 0.8,
                 guidance_scale: float = 1.0, rank_points: int = 2048,
                 compile_timeout_s: float | None = COMPILE_TIMEOUT_S, snap: bool = True,
                 snap_tolerance: float = SnapSettings.tolerance, fit: int = 0,
                 fit_settings: FitSettings = FitSettings()):
        self.diffusion, self.tokenizer = diffusion, tokenizer
        self.steps, self.truncation, self.guidance_scale = steps, truncation, guidance_scale
        self.rank_points, self.compile_timeout_s = rank_points, compile_timeout_s
        self.snap, self.snap_tolerance = snap, snap_tolerance
        self.fit, self.fit_settings = fit, fit_settings

    def snap_settings(self, mm_per_unit: float | None = None, size_mm: float | None = None) -> SnapSettings | None:
        """The candidates' `SnapSettings` for a part of that scale; None when snapping is off."""
        return SnapSettings(self.snap_tolerance, mm_per_unit, size_mm) if self.snap else None

    @classmethod
    def load(cls, run: str | Path, device: torch.device, **options) -> tuple["CandidateSampler", dict]:
        """From the run's diffusion export and codebooks; also returns the export's metadata."""
        diffusion, tokenizer, meta = load_generator(run, device)
        return cls(diffusion, tokenizer, **options), meta

    @torch.no_grad()
    def sample_tokens(self, cond: torch.Tensor | None, k: int, generator, steps: int | None = None) -> np.ndarray:
        """(k, L) int tokens. cond: (1, D) (repeated for the k samples), (k, D), or None
        for the null condition. generator: one torch.Generator, or [(generator, rows), ...]
        giving each group of rows its own stream (several requests in one call)."""
        if k < 1:
            raise ConfigError("--candidates must be at least 1")
        if cond is not None and cond.shape[0] == 1:
            cond = cond.expand(k, -1)
        return self.diffusion.sample(k, cond=cond, steps=steps or self.steps, truncation=self.truncation,
                                     guidance_scale=self.guidance_scale, generator=generator).cpu().numpy()

    def decode(self, tokens: np.ndarray) -> list:
        """(k, L) tokens -> k programs (CADProgram, or the Exception that stood in the way)."""
        return self.tokenizer.decode(tokens, name_prefix="candidate")

    def evaluate(self, index: int, seq: list[int], program, target: np.ndarray | None, seed: int,
                 mm_per_unit: float | None = None, size_mm: float | None = None) -> Candidate:
        """Compile one decoded candidate and, with a target cloud, its Chamfer distance to it
        (surface points drawn from a stream of its own: `seed` and its sampling index);
        snapped first when snapping is on (mm_per_unit, size_mm: see `SnapSettings`)."""
        snap = self.snap_settings(mm_per_unit, size_mm)
        if self.compile_timeout_s is None or isinstance(program, Exception):
            return evaluate_candidate(index, seq, program, target, seed, self.rank_points, snap)
        summary = None
        try:
            valid, reason, chamfer, faces, program, summary = process_worker().call(
                "img2cadseq.pipeline.candidates:_evaluate_in_child", index, program, target, seed, self.rank_points, snap,
                timeout=self.compile_timeout_s)
        except Exception as e:  # Timeout, a crashed child, or what the function raised
            valid, reason, chamfer, faces = False, failure_reason(e), None, 0
        return Candidate(0, index, seq, valid, reason, chamfer, faces, program, snap=summary)

    @staticmethod
    def rank(cands: list[Candidate]) -> list[Candidate]:
        """Valid first, then by Chamfer, then in sampling order; sets each rank."""
        cands = sorted(cands, key=lambda c: ranking_key(c.valid, c.chamfer, c.sample))
        for r, c in enumerate(cands):
            c.rank = r
        return cands

    @torch.no_grad()
    def candidates(self, cond: torch.Tensor | None, k: int, generator: torch.Generator, seed: int,
                   target: np.ndarray | None = None, mm_per_unit: float | None = None,
                   size_mm: float | None = None) -> list[Candidate]:
        """cond: (1, D) (repeated for the k samples) or None for the null condition."""
        tokens = self.sample_tokens(cond, k, generator)
        programs = self.decode(tokens)
        ranked = self.rank([self.evaluate(i, seq, prog, target, seed, mm_per_unit, size_mm)
                            for i, (seq, prog) in enumerate(zip(tokens.tolist(), programs))])
        return self.fit_ranked(ranked, target, seed, mm_per_unit, size_mm)

    def fit_ranked(self, ranked: list[Candidate], target: np.ndarray | None, seed: int,
                   mm_per_unit: float | None = None, size_mm: float | None = None,
                   k: int | None = None) -> list[Candidate]:
        """The first k (default `self.fit`) valid candidates of a ranked list fitted to the
        target, and the list ranked again; unchanged without a target or with k = 0."""
        k = self.fit if k is None else k
        if not k or target is None:
            return ranked
        snap = self.snap_settings(mm_per_unit, size_mm)
        for cand in [c for c in ranked if c.valid][:k]:
            self.fit_one(cand, target, seed, snap)
        return self.rank(ranked)

    def fit_one(self, cand: Candidate, target: np.ndarray, seed: int, snap: SnapSettings | None,
                settings: FitSettings | None = None) -> Candidate:
        """`fit_candidate` in the isolated child under the time limit (plus the fit's own
        budget), or here without a limit; a timeout or crash leaves the candidate as it was."""
        settings = settings or self.fit_settings
        if self.compile_timeout_s is None:
            return fit_candidate(cand, target, seed, self.rank_points, settings, snap)
        try:
            program, chamfer, faces, summary = process_worker().call(
                "img2cadseq.pipeline.candidates:_fit_in_child", cand.sample, cand.program, cand.chamfer, target, seed,
                self.rank_points, settings, snap, timeout=self.compile_timeout_s + settings.time_budget_s)
        except Exception as e:  # Timeout, a crashed child
            cand.fit = {"applied": False, "chamfer_before": cand.chamfer, "chamfer_after": None,
                        "reverted": failure_reason(e)[:300]}
            return cand
        cand.fit = summary
        if summary["applied"]:
            cand.program, cand.chamfer, cand.faces, cand.shape = program, chamfer, faces, None
        return cand


def evaluate_candidate(index: int, seq: list[int], program, target: np.ndarray | None, seed: int,
                       rank_points: int = 2048, snap: SnapSettings | None = None) -> Candidate:
    """See `CandidateSampler.evaluate`; program is a CADProgram or an Exception. With
    `snap`, the candidate is snapped after it is measured (`snap_candidate`)."""
    if isinstance(program, Exception):
        return Candidate(0, index, seq, False, f"{type(program).__name__}: {program}")
    cand = Candidate(0, index, seq, False, program=program)
    try:
        cand.shape, cand.faces, cand.chamfer = _measure(program, target, seed, index, rank_points)
        cand.valid = True
    except _FAILURES as e:
        cand.reason = f"{type(e).__name__}: {e}"
    return snap_candidate(cand, target, seed, rank_points, snap) if snap is not None else cand


def _measure(program, target: np.ndarray | None, seed: int, index: int, rank_points: int) -> tuple:
    """(shape, faces, Chamfer to target or None) of a program; raises one of _FAILURES when
    it does not compile to a valid solid (or has no surface). The surface points come from
    the candidate's own stream, so a program and its snapped version are measured alike."""
    from img2cadseq.cad import kernel  # OCC: loaded only where it is needed
    shape, info = kernel.compile_valid(program)
    if target is None:
        return shape, info.faces, None
    pts = surface_points(shape, rank_points, np.random.default_rng([seed, index]))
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
        summary["reverted"] = f"snap failed: {type(e).__name__}: {e}"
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
        summary["reverted"] = f"invalid: {type(e).__name__}: {e}"[:300]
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
                  snap: SnapSettings | None = None) -> Candidate:
    """The valid candidate fitted to the target (`cad.fit.fit_program`), then snapped again
    when snapping is on (re-imposing the relations the shared variables do not hold
    exactly), measured as the ranking measures, and kept only when its solid is valid,
    every relation the candidate held still holds, and its Chamfer is lower; else the
    candidate as it was. When the scale is known, the snapped fit is also rounded to the
    design grid (`cad.snap.design_grid`), and the rounded one is kept when it is valid,
    holds the relations and its Chamfer is no worse than the unrounded one's. Either way
    `cand.fit` says what happened: applied, the Chamfer before and after, the fit's own
    record (variables, their values before and after, rounds, seconds), the rounding, and
    why it was reverted."""
    t0 = time.perf_counter()
    summary = {"applied": False, "chamfer_before": cand.chamfer, "chamfer_after": None, "reverted": None}
    cand.fit = summary
    try:
        result = fit_program(cand.program, target, replace(settings, seed=int(seed) * 1000 + cand.sample),
                             shape=cand.shape)
        summary["fit"] = result.summary()
        measured, reason, held = None, None, relations(cand.program)
        for label, program in _resnapped(result.program, snap, summary):
            try:
                lost = _lost_relations(held, program)
                if lost:
                    raise ValueError("relations lost: " + lost)
                shape, faces, chamfer = _measure(program, target, seed, cand.sample, rank_points)
            except _FAILURES + (ArithmeticError,) as e:
                reason = reason or f"{type(e).__name__}: {e}"[:300]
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
            summary["reverted"] = (reason or "no version measured").removeprefix("ValueError: ")
            return cand
    finally:
        summary["seconds"] = round(time.perf_counter() - t0, 3)
    program, shape, faces, chamfer = measured
    summary["chamfer_after"] = chamfer
    if cand.chamfer is not None and not chamfer < cand.chamfer:
        summary["reverted"] = "no better"
        return cand
    summary["applied"] = True
    cand.program, cand.shape, cand.faces, cand.chamfer = program, shape, faces, chamfer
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


def _fit_in_child(index: int, program, chamfer: float | None, target: np.ndarray, seed: int, rank_points: int,
                  settings: FitSettings, snap: SnapSettings | None) -> tuple:
    """fit_candidate as plain data (the program kept, its Chamfer, faces, the fit summary)."""
    c = fit_candidate(Candidate(0, index, [], True, chamfer=chamfer, program=program), target, seed, rank_points,
                      settings, snap)
    return c.program, c.chamfer, c.faces, c.fit


def _evaluate_in_child(index: int, program, target: np.ndarray | None, seed: int, rank_points: int,
                       snap: SnapSettings | None = None) -> tuple:
    """evaluate_candidate as plain data (valid, reason, chamfer, faces, the program kept,
    the snap summary): a shape does not cross processes."""
    c = evaluate_candidate(index, [], program, target, seed, rank_points, snap)
    return c.valid, c.reason, c.chamfer, c.faces, c.program, c.snap
