"""What every subcommand shares: the --seed / --device / --json options and the default setup."""
from __future__ import annotations

import argparse


def add_common(p: argparse.ArgumentParser) -> None:
    """Add ``--seed``, ``--device`` and ``--json`` to a subcommand's parser."""
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda (default cpu)")
    p.add_argument("--json", action="store_true",
                   help="print one JSON object (machine-readable) instead of text; no progress bars")


def add_subcommand(sub, name: str, help: str, description: str) -> argparse.ArgumentParser:
    """A subcommand parser with its one-line ``help`` (top-level list) and ``description``."""
    p = sub.add_parser(name, help=help, description=description)
    add_common(p)
    return p


def setup(args):
    """``(humanoid, camera, device)``: the bundled humanoid and camera on ``args.device``, with
    torch's global generator seeded by ``args.seed``."""
    import torch

    from ..camera import Camera
    from ..kinematics import Humanoid

    torch.manual_seed(args.seed)
    device = torch.device(args.device)
    return Humanoid.default(device=device), Camera.default(device=device), device
