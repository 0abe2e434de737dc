"""The `img2cadseq` command.

    img2cadseq cad compile IN.json -o OUT.step [--normalize]
    img2cadseq cad info FILE.step|FILE.json [--json]
    img2cadseq cad roundtrip IN.json [--json]
    img2cadseq cad synth --n N --seed S -o DIR [--generator families|random|mix]
    img2cadseq cad script IN.json -o OUT.py
    img2cadseq cad import-script PART.py -o PART.json [--json]
    img2cadseq cad snap IN.json -o OUT.json [--tolerance REL] [--angle-tolerance DEG] [--size-mm MM | --round-box | --no-round] [--json]
    img2cadseq data prepare --source synth|deepcad|abc|printcad [--input DIR] -o OUT [options]
    img2cadseq data merge A B [...] -o OUT
    img2cadseq train vqvae --data DIR --run RUN [--level eb|sp|cc|all] [--profile paper|cpu|tiny] [--refit-residuals]
    img2cadseq train diffusion --run RUN [--profile ...]
    img2cadseq train tokens --run RUN --data DIR [--evaluate]
    img2cadseq generate --checkpoint RUN --n N -o DIR [--steps S] [--truncation R]
    img2cadseq reconstruct IMAGE|POINTS --checkpoint RUN -o OUT.step [--candidates K]
    img2cadseq evaluate --run RUN [--setting image|points|unconditional|all] [--train-baselines]
    img2cadseq serve [--checkpoint RUN] [--config serve/config.yaml] [--port P]
    img2cadseq sweep --run RUN --data DATA --num-samples N [--stage align|sampler] [--resume]

Exit status: 0 on success, 2 on bad input (one line on stderr, no traceback).
Lengths are reported in millimetres: DeepCAD JSON is read as metres.
"""
import sys

from img2cadseq.commands import build_parser, main  # noqa: F401  (the entry point; build_parser for callers)

if __name__ == "__main__":
    sys.exit(main())
