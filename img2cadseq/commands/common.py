"""What every command shares: the exit status for bad input, the usage error, and a
parser whose mistakes are one line."""
from __future__ import annotations

import argparse

EXIT_BAD_INPUT = 2

# each top-level command's one-line help, in --help's order: the top level lists them without
# importing the modules that register them (commands/__init__.py)
GROUP_HELP = {
    "cad": "CAD programs, solids and files",
    "data": "prepared datasets (Ray Data)",
    "train": "train a stage on Ray Train",
    "generate": "unconditional parts from a trained run -> STEP, JSON, contact sheet "
                "(valid solids only, unless --raw)",
    "reconstruct": "an image, a scan (mesh) or a point cloud -> STEP, DeepCAD JSON and "
                   "CadQuery script",
    "serve": "the batch-reconstruction HTTP endpoint (Ray Serve), as serve/config.yaml",
    "evaluate": "the paper's metrics on a run's held-out split, baselines beside it",
    "sweep": "a Ray Tune sweep: the alignment's lambda/beta/temperature, or the sampler's "
             "options; results.csv, best.json and a plot in RUN/sweep/NAME",
}


class UsageError(Exception):
    """A user mistake that is not about CAD content (a bad path or option)."""


class OneLineParser(argparse.ArgumentParser):
    """Option mistakes get the same one-line error and exit status 2 as bad input."""

    def error(self, message: str):
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message} (see --help)\n")
