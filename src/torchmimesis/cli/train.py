"""``torchmimesis train``: train proto-symbols from a motion folder (or the synthetic set) and save them."""
from __future__ import annotations

DEFAULT_OUT = "models/symbols.safetensors"


def add_parser(sub) -> None:
    from .common import add_subcommand, integer, number

    p = add_subcommand(
        sub, "train", help="train proto-symbols from a motion folder (or the synthetic set) and save them",
        description="Fit one left-to-right Gaussian-mixture HMM per motion (a proto-symbol) in joint space "
                    "by EM on a motion folder of .beh files or on the synthetic nine motions, and save the "
                    "stacked symbols as one .safetensors file (loading never executes code). Training is "
                    "deterministic for a given --seed, which also draws the split of --train-fraction. "
                    "--bundled regenerates the file that 'torchmimesis simulate' loads.")
    p.add_argument("--data", default=None, metavar="DIR",
                   help="motion folder of .beh files, one sub-folder per motion (default: the synthetic nine "
                        "motions)")
    p.add_argument("--out", default=None, metavar="FILE",
                   help=f"output .safetensors file (default {DEFAULT_OUT}; with --bundled the bundled file)")
    p.add_argument("--n-states", type=integer(1), default=20, help="HMM states per symbol, >= 1 (default 20)")
    p.add_argument("--n-mix", type=integer(1), default=3,
                   help="Gaussian mixture components per state, >= 1 (default 3)")
    p.add_argument("--n-iter", type=integer(1), default=20, help="EM iterations, >= 1 (default 20)")
    p.add_argument("--train-fraction", type=number(0.0, 1.0, low_open=True), default=1.0,
                   help="train on a seeded fraction in (0, 1] of each motion's patterns (default 1: all)")
    p.add_argument("--max-patterns", type=integer(1), default=None,
                   help="use at most this many patterns per motion, >= 1 (default: all)")
    p.add_argument("--bundled", action="store_true",
                   help="regenerate the bundled file models/synthetic_symbols.safetensors with the "
                        "configuration simulate looks for (the synthetic set, seed 0, two-thirds split, "
                        "20 states, 3 mixtures, 20 EM iterations); overrides the other training options")
    p.set_defaults(run=run)


def run(args) -> int:
    import time

    from ..files import check_writable
    from ..training import (BUNDLED_CONFIG, bundled_symbols_path, load_dataset, split_dataset, train_config,
                            train_symbols)
    from .common import check_device, print_json

    t0 = time.perf_counter()
    if args.bundled:
        if args.data not in (None, "synthetic"):
            raise ValueError("--bundled trains the synthetic set; drop --data")
        for k in ("n_states", "n_mix", "n_iter", "train_fraction", "max_patterns"):
            setattr(args, k, BUNDLED_CONFIG[k])
        args.seed = BUNDLED_CONFIG["split_seed"]
    if not 0.0 < args.train_fraction <= 1.0:
        raise ValueError(f"--train-fraction: expected a value in (0, 1], got {args.train_fraction}")
    device = check_device(args.device)
    out = args.out if args.out is not None else (str(bundled_symbols_path()) if args.bundled else DEFAULT_OUT)
    check_writable(out)
    dataset = load_dataset(args.data, seed=0, max_patterns=args.max_patterns)
    train = split_dataset(dataset, args.train_fraction, seed=args.seed)[0] if args.train_fraction < 1.0 else dataset
    config = train_config(args.data, train, split_seed=args.seed, train_fraction=args.train_fraction,
                          n_states=args.n_states, n_mix=args.n_mix, n_iter=args.n_iter,
                          max_patterns=args.max_patterns)
    symbols = train_symbols(train, n_states=args.n_states, n_mix=args.n_mix, n_iter=args.n_iter, seed=args.seed,
                            device=device, progress=not args.json, meta={"train_config": config})
    symbols.save(out)
    history = getattr(symbols, "fit_history", None)
    res = {"path": str(out), "names": list(symbols.names), "n_states": symbols.n_states, "n_mix": symbols.n_mix,
           "n_train_patterns": {k: len(v) for k, v in train.items()},
           "final_log_likelihood": float(history[-1]) if history else None,
           "seconds": time.perf_counter() - t0, "train_config": config}
    if args.json:
        print_json(res)
    else:
        print(f"trained {len(symbols.names)} proto-symbols ({symbols.n_states} states, {symbols.n_mix} mixtures) "
              f"on {sum(res['n_train_patterns'].values())} patterns in {res['seconds']:.1f} s -> {out}")
    return 0
