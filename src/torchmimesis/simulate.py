"""The paper's simulation (section VII, Table I) and the train / recognize / export commands.

``torchmimesis simulate`` (the main job): proto-symbols of the nine synthetic motions (20 states,
3 mixtures; the bundled trained file when it matches, else trained on a seeded split), every
held-out pattern observed from the paper's three views (or random ones), recognized and imitated
by Strategy I and II, Table I printed beside the paper's numbers, plus a confusion matrix.

The functions here are what the CLI calls; each is usable on its own:
:func:`split_dataset`, :func:`train_symbols`, :func:`load_or_train`, :func:`paper_views`,
:func:`random_views`, :func:`observe_dataset`, :func:`evaluate`, :func:`format_table`.
"""
from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from importlib import resources
from pathlib import Path

import torch
from torch import Tensor

from .rigid import PAPER_VIEWS, pose_to_matrix

__all__ = [
    "PAPER_VIEWS",
    "PAPER_TABLE",
    "BUNDLED_SYMBOLS",
    "split_dataset",
    "train_symbols",
    "load_or_train",
    "paper_views",
    "random_views",
    "observe_dataset",
    "evaluate",
    "format_table",
    "cli_simulate",
    "cli_train",
    "cli_recognize",
    "cli_export",
]

#: Table I of the paper.
PAPER_TABLE = {"position_error_mm": 0.71, "yaw_error_deg": 8.87, "joint_angle_error_deg": 5.42,
               "recognition_rate": 0.96}
#: File name of the bundled trained proto-symbols (package data).
BUNDLED_SYMBOLS = "synthetic_symbols.safetensors"
#: Covariance regularization (rad^2 added to every joint-space covariance diagonal, about 5.7
#: deg std): with 20 states x 3 full-covariance components from 10-20 patterns per motion, the
#: EM default of 1e-6 over-fits (held-out joint-space recognition of the synthetic set 70%;
#: 93% with 1e-3). 1e-2 was chosen on a validation split inside the training split
#: (``bench/reg_covar.py``: fit on 2/3 of the training patterns, imitate the other 1/3; the test
#: patterns are never used): conditioned joint-angle error 4.07 / 3.72 / 3.42 / 3.36 deg for
#: 1e-3 / 3e-3 / 1e-2 / 3e-2 (synthetic, paper views), 3.53 / 3.41 / 3.43 / 3.86 deg on the
#: real mdb data (5 random views, 1 px), recognition 96.6-97.4 % and 100 %.
REG_COVAR = 1e-2
#: Left-to-right transitions may skip one state (tempo variation between patterns).
MAX_JUMP = 2
#: Configuration the bundled file was trained with (``torchmimesis train --bundled``).
BUNDLED_CONFIG = {"data": "synthetic", "data_seed": 0, "split_seed": 0, "train_fraction": 2.0 / 3.0,
                  "n_states": 20, "n_mix": 3, "n_iter": 20, "max_patterns": None, "reg_covar": REG_COVAR,
                  "max_jump": MAX_JUMP}


def _progress_enabled(args) -> bool:
    return not getattr(args, "json", False) and not getattr(args, "quiet", False)


# --------------------------------------------------------------------------- data & training

def load_dataset(data: str | None, seed: int = 0, max_patterns: int | None = None,
                 motions: list[str] | None = None) -> dict:
    """The synthetic nine motions (``data=None`` or ``"synthetic"``) or a ``.beh`` motion folder."""
    from . import data as _data

    if data in (None, "synthetic"):
        ds = _data.synthetic_motions(seed=seed)
    else:
        load_motion_dir = _data.load_motion_dir
        if not Path(data).is_dir():
            raise FileNotFoundError(f"--data: motion folder {data!r} not found")
        ds = load_motion_dir(data)
    if motions:
        unknown = [m for m in motions if m not in ds]
        if unknown:
            raise ValueError(f"--motions: unknown motions {unknown}; the data has {sorted(ds)}")
        ds = {m: ds[m] for m in motions}
    if max_patterns is not None:
        ds = {k: v[:max_patterns] for k, v in ds.items()}
    return ds


