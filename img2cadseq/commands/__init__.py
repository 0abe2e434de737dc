"""The `img2cadseq` command, assembled from its groups: one module each with
`register(subparsers)`, in the order `--help` lists them."""
from __future__ import annotations

import sys

from img2cadseq.cad.errors import CADError
from img2cadseq.commands import cad, data, evaluate, reconstruct, serve, sweep, train
from img2cadseq.commands.common import EXIT_BAD_INPUT, OneLineParser, UsageError
from img2cadseq.config import ConfigError

COMMANDS = (cad, data, train, reconstruct, serve, evaluate, sweep)


def build_parser() -> OneLineParser:
    parser = OneLineParser(prog="img2cadseq", description="Img2CADSeq: images to editable CAD.")
    top = parser.add_subparsers(dest="group", required=True)
    for command in COMMANDS:
        command.register(top)
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (CADError, ConfigError, UsageError, OSError) as e:
        print(f"img2cadseq: error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
