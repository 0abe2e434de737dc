"""Training configs: one per stage, with named profiles.

- `paper`: the paper's settings (section 4.2) on 8 GPUs: VQ-VAEs 200 epochs, global batch
  1,024 (128 per GPU), cosine schedule warmed up to 1e-4; VQ-Diffusion 50,000
  iterations, global batch 2,048 (256 per GPU), lr 1e-4 with 5,000 warm-up steps, 100
  diffusion steps with a linear schedule.
- `cpu`: small models that train in minutes on a 2-CPU machine (2 workers x 1 CPU).
- `tiny`: seconds; for tests and the demo pipeline.

Every profile's codebooks carry residual stages after each VQ-VAE code
(`RESIDUAL_STAGES`, `models.residual_codebooks`): the paper's single code per row cannot
hold a row's continuous parameters (docs/codebooks.md).

Stages, in the order `jobs/run_all.py` runs them: VQ-VAEs (`vqvae_profile`), tokens,
image -> points base model and its LoRA fine-tuning (`image2points_profile`), UA-DGCNN
+ contrastive alignment (`align_profile`), then the VQ-Diffusion model conditioned on
the aligned point embedding (`diffusion_profile`).

A profile is a starting point: a config file (JSON/YAML with the same nested keys) or
command-line options override its fields.
"""
from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field

from img2cadseq.config import ConfigError, checked_value, from_dict
from img2cadseq.data.augment import AugmentConfig
from img2cadseq.encoding.flat import check_encoding
from img2cadseq.models.contrastive import ContrastiveConfig
from img2cadseq.models.diffusion import DiffusionConfig
from img2cadseq.models.image2points import ImageToPointsConfig, LoRAConfig
from img2cadseq.models.residual_codebooks import BASES
from img2cadseq.models.uadgcnn import UADGCNNConfig
from img2cadseq.models.vqvae import VQVAEConfig


@dataclass
class TrainSchedule:
    epochs: int = 200
    max_steps: int = 0             # 0: no limit besides epochs
    batch_size: int = 128          # per worker and micro-batch
    # micro-batches per optimiser step: the global batch is batch_size x num_workers x
    # accumulate (2 GPUs x 128 x 4 reach the paper's 1,024 of 8 GPUs x 128)
    accumulate: int = 1
    lr: float = 1e-4
    warmup_steps: int = 1000
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    checkpoint_every: int = 500    # steps (and at the end)
    log_every: int = 50            # steps
    seed: int = 0

    def __post_init__(self):
        if self.accumulate < 1:
            raise ConfigError(f"schedule: accumulate must be at least 1, got {self.accumulate}")


PLACEMENT_STRATEGIES = ("PACK", "SPREAD", "STRICT_PACK", "STRICT_SPREAD")


@dataclass
class TrainResources:
    """Where and how wide a stage trains. On a multi-node cluster the run folder must be
    on storage every node mounts (rank 0 writes metrics.csv there), and storage_path may
    put the checkpoints on an object store."""
    num_workers: int = 8
    cpus_per_worker: float = 1.0
    use_gpu: bool = True
    max_failures: int = 2          # worker-group restarts from the last checkpoint
    # Ray Train's checkpoints: "" puts them in <run>/<stage>/ray, else under this root (an
    # s3:// URI or a path every node mounts; default: the IMG2CADSEQ_STORAGE variable)
    storage_path: str = ""
    # the worker group's placement group: PACK (as few nodes as possible) or SPREAD (one
    # worker per node where it can: a lost node costs fewer workers); STRICT_* fail to place
    # rather than bend
    placement_strategy: str = "PACK"

    def __post_init__(self):
        if self.placement_strategy not in PLACEMENT_STRATEGIES:
            raise ConfigError(f"resources.placement_strategy must be one of {', '.join(PLACEMENT_STRATEGIES)}, "
                              f"got {self.placement_strategy!r}")


