"""`python jobs/train_diffusion.py ...` = `img2cadseq train diffusion ...` (see --help).

Under `ray job submit --working-dir . -- python jobs/train_diffusion.py ...` the job joins the cluster;
give absolute --run/--data paths on storage every node sees (the working directory is an
uploaded copy).
"""
import sys

from img2cadseq.cli import main

if __name__ == "__main__":
    sys.exit(main(['train', 'diffusion', *sys.argv[1:]]))
