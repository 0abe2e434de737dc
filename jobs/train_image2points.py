"""`python jobs/train_image2points.py ...` = `img2cadseq train image2points ...` (see --help).

Under `ray job submit --working-dir . -- python jobs/train_image2points.py ...` the job joins the cluster;
give absolute --run/--data paths on storage every node sees (the working directory is an
uploaded copy).
"""
import sys

from img2cadseq.cli import main

if __name__ == "__main__":
    sys.exit(main(['train', 'image2points', *sys.argv[1:]]))
