"""The torchmimesis command line: simulate (the paper's Table I), train, recognize, render, export.

One module per subcommand; each defines ``add_parser(subparsers)`` and ``run(args)``, and ``run``
imports the library only when it runs, so ``--help`` stays fast.
"""
from __future__ import annotations

import argparse
import sys

from . import export, recognize, render, simulate, train

__all__ = ["build_parser", "main"]

_COMMANDS = (simulate, train, recognize, render, export)

DESCRIPTION = ("HMM proto-symbol mimesis from one monocular camera: recognize a demonstrator's motion "
               "from the 2D markers of one camera and imitate it in 3D. Every subcommand takes --seed, "
               "--device and --json; 'torchmimesis COMMAND --help' describes each.")


def build_parser() -> argparse.ArgumentParser:
    """The ``torchmimesis`` parser with its five subcommands."""
    parser = argparse.ArgumentParser(prog="torchmimesis", description=DESCRIPTION)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for command in _COMMANDS:
        command.add_parser(sub)
    return parser


def main(argv=None) -> int:
    """Parse ``argv`` (default ``sys.argv[1:]``) and run the subcommand; its exit status.

    A bad argument that only the library can judge (a missing file, a malformed camera, ...)
    prints ``torchmimesis COMMAND: error: ...`` and returns 2, as argparse does for its own.
    """
    args = build_parser().parse_args(argv)
    try:
        rc = args.run(args)
    except (ValueError, TypeError, FileNotFoundError) as exc:
        print(f"torchmimesis {args.command}: error: {exc}", file=sys.stderr)
        return 2
    return int(rc or 0)
