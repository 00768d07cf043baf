"""``torchmimesis export``: saved proto-symbols to JSON or NumPy, for other tools."""
from __future__ import annotations

#: The parameter tensors written, when the symbols have them.
ARRAYS = ("startprob", "transmat", "weights", "means", "covars", "noise_covar", "joint_means", "joint_covars",
          "cross_covars")


def add_parser(sub) -> None:
    from .common import add_subcommand

    p = add_subcommand(
        sub, "export", help="export saved proto-symbols to JSON (.json) or NumPy (.npz)",
        description="Write the parameters of saved proto-symbols (names, space, meta and the tensors "
                    "startprob [K, N], transmat [K, N, N], weights [K, N, M], means [K, N, M, D], covars "
                    "[K, N, M, D, D], and the joint-space moments of converted symbols) to one JSON object "
                    "(.json, nested lists) or one NumPy archive (.npz), chosen by the suffix of OUT.")
    p.add_argument("symbols", help="saved proto-symbols (.safetensors)")
    p.add_argument("out", help="output file ending in .json or .npz")
    p.set_defaults(run=run)


def run(args) -> int:
    import io
    import json
    from pathlib import Path

    from ..files import atomic_write
    from ..symbols import ProtoSymbols

    out = Path(args.out)
    if out.suffix not in (".json", ".npz"):
        raise ValueError(f"OUT must end in .json or .npz, got {str(out)!r}")
    symbols = ProtoSymbols.load(args.symbols, device="cpu")
    arrays = {k: getattr(symbols, k) for k in ARRAYS if getattr(symbols, k, None) is not None}
    info = {"names": list(symbols.names), "space": symbols.space, "meta": symbols.meta or {},
            "shapes": {k: list(v.shape) for k, v in arrays.items()}}
    if out.suffix == ".json":
        atomic_write(out, json.dumps(dict(info, **{k: v.tolist() for k, v in arrays.items()})))
    else:
        import numpy as np

        buf = io.BytesIO()
        np.savez(buf, names=np.array(symbols.names), space=np.array(symbols.space),
                 meta=np.array(json.dumps(symbols.meta or {})),
                 **{k: v.detach().cpu().numpy() for k, v in arrays.items()})
        atomic_write(out, buf.getvalue())
    res = dict(info, path=str(out))
    if args.json:
        print(json.dumps(res))
    else:
        print(f"exported {len(symbols.names)} proto-symbols ({symbols.space} space) -> {out}")
    return 0