@dataclass
class BankResources:
    """The condition bank's Ray Data actor pool (`train/condition_bank.py`); the defaults
    fit a 2-CPU machine. Fractional CPUs: actors holding every slot starve Ray Data's own
    tasks. On a cluster: workers ~ its CPUs / cpus_per_worker, less a slot or two."""
    workers: int = 2               # actors, each with the alignment and image -> points models loaded once
    cpus_per_worker: float = 0.5   # Ray slots per actor; torch threads = max(1, round(cpus_per_worker))
    batch: int = 16                # models per actor call (a call takes seconds, not minutes)

    def __post_init__(self):
        if self.workers < 1 or self.batch < 1:
            raise ConfigError(f"bank: workers and batch must be >= 1, got {self.workers} and {self.batch}")
        if not self.cpus_per_worker > 0:
            raise ConfigError(f"bank: cpus_per_worker must be positive, got {self.cpus_per_worker}")


@dataclass
class VQVAEStageConfig:
    level: str = "cc"
    data: str = "data/prepared"    # a prepared folder (jobs/prepare_data.py)
    run: str = "runs/default"      # the run folder; this stage writes <run>/vqvae/<level>/
    model: VQVAEConfig = field(default_factory=VQVAEConfig)
    schedule: TrainSchedule = field(default_factory=TrainSchedule)
    resources: TrainResources = field(default_factory=TrainResources)
    restart_every: int = 100       # steps between dead-code restarts
    amp: bool = True               # bf16 autocast on CUDA (ignored on CPU)
    # "hierarchical": the paper's encoding (the features stored at preparation time);
    # "flat": the ablation's HNC-CAD-like encoding (`encoding.flat`), computed from each
    # model's program_json. Recorded in every exported model.pt (its codec state).
    encoding: str = "hierarchical"
    # residual codebooks fitted after training (`models.residual_codebooks`): stages per row
    # after the VQ-VAE's code (0: the paper's one token per row), codes per stage
    residual_stages: int = 0
    residual_size: int = 256
    residual_base: str = "decoder"  # what the stages refine: "decoder" (y - ŷ) or "values" (y)

    def __post_init__(self):
        check_encoding(self.encoding)
        if self.residual_stages < 0 or (self.residual_stages and self.residual_size < 2):
            raise ConfigError("residual_stages must be >= 0 and residual_size >= 2")
        if self.residual_base not in BASES:
            raise ConfigError(f"residual_base must be one of {', '.join(BASES)}, got {self.residual_base!r}")


@dataclass
class DiffusionStageConfig:
    run: str = "runs/default"      # reads <run>/tokens, writes <run>/diffusion/
    data: str = "data/prepared"    # used to encode tokens when <run>/tokens is missing
    model: DiffusionConfig = field(default_factory=lambda: DiffusionConfig(vocab_size=0, seq_len=0))
    schedule: TrainSchedule = field(default_factory=lambda: TrainSchedule(
        epochs=10**6, max_steps=50_000, batch_size=256, lr=1e-4, warmup_steps=5000, checkpoint_every=2000))
    resources: TrainResources = field(default_factory=TrainResources)
    amp: bool = True
    # a diffusion export (model.pt) of the same shape whose weights start the training
    # (a sweep trial adapts its run's model to the trial's new point embedding)
    init_from: str = ""
    # "points": condition on the aligned point embedding z_P (<run>/align/condition_bank.npz,
    # with the null condition for a share cond_drop_prob of rows, so the same model also
    # samples unconditionally); "none": unconditional only; "auto": points when the bank exists
    condition: str = "auto"
    # with the point condition: the share of training rows conditioned on one of the bank's
    # ground-truth draws (the rest on a predicted view's embedding); None draws uniformly
    # over all the bank's embeddings (2 ground-truth draws against 4 views by default, so
    # two rows in three saw a blurred cloud's embedding)
    truth_share: float | None = None

    def __post_init__(self):
        if self.truth_share is not None and not 0.0 <= self.truth_share <= 1.0:
            raise ConfigError(f"diffusion: truth_share must be in [0, 1] or null, got {self.truth_share}")


IMAGE2POINTS_MODES = ("base", "lora")


