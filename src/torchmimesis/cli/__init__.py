"""The torchmimesis command line: simulate (the paper's Table I), train, recognize, render, export,
space.

One module per subcommand; each defines ``add_parser(subparsers)`` and ``run(args)``, and ``run``
imports the library only when it runs, so ``--help`` stays fast.
"""
from __future__ import annotations

import argparse
import sys

from .common import EXIT_BROKEN_PIPE, Parser, add_debug, check_device, report_error
from . import export, recognize, render, simulate, space, train

__all__ = ["build_parser", "main"]

_COMMANDS = (simulate, train, recognize, render, export, space)

DESCRIPTION = ("HMM proto-symbol mimesis from one monocular camera: recognize a demonstrator's motion "
               "from the 2D markers of one camera and imitate it in 3D. Every subcommand takes --seed, "
               "--device, --json and --debug; 'torchmimesis COMMAND --help' describes each. Exit status: "
               "0 success, 1 the run completed but something it was asked to produce failed, 2 an error "
               "in the arguments, files or device (one line on stderr naming it), 3 an internal error, "
               "130 interrupted, 141 stdout closed early.")


def build_parser() -> argparse.ArgumentParser:
    """The ``torchmimesis`` parser with its subcommands."""
    parser = Parser(prog="torchmimesis", description=DESCRIPTION)
    add_debug(parser)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for command in _COMMANDS:
        command.add_parser(sub)
    return parser


def main(argv=None) -> int:
    """Parse ``argv`` (default ``sys.argv[1:]``) and run the subcommand; its exit status.

    Every error is one line on stderr, ``torchmimesis COMMAND: error: ...``, naming the option
    or file and what was expected; the exit status is 2 for an error in the arguments, the
    files or the device (as argparse does for its own), 3 for an internal error, 130 when
    interrupted, 141 when stdout is closed early (``| head``), 1 when a command completed but
    a target failed. ``--debug`` (before or after the subcommand) prints the traceback first.
    The messages are made in one place, :func:`torchmimesis.cli.common.error_message`.
    """
    args = build_parser().parse_args(argv)
    prog = f"torchmimesis {args.command}"
    try:
        if getattr(args, "device", None) is not None:
            check_device(args.device)
        rc = args.run(args)
    except BrokenPipeError:  # the reader of stdout went away (``| head``): stop quietly
        _silence_stdout()
        return EXIT_BROKEN_PIPE
    except BaseException as exc:
        if isinstance(exc, (SystemExit, GeneratorExit)):
            raise
        return report_error(prog, exc, debug=getattr(args, "debug", False))
    return int(rc or 0)


def _silence_stdout() -> None:
    import os

    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):
        pass
