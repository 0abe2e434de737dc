"""`python jobs/reconstruct.py IMAGE -o OUT.step --checkpoint RUN` = `img2cadseq reconstruct ...` (see --help)."""
import sys

from img2cadseq.cli import main

if __name__ == "__main__":
    sys.exit(main(['reconstruct', *sys.argv[1:]]))