def split_dataset(dataset: dict, train_fraction: float = 2.0 / 3.0, seed: int = 0):
    """Seeded split of each motion's patterns: ``(train, test)`` dicts.

    Each motion keeps ``round(train_fraction * n)`` patterns for training (at least one, and at
    least one left for testing when it has two or more).
    """
    g = torch.Generator().manual_seed(seed)
    train, test = {}, {}
    for name in dataset:
        seqs = list(dataset[name])
        n = len(seqs)
        perm = torch.randperm(n, generator=g).tolist()
        k = min(max(1, int(round(train_fraction * n))), max(1, n - 1))
        train[name] = [seqs[i] for i in sorted(perm[:k])]
        test[name] = [seqs[i] for i in sorted(perm[k:])]
    return train, test


def train_symbols(train: dict, n_states: int = 20, n_mix: int = 3, n_iter: int = 20, seed: int = 0,
                  device="cpu", progress: bool = True, meta: dict | None = None,
                  reg_covar: float = REG_COVAR, max_jump: int = MAX_JUMP):
    """Proto-symbols in joint space trained by EM (``ProtoSymbols.fit``, left-to-right).

    ``n_states`` is capped by the shortest training pattern.
    """
    from .symbols import ProtoSymbols

    ds = {k: [s.to(device=device, dtype=torch.float64) for s in v] for k, v in train.items()}
    min_len = min(s.shape[0] for v in ds.values() for s in v)
    n_states = min(n_states, min_len)
    return ProtoSymbols.fit(ds, n_states=n_states, n_mix=n_mix, n_iter=n_iter, seed=seed, reg_covar=reg_covar,
                            max_jump=max_jump, progress=progress, device=device, meta=meta)


def dataset_fingerprint(dataset: dict) -> str:
    """SHA-256 (first 16 hex digits) of the names and float64 bytes of a motion dataset: a bundled
    file trained on other data (a changed synthetic generator) no longer matches."""
    import hashlib

    hsh = hashlib.sha256()
    for name in sorted(dataset):
        hsh.update(name.encode())
        for s in dataset[name]:
            hsh.update(s.detach().to("cpu", torch.float64).contiguous().numpy().tobytes())
    return hsh.hexdigest()[:16]


def bundled_symbols_path() -> Path:
    return Path(str(resources.files("torchmimesis").joinpath("data", BUNDLED_SYMBOLS)))


def bundled_config(train: dict) -> dict:
    """The configuration of the bundled file, with the fingerprint of ``train``."""
    return dict(BUNDLED_CONFIG, train_fingerprint=dataset_fingerprint(train))


def _config_matches(meta: dict, config: dict) -> bool:
    want = meta.get("train_config")
    if not isinstance(want, dict):
        return False
    for k, v in config.items():
        w = want.get(k)
        if isinstance(v, float) or isinstance(w, float):
            if w is None or v is None or abs(float(w) - float(v)) > 1e-9:
                return False
        elif w != v:
            return False
    return True


def load_or_train(config: dict, train: dict, device="cpu", progress: bool = True,
                  retrain: bool = False):
    """The bundled symbols when their ``meta["train_config"]`` equals ``config``; else train.

    Returns:
        ``(symbols, source)`` with ``source`` "bundled" or "trained".
    """
    from .symbols import ProtoSymbols

    path = bundled_symbols_path()
    if not retrain and path.is_file():
        try:
            syms = ProtoSymbols.load(path, device=device)
        except (ValueError, OSError):
            syms = None
        if syms is not None and _config_matches(syms.meta or {}, config) and sorted(syms.names) == sorted(train):
            return syms, "bundled"
    syms = train_symbols(train, n_states=config["n_states"], n_mix=config["n_mix"], n_iter=config["n_iter"],
                         seed=config["split_seed"], device=device, progress=progress,
                         meta={"train_config": dict(config)})
    return syms, "trained"


# ------------------------------------------------------------------------------------ views

def paper_views(dtype=torch.float64, device="cpu") -> Tensor:
    """``[3, 4, 4]``: the paper's three demonstrator poses as T_CD."""
    return pose_to_matrix(torch.tensor(PAPER_VIEWS, dtype=dtype, device=device))


