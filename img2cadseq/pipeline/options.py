"""The sampler options of a reconstruction, shared by the command line, its --config file,
the sampler sweep and the server."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from img2cadseq.config import ConfigError


@dataclass
class ReconstructOptions:
    """The sampler options of `reconstruct`, also the keys of its --config file (a sampler
    sweep's best.json) and the parameters of a sampler sweep."""
    candidates: int = 8      # token sequences sampled and ranked
    steps: int = 10          # diffusion sampling steps (as the server: benchmarks/bench_serve.py)
    truncation: float = 0.8
    guidance: float = 1.0    # classifier-free guidance scale (1 = none)
    snap: bool = True        # snap each candidate (candidates.snap_candidate); --no-snap: off
    fit: bool = True         # fit the best candidates to the cloud (candidates.fit_candidate); --no-fit: off
    fit_candidates: int = 2  # how many of the best valid candidates are fitted

    @classmethod
    def build(cls, values: dict, where: str) -> "ReconstructOptions":
        """From a mapping (unknown keys, wrong types and out-of-range values: ConfigError)."""
        fields = {f.name: f.type for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - set(fields))
        if unknown:
            raise ConfigError(f"{where}: unknown key {unknown[0]!r}; known: {', '.join(fields)}")
        out = {}
        for key, value in values.items():
            if fields[key] in (bool, "bool"):
                if not isinstance(value, bool):
                    raise ConfigError(f"{where}: {key}: expected true or false, got {value!r}")
                out[key] = value
                continue
            integer = fields[key] in (int, "int")
            if isinstance(value, bool) or not isinstance(value, (int, float)) or (integer and value != int(value)):
                raise ConfigError(f"{where}: {key}: expected {'an integer' if integer else 'a number'}, got {value!r}")
            out[key] = int(value) if integer else float(value)
        opts = cls(**out)
        if opts.candidates < 1:
            raise ConfigError(f"{where}: candidates must be at least 1")
        if opts.fit_candidates < 1:
            raise ConfigError(f"{where}: fit_candidates must be at least 1")
        if opts.steps < 1:
            raise ConfigError(f"{where}: steps must be at least 1")
        if not 0 < opts.truncation <= 1:
            raise ConfigError(f"{where}: truncation must be in (0, 1]")
        if not opts.guidance > 0:
            raise ConfigError(f"{where}: guidance must be positive")
        return opts
