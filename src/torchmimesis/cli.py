"""The ``torchmimesis`` command line: simulate (the main job), train, recognize, render, export.

Every subcommand takes ``--seed``, ``--device`` and ``--json``. Each subcommand's work lives in
the module of its concept; this file only parses arguments and dispatches.
"""
from __future__ import annotations

import argparse
import sys


def _lazy(module: str, name: str):
    """A subcommand handler that imports ``torchmimesis.<module>.<name>`` only when it runs, so
    ``--help`` and the other subcommands never pay for matplotlib or the models."""
    def run(args):
        from importlib import import_module
        return getattr(import_module(f".{module}", __package__), name)(args)
    return run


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
    p.add_argument("--pattern", type=int, default=0,
                   help="which pattern of each motion to draw (index, default 0)")
    p.add_argument("--frames", type=int, default=8, help="poses per strip (default 8)")

    p.set_defaults(func=_lazy("plots", "cli_render"))


def _add_simulate(sub) -> None:
    p = sub.add_parser("simulate", help="the paper's simulation: Table I (recognition and imitation from one camera)",
                       description="Train (or load the bundled) proto-symbols, observe every held-out test pattern "
                                   "from the paper's three views (or random ones), recognize and imitate it by "
                                   "Strategy I and II, and print Table I beside the paper's numbers with a "
                                   "confusion matrix.")
    _common(p)
    p.add_argument("--views", default="paper", help="'paper' (the paper's three views) or 'random:N' (default paper)")
    p.add_argument("--noise-px", type=float, default=0.0, help="Gaussian pixel noise std (default 0)")
    p.add_argument("--data", default=None, help="motion folder of .beh files, e.g. ../shared/data/mdb "
                                                "(default: the bundled synthetic nine motions)")
    p.add_argument("--strategy", choices=["I", "II", "ray", "both", "all"], default="both",
                   help="I (image space), II (camera spherical, eq 8), ray (the well-conditioned (x/z, y/z) "
                        "form), both (I and II, default) or all three")
    p.add_argument("--out", default=None, help="folder for one PNG per motion (2D observation beside the 3D imitation)")
    p.add_argument("--conversion", choices=["jacobian", "monte_carlo", "unscented"], default="unscented",
                   help="joint-to-Cartesian conversion of the symbols; the sigma points (unscented) or "
                        "particles (monte_carlo) are then projected per view (default unscented)")
    p.add_argument("--recognition-noise-px", type=float, default=0.0,
                   help="pixel noise std assumed by the recognition scores only (broader emissions; generation "
                        "keeps --noise-px, at least 0.5); default 0 = the same as generation")
    p.add_argument("--no-visibility-evidence", action="store_true",
                   help="score only the visible markers' positions, not which markers are hidden")
    p.add_argument("--smoothing", type=float, default=0.0,
                   help="std (frames) of the temporal smoothing of the conditioned generation (default 0: off)")
    p.add_argument("--symbols", default=None, help="a saved symbol file to use instead of training")
    p.add_argument("--retrain", action="store_true", help="train even when the bundled symbols match")
    p.add_argument("--train-fraction", type=float, default=2.0 / 3.0, help=argparse.SUPPRESS)
    p.add_argument("--n-states", type=int, default=20, help=argparse.SUPPRESS)
    p.add_argument("--n-mix", type=int, default=3, help=argparse.SUPPRESS)
    p.add_argument("--n-iter", type=int, default=20, help=argparse.SUPPRESS)
    p.add_argument("--max-patterns", type=int, default=None, help=argparse.SUPPRESS)
    p.add_argument("--motions", default=None, help=argparse.SUPPRESS)
    p.add_argument("--quiet", action="store_true", help=argparse.SUPPRESS)

    p.set_defaults(func=_lazy("simulate", "cli_simulate"))


def _add_train(sub) -> None:
    p = sub.add_parser("train", help="train proto-symbols from a motion folder (or the synthetic set) and save them")
    _common(p)
    p.add_argument("--data", default=None, help="motion folder of .beh files (default: the synthetic nine motions)")
    p.add_argument("--out", default=None, help="output .safetensors (default models/symbols.safetensors)")
    p.add_argument("--n-states", type=int, default=20, help="HMM states per symbol (default 20)")
    p.add_argument("--n-mix", type=int, default=3, help="mixture components per state (default 3)")
    p.add_argument("--n-iter", type=int, default=20, help="EM iterations (default 20)")
    p.add_argument("--train-fraction", type=float, default=1.0,
                   help="train on a seeded fraction of each motion's patterns (default 1: all)")
    p.add_argument("--max-patterns", type=int, default=None, help="use at most this many patterns per motion")
    p.add_argument("--bundled", action="store_true",
                   help="regenerate the bundled file src/torchmimesis/data/synthetic_symbols.safetensors "
                        "(the configuration simulate looks for)")

    p.set_defaults(func=_lazy("simulate", "cli_train"))


def _add_recognize(sub) -> None:
    p = sub.add_parser("recognize", help="recognize and imitate one observed sequence (uv/visible file)")
    _common(p)
    p.add_argument("symbols", help="saved proto-symbols (.safetensors, joint space)")
    p.add_argument("observation", help=".npz / .pt / .safetensors with uv [T, 16, 2] and visible [T, 16]")
    p.add_argument("--strategy", choices=["I", "II", "ray"], default="I", help="default I")
    p.add_argument("--noise-px", type=float, default=1.0, help="assumed pixel noise std (default 1)")
    p.add_argument("--conversion", choices=["jacobian", "monte_carlo", "unscented"], default="jacobian")
    p.add_argument("--out", default=None, help="write the generated joint angles to this .npz")

    p.set_defaults(func=_lazy("simulate", "cli_recognize"))


def _add_export(sub) -> None:
    p = sub.add_parser("export", help="export saved proto-symbols to JSON (.json) or NumPy (.npz)")
    _common(p)
    p.add_argument("symbols", help="saved proto-symbols (.safetensors)")
    p.add_argument("out", help="output file ending in .json or .npz")

    p.set_defaults(func=_lazy("simulate", "cli_export"))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="torchmimesis", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    _add_render(sub)
    _add_simulate(sub)
    _add_train(sub)
    _add_recognize(sub)
    _add_export(sub)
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
