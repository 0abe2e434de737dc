"""`img2cadseq data prepare` and `jobs/prepare_data.py`: options -> PrepareConfig -> prepare().

A config file (--config, JSON or YAML, keys as in `config.PrepareConfig`) is read
first; command-line options override it.
"""
from __future__ import annotations

import argparse
import sys

from img2cadseq.commands.common import GROUP_HELP
from img2cadseq.config import ConfigError, PrepareConfig, from_dict, read_config_file
from img2cadseq.data.merge import merge_prepared

# option -> (path in the config, type)
_OVERRIDES = {
    "source": (("source",), str), "input": (("input",), str), "output": (("output",), str),
    "n": (("synth_n",), int), "seed": (("synth_seed",), int),
    "generator": (("synth_generator",), str), "limit": (("limit",), int),
    "families": (("synth_families",), lambda v: [f for f in v.split(",") if f]),
    "shard_size": (("shard_size",), int), "split_file": (("split_file",), str),
    "points": (("record", "n_points"), int), "views": (("record", "n_views"), int),
    "image_size": (("record", "image_size"), int),
    "workers": (("resources", "workers"), int), "cpus_per_worker": (("resources", "cpus_per_worker"), float),
    "num_cpus": (("resources", "num_cpus"), int), "executor": (("resources", "executor"), str), "curation_total": (("curation", "total"), int),
    "model_timeout": (("resources", "model_timeout_s"), float),
}


def add_prepare_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--source", choices=("synth", "deepcad", "abc", "printcad"), help="default: synth")
    p.add_argument("--input", help="folder of models (deepcad, abc, printcad)")
    p.add_argument("--output", "-o", help="output folder (default data/prepared); a rerun resumes")
    p.add_argument("--config", help="JSON or YAML file with PrepareConfig keys")
    p.add_argument("--n", type=int, help="synth: number of generated parts (default 300)")
    p.add_argument("--seed", type=int, help="synth: generator seed")
    p.add_argument("--generator", choices=("families", "random", "mix"),
                   help="synth: families (default), random (CAD-Recode-style) or mix (even indices families, odd random)")
    p.add_argument("--families", metavar="NAME,...",
                   help="synth: only these part families (default: all 11; e.g. ring_washer,plate_holes)")
    p.add_argument("--limit", type=int, help="only the first N models (by id)")
    p.add_argument("--shard-size", type=int, help="models per shard (default 8)")
    p.add_argument("--split-file", help="official split JSON (default: <input>/train_val_test_split.json), or "
                                        "'cadprompt': the shipped held-out half of the cadprompt parts")
    p.add_argument("--points", type=int, help="points per model (default 4096)")
    p.add_argument("--views", type=int, help="rendered views per model (default 4)")
    p.add_argument("--image-size", type=int, help="view size in pixels (default 224)")
    p.add_argument("--no-render", action="store_true", help="skip the renders (programs and points only)")
    p.add_argument("--curate", action="store_true", help="abc: select CAD-220K face-count tiers first")
    p.add_argument("--curation-total", type=int, help="abc --curate: models to select (default: all tiers allow)")
    p.add_argument("--workers", type=int, help="Ray actors building records (default 2)")
    p.add_argument("--cpus-per-worker", type=float, help="Ray CPU slots per actor (default 0.5)")
    p.add_argument("--num-cpus", type=int, help="CPUs of the private local Ray instance (default: all)")
    p.add_argument("--executor", choices=("ray_data", "actors"),
                   help="ray_data (default): a Ray Data actor pool; actors: plain Ray actors (less start-up)")
    p.add_argument("--model-timeout", type=float, metavar="SECONDS",
                   help="time limit per model (default 60): past it the model is a Timeout error row")


def config_from_args(args: argparse.Namespace) -> PrepareConfig:
    data = read_config_file(args.config) if args.config else {}
    if not isinstance(data, dict):
        raise ConfigError(f"{args.config}: expected a mapping at the top level")
    for option, (path, kind) in _OVERRIDES.items():
        value = getattr(args, option)
        if value is None:
            continue
        node = data
        for key in path[:-1]:
            node = node.setdefault(key, {})
        node[path[-1]] = kind(value)
    if args.no_render:
        data.setdefault("record", {})["render"] = False
    if args.curate:
        data["curate"] = True
    cfg = from_dict(PrepareConfig, data)
    _check(cfg)
    return cfg


def _check(cfg: PrepareConfig) -> None:
    positive = {"shard_size": cfg.shard_size, "record.n_points": cfg.record.n_points,
                "record.n_views": cfg.record.n_views, "record.image_size": cfg.record.image_size,
                "record.layer_size": cfg.record.layer_size,
                "resources.workers": cfg.resources.workers}
    for name, value in positive.items():
        if not isinstance(value, int) or value < 1:
            raise ConfigError(f"{name} must be a positive integer, got {value!r}")
    if cfg.resources.executor not in ("ray_data", "actors"):
        raise ConfigError(f"resources.executor must be ray_data or actors, got {cfg.resources.executor!r}")
    if not cfg.resources.cpus_per_worker > 0:
        raise ConfigError("resources.cpus_per_worker must be > 0")
    if cfg.source == "synth" and cfg.synth_n < 1:
        raise ConfigError("synth_n must be at least 1")
    from img2cadseq.cad.errors import InvalidInputError
    from img2cadseq.synth.generators import GENERATORS, check_families  # OCC: loaded only where it is needed
    if cfg.synth_generator not in GENERATORS:
        raise ConfigError(f"synth_generator must be one of {', '.join(GENERATORS)}, got {cfg.synth_generator!r}")
    try:
        check_families(cfg.synth_families)
    except InvalidInputError as e:
        raise ConfigError(f"synth_families: {e}") from None
    from img2cadseq.data.prepare import check_model_timeout  # OCC: loaded only where it is needed
    check_model_timeout(cfg)


EXIT_JOB_FAILED = 1  # the job stopped (a full disk) or left shards unfinished; a rerun resumes


def run_prepare(args: argparse.Namespace) -> int:
    from img2cadseq.data.prepare import PrepareError, prepare  # OCC: loaded only where it is needed
    try:
        manifest = prepare(config_from_args(args))
    except PrepareError as e:
        print(f"img2cadseq: error: {e}", file=sys.stderr)
        return EXIT_JOB_FAILED
    unfinished = manifest["failures_by_reason"].get("ShardNotFinished", 0)
    if unfinished:
        print(f"img2cadseq: error: {unfinished} models are in shards that did not finish (ShardNotFinished in "
              f"{manifest['errors_table']}): rerun the same command to resume", file=sys.stderr)
        return EXIT_JOB_FAILED
    return 0


def register(top) -> None:
    data = top.add_parser("data", help=GROUP_HELP["data"]).add_subparsers(dest="command", required=True)
    p = data.add_parser("prepare", help="models -> parquet shards of points, renders and features")
    add_prepare_arguments(p)
    p.set_defaults(func=run_prepare)
    p = data.add_parser("merge", help="several prepared folders -> one (a training mix); splits are kept")
    p.add_argument("inputs", nargs="+", help="prepared folders (data prepare outputs)")
    p.add_argument("--output", "-o", required=True, help="a new folder")
    p.set_defaults(func=cmd_merge)


def cmd_merge(args) -> int:
    manifest = merge_prepared(args.inputs, args.output)
    counts = manifest["counts"]
    print(f"merged {len(args.inputs)} folders into {args.output}: {counts['records']} models "
          f"({', '.join(f'{k} {v}' for k, v in counts['by_split'].items())}), {counts['shards']} shards")
    return 0
