"""``torchmimesis export``: saved proto-symbols to JSON or NumPy (for other tools), or a recognizer
for deployment as a ``torch.export`` program (.pt2) or a TorchScript file (.pt) with its sidecar."""
from __future__ import annotations

#: The parameter tensors written, when the symbols have them.
ARRAYS = ("startprob", "transmat", "weights", "means", "covars", "noise_covar", "joint_means", "joint_covars",
          "cross_covars")

#: --recognizer -> class name in torchmimesis.recognizers.
RECOGNIZERS = {"joint": "JointRecognizer", "view": "ViewRecognizer", "camera": "CameraRecognizer",
               "streaming": "StreamingRecognizer", "streaming-view": "StreamingViewRecognizer",
               "streaming-camera": "StreamingCameraRecognizer", "decoder": "ViewDecoder"}
SUFFIXES = (".json", ".npz", ".pt2", ".pt")


def add_parser(sub) -> None:
    from .common import add_subcommand, number

    p = add_subcommand(
        sub, "export", help="export saved proto-symbols (.json, .npz) or a recognizer for deployment (.pt2, .pt)",
        description="By the suffix of OUT: .json / .npz write the parameters of saved proto-symbols (names, "
                    "space, meta and the tensors startprob [K, N], transmat [K, N, N], weights [K, N, M], "
                    "means [K, N, M, D], covars [K, N, M, D, D], and the joint-space moments of converted "
                    "symbols); .pt2 writes a recognizer as a torch.export program (dynamic batch size and "
                    "sequence length) and .pt as a TorchScript file, each with a JSON sidecar OUT.json "
                    "describing its inputs, outputs, view, strategy, marker order, dtype and the symbols' "
                    "fingerprint. Plain PyTorch loads them (torch.export.load / torch.jit.load), without "
                    "torchmimesis. The view and camera recognizers use the bundled humanoid and camera.")
    p.add_argument("symbols", help="saved proto-symbols (.safetensors)")
    p.add_argument("out", help="output file ending in .json, .npz, .pt2 or .pt")
    p.add_argument("--recognizer", choices=sorted(RECOGNIZERS), default="joint",
                   help="for .pt2 / .pt: joint (scores joint-space frames), view (2D markers of one fixed view), "
                        "camera (the view T_CD is an input), streaming (joint, one frame per call), "
                        "streaming-view, streaming-camera, decoder (index, Viterbi path, joint angles; fixed view)"
                        " (default joint)")
    p.add_argument("--view", default="0,0.3,1.0,-45,0,0",
                   help="x,y,z,alpha,beta,gamma (metres, degrees) of the demonstrator in the camera frame: the "
                        "fixed view of view/streaming-view/decoder, the example view of the camera forms "
                        "(default: the paper's first view)")
    p.add_argument("--strategy", choices=("I", "II", "ray"), default="I",
                   help="observation space of the view forms: I (pixels), II (eq 8 angles), ray (default I; "
                        "camera forms too)")
    p.add_argument("--dtype", choices=("float32", "float64"), default="float32",
                   help="dtype of the recognizer's inputs and scores (default float32)")
    p.add_argument("--noise-px", type=number(0.0), default=1.0,
                   help="pixel noise std assumed when scoring 2D markers (default 1.0)")
    p.add_argument("--no-visibility-evidence", action="store_true",
                   help="view and camera forms: do not score which markers are hidden (the visibility model)")
    p.set_defaults(run=run)


def _parse_view(text: str):
    import math

    import torch

    from ..rigid import pose_to_matrix

    parts = text.split(",")
    try:
        vals = [float(v) for v in parts]
    except ValueError:
        vals = []
    if len(vals) != 6 or not all(math.isfinite(v) for v in vals):
        raise ValueError(f"--view: expected six finite numbers x,y,z,alpha,beta,gamma, got {text!r}")
    return pose_to_matrix(torch.tensor(vals, dtype=torch.float64))


def build_recognizer(symbols, kind: str, view_text: str, strategy: str, dtype, noise_px: float, device,
                     visibility_evidence: bool = True):
    """``(module, example or None)`` for ``--recognizer kind``."""
    from .. import recognizers
    from ..camera import Camera
    from ..kinematics import Humanoid

    cls = getattr(recognizers, RECOGNIZERS[kind])
    if kind in ("joint", "streaming"):
        return cls(symbols, dtype=dtype), None
    T_CD = _parse_view(view_text)
    h = Humanoid.default(device=device)
    cam = Camera.default(device=device)
    if kind in ("camera", "streaming-camera"):
        from ..export import example_inputs
        module = cls(symbols, h, cam, strategy, dtype=dtype, noise_px=noise_px,
                     visibility_evidence=visibility_evidence)
        return module, example_inputs(module, T_CD=T_CD.to(device))
    return cls(symbols, h, cam, T_CD.to(device), strategy, dtype=dtype, noise_px=noise_px,
               visibility_evidence=visibility_evidence), None


def run(args) -> int:
    import io
    import json
    from pathlib import Path

    import torch

    from ..files import atomic_write
    from ..symbols import ProtoSymbols
    from .common import check_device, print_json

    out = Path(args.out)
    if out.suffix not in SUFFIXES:
        raise ValueError(f"OUT must end in .json, .npz, .pt2 or .pt, got {str(out)!r}")
    device = check_device(args.device)
    symbols = ProtoSymbols.load(args.symbols, device="cpu")
    if out.suffix in (".pt2", ".pt"):
        from ..export import save

        torch.manual_seed(args.seed)
        dtype = getattr(torch, args.dtype)
        module, example = build_recognizer(symbols.to(device), args.recognizer, args.view, args.strategy, dtype,
                                           args.noise_px, device, not args.no_visibility_evidence)
        fmt = "export" if out.suffix == ".pt2" else "torchscript"
        path, side = save(module, out, format=fmt, example=example)
        res = {"path": str(path), "sidecar": str(side), "recognizer": type(module).__name__, "format": fmt,
               "names": list(module.names), "dtype": args.dtype}
        if args.json:
            print_json(res)
        else:
            print(f"exported a {type(module).__name__} ({len(module.names)} proto-symbols, {args.dtype}) -> "
                  f"{path} (+ {side.name})")
        return 0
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
