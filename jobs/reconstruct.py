"""`python jobs/reconstruct.py IMAGE -o OUT.step --checkpoint RUN` = `img2cadseq reconstruct ...` (see --help)."""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from img2cadseq.cli import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main(['reconstruct', *sys.argv[1:]]))
