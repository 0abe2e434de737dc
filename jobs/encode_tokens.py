"""`python jobs/encode_tokens.py ...` = `img2cadseq train tokens ...` (see --help).

Under `ray job submit --working-dir . -- python jobs/encode_tokens.py ...` the job joins the cluster;
give absolute --run/--data paths on storage every node sees (the working directory is an
uploaded copy).
"""
import sys

from img2cadseq.cli import main

if __name__ == "__main__":
    sys.exit(main(['train', 'tokens', *sys.argv[1:]]))
