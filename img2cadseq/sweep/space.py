"""A sweep's search space and settings: read from `default.yaml` and a user's config file,
checked (unknown names, empty or inverted ranges, wrong types) before anything starts,
and turned into Tune's param_space.

Each parameter maps to where it goes: an alignment parameter to its key in the stage config
(`ALIGN_PARAMS`), a sampler parameter to the reconstructor's option of the same name.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

from img2cadseq.config import ConfigError, read_config_file

DEFAULT_CONFIG = Path(__file__).with_name("default.yaml")
STAGES = ("align", "sampler")

# sweep parameter -> its path in AlignStageConfig
ALIGN_PARAMS = {"lam": ("point", "lam"), "beta": ("point", "beta"),
                "temperature": ("sequence", "init_temperature"),
                "learnable_temperature": ("sequence", "learnable_temperature"),
                "importance_weight": ("importance_weight",)}
# sweep parameter -> type (the reconstructor's options: `img2cadseq reconstruct --config`)
SAMPLER_PARAMS = {"guidance": float, "truncation": float, "steps": int, "candidates": int}
DOMAINS = ("uniform", "loguniform", "randint", "choice", "grid")


@dataclass
class Domain:
    kind: str          # one of DOMAINS
    values: tuple      # (low, high) for the ranges, the values for choice and grid

    @property
    def log_scale(self) -> bool:
        return self.kind == "loguniform"

    def to_tune(self):
        from ray import tune  # Ray: loaded only where it is needed
        if self.kind == "grid":
            return tune.grid_search(list(self.values))
        if self.kind == "choice":
            return tune.choice(list(self.values))
        return getattr(tune, self.kind)(*self.values)


@dataclass
class SweepSettings:
    max_concurrent_trials: int = 2
    trial_cpus: float = 0.05
    cpus_per_worker: float = 0.95
    reports: int = 4
    grace_period: int = 2
    reduction_factor: int = 2
    heldout_models: int = 8
    heldout_split: str = "val"
    objective_candidates: int = 4
    objective_steps: int = 10
    objective_seeds: int = 2
    invalid_chamfer: float = 1.0
    diffusion_steps: int = -1
    include_default: bool = True
    seed: int = 0

    def check(self) -> None:
        positive = ("max_concurrent_trials", "reports", "grace_period", "heldout_models", "objective_candidates",
                    "objective_steps", "objective_seeds")
        for key in positive:
            if getattr(self, key) < 1:
                raise ConfigError(f"settings.{key}: must be at least 1, not {getattr(self, key)}")
        if self.reduction_factor < 2:
            raise ConfigError(f"settings.reduction_factor: must be at least 2, not {self.reduction_factor}")
        if not self.trial_cpus > 0 or not self.cpus_per_worker > 0:
            raise ConfigError("settings.trial_cpus and settings.cpus_per_worker: must be positive")
        if self.diffusion_steps < -1:
            raise ConfigError(f"settings.diffusion_steps: -1 (the profile's), 0 or a step count, not {self.diffusion_steps}")
        if self.heldout_split not in ("train", "val", "test"):
            raise ConfigError(f"settings.heldout_split: train, val or test, not {self.heldout_split!r}")


@dataclass
class SweepSpace:
    stage: str
    params: dict[str, Domain]
    settings: SweepSettings

    def param_space(self) -> dict:
        return {name: d.to_tune() for name, d in self.params.items()}

    def trials(self, num_samples: int) -> int:
        """How many trials a sweep of num_samples makes: each sample crosses every grid value."""
        n = num_samples
        for d in self.params.values():
            n *= len(d.values) if d.kind == "grid" else 1
        return n

    @property
    def has_grid(self) -> bool:
        return any(d.kind == "grid" for d in self.params.values())


def _number(value, where: str, integer: bool = False):
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"{where}: expected a number, got {value!r}")
    if integer and value != int(value):
        raise ConfigError(f"{where}: expected an integer, got {value!r}")
    return int(value) if integer else float(value)


def parse_domain(name: str, spec, where: str, value_type=None) -> Domain:
    """{kind: values} -> Domain; ConfigError (one line, naming `where`) for a bad one."""
    if not isinstance(spec, dict) or len(spec) != 1:
        raise ConfigError(f"{where}: expected one of {{{': ..., '.join(DOMAINS)}: ...}}, got {spec!r}")
    (kind, values), = spec.items()
    if kind not in DOMAINS:
        raise ConfigError(f"{where}: unknown kind {kind!r}; known: {', '.join(DOMAINS)}")
    if not isinstance(values, (list, tuple)):
        raise ConfigError(f"{where}.{kind}: expected a list, got {values!r}")
    if kind in ("choice", "grid"):
        if not values:
            raise ConfigError(f"{where}.{kind}: empty list of values")
        if value_type is not None:
            values = [_number(v, f"{where}.{kind}", value_type is int) if value_type in (int, float) else v
                      for v in values]
        return Domain(kind, tuple(values))
    if len(values) != 2:
        raise ConfigError(f"{where}.{kind}: expected [low, high], got {values!r}")
    integer = kind == "randint" or value_type is int
    low, high = (_number(v, f"{where}.{kind}", integer) for v in values)
    if low == high:
        raise ConfigError(f"{where}.{kind}: empty range [{low}, {high}] (use choice: [{low}] for one value)")
    if low > high:
        raise ConfigError(f"{where}.{kind}: inverted range [{low}, {high}] (low must be below high)")
    if kind == "loguniform" and low <= 0:
        raise ConfigError(f"{where}.{kind}: low must be positive for a log range, got {low}")
    if integer and kind != "randint":
        raise ConfigError(f"{where}: {name} takes integers: use randint, choice or grid")
    return Domain(kind, (low, high))


def load_space(stage: str, config: str | Path | None = None) -> SweepSpace:
    """The default space and settings, with `config` (a JSON/YAML file) over them."""
    if stage not in STAGES:
        raise ConfigError(f"unknown sweep stage {stage!r}; known: {', '.join(STAGES)}")
    base = read_config_file(DEFAULT_CONFIG)
    user = read_config_file(config) if config else {}
    where = str(config) if config else str(DEFAULT_CONFIG)
    if not isinstance(user, dict):
        raise ConfigError(f"{where}: expected a mapping at the top level")
    unknown = sorted(set(user) - {*STAGES, "settings"})
    if unknown:
        raise ConfigError(f"{where}: unknown section(s) {', '.join(unknown)}; known: {', '.join((*STAGES, 'settings'))}")
    raw = user.get(stage, base[stage])
    if not isinstance(raw, dict) or not raw:
        raise ConfigError(f"{where}: {stage}: expected a mapping of at least one parameter")
    known = ALIGN_PARAMS if stage == "align" else SAMPLER_PARAMS
    params = {}
    for name, spec in raw.items():
        if name not in known:
            raise ConfigError(f"{where}: {stage}.{name}: unknown parameter; known: {', '.join(known)}")
        value_type = SAMPLER_PARAMS.get(name) if stage == "sampler" else (
            bool if name == "learnable_temperature" else float)
        if value_type is bool and not (isinstance(spec, dict) and set(spec) <= {"choice", "grid"}):
            raise ConfigError(f"{where}: {stage}.{name}: a true/false parameter takes choice or grid")
        params[name] = parse_domain(name, spec, f"{where}: {stage}.{name}", value_type)
    settings_raw = {**base["settings"], **(user.get("settings") or {})}
    fields = {f.name: f for f in dataclasses.fields(SweepSettings)}
    bad = sorted(set(settings_raw) - set(fields))
    if bad:
        raise ConfigError(f"{where}: settings.{bad[0]}: unknown key; known: {', '.join(fields)}")
    for key, value in settings_raw.items():
        want = type(getattr(SweepSettings(), key))
        if want is float and isinstance(value, int) and not isinstance(value, bool):
            settings_raw[key] = float(value)
        elif not isinstance(value, want) or (want is int and isinstance(value, bool)):
            raise ConfigError(f"{where}: settings.{key}: expected {want.__name__}, got {value!r}")
    settings = SweepSettings(**settings_raw)
    settings.check()
    return SweepSpace(stage, params, settings)


def align_overrides(params: dict) -> dict:
    """{lam: 0.4, temperature: 0.05, ...} -> the nested AlignStageConfig keys they set: the
    shape of best.json, which `train align --config` reads. A temperature below the
    default floor lowers the floor with it."""
    out: dict = {}
    for name, value in params.items():
        path = ALIGN_PARAMS[name]
        node = out
        for key in path[:-1]:
            node = node.setdefault(key, {})
        node[path[-1]] = value
    t = params.get("temperature")
    if t is not None and isinstance(t, (int, float)) and 0 < t < 0.01:
        out["sequence"]["min_temperature"] = t
    return out
