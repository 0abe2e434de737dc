"""What every command shares: the exit status for bad input, the usage error, and a
parser whose mistakes are one line."""
from __future__ import annotations

import argparse

EXIT_BAD_INPUT = 2


class UsageError(Exception):
    """A user mistake that is not about CAD content (a bad path or option)."""


class OneLineParser(argparse.ArgumentParser):
    """Option mistakes get the same one-line error and exit status 2 as bad input."""

    def error(self, message: str):
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message} (see --help)\n")
