"""The ``torchmimesis`` command line: simulate (the main job), train, recognize, render, export.

Every subcommand takes ``--seed``, ``--device`` and ``--json``. Each subcommand's work lives in
the module of its concept; this file only parses arguments and dispatches.
"""
from __future__ import annotations

import argparse
import sys


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda (default cpu)")
    p.add_argument("--json", action="store_true", help="print machine-readable JSON results")


def _add_render(sub) -> None:
    p = sub.add_parser("render", help="draw skeleton strips of every motion in a folder (PNG)")
    _common(p)
    p.add_argument("--data", default=None,
                   help="motion folder of .beh files (default: the bundled synthetic motions)")
    p.add_argument("--out", default="out/render", help="output folder for the PNGs (default out/render)")

    def run(args):
        from .plots import cli_render
        return cli_render(args)

    p.set_defaults(func=run)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="torchmimesis", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    _add_render(sub)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        rc = args.func(args)
    except (ValueError, TypeError, FileNotFoundError) as exc:
        print(f"torchmimesis {args.command}: error: {exc}", file=sys.stderr)
        return 2
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
