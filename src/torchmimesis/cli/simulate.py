"""``torchmimesis simulate``: the paper's simulation, Table I."""
from __future__ import annotations

STRATEGIES = {"I": ("I",), "II": ("II",), "ray": ("ray",), "both": ("I", "II"), "all": ("I", "II", "ray")}


def views_spec(text: str) -> str:
    """An argparse ``type=`` for ``--views``: ``paper``, ``random:N`` or ``side:N`` with an integer
    N >= 1."""
    import argparse

    if text == "paper":
        return text
    for kind in ("random", "side"):
        if text.startswith(kind + ":"):
            n = text.split(":", 1)[1]
            if n.strip().lstrip("+").isdigit() and int(n) >= 1:
                return f"{kind}:{int(n)}"
    raise argparse.ArgumentTypeError(f"expected 'paper', 'random:N' or 'side:N' with an integer N >= 1, got {text!r}")


def scale_range(text: str) -> tuple:
    """An argparse ``type=`` for ``--body-scale``: ``LOW:HIGH`` (or one number) with 0.5 < LOW <=
    HIGH < 2."""
    import argparse

    from ..body import check_scale_range

    parts = text.split(":")
    try:
        if len(parts) not in (1, 2):
            raise ValueError
        lo, hi = float(parts[0]), float(parts[-1])
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LOW:HIGH (two numbers, e.g. 0.85:1.15), got {text!r}") from None
    try:
        return check_scale_range(lo, hi)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected LOW:HIGH within (0.5, 2), got {text!r} ({exc})") from None


def add_parser(sub) -> None:
    from .common import add_subcommand, number

    p = add_subcommand(
        sub, "simulate", help="the paper's simulation: Table I (recognition and imitation from one camera)",
        description="Load the bundled proto-symbols of the nine synthetic motions (or train them when the "
                    "data or split differ), observe every held-out test pattern from the paper's three "
                    "views (or random ones) with self-occlusion and optional pixel noise, recognize and "
                    "imitate each by Strategy I and II, and print Table I beside the paper's numbers "
                    "with a confusion matrix per strategy.")
    p.add_argument("--views", type=views_spec, default="paper", metavar="{paper,random:N,side:N}",
                   help="'paper' (the paper's three views), 'random:N' (N random upright views, any yaw, "
                        "2-6 m away) or 'side:N' (as random, within 20 degrees of the demonstrator's side; "
                        "default paper)")
    p.add_argument("--body-scale", type=scale_range, default=None, metavar="LOW:HIGH",
                   help="each test sequence performed by a demonstrator of a uniform scale in LOW:HIGH "
                        "(0.5 < LOW <= HIGH < 2) of the model body, seeded (default: the model body, or 1:1 with "
                        "--body-jitter); Table I then adds the scale-normalised position error and the height error")
    p.add_argument("--body-jitter", type=number(low=0.0, high=0.5, high_open=True), default=0.0, metavar="FRACTION",
                   help="with --body-scale: each named segment (upper arm, forearm, thigh, shank, trunk width "
                        "and height) varied by a uniform factor within 1 +- FRACTION (default 0)")
    p.add_argument("--noise-px", type=number(low=0.0), default=0.0, metavar="PX",
                   help="std (pixels, >= 0) of the Gaussian noise added to the observed markers (default 0)")
    p.add_argument("--data", default=None, metavar="DIR",
                   help="motion folder of .beh files, one sub-folder per motion (default: the synthetic "
                        "nine motions)")
    p.add_argument("--strategy", choices=list(STRATEGIES), default="both",
                   help="I (image space), II (camera spherical, eq 8), ray (the well-conditioned "
                        "(x/z, y/z) form), both (I and II, default) or all three")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="folder for one PNG per motion and strategy: the 2D observation beside the 3D "
                        "imitation (default: no figures)")
    p.add_argument("--conversion", choices=["jacobian", "monte_carlo", "unscented"], default="unscented",
                   help="joint-to-Cartesian conversion of the symbols; the sigma points (unscented) or "
                        "particles (monte_carlo) are then projected per view (default unscented)")
    p.add_argument("--no-visibility-evidence", action="store_true",
                   help="score only the visible markers' positions, not which markers are hidden")
    p.add_argument("--smoothing", type=number(low=0.0), default=0.0,
                   help="std (frames, >= 0) of the temporal smoothing of the conditioned generation "
                        "(default 0: off)")
    p.add_argument("--symbols", default=None, metavar="FILE",
                   help="a saved proto-symbol file (.safetensors, joint space) to use instead of the bundled "
                        "or trained ones")
    p.add_argument("--retrain", action="store_true", help="train even when the bundled symbols match")
    p.set_defaults(run=run)


def run(args) -> int:
    from ..files import check_writable
    from ..simulate import format_table, run_simulation
    from .common import print_json

    if args.out is not None:
        check_writable(args.out, folder=True)
    res = run_simulation(data=args.data, views=args.views, noise_px=args.noise_px,
                         strategies=STRATEGIES[args.strategy], conversion=args.conversion,
                         visibility_evidence=not args.no_visibility_evidence, smoothing=args.smoothing,
                         symbols=args.symbols, retrain=args.retrain, out=args.out, seed=args.seed,
                         device=args.device, progress=not args.json, body_scale=args.body_scale if args.body_scale is not None or args.body_jitter == 0 else (1.0, 1.0),
                         body_jitter=args.body_jitter)
    if args.json:
        print_json(res)
        return 0
    print(f"proto-symbols: {len(res['names'])} motions, {res['n_states']} states, {res['n_mix']} mixtures "
          f"({res['symbols_source']}); {res['n_test_sequences']} test sequences ({res['views']} views, "
          f"noise {res['noise_px']:g} px" + ("" if "body_scale" not in res else
          f"; bodies scaled {res['body_scale'][0]:g}-{res['body_scale'][1]:g}, segments +-{res['body_jitter']:g}") + ")")
    print(format_table(res["strategies"], res["names"]))
    if res["figures"]:
        print(f"\nfigures: {len(res['figures'])} PNGs in {args.out}")
    print(f"\ntotal time {res['seconds']:.1f} s (symbols {res['symbols_source']} in "
          f"{res['seconds_training']:.1f} s, Cartesian conversion {res['seconds_cartesian_conversion']:.1f} s)")
    return 0
