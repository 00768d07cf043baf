"""``torchmimesis space``: the map of a symbol file, with the held-out sequences located in it."""
from __future__ import annotations

import math


def add_parser(sub) -> None:
    from .common import add_subcommand, integer

    p = add_subcommand(
        sub, "space", help="map the proto-symbols (distances between their HMMs, MDS) and locate motions",
        description="Fit the proto-symbol space of a symbol file: the distances between its HMMs (nats per "
                    "frame), their classical MDS map, and the held-out split of --data located in it, in joint "
                    "space or seen through the camera from the paper's three views. Prints the distance "
                    "matrix, the map's stress and the share of located sequences whose nearest symbol point "
                    "is their own label; --out draws the map, --strip a motion synthesized from --blend.")
    p.add_argument("symbols", nargs="?", default=None,
                   help="saved joint-space proto-symbols (.safetensors; default: the bundled synthetic ones)")
    p.add_argument("--data", default=None, metavar="DIR",
                   help="folder of .beh motions whose held-out split is located (default: the synthetic set); "
                        "the split is the symbols' own (their train_config) when they carry one")
    p.add_argument("--distance", choices=["kl", "bhattacharyya"], default="kl",
                   help="kl (Monte Carlo divergence rate, default) or bhattacharyya (closed form)")
    p.add_argument("--dim", type=integer(1), default=None, help="axes of the map (default: every positive eigenvalue)")
    p.add_argument("--samples", type=integer(2), default=64, help="sequences sampled per symbol for kl (default 64)")
    p.add_argument("--frames", type=integer(1), default=60, help="frames per sampled sequence (default 60)")
    p.add_argument("--observe", choices=["joint", "camera"], default="joint",
                   help="locate the test sequences from their joint angles (default) or from the camera "
                        "scores of Mimesis.imitate, every sequence seen from the paper's three views")
    p.add_argument("--out", default=None, metavar="PNG", help="draw the map with the located sequences")
    p.add_argument("--blend", default=None, metavar="NAME:W,...",
                   help="weights of a synthesized symbol, e.g. punch:0.5,throw:0.5 (summing to 1)")
    p.add_argument("--strip", default=None, metavar="PNG",
                   help="draw the expected motion of --blend (default blend: the first two symbols, 50/50)")
    p.set_defaults(run=run)


def parse_blend(spec: str) -> dict:
    """``{"punch": 0.5, "throw": 0.5}`` from ``"punch:0.5,throw:0.5"``."""
    out = {}
    for part in spec.split(","):
        name, sep, w = part.strip().rpartition(":")
        if not sep or not name:
            raise ValueError(f"--blend: expected NAME:WEIGHT[,NAME:WEIGHT...], got {spec!r}")
        try:
            v = float(w)
        except ValueError:
            v = float("nan")
        if not math.isfinite(v):
            raise ValueError(f"--blend: weight {w!r} of {name!r} is not a finite number")
        out[name] = v
    return out


def locate_split(space, test: dict, observe: str, humanoid=None, camera=None, seed: int = 0):
    """``(points [B, dim], labels [B])`` of the sequences of ``test`` (``{label: [Tensor[T, J]]}``),
    located from their joint angles or from the camera scores of the paper's three views."""
    import torch

    if observe == "joint":
        seqs = [(lab, x) for lab in test for x in test[lab]]
        T = max(x.shape[0] for _, x in seqs)
        dev, dt = space.coordinates.device, space.symbols.means.dtype
        X = torch.zeros(len(seqs), T, seqs[0][1].shape[-1], dtype=dt, device=dev)
        for i, (_, x) in enumerate(seqs):
            X[i, : x.shape[0]] = x.to(X)
        L = torch.tensor([x.shape[0] for _, x in seqs], device=dev)
        return space.locate_motion(X, lengths=L), [lab for lab, _ in seqs]
    from ..mimesis import Mimesis
    from ..simulate import observe_dataset
    from ..viewpoints import paper_views

    items = observe_dataset(test, paper_views(device=humanoid.device), humanoid, camera, noise_px=0.0, seed=seed)
    mim = Mimesis(space.symbols, humanoid, camera, noise_px=0.0, conversion="unscented", seed=seed)
    res = mim.imitate_batch([it["uv"] for it in items], [it["visible"] for it in items])
    scores = torch.stack([r.scores for r in res]).to(space.coordinates)
    L = [int(it["uv"].shape[0]) for it in items]
    return space.locate(scores, L), [it["label"] for it in items]