def random_views(n: int, humanoid, camera, seed: int = 0, distance=(2.0, 6.0), min_visible: int = 14,
                 dtype=torch.float64, device="cpu") -> Tensor:
    """``[n, 4, 4]`` random upright views: any yaw, the waist 2-6 m in front of the camera.

    The demonstrator stands upright ({D} z = up = -y of the camera, up to a camera tilt of
    +-10 deg), turned by a uniform yaw, at a uniform distance in ``distance``, shifted across
    the field of view; a view is redrawn until at least ``min_visible`` markers of the zero pose
    project inside the image.
    """
    g = torch.Generator().manual_seed(seed)
    p0 = humanoid.marker_positions(torch.zeros(humanoid.n_joints, dtype=humanoid.dtype,
                                               device=humanoid.device)).to(dtype=dtype, device="cpu")
    out = []
    tries = 0
    while len(out) < n:
        tries += 1
        if tries > 1000 * max(n, 1):
            raise RuntimeError("random_views: could not place the demonstrator in the image")
        u = torch.rand(5, generator=g, dtype=dtype)
        d = distance[0] + (distance[1] - distance[0]) * float(u[2])
        # rigid.py's convention: alpha = the demonstrator's yaw, beta = the camera's pitch (+-10 deg)
        pose = torch.stack([(u[3] - 0.5) * 0.3 * d, 0.1 + 0.2 * u[4], torch.tensor(d, dtype=dtype),
                            360.0 * u[0] - 180.0, 20.0 * (u[1] - 0.5), torch.zeros((), dtype=dtype)])
        T = pose_to_matrix(pose)
        pC = p0 @ T[:3, :3].T + T[:3, 3]
        cam_pts = pC.to(dtype=camera_dtype(camera), device=getattr(camera, "device", "cpu"))
        if int(camera.in_view(cam_pts).sum()) >= min_visible:
            out.append(T)
    return torch.stack(out).to(device)


def camera_dtype(camera):
    for name in ("focal",):
        v = getattr(camera, name, None)
        if isinstance(v, Tensor):
            return v.dtype
    return torch.float64


def parse_views(spec: str, humanoid, camera, seed: int) -> tuple[Tensor, str]:
    if spec == "paper":
        return paper_views(), "paper"
    if spec.startswith("random:"):
        try:
            n = int(spec.split(":", 1)[1])
        except ValueError:
            n = -1
        if n < 1:
            raise ValueError(f"--views: expected 'paper' or 'random:N' with N >= 1, got {spec!r}")
        return random_views(n, humanoid, camera, seed=seed), spec
    raise ValueError(f"--views: expected 'paper' or 'random:N', got {spec!r}")


# ------------------------------------------------------------------------------ simulation

def observe_dataset(test: dict, views: Tensor, humanoid, camera, noise_px: float = 0.0, seed: int = 0):
    """Observe every test pattern from every view.

    Returns:
        list of dicts ``{label, pattern, view, theta [T, J], T_CD [4, 4], uv, visible}``.
    """
    from .mimesis import observe

    g = torch.Generator().manual_seed(seed + 7919)
    items = []
    for v in range(views.shape[0]):
        for label, seqs in test.items():
            for i, th in enumerate(seqs):
                uv, vis = observe(humanoid, th.to(dtype=humanoid.dtype, device=humanoid.device), views[v].to(
                    dtype=humanoid.dtype, device=humanoid.device), camera, noise_px=noise_px, generator=g)
                items.append({"label": label, "pattern": i, "view": v, "theta": th, "T_CD": views[v],
                              "uv": uv, "visible": vis})
    return items


