"""The serving application's settings: the `args` block of serve/config.yaml, checked
key by key (an unknown key, a wrong type or a bad value is one line naming the key). The
chain's options (`args.sampler`) are `ReconstructOptions`, the command line's, with its
defaults; a request may change candidates, steps, snap and fit within `limits`."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from img2cadseq.config import ConfigError
from img2cadseq.geometry.scan import DEFAULT_MAX_TRIANGLES
from img2cadseq.pipeline.options import ReconstructOptions

CONFIG_FILE = Path(__file__).with_name("config.yaml")
DEPLOYMENTS = ("Ingress", "PredictClouds", "Sampler", "CompileRank")


@dataclass
class Limits:
    max_upload_bytes: int = 20_000_000
    max_body_bytes: int = 100_000_000
    max_pixels: int = 40_000_000
    max_triangles: int = DEFAULT_MAX_TRIANGLES   # a larger scan is refused from its header
    max_batch_files: int = 64
    max_candidates: int = 16
    max_steps: int = 100
    request_timeout_s: float = 120.0
    max_inflight: int = 32


@dataclass
class ResultSettings:
    dir: str = "serve_results"
    max_age_s: float = 86_400.0
    max_bytes: int = 2_000_000_000


@dataclass
class DeploymentSettings:
    num_cpus: float = 0.25
    num_gpus: float = 0.0
    num_replicas: int | None = 1
    max_ongoing_requests: int | None = None
    max_batch_size: int = 1
    batch_wait_timeout_s: float = 0.0
    torch_threads: int = 1
    autoscaling_config: dict | None = None
    env: dict = field(default_factory=dict)   # environment variables of the replicas

    def options(self) -> dict:
        """Keyword arguments of `Deployment.options`."""
        actor = {"num_cpus": self.num_cpus, "num_gpus": self.num_gpus}
        if self.env:
            actor["runtime_env"] = {"env_vars": {str(k): str(v) for k, v in self.env.items()}}
        out = {"ray_actor_options": actor}
        if self.autoscaling_config:
            out["autoscaling_config"] = dict(self.autoscaling_config)
        else:
            out["num_replicas"] = self.num_replicas
        if self.max_ongoing_requests:
            out["max_ongoing_requests"] = self.max_ongoing_requests
        return out


@dataclass
class ServeSettings:
    run: str = ""                  # "": the model shipped with the package (runs.SHIPPED_RUN)
    sampler: ReconstructOptions = field(default_factory=ReconstructOptions)
    limits: Limits = field(default_factory=Limits)
    results: ResultSettings = field(default_factory=ResultSettings)
    deployments: dict = field(default_factory=dict)   # name -> DeploymentSettings

    def deployment(self, name: str) -> DeploymentSettings:
        return self.deployments.get(name) or DeploymentSettings()

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def _build(cls, values, where: str):
    if not isinstance(values, dict):
        raise ConfigError(f"{where}: expected a mapping, got {type(values).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs = {}
    for key, value in values.items():
        if key not in fields:
            raise ConfigError(f"{where}.{key}: unknown key; known: {', '.join(fields)}")
        default = getattr(cls(), key)
        kwargs[key] = _check(value, default, f"{where}.{key}")
    return cls(**kwargs)


def _check(value, default, where: str):
    if isinstance(default, bool) and not isinstance(value, bool):
        raise ConfigError(f"{where}: expected true or false, got {value!r}")
    if isinstance(default, bool) or default is None or isinstance(default, (dict, str)):
        if isinstance(default, str) and not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        if isinstance(default, dict) and not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping, got {value!r}")
        return value
    if isinstance(default, int) and not (isinstance(value, int) and not isinstance(value, bool)):
        raise ConfigError(f"{where}: expected an integer, got {value!r}")
    if isinstance(default, float) and not (isinstance(value, (int, float)) and not isinstance(value, bool)):
        raise ConfigError(f"{where}: expected a number, got {value!r}")
    if value < 0:
        raise ConfigError(f"{where}: must not be negative, got {value!r}")
    return value


def parse_settings(args: dict | None) -> ServeSettings:
    args = dict(args or {})
    known = {f.name for f in dataclasses.fields(ServeSettings)}
    for key in args:
        if key not in known:
            raise ConfigError(f"args.{key}: unknown key; known: {', '.join(sorted(known))}")
    settings = ServeSettings(
        run=_check(args.get("run", ""), "", "args.run"),
        sampler=_options(args.get("sampler", {})),
        limits=_build(Limits, args.get("limits", {}), "args.limits"),
        results=_build(ResultSettings, args.get("results", {}), "args.results"))
    deployments = args.get("deployments", {}) or {}
    if not isinstance(deployments, dict):
        raise ConfigError("args.deployments: expected a mapping of deployment name -> settings")
    for name, values in deployments.items():
        if name not in DEPLOYMENTS:
            raise ConfigError(f"args.deployments.{name}: unknown deployment; known: {', '.join(DEPLOYMENTS)}")
        values = dict(values or {})
        if "num_replicas" in values and values.get("autoscaling_config"):
            raise ConfigError(f"args.deployments.{name}: give num_replicas or autoscaling_config, not both")
        settings.deployments[name] = _build(DeploymentSettings, values, f"args.deployments.{name}")
    lim = settings.limits
    for key in ("max_upload_bytes", "max_body_bytes", "max_pixels", "max_triangles", "max_batch_files",
                "max_candidates", "max_steps", "max_inflight"):
        if getattr(lim, key) < 1:
            raise ConfigError(f"args.limits.{key}: must be at least 1")
    o = settings.sampler
    if not 1 <= o.candidates <= lim.max_candidates:
        raise ConfigError("args.sampler: candidates must be between 1 and limits.max_candidates")
    if not 1 <= o.steps <= lim.max_steps:
        raise ConfigError("args.sampler: steps must be between 1 and limits.max_steps")
    if not 0 <= o.retrieved <= lim.max_candidates:
        raise ConfigError("args.sampler: retrieved must be between 0 and limits.max_candidates")
    if not 1 <= o.fit_candidates <= lim.max_candidates:
        raise ConfigError("args.sampler: fit_candidates must be between 1 and limits.max_candidates")
    return settings


def _options(values) -> ReconstructOptions:
    if not isinstance(values, dict):
        raise ConfigError(f"args.sampler: expected a mapping, got {type(values).__name__}")
    return ReconstructOptions.build(values, "args.sampler")


def read_config(path: str | Path | None = None) -> tuple[dict, dict]:
    """(the whole Serve config, the one application's entry) of a config file."""
    path = Path(path) if path else CONFIG_FILE
    if not path.is_file():
        raise ConfigError(f"{path}: no such config file")
    try:
        config = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: not valid YAML ({' '.join(str(e).split())[:200]})") from None
    apps = (config or {}).get("applications") or []
    if len(apps) != 1 or not isinstance(apps[0], dict):
        raise ConfigError(f"{path}: expected exactly one entry under applications")
    return config, apps[0]
