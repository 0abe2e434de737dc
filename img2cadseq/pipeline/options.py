"""The options of the reconstruction chain, with their one set of defaults: read by the
command line (and its --config file), the server's config (`args.sampler`), the sampler
sweep and the evaluation."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from img2cadseq.cad.fit import FitSettings
from img2cadseq.cad.snap import DEFAULT_TOLERANCE as SNAP_TOLERANCE
from img2cadseq.config import ConfigError
from img2cadseq.pipeline.picture import PictureWeights


@dataclass
class ReconstructOptions:
    """The chain's options (`pipeline.chain`): the keys of `reconstruct --config` (a sampler
    sweep's best.json), of the server's `args.sampler`, and the parameters of a sampler
    sweep. The defaults are the product's settings (4 candidates and 4 retrieved parts, 10
    steps, snap, fit of 2); the research tools pass retrieved=0 to measure the generator."""
    candidates: int = 4      # token sequences sampled and ranked (a request's default in the server)
    # training parts nearest by z_P (the run's retrieval library) ranked beside the generated
    # candidates and fitted the same way; 0: generated only (the paper's method). 4: of 1, 2
    # and 4 the best on validation, and better than either source alone (bench_product.py)
    retrieved: int = 4
    steps: int = 10          # reverse diffusion steps: the fewest within 5% of 100 steps' mean Chamfer (bench_serve.py)
    truncation: float = 0.8  # kept probability mass (1 = none)
    guidance: float = 1.0    # classifier-free guidance scale (1 = none)
    snap: bool = True        # snap each candidate (candidates.snap_candidate); --no-snap: off
    snap_tolerance: float = SNAP_TOLERANCE  # times the part's bounding-box diagonal (cad.snap)
    fit: bool = True         # fit the best candidates to the cloud (candidates.fit_candidate); --no-fit: off
    fit_candidates: int = 2  # how many of the best valid candidates are fitted
    fit_budget_s: float = FitSettings.time_budget_s  # per fitted candidate; the fit's round in progress finishes
    rank_points: int = 2048  # surface points of a candidate measured against the cloud
    # an image's candidates measured against the picture (pipeline.picture: the camera found,
    # the silhouette IoU and outline, drawn on the page); --no-picture: off
    picture: bool = True
    # and ranked by it: the weights of (1 - silhouette IoU) and of the outline Chamfer beside
    # the cloud Chamfer (0 and 0: by the Chamfer alone)
    picture_iou_weight: float = 0.0
    picture_outline_weight: float = 0.0
    picture_cloud_camera: bool = False  # score at the predicted cloud's camera, not each candidate's own
    picture_fit_weight: float = 0.0     # the fit's pull of the part's silhouette onto the picture (cad.fit.PictureTerm)
    compile_timeout_s: float | None = 20.0  # per candidate, in its isolated child; past it: "time limit". None: in this process

    @classmethod
    def build(cls, values: dict, where: str) -> "ReconstructOptions":
        """From a mapping (unknown keys, wrong types and out-of-range values: ConfigError)."""
        fields = {f.name: str(f.type).split(" | ")[0] for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - set(fields))
        if unknown:
            raise ConfigError(f"{where}: unknown key {unknown[0]!r}; known: {', '.join(fields)}")
        out = {}
        for key, value in values.items():
            if fields[key] == "bool":
                if not isinstance(value, bool):
                    raise ConfigError(f"{where}: {key}: expected true or false, got {value!r}")
                out[key] = value
                continue
            integer = fields[key] == "int"
            if isinstance(value, bool) or not isinstance(value, (int, float)) or (integer and value != int(value)):
                raise ConfigError(f"{where}: {key}: expected {'an integer' if integer else 'a number'}, got {value!r}")
            out[key] = int(value) if integer else float(value)
        opts = cls(**out)
        if opts.candidates < 1:
            raise ConfigError(f"{where}: candidates must be at least 1")
        if opts.retrieved < 0:
            raise ConfigError(f"{where}: retrieved must be at least 0")
        if opts.fit_candidates < 1:
            raise ConfigError(f"{where}: fit_candidates must be at least 1")
        if opts.steps < 1:
            raise ConfigError(f"{where}: steps must be at least 1")
        if not 0 < opts.truncation <= 1:
            raise ConfigError(f"{where}: truncation must be in (0, 1]")
        if not opts.guidance > 0:
            raise ConfigError(f"{where}: guidance must be positive")
        for key in ("snap_tolerance", "fit_budget_s", "compile_timeout_s"):
            if not getattr(opts, key) > 0:
                raise ConfigError(f"{where}: {key} must be positive")
        for key in ("picture_iou_weight", "picture_outline_weight", "picture_fit_weight"):
            if getattr(opts, key) < 0:
                raise ConfigError(f"{where}: {key} must be at least 0")
        if opts.rank_points < 16:
            raise ConfigError(f"{where}: rank_points must be at least 16")
        return opts

    @property
    def picture_weights(self) -> PictureWeights:
        return PictureWeights(self.picture_iou_weight, self.picture_outline_weight, self.picture_cloud_camera,
                              self.picture_fit_weight)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)