def evaluate(mim, items: list, strategies=("I", "II"), progress: bool = True, batch: int = 64,
             true_pose: bool = False) -> dict:
    """Run :meth:`Mimesis.imitate_batch` on observed items and compute Table I's metrics.

    Returns:
        dict per strategy with ``position_error_mm``, ``yaw_error_deg``,
        ``joint_angle_error_deg`` (conditioned generation), ``joint_angle_error_paper_deg``
        (the paper's state means), ``recognition_rate``, ``confusion`` (rows true, columns
        recognized, in ``mim.names`` order), ``n_sequences``, ``n_failed`` (no pose) and
        ``seconds_per_sequence``. ``true_pose=True`` gives the pipeline the true T_CD (a study of
        recognition and generation alone).
    """
    from tqdm.auto import tqdm

    from .mimesis import position_error_mm, yaw_error_deg

    names = list(mim.names)
    out = {}
    if not true_pose:  # one batched pose estimate per sequence, shared by the strategies
        t0 = time.perf_counter()
        for s in range(0, len(items), batch):
            chunk = [it for it in items[s: s + batch] if "T_est" not in it]
            try:
                poses, _ = mim.estimate_poses([it["uv"] for it in chunk], [it["visible"] for it in chunk])
                for it, Tp in zip(chunk, poses):
                    it["T_est"] = Tp
            except ValueError:
                for it in chunk:
                    try:
                        it["T_est"] = mim.estimate_poses([it["uv"]], [it["visible"]])[0][0]
                    except ValueError:
                        it["T_est"] = None
        seconds_pose = (time.perf_counter() - t0) / max(1, len(items))
    else:
        seconds_pose = 0.0
    for strat in strategies:
        pos, yaw, ja, jap, correct, vidx = [], [], [], [], [], []
        conf = torch.zeros(len(names), len(names), dtype=torch.long)
        failed = 0
        t0 = time.perf_counter()
        bar = tqdm(total=len(items), desc=f"strategy {strat}", unit="seq", disable=not progress, leave=False)
        for s in range(0, len(items), batch):
            chunk = items[s: s + batch]
            ok = []
            for it in chunk:
                if (not true_pose and it.get("T_est") is None) or not bool(it["visible"].any()):
                    failed += 1
                else:
                    ok.append(it)
            if ok:
                res = mim.imitate_batch([it["uv"] for it in ok], [it["visible"] for it in ok], strategy=strat,
                                        T_CD=[it["T_CD"] if true_pose else it["T_est"] for it in ok],
                                        T_CD_estimated=not true_pose)
                for it, r in zip(ok, res):
                    T_true = it["T_CD"].to(r.T_CD)
                    pos.append(float(position_error_mm(r.T_CD, T_true)))
                    yaw.append(float(yaw_error_deg(r.T_CD, T_true)))
                    th = it["theta"].to(r.joint_angles)
                    ja.append(float(torch.rad2deg((r.joint_angles - th).abs()).mean()))
                    jap.append(float(torch.rad2deg((r.joint_angles_paper - th).abs()).mean()))
                    ti = names.index(it["label"]) if it["label"] in names else -1
                    correct.append(r.label == it["label"])
                    vidx.append(it["view"])
                    if ti >= 0:
                        conf[ti, r.index] += 1
                    it.setdefault("results", {})[strat] = r
            bar.update(len(chunk))
        bar.close()
        n = len(pos)
        mean = (lambda v: sum(v) / len(v) if v else float("nan"))
        out[strat] = {
            "position_error_mm": mean(pos),
            "yaw_error_deg": mean(yaw),
            "joint_angle_error_deg": mean(ja),
            "joint_angle_error_paper_deg": mean(jap),
            "recognition_rate": (sum(correct) / (n + failed)) if (n + failed) else float("nan"),
            "position_error_mm_median": _median(pos),
            "yaw_error_deg_median": _median(yaw),
            "yaw_error_deg_max": max(yaw) if yaw else float("nan"),
            "n_sequences": n + failed,
            "n_failed": failed,
            "confusion": conf.tolist(),
            "per_view": {str(v): {"recognition_rate": sum(c for c, w in zip(correct, vidx) if w == v) /
                                  max(1, sum(1 for w in vidx if w == v)),
                                  "joint_angle_error_deg": mean([e for e, w in zip(ja, vidx) if w == v]),
                                  "yaw_error_deg": mean([e for e, w in zip(yaw, vidx) if w == v]),
                                  "n": sum(1 for w in vidx if w == v)}
                         for v in sorted(set(vidx))},
            "seconds_per_sequence": (time.perf_counter() - t0) / max(1, n + failed) + seconds_pose,
            "seconds_pose_per_sequence": seconds_pose,
        }
    return out


def _median(v):
    if not v:
        return float("nan")
    return float(torch.tensor(v).median())


