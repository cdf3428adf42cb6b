"""The package's one error type and the parser that turns it into one line.

Every bad value (a flag, a run file's field, a size that cannot run) raises `ConfigError` naming
the option; every command line parses with `OneLineParser`, which prints it as one line on
stderr and exits with status 2.
"""

from __future__ import annotations

import argparse
import sys

__all__ = ["ConfigError", "OneLineParser"]


class ConfigError(ValueError):
    """A configuration value that cannot work: `flag` names the option."""

    def __init__(self, flag: str, message: str):
        super().__init__(f"{flag}: {message}")
        self.flag = flag


class OneLineParser(argparse.ArgumentParser):
    """argparse with one-line errors (exit status 2); every command line of the package."""

    def error(self, message: str) -> None:  # one clear line, exit status 2
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        raise SystemExit(2)

    def fail(self, err: Exception) -> None:
        """Exits 2 with `err` as one line."""
        self.error(str(err))