def run(args) -> int:
    import time

    from ..training import bundled_symbols_path, load_dataset, split_dataset
    from ..space import SymbolSpace, check_weights
    from ..symbols import ProtoSymbols
    from .common import print_json, setup

    humanoid, camera, device = setup(args)
    t0 = time.perf_counter()
    path = args.symbols or bundled_symbols_path()
    symbols = ProtoSymbols.load(path, device=device)
    if symbols.space != "joint":
        raise ValueError(f"symbols: expected joint-space proto-symbols, {path} holds space {symbols.space!r}")
    if args.dim is not None and args.dim > symbols.n_symbols - 1:
        raise ValueError(f"--dim: expected at most K - 1 = {symbols.n_symbols - 1} (the symbols' number less one), "
                         f"got {args.dim}")
    blend = None
    if args.blend:
        blend = parse_blend(args.blend)
        try:
            check_weights(blend, list(symbols.names))
        except (ValueError, TypeError) as e:
            raise ValueError(f"--blend: {e}") from None
    cfg = (symbols.meta or {}).get("train_config") or {}
    fraction = float(cfg.get("train_fraction") or 2.0 / 3.0)
    split_seed = int(cfg.get("split_seed", args.seed)) if cfg else args.seed
    dataset = load_dataset(args.data, seed=0)
    _, test = split_dataset(dataset, fraction, seed=split_seed)
    test = {k: v for k, v in test.items() if v and k in symbols.names}
    if not test:
        raise ValueError(f"--data {args.data or 'synthetic'}: no held-out sequence of the symbols' motions "
                         f"{symbols.names} to locate (motions there: {sorted(dataset)})")
    space = SymbolSpace.fit(symbols, dim=args.dim, distance=args.distance, n_samples=args.samples,
                            n_frames=args.frames, seed=args.seed)
    t_fit = time.perf_counter() - t0
    res = {"symbols": str(path), "names": space.names, "distance": space.distance, "dim": space.dim,
           "distances": space.distances.tolist(), "stress": space.stress,
           "eigenvalues": space.eigenvalues.tolist(), "coordinates": space.coordinates.tolist(),
           "seconds_fit": t_fit, "observe": args.observe}
    if space.standard_errors is not None:
        res["standard_errors"] = space.standard_errors.tolist()
    points, labels = locate_split(space, test, args.observe, humanoid, camera, seed=args.seed)
    near = space.nearest(points).tolist()
    ok = [lab == space.names[j] for lab, j in zip(labels, near)]
    res["located_share"] = sum(ok) / len(ok)
    res["n_located"] = len(ok)
    res["located_per_label"] = {n: sum(o for o, lab in zip(ok, labels) if lab == n) /
                                max(1, sum(1 for lab in labels if lab == n)) for n in space.names if n in test}
    if args.out:
        res["map"] = str(space.plot(args.out, observations=(points, labels)))
    if args.strip or args.blend:
        blend = blend or {space.names[0]: 0.5, space.names[1]: 0.5}
        res["blend"] = blend
        theta = space.generate(blend, args.frames)
        res["blend_point"] = space.locate_motion(theta[None])[0].tolist()
        if args.strip:
            res["strip"] = str(space.plot_generated(blend, humanoid, args.strip, n_frames=args.frames))
    res["seconds"] = time.perf_counter() - t0
    if args.json:
        print_json(res)
        return 0
    names = space.names
    w = max(len(n) for n in names) + 2
    print(f"proto-symbol space of {path}: {len(names)} symbols, distance {space.distance} (nats per frame), "
          f"{space.dim} axes, stress {space.stress:.4f}")
    print(f"{'':<{w}}" + "".join(f"{n[:9]:>10}" for n in names))
    for i, n in enumerate(names):
        print(f"{n:<{w}}" + "".join(f"{v:10.2f}" for v in space.distances[i].tolist()))
    if space.standard_errors is not None:
        print(f"Monte Carlo standard error: at most {float(space.standard_errors.max()):.2f} nats per frame "
              f"({args.samples} sequences x {args.frames} frames per symbol)")
    lam = space.eigenvalues.tolist()
    print("eigenvalues: " + ", ".join(f"{v:.3g}" for v in lam))
    print(f"located ({args.observe}): {100 * res['located_share']:.1f} % of {res['n_located']} held-out "
          f"sequences nearest their own symbol")
    for key in ("map", "strip"):
        if key in res:
            print(f"{key} written to {res[key]}")
    if "blend" in res:
        print("blend " + ", ".join(f"{k} {v:g}" for k, v in res["blend"].items()) + " located at "
              + ", ".join(f"{v:.2f}" for v in res["blend_point"][:3]) + (" ..." if space.dim > 3 else ""))
    return 0
