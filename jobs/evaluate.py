"""`python jobs/evaluate.py --run RUN --setting image|points|unconditional|all` = `img2cadseq evaluate ...`.

Evaluates a trained run on its prepared held-out split with the paper's metrics, on Ray,
with the baselines (retrieval, Model 1 flat codebook, Model 3 without the point-cloud
bridge) beside the full model; writes RUN/eval/{metrics.json, per_model.json, report.md,
grid.png, distributions.png}. See --help.
"""
import sys

from img2cadseq.cli import main

if __name__ == "__main__":
    sys.exit(main(['evaluate', *sys.argv[1:]]))
