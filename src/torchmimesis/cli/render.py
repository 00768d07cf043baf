"""``torchmimesis render``: skeleton strips of every motion in a folder (one PNG per motion)."""
from __future__ import annotations


def add_parser(sub) -> None:
    from .common import add_subcommand, integer

    p = add_subcommand(
        sub, "render", help="draw skeleton strips of every motion in a folder (PNG)",
        description="Draw one pattern of every motion as a strip of poses seen from the front and the side "
                    "(right limbs blue, left limbs orange, static markers crimson; each frame standing on "
                    "a flat floor) and write one PNG per motion, <out>/<label>.png. Prints the files "
                    "written.")
    p.add_argument("--data", default=None, metavar="DIR",
                   help="motion folder of .beh files, one sub-folder per motion (default: the synthetic nine "
                        "motions drawn with --seed)")
    p.add_argument("--out", default="out/render", metavar="DIR", help="output folder for the PNGs (default out/render)")
    p.add_argument("--pattern", type=integer(0), default=0,
                   help="which pattern of each motion to draw (index >= 0, clamped to the last; default 0)")
    p.add_argument("--frames", type=integer(1), default=8, help="poses per strip, >= 1 (default 8)")
    p.set_defaults(run=run)


def run(args) -> int:
    from ..data import load_motion_dir
    from ..files import check_writable
    from ..kinematics import Humanoid
    from ..plots import render_motions
    from ..synthetic import synthetic_motions
    from .common import check_device, print_json

    device = check_device(args.device)
    check_writable(args.out, folder=True)
    dataset = load_motion_dir(args.data) if args.data else synthetic_motions(seed=args.seed)
    humanoid = Humanoid.default(device=device)
    files = render_motions(dataset, humanoid, args.out, n_frames=args.frames, pattern=args.pattern,
                           progress=not args.json)
    if args.json:
        print_json([str(f) for f in files])
    else:
        for f in files:
            print(f)
    return 0
