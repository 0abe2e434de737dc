"""A run folder's layout, and loading each trained stage of it for inference.

    <run>/vqvae/{eb,sp,cc}/model.pt        the three codebooks (the tokenizer)
    <run>/tokens/tokens.npz, layout.json   every model's token sequence
    <run>/image2points_base/model.pt       image -> points, base model
    <run>/image2points/model.pt            ... the same with LoRA on its q/v
    <run>/align/model.pt                   UA-DGCNN + sequence encoder (InfoNCE)
    <run>/align/condition_bank.npz         z_P of every model, what diffusion trains on
    <run>/diffusion/model.pt               VQ-Diffusion export (+ its token layout)
    <run>/baselines/<name>/                a baseline, itself laid out as a run

Training writes through `RunLayout`; the pipeline, generation, evaluation and serving
read through it and the loaders below, so nothing at inference imports `train/`.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from .atomic import replacing
from .config import ConfigError

# what a condition bank holds when it is not point embeddings (the no-bridge baseline's)
IMAGE_FEATURES = "image_features"

# The trained model shipped with the package (`jobs/export_model.py` writes it from a run):
# what `reconstruct` and the server use when no run folder is given. Weights and metadata
# only, each file loadable with weights_only=True; its eval/ holds the evaluation report.
SHIPPED_RUN = Path(__file__).resolve().parent / "pretrained" / "cpu"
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


def resolve_run(run: str | Path | None) -> Path:
    """`run`, or with none given the trained model shipped with the package (SHIPPED_RUN)."""
    if run:
        return Path(run)
    if not (SHIPPED_RUN / "diffusion" / "model.pt").is_file():
        raise ConfigError(f"no --checkpoint given, and no trained model is shipped in {SHIPPED_RUN} "
                          f"(train one: jobs/run_all.py, then jobs/export_model.py)")
    return SHIPPED_RUN


def save_plain(obj: dict, path: str | Path) -> None:
    """torch.save to a temporary name beside `path`, then rename: a writer killed mid-write
    (or a full disk) leaves the previous file, never a truncated one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with replacing(path) as tmp:
        torch.save(obj, tmp)


def _load_failure(e: Exception) -> str:
    """The informative part of torch's refusal (its message is mostly advice to load with
    weights_only=False, which is wrong advice for a file from someone else)."""
    text = " ".join(str(e).split())
    if "WeightsUnpickler error:" in text:
        text = "a pickled object or instruction: " + text.split("WeightsUnpickler error:", 1)[1].split(" Check the")[0]
    return f"{type(e).__name__}: {text.strip()[:160]}"


def load_plain(path: str | Path) -> dict:
    """A torch file of tensors and plain data only (weights_only=True: a pickled object in
    it is refused with one line, and never runs)."""
    import warnings
    try:
        with warnings.catch_warnings():  # torch warns about a foreign pickle protocol: the error says enough
            warnings.simplefilter("ignore")
            return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises UnpicklingError, RuntimeError, EOFError, ... for what it refuses
        reason = _load_failure(e)
        raise ConfigError(f"{path}: not a plain torch export (loaded with weights_only=True, so only tensors "
                          f"and plain data are accepted; refused {reason})") from None


def _load_export(path: Path, kind: str, what: str) -> dict:
    if not path.is_file():
        raise ConfigError(f"{path}: no {what}")
    state = load_plain(path)
    if not isinstance(state, dict) or state.get("kind") != kind:
        raise ConfigError(f"{path}: not a {what} export")
    return state


def load_diffusion(path: str | Path):
    """(VQDiffusion in eval mode, the exported dict without weights) from a model.pt."""
    from .models.diffusion import DiffusionConfig, VQDiffusion
    state = _load_export(Path(path), "diffusion", "diffusion model (train it with jobs/train_diffusion.py)")
    model = VQDiffusion(DiffusionConfig(**state["config"]))
    model.load_state_dict(state.pop("state_dict"))
    return model.eval(), state


