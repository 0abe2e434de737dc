"""`python -m img2cadseq ...` = the `img2cadseq` command."""
import sys

from img2cadseq.commands import main

sys.exit(main())