def format_table(metrics: dict, names: list[str]) -> str:
    """Table I beside the paper's numbers, then one confusion matrix per strategy."""
    strats = list(metrics)
    head = f"{'Table I':<38}{'paper':>10}" + "".join(f"{'strategy ' + s:>14}" for s in strats)
    rows = [head, "-" * len(head)]

    def row(title, key, paper, fmt, scale=1.0):
        p = "" if paper is None else fmt.format(paper * scale)
        vals = "".join(f"{fmt.format(metrics[s][key] * scale):>14}" for s in strats)
        rows.append(f"{title:<38}{p:>10}{vals}")

    row("position error (mm)", "position_error_mm", PAPER_TABLE["position_error_mm"], "{:.2f}")
    row("yaw angle error (deg)", "yaw_error_deg", PAPER_TABLE["yaw_error_deg"], "{:.2f}")
    row("joint angle error, state means (deg)", "joint_angle_error_paper_deg", PAPER_TABLE["joint_angle_error_deg"],
        "{:.2f}")
    row("joint angle error, conditioned (deg)", "joint_angle_error_deg", None, "{:.2f}")
    row("motion recognition success (%)", "recognition_rate", PAPER_TABLE["recognition_rate"], "{:.1f}", 100.0)
    rows.append(f"{'sequences (no pose: failed)':<38}{'':>10}" + "".join(
        f"{str(metrics[s]['n_sequences']) + ' (' + str(metrics[s]['n_failed']) + ')':>14}" for s in strats))
    text = "\n".join(rows)
    short = [n[:8] for n in names]
    for s in strats:
        conf = metrics[s]["confusion"]
        lines = [f"\nconfusion, strategy {s} (rows: true motion, columns: recognized)",
                 f"{'':<14}" + "".join(f"{n:>9}" for n in short)]
        for i, n in enumerate(names):
            lines.append(f"{n:<14}" + "".join(f"{c:>9}" for c in conf[i]))
        text += "\n".join(lines)
    return text


# --------------------------------------------------------------------------------- figures