def load_alignment(path: str | Path):
    """(AlignmentModel in eval mode, the exported dict without weights) from <run>/align/model.pt."""
    from .models.alignment import AlignmentModel
    from .models.contrastive import ContrastiveConfig
    from .models.uadgcnn import UADGCNNConfig
    state = _load_export(Path(path), "align", "alignment model (train it with jobs/train_align.py)")
    model = AlignmentModel(UADGCNNConfig(**state["point_config"]), ContrastiveConfig(**state["sequence_config"]))
    model.load_state_dict(state.pop("state_dict"))
    return model.eval(), state


def load_tokenizer(run: str | Path, seq_len: int = 0, device: str | torch.device = "cpu"):
    """The run's three codebooks as a `HierarchicalTokenizer`."""
    from .encoding.tokens import HierarchicalTokenizer
    layout = RunLayout(run)
    if not layout.vqvae.is_dir():
        raise ConfigError(f"{run}: no vqvae/ folder (train the codebooks with jobs/train_vqvae.py --level all)")
    return HierarchicalTokenizer.load(layout.vqvae, seq_len=seq_len, device=device)


def load_tokens(run: str | Path):
    """(npz arrays {"ids", "splits", "tokens"}, TokenLayout) of a run's tokens folder."""
    from .encoding.tokens import TokenLayout
    layout = RunLayout(run)
    if not layout.tokens_npz.is_file():
        raise FileNotFoundError(f"{layout.tokens}: no tokens.npz (run jobs/encode_tokens.py or train the VQ-VAEs first)")
    meta = json.loads((layout.tokens / "layout.json").read_text())
    with np.load(layout.tokens_npz) as z:
        arrays = {k: z[k] for k in z.files}
    return arrays, TokenLayout(**meta["layout"])


def load_image2points(run: str | Path, device: str | torch.device = "cpu", required: bool = True):
    """The run's latest image -> points model in eval mode on `device` (None when the run
    has none and not `required`)."""
    from .models.image2points import load_checkpoint
    path = RunLayout(run).latest_image2points()
    if path is None:
        if required:
            raise ConfigError(f"{run}: no image -> points model (train jobs/train_image2points.py)")
        return None
    return load_checkpoint(path)[0].eval().to(device)


def load_generator(run: str | Path, device: str | torch.device = "cpu"):
    """(diffusion model on device, its tokenizer, the export's metadata): what samples
    token sequences and decodes them to programs."""
    layout = RunLayout(run)
    if not layout.diffusion_model.is_file():
        raise ConfigError(f"{run}: no diffusion/model.pt (train the stages first: jobs/run_all.py)")
    diffusion, meta = load_diffusion(layout.diffusion_model)
    tokenizer = load_tokenizer(run, seq_len=meta["layout"]["seq_len"], device=device)
    return diffusion.to(device), tokenizer, meta


def describe(run: str | Path) -> dict:
    """Each trained stage's metadata (no weights) and the run's profile, as plain data."""
    layout = RunLayout(run)
    out: dict = {"run": str(layout.root.resolve()), "stages": {}}
    for name, path in (("diffusion", layout.diffusion_model), ("align", layout.align_model)):
        if path.is_file():
            state = load_plain(path)
            state.pop("state_dict", None)
            out["stages"][name] = state
    i2p = layout.latest_image2points()
    if i2p is not None:
        ckpt = load_plain(i2p)
        out["stages"]["image2points"] = {"path": str(i2p), "config": ckpt.get("config"), "lora": ckpt.get("lora")}
    metrics = layout.root / "run.json"
    if metrics.is_file():
        out["job"] = json.loads(metrics.read_text())
    if layout.tokens.joinpath("layout.json").is_file():
        out["tokens"] = json.loads(layout.tokens.joinpath("layout.json").read_text())
    baselines = layout.root / "baselines"
    out["baselines"] = sorted(p.name for p in baselines.iterdir() if p.is_dir()) if baselines.is_dir() else []
    return out
