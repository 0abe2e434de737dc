"""The reconstructor: one image (or point cloud) in, a STEP file and its program out.

    image -> coarse points (image2points, LoRA-tuned) -> UA-DGCNN importance, resampling
    and z_P -> K token sequences (VQ-Diffusion conditioned on z_P) -> programs (the
    VQ-VAE decoders) -> solids (OpenCascade)

Candidates are ranked valid first, then by the Chamfer distance between points sampled
on the candidate's surface and the cloud the condition came from (the predicted cloud
for an image, the given one for a point file). With snapping on (`SnapSettings`, the
default of the reconstructor), each decoded program is snapped (`cad.snap.snap_program`:
near-relations made exact) and the snapped one kept when its solid is valid and its
Chamfer is at most `SNAP_CHAMFER_GUARD` times the unsnapped one's (`snap_candidate`).

Everything lives in the normalised frame of the training data (centred, largest
half-extent 0.75): a point file is normalised on the way in and its STEP file is written
back in the file's own units (taken as mm); an image has no scale, so its STEP is written
at 1 unit = 100 mm like generated samples.

The same input with the same seed gives the same candidates (every random draw comes
from one seeded generator, and the models run in eval mode).
"""
from __future__ import annotations

import json
import time
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from .cad.errors import CADError
from .cad.fit import FitSettings
from .cad.snap import DEFAULT_TOLERANCE as SNAP_TOLERANCE
from .config import ConfigError, InputError  # noqa: F401  (InputError: callers take it from here too)
from .geometry.framing import resize_square  # noqa: F401  (the square resize callers take from here)

MAX_IMAGE_PIXELS = 40_000_000      # a larger "photo" is refused (decompression bombs, mistakes)
MIN_IMAGE_SIDE = 8
MIN_POINTS = 16
# a candidate's compile (and its Chamfer points) past this is a Timeout; the slowest valid
# programs measured compile in well under a second (perf-notes), so 20 s is only ever a hang
COMPILE_TIMEOUT_S = 20.0
# what a candidate that does not compile to a valid solid raises (OCC, the kernel's checks)
_FAILURES = (CADError, ValueError, RuntimeError)
IMAGE_UNIT_MM = 100.0              # as compile_check.UNIT_MM
# a snapped program is kept only if its Chamfer to the target is at most this times the
# unsnapped one's: snapping is meant to make exact what is nearly so, not to move the part
SNAP_CHAMFER_GUARD = 1.02
POINT_FILE_SUFFIXES = (".ply", ".xyz", ".txt", ".csv", ".npy", ".pts", ".obj", ".off")