def save_figures(items: list, mim, out_dir: str, strategy: str, names: list[str]) -> list[str]:
    """One PNG per motion (its first observed item): the 2D observation beside the 3D imitation."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    h = mim.humanoid
    bones = [(h.marker_names.index(a) if isinstance(a, str) else a, h.marker_names.index(b) if isinstance(b, str) else b)
             for a, b in h.bones]
    W, H = _image_size(mim.camera)
    written = []
    done = set()
    for it in items:
        r = it.get("results", {}).get(strategy)
        if r is None or it["label"] in done:
            continue
        done.add(it["label"])
        uv, vis = it["uv"].cpu(), it["visible"].cpu()
        Tn = uv.shape[0]
        frames = sorted(set(int(round(x)) for x in torch.linspace(0, Tn - 1, 6).tolist()))
        fig = plt.figure(figsize=(11, 4.6))
        ax = fig.add_subplot(1, 2, 1)
        cmap = plt.get_cmap("viridis")
        for j, f in enumerate(frames):
            col = cmap(j / max(1, len(frames) - 1))
            for a, b in bones:
                if vis[f, a] and vis[f, b]:
                    ax.plot([uv[f, a, 0], uv[f, b, 0]], [uv[f, a, 1], uv[f, b, 1]], color=col, lw=1.2)
            ax.scatter(uv[f, vis[f], 0], uv[f, vis[f], 1], s=8, color=col)
        ax.set_xlim(0, W)
        ax.set_ylim(H, 0)
        ax.set_aspect("equal")
        ax.set_title(f"{it['label']}: 2D observation (view {it['view']})")
        ax3 = fig.add_subplot(1, 2, 2, projection="3d")
        p = h.marker_positions(r.joint_angles.to(dtype=h.dtype, device=h.device)).detach().cpu()
        ptrue = h.marker_positions(it["theta"].to(dtype=h.dtype, device=h.device)).detach().cpu()
        for j, f in enumerate(frames):
            col = cmap(j / max(1, len(frames) - 1))
            off = torch.tensor([0.0, 1.0 * j, 0.0], dtype=p.dtype)
            for a, b in bones:
                q = torch.stack([p[f, a], p[f, b]]) + off
                ax3.plot(q[:, 0], q[:, 1], q[:, 2], color=col, lw=1.5)
                q = torch.stack([ptrue[f, a], ptrue[f, b]]) + off
                ax3.plot(q[:, 0], q[:, 1], q[:, 2], color="0.7", lw=0.8, ls="--")
        ax3.set_title(f"generated 3D motion: {r.label} (grey: observed)")
        ax3.set_box_aspect((1, 0.8 * max(1, len(frames)), 1.6))
        ax3.view_init(elev=12, azim=-70)
        ax3.set_xticks([])
        ax3.set_yticks([])
        fig.tight_layout()
        path = out / f"mimesis_{strategy}_{it['label']}.png"
        tmp = out / f".{path.name}.tmp.png"
        fig.savefig(tmp, dpi=90)
        plt.close(fig)
        os.replace(tmp, path)
        written.append(str(path))
    return written


def _image_size(camera):
    size = getattr(camera, "image_size", (640, 480))
    if isinstance(size, Tensor):
        size = size.tolist()
    return float(size[0]), float(size[1])


# -------------------------------------------------------------------------------------- CLI

def _setup(args):
    from .camera import Camera
    from .kinematics import Humanoid

    torch.manual_seed(args.seed)
    device = torch.device(args.device)
    humanoid = Humanoid.default(device=device)
    camera = Camera.default()
    if hasattr(camera, "to"):
        try:
            camera = camera.to(device=device)
        except TypeError:
            camera = camera.to(device)
    return humanoid, camera, device


def cli_simulate(args) -> int:
    """``torchmimesis simulate``: Table I (see the module docstring)."""
    from .mimesis import Mimesis

    t0 = time.perf_counter()
    progress = _progress_enabled(args)
    humanoid, camera, device = _setup(args)
    strategies = {"both": ("I", "II"), "all": ("I", "II", "ray")}.get(args.strategy, (args.strategy,))
    dataset = load_dataset(args.data, seed=args.seed if args.data else 0, max_patterns=args.max_patterns,
                           motions=args.motions.split(",") if args.motions else None)
    train, test = split_dataset(dataset, args.train_fraction, seed=args.seed)
    config = {"data": "synthetic" if args.data in (None, "synthetic") else str(Path(args.data).resolve()),
              "data_seed": 0 if args.data in (None, "synthetic") else None, "split_seed": args.seed,
              "train_fraction": args.train_fraction, "n_states": args.n_states, "n_mix": args.n_mix,
              "n_iter": args.n_iter, "max_patterns": args.max_patterns, "reg_covar": REG_COVAR, "max_jump": MAX_JUMP,
              "train_fingerprint": dataset_fingerprint(train)}
    if args.motions:
        config["motions"] = args.motions
    if args.symbols:
        from .symbols import ProtoSymbols

        symbols, source = ProtoSymbols.load(args.symbols, device=device), "file"
    else:
        symbols, source = load_or_train(config, train, device=device, progress=progress,
                                        retrain=args.retrain)
    t_train = time.perf_counter() - t0
    views, views_name = parse_views(args.views, humanoid, camera, seed=args.seed)
    items = observe_dataset(test, views, humanoid, camera, noise_px=args.noise_px, seed=args.seed)
    t1 = time.perf_counter()
    rec_noise = getattr(args, "recognition_noise_px", 0.0) or None
    mim = Mimesis(symbols, humanoid, camera, noise_px=args.noise_px, conversion=args.conversion,
                  smoothing=args.smoothing, recognition_noise_px=rec_noise, seed=args.seed,
                  visibility_evidence=not getattr(args, "no_visibility_evidence", False))
    t_conv = time.perf_counter() - t1
    metrics = evaluate(mim, items, strategies, progress=progress)
    figures = []
    if args.out:
        for s in strategies:
            figures += save_figures(items, mim, args.out, s, list(mim.names))
    seconds = time.perf_counter() - t0
    result = {
        "strategies": metrics,
        "n_test_sequences": len(items),
        "views": views_name,
        "view_poses": views.tolist(),
        "noise_px": args.noise_px,
        "seconds": seconds,
        "seconds_training": t_train,
        "seconds_cartesian_conversion": t_conv,
        "symbols_source": source,
        "names": list(mim.names),
        "n_states": symbols.n_states,
        "n_mix": symbols.n_mix,
        "conversion": args.conversion,
        "recognition_noise_px": rec_noise,
        "visibility_evidence": mim.visibility_evidence,
        "data": config["data"],
        "seed": args.seed,
        "paper": PAPER_TABLE,
        "figures": figures,
    }
    if args.json:
        print(json.dumps(result))
    else:
        print(f"proto-symbols: {len(mim.names)} motions, {symbols.n_states} states, {symbols.n_mix} mixtures "
              f"({source}); {len(items)} test sequences ({views_name} views, noise {args.noise_px:g} px)")
        print(format_table(metrics, list(mim.names)))
        if figures:
            print(f"\nfigures: {len(figures)} PNGs in {args.out}")
        print(f"\n{seconds:.1f} s")
    return 0


def _atomic_save_symbols(symbols, path: str) -> Path:
    return symbols.save(path)


def cli_train(args) -> int:
    """``torchmimesis train``: train proto-symbols from a motion folder or the synthetic set, save them."""
    t0 = time.perf_counter()
    progress = _progress_enabled(args)
    device = torch.device(args.device)
    dataset = load_dataset(args.data, seed=0, max_patterns=args.max_patterns)
    if args.bundled:
        for k, v in BUNDLED_CONFIG.items():
            if k in ("n_states", "n_mix", "n_iter", "train_fraction", "max_patterns"):
                setattr(args, k, v)
        args.seed = BUNDLED_CONFIG["split_seed"]
        if args.data not in (None, "synthetic"):
            raise ValueError("--bundled trains the synthetic set; drop --data")
    if args.train_fraction < 1.0:
        train, _ = split_dataset(dataset, args.train_fraction, seed=args.seed)
    else:
        train = dataset
    config = {"data": "synthetic" if args.data in (None, "synthetic") else str(Path(args.data).resolve()),
              "data_seed": 0 if args.data in (None, "synthetic") else None, "split_seed": args.seed,
              "train_fraction": args.train_fraction, "n_states": args.n_states, "n_mix": args.n_mix,
              "n_iter": args.n_iter, "max_patterns": args.max_patterns, "reg_covar": REG_COVAR, "max_jump": MAX_JUMP,
              "train_fingerprint": dataset_fingerprint(train)}
    symbols = train_symbols(train, n_states=args.n_states, n_mix=args.n_mix, n_iter=args.n_iter, seed=args.seed,
                            device=device, progress=progress, meta={"train_config": config})
    out = args.out
    if args.bundled and out is None:
        out = str(bundled_symbols_path())
    if out is None:
        out = "models/symbols.safetensors"
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    symbols.save(out)
    os.chmod(out, 0o644)  # package data must be readable by every user
    res = {"path": str(out), "names": list(symbols.names), "n_states": symbols.n_states, "n_mix": symbols.n_mix,
           "n_train_patterns": {k: len(v) for k, v in train.items()},
           "final_log_likelihood": float(symbols.fit_history[-1]) if getattr(symbols, "fit_history", None) else None,
           "seconds": time.perf_counter() - t0, "train_config": config}
    if args.json:
        print(json.dumps(res))
    else:
        print(f"trained {len(symbols.names)} proto-symbols ({symbols.n_states} states, {symbols.n_mix} mixtures) "
              f"on {sum(res['n_train_patterns'].values())} patterns in {res['seconds']:.1f} s -> {out}")
    return 0


def load_observation(path: str):
    """``(uv [T, K, 2], visible [T, K])`` from a .npz / .pt / .safetensors file with keys ``uv``, ``visible``."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"observation file {path!r} not found")
    if p.suffix == ".npz":
        import numpy as np

        with np.load(p, allow_pickle=False) as z:
            if "uv" not in z:
                raise ValueError(f"{path}: expected arrays 'uv' [T, K, 2] and optionally 'visible' [T, K]")
            uv = torch.from_numpy(z["uv"].astype("float64"))
            vis = torch.from_numpy(z["visible"].astype(bool)) if "visible" in z else None
    elif p.suffix == ".safetensors":
        from safetensors.torch import load_file

        d = load_file(str(p))
        uv, vis = d["uv"].double(), d.get("visible")
        vis = vis.bool() if vis is not None else None
    else:
        d = torch.load(p, weights_only=True, map_location="cpu")
        if not isinstance(d, dict) or "uv" not in d:
            raise ValueError(f"{path}: expected a dict with 'uv' [T, K, 2] and optionally 'visible' [T, K]")
        uv = torch.as_tensor(d["uv"]).double()
        vis = torch.as_tensor(d["visible"]).bool() if "visible" in d else None
    if vis is None:
        vis = torch.isfinite(uv).all(-1)
    return uv, vis


