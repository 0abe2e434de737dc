"""The `img2cadseq` command, assembled from its groups: one module each with
`register(subparsers)`. A command line loads only the module of the command it names
(the others are listed by their help line alone): each module imports what its
commands run (torch, Ray, OpenCascade), seconds of a start a `cad info` does not need."""
from __future__ import annotations

import importlib
import sys

from img2cadseq.cad.errors import CADError
from img2cadseq.commands.common import EXIT_BAD_INPUT, GROUP_HELP, OneLineParser, UsageError
from img2cadseq.config import ConfigError

# top-level command -> the module (img2cadseq.commands.<name>) that registers it
MODULES = {"cad": "cad", "data": "data", "train": "train", "generate": "train", "reconstruct": "reconstruct",
           "serve": "serve", "evaluate": "evaluate", "sweep": "sweep"}


def build_parser(argv: list[str] | None = None) -> OneLineParser:
    """The whole parser; given a command line, only its command's module is loaded and
    registered, the others stand in as their help line (a parse of that line is the same)."""
    chosen = None if argv is None else next((a for a in argv if not a.startswith("-")), "")
    parser = OneLineParser(prog="img2cadseq", description="Img2CADSeq: images to editable CAD.")
    top = parser.add_subparsers(dest="group", required=True)
    registered: set[str] = set()
    for name in GROUP_HELP:
        module = MODULES[name]
        if chosen is None or MODULES.get(chosen) == module:
            if module not in registered:  # one module may register several commands (train, generate)
                importlib.import_module(f"img2cadseq.commands.{module}").register(top)
                registered.add(module)
        else:
            top.add_parser(name, help=GROUP_HELP[name])
    return parser


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser(argv).parse_args(argv)
    try:
        return args.func(args)
    except (CADError, ConfigError, UsageError, OSError) as e:
        print(f"img2cadseq: error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
