"""`python jobs/train_align.py ...` = `img2cadseq train align ...` (see --help).

Under `ray job submit --working-dir . -- python jobs/train_align.py ...` the job joins the cluster;
give absolute --run/--data paths on storage every node sees (the working directory is an
uploaded copy).
"""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from img2cadseq.cli import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main(['train', 'align', *sys.argv[1:]]))