def cli_recognize(args) -> int:
    """``torchmimesis recognize SYMBOLS OBSERVATION``: recognize and imitate one observed sequence."""
    from .mimesis import Mimesis
    from .symbols import ProtoSymbols

    humanoid, camera, device = _setup(args)
    symbols = ProtoSymbols.load(args.symbols, device=device)
    uv, vis = load_observation(args.observation)
    mim = Mimesis(symbols, humanoid, camera, noise_px=args.noise_px, conversion=args.conversion)
    r = mim.imitate(uv.to(device), vis.to(device), strategy=args.strategy)
    from .rigid import matrix_to_pose

    res = {"label": r.label, "index": r.index, "scores": dict(zip(mim.names, r.scores.tolist())),
           "T_CD": r.T_CD.tolist(), "pose": matrix_to_pose(r.T_CD.cpu()).tolist(),
           "strategy": args.strategy, "n_frames": int(uv.shape[0])}
    if args.out:
        path = Path(args.out)
        path.parent.mkdir(parents=True, exist_ok=True)
        import numpy as np

        tmp = path.with_name(f".{path.name}.tmp.npz")
        np.savez(tmp, joint_angles=r.joint_angles.detach().cpu().numpy(),
                 joint_angles_paper=r.joint_angles_paper.detach().cpu().numpy(),
                 states=r.states.cpu().numpy(), T_CD=r.T_CD.cpu().numpy())
        os.replace(tmp, path)
        res["out"] = str(path)
    if args.json:
        print(json.dumps(res))
    else:
        print(f"recognized: {r.label}")
        for n, s in sorted(res["scores"].items(), key=lambda kv: -kv[1]):
            print(f"  {n:<14}{s:14.1f}")
        print("pose (x, y, z, alpha, beta, gamma): " + ", ".join(f"{v:.3f}" for v in res["pose"]))
    return 0