@dataclass
class ImageToPointsStageConfig:
    """Image -> coarse point cloud. mode "base" trains every weight (the stand-in for a
    pretrained backbone such as Dens3R) into <run>/image2points_base/; mode "lora"
    starts from `base_checkpoint` and trains LoRA adapters on the backbone's attention
    q/v projections (plus the point decoder when lora.train_decoder) into <run>/image2points/."""
    mode: str = "base"
    data: str = "data/prepared"
    run: str = "runs/default"
    base_checkpoint: str = ""      # lora: default <run>/image2points_base/model.pt
    model: ImageToPointsConfig = field(default_factory=ImageToPointsConfig)
    lora: LoRAConfig = field(default_factory=LoRAConfig)
    target_points: int = 2048      # ground-truth surface points in each Chamfer term
    augment: AugmentConfig = field(default_factory=AugmentConfig)  # dense decoder: the photo-like repaint
    schedule: TrainSchedule = field(default_factory=lambda: TrainSchedule(
        epochs=100, batch_size=64, lr=1e-4, warmup_steps=1000, checkpoint_every=2000))
    resources: TrainResources = field(default_factory=TrainResources)
    amp: bool = True


@dataclass
class AlignStageConfig:
    """UA-DGCNN (importance + resampling + geometric encoder) and the causal CAD
    sequence encoder, trained together: symmetric InfoNCE between z_S and z_P plus the
    importance loss against the stored sharp-edge distances. Writes <run>/align/."""
    data: str = "data/prepared"
    run: str = "runs/default"      # reads <run>/tokens
    point: UADGCNNConfig = field(default_factory=UADGCNNConfig)
    sequence: ContrastiveConfig = field(default_factory=lambda: ContrastiveConfig(vocab_size=0, seq_len=0))
    importance_weight: float = 1.0
    jitter: float = 0.005          # Gaussian noise on the training clouds (predicted clouds are noisy)
    # InfoNCE over all DDP ranks' pairs (all-gathered); False: each rank's own batch only
    global_negatives: bool = True
    bank_draws: int = 2            # condition bank: resampled draws per ground-truth cloud (+ one per view)
    bank: BankResources = field(default_factory=BankResources)
    # retrieval top-1 on this split at every checkpoint, reported as heldout_retrieval
    # ("" = only once, after training); a sweep's early stopping ranks trials by it
    heldout_split: str = ""
    schedule: TrainSchedule = field(default_factory=lambda: TrainSchedule(
        epochs=300, batch_size=64, lr=1e-3, warmup_steps=500, checkpoint_every=2000))
    resources: TrainResources = field(default_factory=TrainResources)
    amp: bool = True


CODEBOOK_SIZES = {"paper": {"eb": 512, "sp": 1024, "cc": 1024},
                  "cpu": {"eb": 256, "sp": 512, "cc": 512},
                  "tiny": {"eb": 16, "sp": 32, "cc": 32}}
PROFILES = tuple(CODEBOOK_SIZES)
_CPU_RESOURCES = dict(num_workers=2, cpus_per_worker=1.0, use_gpu=False, max_failures=2)


# residual stages per row and what they refine: what each level needs to keep its parameters
# within DeepCAD's 3 of 256 levels on held-out parts (docs/codebooks.md)
RESIDUAL_STAGES = {"eb": 6, "sp": 3, "cc": 3}
RESIDUAL_BASES = {"eb": "values", "sp": "decoder", "cc": "values"}


def vqvae_profile(name: str, level: str) -> VQVAEStageConfig:
    if name not in CODEBOOK_SIZES:
        raise ConfigError(f"unknown profile {name!r}; known: {', '.join(PROFILES)}")
    k = CODEBOOK_SIZES[name][level]
    if name == "paper":
        return VQVAEStageConfig(level=level, model=VQVAEConfig(level=level, codebook_size=k),
                                residual_stages=RESIDUAL_STAGES[level], residual_base=RESIDUAL_BASES[level])
    if name == "cpu":
        return VQVAEStageConfig(
            level=level, model=VQVAEConfig(level=level, width=128, depth=2, heads=4, dropout=0.0,
                                           codebook_size=k, code_dim=32),
            schedule=TrainSchedule(epochs=10**6, max_steps=1500, batch_size=64, lr=1e-3, warmup_steps=100,
                                   checkpoint_every=500, log_every=50),
            resources=TrainResources(**_CPU_RESOURCES), residual_stages=RESIDUAL_STAGES[level],
            residual_base=RESIDUAL_BASES[level])
    return VQVAEStageConfig(
        level=level, model=VQVAEConfig(level=level, width=32, depth=1, heads=2, dropout=0.0,
                                       codebook_size=k, code_dim=8),
        schedule=TrainSchedule(epochs=10**6, max_steps=40, batch_size=16, lr=2e-3, warmup_steps=5,
                               checkpoint_every=20, log_every=10),
        resources=TrainResources(num_workers=1, cpus_per_worker=1.0, use_gpu=False, max_failures=1),
        restart_every=20, residual_stages=1, residual_size=16)