def load_image(path: str | Path, size: int | None = None, max_pixels: int | None = None) -> np.ndarray:
    """(S, S, 3) uint8: the image padded to a square with its border colour, then resized
    to size x size (kept at its own size when size is None; see `resize_square`). An
    image of more than max_pixels (default MAX_IMAGE_PIXELS) is refused before decoding."""
    from PIL import Image, UnidentifiedImageError
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    max_pixels = max_pixels or MAX_IMAGE_PIXELS
    Image.MAX_IMAGE_PIXELS = max(MAX_IMAGE_PIXELS, max_pixels)
    try:
        with warnings.catch_warnings():  # PIL warns past the limit; the check below says why in one line
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            im = Image.open(path)
        with im:
            w, h = im.size
            if w * h > max_pixels:
                raise InputError(f"{path}: {w}x{h} pixels is more than the {max_pixels:,} accepted")
            if min(w, h) < MIN_IMAGE_SIDE:
                raise InputError(f"{path}: {w}x{h} pixels is too small (at least {MIN_IMAGE_SIDE} a side)")
            if im.mode in ("RGBA", "LA", "PA") or "transparency" in im.info:
                # a cut-out part: transparent pixels become the white of the training renders
                rgba = im.convert("RGBA")
                im = Image.new("RGB", rgba.size, (255, 255, 255))
                im.paste(rgba, mask=rgba.getchannel("A"))
            else:
                im = im.convert("RGB")
            im.load()
    except Image.DecompressionBombError:  # PIL's own limit (2 x ours) stops it before it reads the size out
        raise InputError(f"{path}: more than the {max_pixels:,} pixels accepted") from None
    except UnidentifiedImageError as e:
        raise InputError(f"{path}: not a readable image ({type(e).__name__})") from None
    except (OSError, ValueError) as e:  # PIL raises ValueError on some broken headers (PPM)
        raise InputError(f"{path}: not a readable image ({' '.join(str(e).split())[:160]})") from None
    arr = np.asarray(im)
    border = np.concatenate([arr[0], arr[-1], arr[:, 0], arr[:, -1]]).reshape(-1, 3)
    fill = tuple(int(v) for v in np.median(border, axis=0))
    side = max(w, h)
    square = Image.new("RGB", (side, side), fill)
    square.paste(im, ((side - w) // 2, (side - h) // 2))
    return resize_square(np.asarray(square), size) if size else np.asarray(square)


def load_points(path: str | Path) -> np.ndarray:
    """(N, 3) float64 from a .ply/.obj/.off (vertices), .npy, or a text file with x y z
    in the first three columns."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    suffix = path.suffix.lower()
    if suffix not in POINT_FILE_SUFFIXES:
        raise InputError(f"{path}: unknown point file type {suffix or '(none)'}; use one of "
                         f"{', '.join(POINT_FILE_SUFFIXES)}")
    try:
        if suffix == ".npy":
            pts = np.load(path, allow_pickle=False)
        elif suffix in (".ply", ".obj", ".off"):
            import trimesh
            pts = np.asarray(trimesh.load(path, process=False).vertices)
        else:
            pts = np.loadtxt(path, delimiter="," if suffix == ".csv" else None, ndmin=2)[:, :3]
        pts = np.asarray(pts, dtype=np.float64)  # an .npy of strings or records fails here
    except Exception as e:  # every reader has its own error types
        raise InputError(f"{path}: not a readable point file ({type(e).__name__}: {str(e)[:120]})") from None
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise InputError(f"{path}: expected N x 3 coordinates, got shape {pts.shape}")
    pts = pts[:, :3]
    if not np.isfinite(pts).all():
        raise InputError(f"{path}: {int((~np.isfinite(pts)).any(1).sum())} points have NaN or infinite coordinates")
    if len(pts) < MIN_POINTS:
        raise InputError(f"{path}: {len(pts)} points; at least {MIN_POINTS} are needed")
    if not np.ptp(pts, axis=0).max() > 0:
        raise InputError(f"{path}: every point is the same")
    return pts


def normalize_points(points: np.ndarray, size: float = 0.75) -> tuple[np.ndarray, float, np.ndarray]:
    """(normalised points, scale, translate), normalised = scale * points + translate: the
    box centred at the origin, its largest half-extent `size` (the data's frame)."""
    lo, hi = points.min(0), points.max(0)
    scale = size / (0.5 * float((hi - lo).max()))
    translate = -scale * 0.5 * (lo + hi)
    return points * scale + translate, scale, translate


def surface_points(shape, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) points uniformly over a solid's surface (`kernel.surface_samples`: a coarse
    mesh is enough to rank)."""
    from .cad import kernel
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
            from .cad.snap import part_size
            return part_size(program)[1] * float(self.mm_per_unit)
        return None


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
            from .cad import kernel
            self.shape = kernel.compile_valid(self.program)[0]
        return self.shape

    def summary(self) -> dict:
        return {"rank": self.rank, "sample": self.sample, "valid": self.valid, "reason": self.reason, "chamfer": self.chamfer,
                "faces": self.faces, "tokens": self.tokens, **({"snap": self.snap} if self.snap is not None else {}),
                **({"fit": self.fit} if self.fit is not None else {})}


@dataclass
class Reconstruction:
    candidates: list[Candidate]             # ranked: valid first, then by Chamfer
    coarse_points: np.ndarray               # (N, 3) the predicted (or given, normalised) cloud
    refined_points: np.ndarray              # (M, 3) after the importance resampling
    scores: np.ndarray                      # (N,) importance of each coarse point
    input_kind: str                         # "image" | "points"
    scale: float = 1.0                      # normalised = scale * input + translate (points)
    translate: np.ndarray = field(default_factory=lambda: np.zeros(3))
    framing: list[dict] = field(default_factory=list)  # images: how each was framed (`Framing.to_dict`)
    notes: dict = field(default_factory=dict)          # more facts for the report (a scan's cleaning)

    @property
    def candidates_in_order(self) -> list[Candidate]:
        return sorted(self.candidates, key=lambda c: c.sample)

    @property
    def best(self) -> Candidate | None:
        return self.candidates[0] if self.candidates and self.candidates[0].valid else None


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
        from .runs import load_generator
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
        from .isolated import failure_reason, process_worker
        summary = None
        try:
            valid, reason, chamfer, faces, program, summary = process_worker().call(
                "img2cadseq.pipeline:_evaluate_in_child", index, program, target, seed, self.rank_points, snap,
                timeout=self.compile_timeout_s)
        except Exception as e:  # Timeout, a crashed child, or what the function raised
            valid, reason, chamfer, faces = False, failure_reason(e), None, 0
        return Candidate(0, index, seq, valid, reason, chamfer, faces, program, snap=summary)

    @staticmethod
    def rank(cands: list[Candidate]) -> list[Candidate]:
        """Valid first, then by Chamfer, then in sampling order; sets each rank."""
        cands = sorted(cands, key=lambda c: (not c.valid, c.chamfer if c.chamfer is not None else float("inf"), c.sample))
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
        from .isolated import failure_reason, process_worker
        try:
            program, chamfer, faces, summary = process_worker().call(
                "img2cadseq.pipeline:_fit_in_child", cand.sample, cand.program, cand.chamfer, target, seed,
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
    from .cad import kernel
    from .eval.metrics import chamfer_distance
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
    from .cad.snap import snap_program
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
    from .cad.fit import fit_program
    from .cad.snap import relations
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
    from .cad.snap import snap_program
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
    from .cad.snap import relations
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


class Reconstructor:
    """The trained stages of a run folder, loaded once; see the module docstring. `snap`
    and `snap_tolerance`: see `CandidateSampler` (on by default, as in `reconstruct`);
    `fit`: the number of best candidates fitted to the cloud (`CandidateSampler`; 0 here,
    2 in `reconstruct` and the server)."""

    def __init__(self, run: str | Path, device: str | torch.device | None = None, steps: int | None = 50,
                 truncation: float = 0.8, guidance_scale: float = 1.0, rank_points: int = 2048,
                 image2points: bool = True, compile_timeout_s: float | None = COMPILE_TIMEOUT_S,
                 snap: bool = True, snap_tolerance: float = SnapSettings.tolerance, fit: int = 0,
                 fit_settings: FitSettings = FitSettings()):
        from .runs import RunLayout, load_alignment, load_image2points
        run = Path(run)
        self.run = run
        layout = RunLayout(run)
        self.device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        self.sampler, self.meta = CandidateSampler.load(run, self.device, steps=steps, truncation=truncation,
                                                        guidance_scale=guidance_scale, rank_points=rank_points,
                                                        compile_timeout_s=compile_timeout_s, snap=snap,
                                                        snap_tolerance=snap_tolerance, fit=fit,
                                                        fit_settings=fit_settings)
        if self.meta.get("condition") != "points":
            raise ConfigError(f"{layout.diffusion_model}: trained without the point condition "
                              f"(retrain it after jobs/train_align.py)")
        self.diffusion, self.tokenizer = self.sampler.diffusion, self.sampler.tokenizer
        self.align, _ = load_alignment(layout.align_model)
        self.align.to(self.device)
        self.image2points = load_image2points(run, self.device, required=False) if image2points else None

    @property
    def image_size(self) -> int:
        if self.image2points is None:
            raise ConfigError(f"{self.run}: no image -> points model (train jobs/train_image2points.py)")
        return self.image2points.cfg.image_size

    def reconstruct_image(self, image: np.ndarray, candidates: int = 8, seed: int = 0,
                          size_mm: float | None = None) -> Reconstruction:
        """image: (H, W, 3) uint8 (`load_image`); framed (or resized) for the model (`prepare_image`).
        size_mm: the part's longest side, when known (snapping rounds to whole mm)."""
        return self.reconstruct_views([image], candidates, seed, size_mm)

    def predict_views(self, images: list[np.ndarray]) -> tuple[np.ndarray, list[dict]]:
        """Several photos of one part, each (H_i, W_i, 3) uint8 -> (one fused (N, 3) cloud
        (`fuse_clouds`), how each photo was framed); one image gives its own cloud."""
        from .models.image2points import fuse_clouds, predict_images
        if self.image2points is None:
            raise ConfigError(f"{self.run}: no image -> points model (train jobs/train_image2points.py)")
        clouds, framings = predict_images(self.image2points, images)
        return fuse_clouds(self.image2points.cfg, list(clouds)), [f.to_dict() for f in framings]

    def reconstruct_views(self, images: list[np.ndarray], candidates: int = 8, seed: int = 0,
                          size_mm: float | None = None) -> Reconstruction:
        """One part from one or several photos (views); ranked against the fused cloud."""
        cloud, framings = self.predict_views(images)
        rec = self.reconstruct_cloud(cloud, candidates, seed, size_mm=size_mm)
        rec.framing = framings
        return rec

    def reconstruct_points(self, points: np.ndarray, candidates: int = 8, seed: int = 0,
                           size_mm: float | None = None) -> Reconstruction:
        """points: (N, 3) in mm, any frame (normalised here, and written back in it)."""
        normalised, scale, translate = normalize_points(np.asarray(points, np.float64))
        rec = self.reconstruct_cloud(normalised.astype(np.float32), candidates, seed, kind="points",
                                     mm_per_unit=1.0 / scale, size_mm=size_mm)
        rec.scale, rec.translate = scale, translate
        return rec

    @torch.no_grad()
    def embed(self, coarse: np.ndarray, generator: torch.Generator) -> tuple[dict, torch.Tensor]:
        """(N, 3) normalised cloud -> (UA-DGCNN outputs for a bootstrap of it, the bootstrap's
        indices (1, M)), as in training; out["z"] (1, D) is z_P."""
        from .models.alignment import embed_points
        cloud = torch.from_numpy(np.asarray(coarse, np.float32)).to(self.device)[None]
        return embed_points(self.align, cloud, generator)

    @staticmethod
    def importance(coarse: np.ndarray, out: dict, idx: torch.Tensor) -> np.ndarray:
        """(N,) importance of each coarse point (0 where the bootstrap left it out)."""
        scores = np.zeros(len(coarse), np.float32)
        scores[idx[0].cpu().numpy()] = out["scores"][0].float().cpu().numpy()
        return scores

    @torch.no_grad()
    def reconstruct_cloud(self, coarse: np.ndarray, k: int, seed: int = 0, conditional: bool = True,
                          kind: str = "image", mm_per_unit: float | None = None,
                          size_mm: float | None = None) -> Reconstruction:
        """Candidates for a cloud (N, 3) in the normalised frame; conditional=False samples
        with the null condition (a baseline) but ranks the same way. mm_per_unit, size_mm:
        the part's scale for snapping (`SnapSettings`)."""
        if k < 1:
            raise ConfigError("--candidates must be at least 1")
        gen = torch.Generator(device=self.device).manual_seed(seed)
        out, idx = self.embed(coarse, gen)
        cands = self.sampler.candidates(out["z"].float() if conditional else None, k, gen, seed, coarse,
                                        mm_per_unit, size_mm)
        return Reconstruction(cands, coarse, out["refined"][0].float().cpu().numpy(),
                              self.importance(coarse, out, idx), kind)


def with_extension(base: Path, ext: str) -> Path:
    """base + ext, keeping every dot of the name ("part.v2" -> "part.v2.step")."""
    return base.parent / (base.name + ext)


def output_frame(program, shape, input_kind: str, scale: float = 1.0, translate=None,
                 size_mm: float | None = None):
    """(program, shape, to_mm) in the frame a candidate is written in: a point file's own
    frame and units (taken as mm; the inverse of `normalize_points`), or for an image 1
    unit = 100 mm; with size_mm the part is scaled so that its longest side is that."""
    from .cad import kernel
    from .cad.normalize import transform_program
    to_mm = IMAGE_UNIT_MM
    if input_kind == "points":
        inv, shift = 1.0 / scale, -np.asarray(translate if translate is not None else np.zeros(3)) / scale
        program, shape, to_mm = transform_program(program, inv, shift), kernel.affine_shape(shape, inv, shift), 1.0
    if size_mm:
        lo, hi = np.array(kernel.bounding_box(shape)).reshape(2, 3)
        factor = float(size_mm) / (float((hi - lo).max()) * to_mm)
        program, shape = transform_program(program, factor, np.zeros(3)), kernel.affine_shape(shape, factor, np.zeros(3))
    return program, shape, to_mm


def cloud_to_output(points: np.ndarray, shape, input_kind: str, scale: float = 1.0, translate=None,
                    size_mm: float | None = None) -> np.ndarray:
    """A cloud (N, 3) in the normalised frame -> (N, 3) in the frame and units the STEP of
    `shape` is written in (`output_frame`, mm): the same affine map as the part's."""
    from .cad import kernel
    pts = np.asarray(points, np.float64)
    to_mm, factor = IMAGE_UNIT_MM, 1.0
    if input_kind == "points":
        shift = -np.asarray(translate if translate is not None else np.zeros(3)) / scale
        pts, factor, to_mm = pts / scale + shift, 1.0 / scale, 1.0
    if size_mm:
        lo, hi = np.array(kernel.bounding_box(shape)).reshape(2, 3)
        pts = pts * float(size_mm) / (float((hi - lo).max()) * factor * to_mm)
    return pts * to_mm


def write_cloud(points: np.ndarray, path: str | Path) -> None:
    """(N, 3) points as a binary PLY point cloud."""
    import trimesh
    trimesh.PointCloud(np.asarray(points, np.float64)).export(str(path))


def write_candidate(program, shape, base: str | Path, input_kind: str, scale: float = 1.0, translate=None,
                    size_mm: float | None = None) -> dict:
    """BASE.step, BASE.json (DeepCAD) and BASE.py (CadQuery) of one candidate given in the
    normalised frame, written in the frame of `output_frame`. Returns their paths."""
    from .cad import kernel
    from .cad.cq_script import program_to_cadquery_script
    from .cad.deepcad_json import write_deepcad_json
    base = Path(base)
    program, shape, to_mm = output_frame(program, shape, input_kind, scale, translate, size_mm)
    paths = {"step": with_extension(base, ".step"), "json": with_extension(base, ".json"),
             "cadquery": with_extension(base, ".py")}
    kernel.export_step(shape, paths["step"], to_mm=to_mm)
    write_deepcad_json(program, paths["json"])
    paths["cadquery"].write_text(program_to_cadquery_script(program, to_mm=to_mm))
    return {k: str(v) for k, v in paths.items()}


def units_note(input_kind: str, size_mm: float | None = None) -> str:
    if size_mm:
        return f"mm, scaled so that the longest side is {size_mm:g} mm"
    return "input units (mm)" if input_kind == "points" else f"1 unit = {IMAGE_UNIT_MM:g} mm"


def write_reconstruction(rec: Reconstruction, out_step: str | Path, all_candidates: bool = False,
                         size_mm: float | None = None) -> dict:
    """Write the best candidate as OUT.step, OUT.json (DeepCAD), OUT.py (CadQuery),
    OUT.points.ply (the cloud it was conditioned on and ranked against, in the STEP's
    frame and units) and OUT.report.json (every candidate's rank, validity, reason,
    Chamfer, and what snapping did to it when it was snapped; for images how each was
    framed); with
    all_candidates also OUT_candidates/candidate_<rank>.{step,json,py}. OUT keeps every
    dot of the name given (part.v2.step -> part.v2.json). Returns the report."""
    out_step = Path(out_step)
    out_step.parent.mkdir(parents=True, exist_ok=True)
    stem = out_step.with_suffix("")

    def write(c: Candidate, base: Path) -> dict:
        return write_candidate(c.program, c.solid(), base, rec.input_kind, rec.scale, rec.translate, size_mm)

    report = {"input": rec.input_kind, "candidates": [c.summary() for c in rec.candidates],
              "units": units_note(rec.input_kind, size_mm), "best": None}
    if rec.framing:
        report["framing"] = rec.framing
    report.update(rec.notes)
    if rec.best is not None:
        report["best"] = {"rank": 0, "chamfer": rec.best.chamfer, **write(rec.best, stem)}
        points = with_extension(stem, ".points.ply")
        write_cloud(cloud_to_output(rec.coarse_points, rec.best.solid(), rec.input_kind, rec.scale, rec.translate,
                                    size_mm), points)
        report["best"]["points"] = str(points)
        if rec.best.snap is not None:
            report["best"]["snapped"] = rec.best.snap["applied"]
    if all_candidates:
        folder = with_extension(stem, "_candidates")
        folder.mkdir(exist_ok=True)
        for c in rec.candidates:
            if c.valid:
                report["candidates"][c.rank].update(write(c, folder / f"candidate_{c.rank:02d}"))
    with_extension(stem, ".report.json").write_text(json.dumps(report, indent=1))
    return report
