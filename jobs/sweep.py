"""`python jobs/sweep.py ...` = `img2cadseq sweep ...` (see --help): a Ray Tune sweep over a
trained run, into RUN/sweep/NAME (results.csv, best.json, summary.json, objective.png).

    python jobs/sweep.py --run runs/demo --data runs/demo/data --num-samples 12 --max-steps 150
    python jobs/sweep.py --run runs/demo --data runs/demo/data --stage sampler --num-samples 12

Under `ray job submit --working-dir . -- python jobs/sweep.py ...` the job joins the cluster;
give absolute --run/--data paths on storage every node sees.
"""
import sys

from img2cadseq.cli import main

if __name__ == "__main__":
    sys.exit(main(['sweep', *sys.argv[1:]]))
