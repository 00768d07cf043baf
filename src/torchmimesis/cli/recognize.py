"""``torchmimesis recognize``: recognize and imitate one observed marker sequence."""
from __future__ import annotations

#: The fields of a camera file, as ``Camera(...)`` takes them.
CAMERA_FIELDS = ("focal", "pixel_size", "center", "kappa", "image_size")


def add_parser(sub) -> None:
    from .common import add_subcommand, file_suffix, number

    p = add_subcommand(
        sub, "recognize", help="recognize and imitate one observed sequence (uv/visible file)",
        description="Read saved joint-space proto-symbols and one observed sequence of 2D markers, estimate "
                    "the demonstrator's pose T_CD from the static markers, convert the symbols for that "
                    "view, recognize the motion (the best-scoring proto-symbol) and generate its joint "
                    "angles conditioned on the observation. Prints the recognized motion, every symbol's "
                    "score and the pose; --out saves the imitation.")
    p.add_argument("symbols", help="saved proto-symbols (.safetensors, joint space)")
    p.add_argument("observation",
                   help=".npz / .pt / .safetensors with uv [T, 16, 2] (pixels) and optionally visible [T, 16] "
                        "(bool; default: the finite uv)")
    p.add_argument("--camera", default=None, metavar="FILE",
                   help="JSON file with the camera's fields: focal (m), pixel_size ([su, sv] m per pixel, or "
                        "one number), center ([cu, cv] pixels), kappa (1/m^2, < 0: barrel distortion), "
                        "image_size ([width, height] pixels) (default: the bundled 640x480 camera)")
    p.add_argument("--strategy", choices=["I", "II", "ray"], default="I",
                   help="I (image space, default), II (camera spherical, eq 8) or ray ((x/z, y/z))")
    p.add_argument("--noise-px", type=number(low=0.0), default=1.0, metavar="PX",
                   help="pixel noise std assumed by the recognition model (default 1)")
    p.add_argument("--conversion", choices=["jacobian", "monte_carlo", "unscented"], default="jacobian",
                   help="joint-to-Cartesian conversion of the symbols: the linearization (jacobian, default), "
                        "particles (monte_carlo) or sigma points (unscented)")
    p.add_argument("--out", type=file_suffix(".npz"), default=None, metavar="FILE",
                   help="write the imitation to this .npz: joint_angles [T, 20] (conditioned generation), "
                        "joint_angles_paper [T, 20] (state means), states [T], T_CD [4, 4]")
    p.set_defaults(run=run)


def load_camera(path: str, device="cpu"):
    """A :class:`~torchmimesis.camera.Camera` from a JSON object with :data:`CAMERA_FIELDS`.

    Raises:
        FileNotFoundError: no such file. IsADirectoryError: a folder.
        PermissionError: the file cannot be read.
        ValueError: not JSON, not an object, a field missing or unknown, or a value the camera
            refuses (the message names the file and the field).
    """
    import json
    import math
    from pathlib import Path

    from ..camera import Camera

    p = Path(path)
    if p.is_dir():
        raise IsADirectoryError(f"--camera {path}: is a folder, expected a JSON camera file")
    if not p.is_file():
        raise FileNotFoundError(f"--camera: camera file {path!r} not found")
    try:
        doc = json.loads(p.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"--camera {path}: not a JSON file ({exc})") from None
    except OSError as exc:
        raise type(exc)(exc.errno, f"--camera: {exc.strerror}", str(path)) from None
    if not isinstance(doc, dict):
        raise ValueError(f"--camera {path}: expected a JSON object with the fields {list(CAMERA_FIELDS)}, "
                         f"got {type(doc).__name__}")
    missing = [k for k in CAMERA_FIELDS if k not in doc]
    unknown = sorted(set(doc) - set(CAMERA_FIELDS))
    if missing or unknown:
        raise ValueError(f"--camera {path}: expected the fields {list(CAMERA_FIELDS)}"
                         + (f"; missing {missing}" if missing else "") + (f"; unknown {unknown}" if unknown else ""))
    for k in CAMERA_FIELDS:
        v = doc[k]
        flat = v if isinstance(v, list) else [v]
        if not flat or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
                               for x in flat):
            raise ValueError(f"--camera {path}: {k}: expected a finite number or a list of finite numbers, "
                             f"got {v!r}")
    try:
        return Camera(**{k: doc[k] for k in CAMERA_FIELDS}, device=device)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"--camera {path}: {exc}") from None


def run(args) -> int:
    import io

    import numpy as np

    from ..data import load_observation
    from ..files import atomic_write, check_writable
    from ..mimesis import Mimesis
    from ..rigid import matrix_to_pose
    from ..symbols import ProtoSymbols
    from .common import print_json, setup

    if args.out:
        check_writable(args.out)
    humanoid, camera, device = setup(args)
    if args.camera is not None:
        camera = load_camera(args.camera, device=device)
    symbols = ProtoSymbols.load(args.symbols, device=device)
    uv, vis = load_observation(args.observation, n_markers=len(humanoid.marker_names))
    mim = Mimesis(symbols, humanoid, camera, noise_px=args.noise_px, conversion=args.conversion)
    r = mim.imitate(uv.to(device), vis.to(device), strategy=args.strategy)
    res = {"label": r.label, "index": r.index, "scores": dict(zip(mim.names, r.scores.tolist())),
           "T_CD": r.T_CD.tolist(), "pose": matrix_to_pose(r.T_CD.cpu()).tolist(),
           "strategy": args.strategy, "n_frames": int(uv.shape[0])}
    if args.out:
        buf = io.BytesIO()
        np.savez(buf, joint_angles=r.joint_angles.detach().cpu().numpy(),
                 joint_angles_paper=r.joint_angles_paper.detach().cpu().numpy(),
                 states=r.states.cpu().numpy(), T_CD=r.T_CD.cpu().numpy())
        res["out"] = str(atomic_write(args.out, buf.getvalue()))
    if args.json:
        print_json(res)
    else:
        print(f"recognized: {r.label}")
        width = max(len(n) for n in res["scores"]) + 2
        for n, s in sorted(res["scores"].items(), key=lambda kv: -kv[1]):
            print(f"  {n:<{width}}{s:14.1f}")
        print("pose (x, y, z, alpha, beta, gamma): " + ", ".join(f"{v:.3f}" for v in res["pose"]))
        if args.out:
            print(f"imitation written to {res['out']}")
    return 0
