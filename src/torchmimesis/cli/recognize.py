"""``torchmimesis recognize``: recognize and imitate one observed marker sequence, or many (a
folder of observation files, or one file holding a batch), streamed to JSON lines."""
from __future__ import annotations

#: The fields of a camera file, as ``Camera(...)`` takes them.
CAMERA_FIELDS = ("focal", "pixel_size", "center", "kappa", "image_size")


def add_parser(sub) -> None:
    from .common import add_subcommand, file_suffix, integer, number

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
                        "(bool; default: the finite uv); or a folder of such files; or one file of many "
                        "sequences: uv [B, T, 16, 2], visible [B, T, 16], lengths [B] (optional); many "
                        "sequences give one JSON line each (stdout, or --jsonl), with a progress bar")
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
    p.add_argument("--jsonl", default=None, metavar="FILE",
                   help="with many sequences: write the JSON lines to this file (written whole at the end; "
                        "default: stdout, line by line)")
    p.add_argument("--batch-size", type=integer(1), default=64, metavar="B",
                   help="with many sequences: sequences imitated together (default 64; memory grows with it)")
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
    many = is_many(args.observation)
    if many and args.out:
        raise ValueError("--out writes one imitation; for a folder or a file of many sequences use --jsonl")
    if args.jsonl:
        if not many:
            raise ValueError("--jsonl is for many sequences (a folder or a file with uv [B, T, K, 2]); "
                             "use --json for one")
        check_writable(args.jsonl)
    humanoid, camera, device = setup(args)
    if args.camera is not None:
        camera = load_camera(args.camera, device=device)
    symbols = ProtoSymbols.load(args.symbols, device=device)
    mim = Mimesis(symbols, humanoid, camera, noise_px=args.noise_px, conversion=args.conversion)
    if many:
        return run_many(args, mim, device)
    uv, vis = load_observation(args.observation, n_markers=len(humanoid.marker_names))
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


# ----------------------------------------------------------------------------- many sequences

def _batch_shape(path):
    """``uv``'s shape in a file of many sequences without reading the data (None when ``path``
    holds no 4-D ``uv``)."""
    import numpy as np

    suffix = path.suffix.lower()
    try:
        if suffix == ".safetensors":
            from safetensors import safe_open

            with safe_open(str(path), "pt") as f:
                return f.get_slice("uv").get_shape() if "uv" in f.keys() else None
        if suffix == ".npz":
            with np.load(path, allow_pickle=False) as z:
                if "uv" not in z.files:
                    return None
                with z.zip.open("uv.npy") as member:
                    version = np.lib.format.read_magic(member)
                    read = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                            else np.lib.format.read_array_header_2_0)
                    shape = read(member)[0]
                return list(shape)
        if suffix == ".pt":
            import torch

            d = torch.load(path, map_location="cpu", weights_only=True)
            uv = d.get("uv") if isinstance(d, dict) else None
            return list(uv.shape) if hasattr(uv, "shape") else None
    except Exception:      # not readable as such: the single-sequence loader names the problem
        return None
    return None


def is_many(observation) -> bool:
    """True for a folder (whose name is not that of an observation file, such as ``x.npz``: that
    is taken for a mistake), or a file whose ``uv`` is ``[B, T, K, 2]``."""
    from pathlib import Path

    from ..data import OBSERVATION_SUFFIXES

    p = Path(observation)
    if p.is_dir():
        return p.suffix.lower() not in OBSERVATION_SUFFIXES
    shape = _batch_shape(p) if p.is_file() else None
    return shape is not None and len(shape) == 4