def diffusion_profile(name: str) -> DiffusionStageConfig:
    if name not in CODEBOOK_SIZES:
        raise ConfigError(f"unknown profile {name!r}; known: {', '.join(PROFILES)}")
    if name == "paper":
        return DiffusionStageConfig()
    if name == "cpu":
        return DiffusionStageConfig(
            # the condition as 4 cross-attention tokens and in adaLN: on the cpu run's held-out
            # models the denoiser uses it (jobs/diagnose.py; docs/shipped-model.md)
            model=DiffusionConfig(vocab_size=0, seq_len=0, width=128, depth=3, heads=4, cond_dim=128,
                                  cond_tokens=4, cond_adaln=True),
            truth_share=0.5,
            schedule=TrainSchedule(epochs=10**6, max_steps=2500, batch_size=32, lr=1e-3, warmup_steps=200,
                                   checkpoint_every=500, log_every=50),
            resources=TrainResources(**_CPU_RESOURCES))
    return DiffusionStageConfig(
        # one condition token: at this size and step count, more condition tokens + adaLN
        # learned the sequences' structure less well (docs/training.md, Profiles)
        model=DiffusionConfig(vocab_size=0, seq_len=0, width=32, depth=1, heads=2, cond_dim=32),
        schedule=TrainSchedule(epochs=10**6, max_steps=40, batch_size=16, lr=2e-3, warmup_steps=5,
                               checkpoint_every=20, log_every=10),
        resources=TrainResources(num_workers=1, cpus_per_worker=1.0, use_gpu=False, max_failures=1))


def image2points_profile(name: str, mode: str = "base") -> ImageToPointsStageConfig:
    if name not in CODEBOOK_SIZES:
        raise ConfigError(f"unknown profile {name!r}; known: {', '.join(PROFILES)}")
    if mode not in IMAGE2POINTS_MODES:
        raise ConfigError(f"unknown image2points mode {mode!r}; known: {', '.join(IMAGE2POINTS_MODES)}")
    if name == "paper":
        return ImageToPointsStageConfig(mode=mode, model=ImageToPointsConfig(n_points=4096),
                                        target_points=4096)
    if name == "cpu":
        return ImageToPointsStageConfig(
            mode=mode, model=ImageToPointsConfig(image_size=128, patch_size=16, width=128, depth=4, heads=4,
                                                 n_points=1024, n_queries=64, decoder_depth=2, dense_size=64,
                                                 dense_channels=16),
            target_points=1024,
            schedule=TrainSchedule(epochs=10**6, max_steps=800 if mode == "base" else 300, batch_size=16,
                                   lr=1e-3 if mode == "base" else 5e-4, warmup_steps=100,
                                   checkpoint_every=500, log_every=50),
            resources=TrainResources(**_CPU_RESOURCES))
    return ImageToPointsStageConfig(
        mode=mode, model=ImageToPointsConfig(image_size=32, patch_size=8, width=32, depth=2, heads=2,
                                             n_points=128, n_queries=16, decoder_depth=1, dense_size=16,
                                             dense_channels=8),
        lora=LoRAConfig(r=4, alpha=8), target_points=128,
        schedule=TrainSchedule(epochs=10**6, max_steps=20, batch_size=8, lr=2e-3, warmup_steps=2,
                               checkpoint_every=10, log_every=5),
        resources=TrainResources(num_workers=1, cpus_per_worker=1.0, use_gpu=False, max_failures=1))


