"""Export a trained run as the shipped model: `python jobs/export_model.py --run RUN
[--out img2cadseq/pretrained/cpu]` (weights and metadata only; see img2cadseq/runs/export.py).
`img2cadseq reconstruct` and the server use that folder when no --checkpoint is given."""
import argparse
import sys

from img2cadseq.config import ConfigError
from img2cadseq.runs.export import export_run
from img2cadseq.runs.layout import SHIPPED_RUN


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", required=True, help="a trained run folder (jobs/run_all.py)")
    ap.add_argument("--out", default=str(SHIPPED_RUN), help=f"destination (default {SHIPPED_RUN})")
    args = ap.parse_args(argv)
    try:
        manifest = export_run(args.run, args.out)
    except ConfigError as e:
        print(f"export_model: error: {e}", file=sys.stderr)
        return 2
    print(f"{len(manifest['files'])} files, {manifest['total_bytes'] / 1e6:.1f} MB in {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
