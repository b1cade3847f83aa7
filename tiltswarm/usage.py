"""What every command module shares: the user's bad input and the usage message.

The ``tiltswarm`` command line is :mod:`ground_station.cli` (nothing imports it); the packages
below it add their own subcommands (:mod:`sitl.commands`). A handler raises :class:`CliError`
for bad input, which the entry point reports as one line on stderr with exit status 2.
"""

from __future__ import annotations

import argparse
import sys


class CliError(Exception):
    """Bad input from the user: reported as one line on stderr, exit status 2."""


def usage(parser: argparse.ArgumentParser) -> int:
    """Print ``parser``'s help on stderr; the exit status of a command given without its
    subcommand (2)."""
    parser.print_help(sys.stderr)
    return 2