def align_profile(name: str) -> AlignStageConfig:
    if name not in CODEBOOK_SIZES:
        raise ConfigError(f"unknown profile {name!r}; known: {', '.join(PROFILES)}")
    if name == "paper":
        return AlignStageConfig(point=UADGCNNConfig(n_out=2048),
                                sequence=ContrastiveConfig(vocab_size=0, seq_len=0, bootstrap_points=2048))
    if name == "cpu":
        return AlignStageConfig(
            # the importance net's EdgeConvs dominate the cost: 512 points, k 10 and narrow
            # layers keep the stage's throughput near the other cpu stages' (docs/training.md)
            point=UADGCNNConfig(k=10, edge_dims=(16, 16, 32, 32), encoder_edge_dims=(32, 32, 64, 64),
                                embed_dim=256, out_dim=128, n_out=256),
            # init_temperature 0.03, not CLIP's 0.07: the cpu sweep's best trials started near
            # 0.03 (docs/sweeps.md)
            sequence=ContrastiveConfig(vocab_size=0, seq_len=0, width=128, depth=2, heads=4, embed_dim=128,
                                       bootstrap_points=512, init_temperature=0.03),
            schedule=TrainSchedule(epochs=10**6, max_steps=800, batch_size=32, lr=1e-3, warmup_steps=100,
                                   checkpoint_every=500, log_every=50),
            resources=TrainResources(**_CPU_RESOURCES))
    return AlignStageConfig(
        point=UADGCNNConfig(k=8, edge_dims=(16, 16, 16, 16), encoder_edge_dims=(16, 16), embed_dim=32,
                            out_dim=32, n_out=64),
        sequence=ContrastiveConfig(vocab_size=0, seq_len=0, width=32, depth=1, heads=2, embed_dim=32,
                                   bootstrap_points=128),
        bank_draws=1,
        schedule=TrainSchedule(epochs=10**6, max_steps=20, batch_size=8, lr=2e-3, warmup_steps=2,
                               checkpoint_every=10, log_every=5),
        resources=TrainResources(num_workers=1, cpus_per_worker=1.0, use_gpu=False, max_failures=1))


# the stages a whole run trains, in order (jobs/run_all.py, jobs/train_shipped.py: --stage-steps)
STAGES = ("vqvae", "image2points_base", "image2points", "align", "diffusion")


def stage_caps(max_steps: int, spec: str) -> dict:
    """{stage: step cap (0: the profile's)} from --max-steps and "stage=n,..." (ValueError names the bad part)."""
    caps = {name: max_steps for name in STAGES}
    for part in filter(None, (p.strip() for p in spec.split(","))):
        name, _, value = part.partition("=")
        if name not in STAGES:
            raise ValueError(f"--stage-steps: unknown stage {name!r}; known: {', '.join(STAGES)}")
        if not value.isdigit():
            raise ValueError(f"--stage-steps: {part!r} needs a step count (stage=n, n >= 0)")
        caps[name] = int(value)
    return caps


def apply_overrides(cfg, overrides: dict, where: str = "config"):
    """A copy of dataclass `cfg` with a nested mapping of fields replaced (unknown keys
    are an error)."""
    updates = {}
    for key, value in overrides.items():
        fields = {f.name: f for f in dataclasses.fields(cfg)}
        if key not in fields:
            raise ConfigError(f"{where}: unknown key {key!r}; known: {', '.join(sorted(fields))}")
        current = getattr(cfg, key)
        if dataclasses.is_dataclass(current):
            if isinstance(value, type(current)):  # code handing over a whole built config
                updates[key] = value
            elif isinstance(value, dict):
                updates[key] = apply_overrides(current, value, f"{where}.{key}")
            else:
                raise ConfigError(f"{where}.{key}: expected a mapping, got {value!r}")
        else:
            updates[key] = checked_value(typing.get_type_hints(type(cfg))[key], value, f"{where}.{key}")
    return dataclasses.replace(cfg, **updates)


__all__ = ["TrainSchedule", "TrainResources", "BankResources", "VQVAEStageConfig", "DiffusionStageConfig",
           "ImageToPointsStageConfig", "AlignStageConfig", "vqvae_profile", "diffusion_profile",
           "image2points_profile", "align_profile", "apply_overrides", "PROFILES", "from_dict"]