def cli_export(args) -> int:
    """``torchmimesis export SYMBOLS OUT``: proto-symbols to JSON (.json) or NumPy (.npz)."""
    from .symbols import ProtoSymbols

    symbols = ProtoSymbols.load(args.symbols, device="cpu")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    arrays = {k: getattr(symbols, k) for k in ("startprob", "transmat", "weights", "means", "covars",
                                                "noise_covar", "joint_means", "joint_covars", "cross_covars")
              if getattr(symbols, k, None) is not None}
    info = {"names": list(symbols.names), "space": symbols.space, "meta": symbols.meta or {},
            "shapes": {k: list(v.shape) for k, v in arrays.items()}}
    if out.suffix == ".json":
        doc = dict(info, **{k: v.tolist() for k, v in arrays.items()})
        fd, tmp = tempfile.mkstemp(dir=str(out.parent), prefix=f".{out.name}.", suffix=".tmp")
        with os.fdopen(fd, "w") as f:
            json.dump(doc, f)
        os.replace(tmp, out)
    elif out.suffix == ".npz":
        import numpy as np

        tmp = out.with_name(f".{out.name}.tmp.npz")
        np.savez(tmp, names=np.array(symbols.names), space=np.array(symbols.space),
                 meta=np.array(json.dumps(symbols.meta or {})), **{k: v.cpu().numpy() for k, v in arrays.items()})
        os.replace(tmp, out)
    else:
        raise ValueError(f"OUT must end in .json or .npz, got {str(out)!r}")
    res = dict(info, path=str(out))
    if args.json:
        print(json.dumps(res))
    else:
        print(f"exported {len(symbols.names)} proto-symbols ({symbols.space} space) -> {out}")
    return 0
