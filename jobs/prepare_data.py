"""Prepare a dataset on Ray Data: `python jobs/prepare_data.py --source deepcad --input DIR -o OUT`.

Also `ray job submit --working-dir . -- python jobs/prepare_data.py ...` on a cluster
(the output folder must then be on storage every node sees). Options: see --help or
`img2cadseq data prepare --help`; the work is `img2cadseq.data.prepare.prepare`.
"""
import sys

from img2cadseq.cli import main

if __name__ == "__main__":
    sys.exit(main(["data", "prepare", *sys.argv[1:]]))
