"""Diagnostic figures of a trained run (img2cadseq/eval/diagnostics.py says what each is):

    python jobs/diagnose.py --run RUN [--data DATA] [--split test] [--max-models 0] [--real REAL] [--out RUN/diagnostics]

writes OUT/diagnostics.json and OUT/diagnostics.md."""
import argparse
import json
import sys
from pathlib import Path

from img2cadseq.config import ConfigError
from img2cadseq.eval.diagnostics import diagnose, diagnostics_markdown


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", required=True)
    ap.add_argument("--data", help="the prepared data (default RUN/data)")
    ap.add_argument("--split", default="test", choices=("train", "val", "test", "heldout"),
                    help="heldout: val and test")
    ap.add_argument("--max-models", type=int, default=0, help="at most this many models (0: the whole split)")
    ap.add_argument("--guidance-models", type=int, default=40, help="models in the guidance sweep (0: no sweep)")
    ap.add_argument("--real", help="a prepared folder of real parts (e.g. cadprompt with its split file): the "
                                   "codebooks' ceiling and accuracies on its test split, beside the run's")
    ap.add_argument("--out", help="output folder (default RUN/diagnostics)")
    args = ap.parse_args(argv)
    try:
        d = diagnose(args.run, args.data, args.split, args.max_models, args.guidance_models, real=args.real)
    except (ConfigError, FileNotFoundError) as e:
        print(f"diagnose: error: {e}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else Path(args.run) / "diagnostics"
    out.mkdir(parents=True, exist_ok=True)
    (out / "diagnostics.json").write_text(json.dumps(d, indent=1))
    (out / "diagnostics.md").write_text(diagnostics_markdown(d))
    print(diagnostics_markdown(d))
    return 0


if __name__ == "__main__":
    sys.exit(main())