def iter_observations(observation, n_markers: int, rank: int = 0, world_size: int = 1):
    """``(name, uv [T, K, 2], visible [T, K], error)`` for every sequence of a folder (its
    observation files in natural order, each read when its turn comes) or of a file of many
    sequences (a ``.safetensors`` file is read one sequence at a time); ``error`` is the
    exception that made a sequence unreadable (then ``uv`` is None). With ``world_size`` > 1 only
    the sequences ``i`` with ``i % world_size == rank`` (the others are not read)."""
    from pathlib import Path

    import torch

    from ..data import OBSERVATION_SUFFIXES, load_observation

    p = Path(observation)
    if p.is_dir():
        import re

        key = lambda f: [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", f.name)]  # noqa: E731
        files = sorted((f for f in p.iterdir() if f.suffix.lower() in OBSERVATION_SUFFIXES), key=key)
        if not files:
            raise ValueError(f"{p}: no observation file ({', '.join(OBSERVATION_SUFFIXES)}) in the folder")
        for f in files[rank::world_size]:
            try:
                uv, vis = load_observation(f, n_markers=n_markers)
                yield f.name, uv, vis, None
            except (ValueError, TypeError, OSError) as e:
                yield f.name, None, None, e
        return
    B, T, K, _ = _batch_shape(p)
    if K != n_markers:
        raise ValueError(f"{p}: 'uv' has {K} markers, expected {n_markers} (shape [B, T, {n_markers}, 2])")
    if p.suffix.lower() == ".safetensors":
        from safetensors import safe_open

        f = safe_open(str(p), "pt")
        keys = set(f.keys())
        get = lambda k, b: f.get_slice(k)[b:b + 1][0] if k in keys else None  # noqa: E731
    else:
        import numpy as np

        if p.suffix.lower() == ".npz":
            with np.load(p, allow_pickle=False) as z:
                d = {k: torch.from_numpy(z[k]) for k in ("uv", "visible", "lengths") if k in z.files}
        else:
            d = torch.load(p, map_location="cpu", weights_only=True)
        get = lambda k, b: d[k][b] if k in d else None  # noqa: E731
    for b in range(rank, B, world_size):
        name = f"{p.name}[{b}]"
        try:
            uv = get("uv", b).to(torch.float64)
            vis = get("visible", b)
            vis = torch.isfinite(uv).all(-1) if vis is None else vis.bool()
            n = get("lengths", b)
            L = T if n is None else int(n)
            if not 1 <= L <= T:
                raise ValueError(f"lengths[{b}] = {L} outside [1, {T}]")
            yield name, uv[:L], vis[:L], None
        except (ValueError, TypeError, RuntimeError) as e:
            yield name, None, None, e


def _result(name, r, names) -> dict:
    from ..rigid import matrix_to_pose

    return {"sequence": name, "label": r.label, "index": r.index,
            "scores": dict(zip(names, r.scores.tolist())), "pose": matrix_to_pose(r.T_CD.cpu()).tolist(),
            "n_frames": int(r.states.shape[0])}


def _imitate_chunk(mim, chunk, strategy, names):
    """Result dicts of a chunk; a sequence that fails alone gets its error instead."""
    if not chunk:
        return []
    try:
        rs = mim.imitate_batch([c[1] for c in chunk], [c[2] for c in chunk], strategy=strategy)
        return [_result(c[0], r, names) for c, r in zip(chunk, rs)]
    except (ValueError, TypeError):
        out = []
        for c in chunk:
            try:
                out.append(_result(c[0], mim.imitate(c[1], c[2], strategy=strategy), names))
            except (ValueError, TypeError) as e:
                out.append({"sequence": c[0], "error": str(e)})
        return out


def _ranks():
    """``(rank, world_size)``: under ``torchrun`` (``WORLD_SIZE`` > 1) the default process group
    (gloo) is initialised here when it is not yet."""
    import os

    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1
    import torch.distributed as dist

    if not dist.is_initialized():
        dist.init_process_group("gloo")
    return dist.get_rank(), dist.get_world_size()


def run_many(args, mim, device) -> int:
    """Recognize every sequence of a folder or a many-sequence file: one JSON line each (stdout, or
    ``--jsonl`` written atomically at the end), ``--batch-size`` at a time, with a progress bar.
    Under ``torchrun`` each rank imitates every ``world_size``-th sequence and rank 0 writes all
    the lines, in the input's order. Exit status 1 when a sequence failed (its line holds
    ``"error"``)."""
    import sys

    from tqdm.auto import tqdm

    from ..files import atomic_write
    from .common import EXIT_OK, EXIT_TARGET_FAILED, dumps_json

    from pathlib import Path

    n_markers = len(mim.humanoid.marker_names)
    shape = _batch_shape(Path(args.observation))
    rank, world = _ranks()
    total = shape[0] if shape else None
    counts = {"ok": 0, "failed": 0}

    def lines():
        bar = tqdm(total=total, unit="seq", desc="recognize", leave=False, disable=True if rank else None)
        chunk = []
        try:
            for name, uv, vis, err in iter_observations(args.observation, n_markers, rank, world):
                bar.update(1)
                chunk.append((name, None, None, err) if err is not None
                             else (name, uv.to(device), vis.to(device), None))
                if len(chunk) == args.batch_size:
                    yield from _emit(chunk)
                    chunk = []
            if chunk:
                yield from _emit(chunk)
        finally:
            bar.close()

    def _emit(chunk):
        done = iter(_imitate_chunk(mim, [c for c in chunk if c[3] is None], args.strategy, mim.names))
        for c in chunk:                       # in the input's order
            res = next(done) if c[3] is None else {"sequence": c[0], "error": str(c[3])}
            counts["failed" if "error" in res else "ok"] += 1
            yield dumps_json(res)

    out = lines()
    if world > 1:                 # every rank's lines, interleaved back into the input's order
        import torch.distributed as dist

        parts: list = [None] * world
        dist.all_gather_object(parts, (list(out), counts))
        counts = {k: sum(c[k] for _, c in parts) for k in counts}
        n = sum(len(ls) for ls, _ in parts)
        out = [parts[i % world][0][i // world] for i in range(n)]
        if rank != 0:
            return EXIT_TARGET_FAILED if counts["failed"] else EXIT_OK
    if args.jsonl:
        def write(tmp):
            with open(tmp, "w") as f:
                for line in out:
                    f.write(line + "\n")
        atomic_write(args.jsonl, write)
    else:
        for line in out:
            print(line, flush=True)
    if not args.json:
        where = f" -> {args.jsonl}" if args.jsonl else ""
        print(f"recognized {counts['ok']} sequence(s), {counts['failed']} failed{where}", file=sys.stderr)
    return EXIT_TARGET_FAILED if counts["failed"] else EXIT_OK
