"""`img2cadseq serve`: the Ray Serve application on this machine."""
from __future__ import annotations

from img2cadseq.commands.common import GROUP_HELP


def register(top) -> None:
    p = top.add_parser("serve", help=GROUP_HELP["serve"])
    p.add_argument("--checkpoint", help="run folder to serve (default: the config's; none there: the shipped model)")
    p.add_argument("--config", help="a Serve config file (default: serve/config.yaml of the package)")
    p.add_argument("--host", help="address to bind (default: the config's, 127.0.0.1)")
    p.add_argument("--port", type=int, help="port (default: the config's, 8000)")
    p.set_defaults(func=run_serve)


def run_serve(args) -> int:
    from serve.app import serve_forever  # Ray Serve: loaded only by the command that serves
    return serve_forever(config=args.config, run=args.checkpoint, host=args.host, port=args.port)
