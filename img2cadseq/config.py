"""Dataclass configs, one per stage, with the paper's values as defaults.

A config file (JSON or YAML) holds a mapping with the same nested keys; unknown keys are
an error (a typo must not silently fall back to a default). Resources (CPUs per Ray
worker or actor) live here and nowhere else: on 2 CPUs several Ray defaults deadlock
(docs/data.md), so every stage sizes its slots from its config.
"""
from __future__ import annotations

import dataclasses
import json
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, get_type_hints

import yaml


class ConfigError(ValueError):
    """A config file or option that cannot be used (one-line message)."""


class InputError(ConfigError):
    """An input file the reconstructor cannot use: an image, a point file, a scan
    (one-line reason; exit code 2 in the CLI, a JSON 400 from the server)."""


@dataclass
class RecordConfig:
    """What one prepared model holds (the paper's settings by default)."""
    n_points: int = 4096
    n_views: int = 4
    image_size: int = 224
    linear_deflection: float = 0.001   # in normalised units
    angular_deflection: float = 0.1    # radians
    sharp_angle_deg: float = 30.0      # faces meeting at more than this form a sharp edge
    elevation_range: tuple[float, float] = (-20.0, 60.0)
    camera_distance: float = 3.0       # with the 45 degree view, a 1.15-radius sphere fits the frame
    view_angle_deg: float = 45.0
    render: bool = True
    layer_size: int = 96               # dense targets: front/back ray hits on a layer_size^2 grid per view
    seed: int = 0                      # with the model id, seeds its points and cameras


@dataclass
class CurationConfig:
    """CAD-220K: ABC models binned by face count, then downsampled per tier."""
    tier_edges: tuple[int, ...] = (10, 50, 100)  # tiers 1-10, 11-50, 51-100, >100 faces
    tier_targets: tuple[int, ...] = (40_000, 120_000, 30_000, 30_000)
    total: int | None = None           # default: min(sum(targets), models that read)
    seed: int = 0


@dataclass
class DataResources:
    """Ray slots of the prepare job; the defaults fit a 2-CPU machine."""
    num_cpus: int | None = None        # for a private local instance; None = all cores
    workers: int = 2                   # actors building records
    cpus_per_worker: float = 0.5       # < 1 leaves CPU slots for Ray Data's own tasks
    batches_in_flight: int = 2         # ray_data: shards queued per actor (1 leaves gaps)
    executor: str = "ray_data"         # ray_data | actors (plain actors: less start-up, docs/data.md)
    model_timeout_s: float | None = 60.0  # per model, far above a record's build time (docs/data.md); past it: a Timeout error row. None: no limit


@dataclass
class PrepareConfig:
    source: str = "synth"              # synth | deepcad | abc | printcad
    input: str | None = None           # folder (deepcad, abc, printcad); unused for synth
    output: str = "data/prepared"
    shard_size: int = 8                # models per parquet shard (one actor call)
    limit: int | None = None           # first N models only (sorted by id)
    synth_n: int = 300
    synth_seed: int = 0
    synth_generator: str = "families"  # families | random | mix (synth.generators)
    synth_families: tuple[str, ...] = ()  # a subset of synth.families.FAMILIES (empty: all)
    split_file: str | None = None      # default: <input>/train_val_test_split.json if present
    curate: bool = False               # abc: curate CAD-220K tiers first
    record: RecordConfig = field(default_factory=RecordConfig)
    curation: CurationConfig = field(default_factory=CurationConfig)
    resources: DataResources = field(default_factory=DataResources)


def from_dict(cls, data: dict[str, Any], where: str = "config"):
    """Build dataclass `cls` from a nested mapping, rejecting unknown keys."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a mapping, got {type(data).__name__}")
    hints = get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {', '.join(unknown)}; known: {', '.join(sorted(names))}")
    values = {}
    for key, value in data.items():
        hint = hints[key]
        if dataclasses.is_dataclass(hint):
            values[key] = from_dict(hint, value, f"{where}.{key}")
        else:
            values[key] = checked_value(hint, value, f"{where}.{key}")
    return cls(**values)


def checked_value(hint, value, where: str):
    """`value` as the field's type `hint` wants it, or ConfigError naming `where`.

    int: an integer (2.0 is 2); float: a number (a YAML "1e-4", which PyYAML reads as a
    string, too); bool, str: exactly; `X | None`: None or X; tuple: a list or tuple (its
    items checked when the hint says their type). A scalar number must not be negative:
    every count, size, rate and time in these configs is >= 0.
    """
    args = typing.get_args(hint)
    if type(None) in args:
        if value is None:
            return None
        rest = [a for a in args if a is not type(None)]
        hint = rest[0] if len(rest) == 1 else hint
    origin = typing.get_origin(hint) or hint
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        items = [a for a in typing.get_args(hint) if a is not Ellipsis]
        if not items:
            return tuple(value)
        if Ellipsis not in typing.get_args(hint) and len(value) != len(items):
            raise ConfigError(f"{where}: expected {len(items)} values, got {len(value)}")
        return tuple(_scalar(items[min(i, len(items) - 1)], v, f"{where}[{i}]", signed=True)
                     for i, v in enumerate(value))
    if hint in (int, float, str, bool):
        return _scalar(hint, value, where)
    return value


def _scalar(hint, value, where: str, signed: bool = False):
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    number = value
    if hint is float and isinstance(value, str):
        try:
            number = float(value)
        except ValueError:
            pass
    if isinstance(number, bool) or not isinstance(number, (int, float)) or number != number:
        raise ConfigError(f"{where}: expected {'an integer' if hint is int else 'a number'}, got {value!r}")
    if hint is int:
        if number != int(number):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        number = int(number)
    else:
        number = float(number)
    if not signed and number < 0:
        raise ConfigError(f"{where}: must not be negative, got {value!r}")
    return number


def to_dict(config) -> dict:
    return json.loads(json.dumps(dataclasses.asdict(config)))


def read_config_file(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such config file")
    text = path.read_text()
    try:
        if path.suffix.lower() in (".yaml", ".yml"):
            data = yaml.safe_load(text) or {}
        else:
            data = json.loads(text)
    except Exception as e:  # a parse error, whatever the parser's class
        raise ConfigError(f"{path}: not a valid config file: {str(e).splitlines()[0]}") from None
    return data
