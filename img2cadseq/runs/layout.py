"""A run folder's layout, where the shipped model lies, and how a run is named in files.

    <run>/vqvae/{eb,sp,cc}/model.pt        the three codebooks (the tokenizer)
    <run>/tokens/tokens.npz, layout.json   every model's token sequence
    <run>/image2points_base/model.pt       image -> points, base model
    <run>/image2points/model.pt            ... the same with LoRA on its q/v
    <run>/align/model.pt                   UA-DGCNN + sequence encoder (InfoNCE)
    <run>/align/condition_bank.npz         z_P of every model, what diffusion trains on
    <run>/align/retrieval.npz              the training parts' z_P and programs (`runs.retrieval`)
    <run>/diffusion/model.pt               VQ-Diffusion export (+ its token layout)
    <run>/baselines/<name>/                a baseline, itself laid out as a run

Training writes through `RunLayout`; the pipeline, generation, evaluation and serving
read through it and `runs.stages`, so nothing at inference imports `train/`.
"""
from __future__ import annotations

import json
from pathlib import Path

from img2cadseq.config import ConfigError

# what a condition bank holds when it is not point embeddings (the no-bridge baseline's)
IMAGE_FEATURES = "image_features"

# The trained model shipped with the package (`jobs/export_model.py` writes it from a run):
# what `reconstruct` and the server use when no run folder is given. Weights and metadata
# only, each file loadable with weights_only=True; its eval/ holds the evaluation report.
SHIPPED_RUN = Path(__file__).resolve().parents[1] / "pretrained" / "cpu"
SHIPPED_FILES = ("run.json", "tokens/layout.json", "vqvae/eb/model.pt", "vqvae/sp/model.pt", "vqvae/cc/model.pt",
                 "image2points/model.pt", "align/model.pt", "diffusion/model.pt")


class RunLayout:
    """Paths of one run folder (nothing is created or checked here)."""

    def __init__(self, root: str | Path):
        self.root = Path(root)

    def __repr__(self) -> str:
        return f"RunLayout({str(self.root)!r})"

    @property
    def vqvae(self) -> Path:
        return self.root / "vqvae"

    def vqvae_model(self, level: str) -> Path:
        return self.vqvae / level / "model.pt"

    @property
    def tokens(self) -> Path:
        return self.root / "tokens"

    @property
    def tokens_npz(self) -> Path:
        return self.tokens / "tokens.npz"

    def image2points(self, mode: str) -> Path:
        """The stage folder of image -> points: mode "base" or "lora"."""
        return self.root / ("image2points_base" if mode == "base" else "image2points")

    def image2points_model(self, mode: str) -> Path:
        return self.image2points(mode) / "model.pt"

    @property
    def align(self) -> Path:
        return self.root / "align"

    @property
    def align_model(self) -> Path:
        return self.align / "model.pt"

    @property
    def condition_bank(self) -> Path:
        return self.align / "condition_bank.npz"

    @property
    def retrieval_library(self) -> Path:
        return self.align / "retrieval.npz"

    @property
    def diffusion(self) -> Path:
        return self.root / "diffusion"

    @property
    def diffusion_model(self) -> Path:
        return self.diffusion / "model.pt"

    def baseline(self, name: str) -> "RunLayout":
        return RunLayout(self.root / "baselines" / name)

    def latest_image2points(self) -> Path | None:
        """The fine-tuned model when there is one, else the base model, else None."""
        for mode in ("lora", "base"):
            path = self.image2points_model(mode)
            if path.is_file():
                return path
        return None

    def recorded_profile(self) -> str | None:
        """The training profile the run's job wrote into run.json (None without one)."""
        path = self.root / "run.json"
        if not path.is_file():
            return None
        try:
            profile = json.loads(path.read_text()).get("profile")
        except (ValueError, AttributeError):
            return None
        return profile if isinstance(profile, str) else None

    def require_trained(self) -> None:
        if not self.diffusion_model.is_file():
            raise ConfigError(f"{self.root}: not a trained run (no diffusion/model.pt; jobs/run_all.py trains one)")


def portable_name(run: str | Path) -> str:
    """The run as written into files that travel (a shipped model, a report): its path
    relative to the repository when it lies inside it, else its folder name; never this
    machine's absolute path."""
    path = Path(run).resolve()
    repo = SHIPPED_RUN.parents[2]
    return str(path.relative_to(repo)) if path.is_relative_to(repo) else path.name


def portable_paths(value, run: str | Path | None = None):
    """`value` (plain data: dicts, lists, strings, numbers) with every absolute path string
    replaced by its path relative to `run` when it lies inside it, else its
    `portable_name`: what an export writes into a shipped model's files."""
    if isinstance(value, dict):
        return {k: portable_paths(v, run) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(portable_paths(v, run) for v in value)
    if isinstance(value, str) and value.startswith("/") and "\n" not in value and len(value) < 4096:
        path = Path(value).resolve()
        if run is not None and path.is_relative_to(Path(run).resolve()):
            return str(path.relative_to(Path(run).resolve()))
        return portable_name(value)
    return value


def resolve_run(run: str | Path | None) -> Path:
    """`run`, or with none given the trained model shipped with the package (SHIPPED_RUN)."""
    if run:
        return Path(run)
    if not (SHIPPED_RUN / "diffusion" / "model.pt").is_file():
        raise ConfigError(f"no --checkpoint given, and no trained model is shipped in {SHIPPED_RUN} "
                          f"(train one: jobs/run_all.py, then jobs/export_model.py)")
    return SHIPPED_RUN




