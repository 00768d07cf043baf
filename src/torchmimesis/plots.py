"""Figures: skeleton strips of motion patterns (the ``torchmimesis render`` command).

Every figure is drawn with matplotlib's Agg backend (no display needed) and written atomically.
"""
from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import torch

__all__ = ["render_motions", "render_pattern", "cli_render", "FRONT", "SIDE"]

#: Viewpoints: name -> (screen-right axis, screen-up axis) in {D} (x forward, y left, z up).
#: "front" looks at the demonstrator from in front (their left on the viewer's right);
#: "side" looks from the demonstrator's right (they face the viewer's right).
FRONT = ("front", (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
SIDE = ("side", (1.0, 0.0, 0.0), (0.0, 0.0, 1.0))
_VIEWS = (FRONT, SIDE)

_RIGHT_COLOR = "tab:blue"
_LEFT_COLOR = "tab:orange"
_TRUNK_COLOR = "0.35"
_STATIC_COLOR = "crimson"

_FOOT_MARKERS = ("l_ankle", "r_ankle", "l_toe", "r_toe")


def _bone_indices(humanoid) -> list[tuple[int, int]]:
    names = list(humanoid.marker_names)
    out = []
    for a, b in humanoid.bones:
        ia = names.index(a) if isinstance(a, str) else int(a)
        ib = names.index(b) if isinstance(b, str) else int(b)
        out.append((ia, ib))
    return out


def _side_of(name: str) -> str:
    if name.startswith(("r_", "right")):
        return "r"
    if name.startswith(("l_", "left")):
        return "l"
    return "c"


def _head_point(humanoid):
    fn = getattr(humanoid, "head_position", None)
    if fn is None:
        return None
    try:
        return torch.as_tensor(fn()).detach().to("cpu", torch.float64).reshape(3)
    except Exception:  # optional API: drawing goes on without a head
        return None


def _pitch_y(points: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    """Rotate ``points [T, ..., 3]`` about the y axis by ``alpha [T]`` (right hand)."""
    c, s = torch.cos(alpha), torch.sin(alpha)
    shape = (-1,) + (1,) * (points.ndim - 2)
    c, s = c.reshape(shape), s.reshape(shape)
    x, y, z = points[..., 0], points[..., 1], points[..., 2]
    return torch.stack([c * x + s * z, y, -s * x + c * z], dim=-1)


def skeleton_frames(theta: torch.Tensor, humanoid, ground="flat"):
    """Marker positions of a pattern for drawing, optionally standing on a floor.

    The model's base (the trunk, frame {D}) is fixed and the data carry no root motion, so a
    display has to choose where the floor is. ``ground`` picks it:

    * ``"flat"`` (default): each frame is pitched about the waist (y axis) so that a support
      foot (ankle within 8 cm of the lower ankle; of two, the one needing less pitch) has the
      sole direction it has in the zero pose, then shifted so that the lowest foot marker is on
      the floor z = 0: a squat then leans the trunk forward over flat feet, as people do.
    * ``"floor"``: shifted only (the trunk stays upright).
    * ``"none"``: the {D} coordinates as they are.

    Args:
        theta: joint angles ``[T, J]``.
        humanoid: a :class:`~torchmimesis.kinematics.Humanoid`.
        ground: ``"flat"``, ``"floor"`` or ``"none"`` (True means ``"flat"``, False ``"none"``).

    Returns:
        ``(markers [T, K, 3], head [T, 3] or None)`` on the CPU, float64.
    """
    if ground is True:
        ground = "flat"
    elif ground is False or ground is None:
        ground = "none"
    if ground not in ("flat", "floor", "none"):
        raise ValueError(f"ground: expected 'flat', 'floor' or 'none', got {ground!r}")
    if not isinstance(theta, torch.Tensor) or theta.ndim != 2 or theta.shape[-1] != humanoid.n_joints:
        raise ValueError(f"theta: expected a tensor [T, {humanoid.n_joints}], got "
                         f"{tuple(getattr(theta, 'shape', ()))}")
    th = theta.to(device=humanoid.device, dtype=humanoid.dtype)
    with torch.no_grad():
        pts = humanoid.marker_positions(th).detach().to("cpu", torch.float64)
        zero = humanoid.marker_positions(torch.zeros_like(th[:1])).detach().to("cpu", torch.float64)[0]
    T = pts.shape[0]
    head = _head_point(humanoid)
    head = None if head is None else head.expand(T, 3).clone()
    names = list(humanoid.marker_names)
    if ground == "none":
        return pts, head
    if ground == "flat" and all(n in names for n in _FOOT_MARKERS):
        la, ra, lt, rt = (names.index(n) for n in _FOOT_MARKERS)

        def level(a, t):  # pitch that gives foot (ankle a, toe t) its zero-pose sole direction
            v, v0 = pts[:, t] - pts[:, a], zero[t] - zero[a]
            return torch.atan2(v[:, 2], v[:, 0]) - torch.atan2(v0[2], v0[0])

        al, ar = level(la, lt), level(ra, rt)
        al, ar = torch.atan2(torch.sin(al), torch.cos(al)), torch.atan2(torch.sin(ar), torch.cos(ar))
        # a foot supports when its ankle is within 8 cm of the lower ankle; of the supporting
        # feet, the one that needs the smaller pitch is levelled
        zl, zr = pts[:, la, 2], pts[:, ra, 2]
        zmin = torch.minimum(zl, zr)
        l_ok, r_ok = zl <= zmin + 0.08, zr <= zmin + 0.08
        pick_left = l_ok & (~r_ok | (al.abs() <= ar.abs()))
        alpha = torch.where(pick_left, al, ar)
        alpha = torch.atan2(torch.sin(alpha), torch.cos(alpha))
        pts = _pitch_y(pts, alpha)
        if head is not None:
            head = _pitch_y(head, alpha)
    idx = [names.index(n) for n in _FOOT_MARKERS if n in names]
    if idx:
        floor = pts[:, idx, 2].amin(dim=1)  # [T]
        pts = pts.clone()
        pts[..., 2] -= floor[:, None]
        if head is not None:
            head = head.clone()
            head[:, 2] -= floor
    return pts, head


def _atomic_savefig(fig, path: Path, dpi: int) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".png", dir=path.parent)
    os.close(fd)
    try:
        fig.savefig(tmp, dpi=dpi, format="png")
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def render_pattern(theta: torch.Tensor, humanoid, path, title: str = "", n_frames: int = 8,
                   ground="flat", dpi: int = 80, trails: bool = True) -> Path:
    """Draw one pattern as a strip of ``n_frames`` poses (columns) from the front and the side (rows).

    Right limbs are blue, left limbs orange, the six static (trunk) markers crimson squares; the
    faint curves are the paths of the wrists and toes over the whole pattern. Unless ``ground``
    is ``"none"`` the floor (z = 0) is drawn and each frame stands on it.

    Args:
        theta: joint angles ``[T, J]`` (radians, the humanoid's column order).
        humanoid: the :class:`~torchmimesis.kinematics.Humanoid` that gives markers and bones.
        path: output PNG file (written atomically).
        title: figure title.
        n_frames: number of evenly spaced frames drawn (first and last included).
        ground: where the floor is, see :func:`skeleton_frames` (display only).
        dpi: resolution.
        trails: draw the wrist and toe paths.

    Returns:
        The path written.
    """
    import matplotlib
    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from matplotlib.figure import Figure

    if not isinstance(n_frames, int) or n_frames < 1:
        raise ValueError(f"n_frames: expected a positive int, got {n_frames!r}")
    path = Path(path)
    if ground is True:
        ground = "flat"
    elif ground is False or ground is None:
        ground = "none"
    pts, head = skeleton_frames(theta, humanoid, ground=ground)
    T = pts.shape[0]
    n = min(n_frames, T)
    frames = torch.linspace(0, T - 1, n).round().long().tolist()
    names = list(humanoid.marker_names)
    bones = _bone_indices(humanoid)
    static = set(int(i) for i in torch.as_tensor(humanoid.static_marker_indices).tolist())
    trail_idx = [names.index(m) for m in ("l_wrist", "r_wrist", "l_toe", "r_toe") if m in names]

    cell_w, cell_h = 1.55, 2.45
    fig = Figure(figsize=(cell_w * n + 0.4, 2 * cell_h + 0.5))
    fig.subplots_adjust(left=0.04, right=0.995, top=0.90, bottom=0.02, wspace=0.02, hspace=0.06)
    for r, (vname, right, up) in enumerate(_VIEWS):
        R = torch.tensor([right, up], dtype=torch.float64)  # [2, 3]
        uv = pts @ R.T  # [T, K, 2]
        huv = None if head is None else head @ R.T
        allu = uv.reshape(-1, 2)
        if huv is not None:
            allu = torch.cat([allu, huv])
        lo = allu.amin(0) - 0.08
        hi = allu.amax(0) + 0.08
        if ground != "none":
            lo[1] = min(float(lo[1]), -0.05)
        ratio = cell_w / cell_h
        half_w = max(float(hi[0] - lo[0]) / 2, float(hi[1] - lo[1]) * ratio / 2)
        half_h = half_w / ratio
        cu = float(lo[0] + hi[0]) / 2
        cv = float(lo[1] + hi[1]) / 2
        for c, t in enumerate(frames):
            ax = fig.add_subplot(2, n, r * n + c + 1)
            ax.set_xlim(cu - half_w, cu + half_w)
            ax.set_ylim(cv - half_h, cv + half_h)
            ax.set_aspect("equal", adjustable="box")
            ax.set_xticks([])
            ax.set_yticks([])
            if ground != "none":
                ax.axhline(0.0, color="0.6", lw=1.0)
            if trails:
                for k in trail_idx:
                    col = _RIGHT_COLOR if _side_of(names[k]) == "r" else _LEFT_COLOR
                    ax.plot(uv[:, k, 0], uv[:, k, 1], color=col, lw=0.6, alpha=0.3)
            # far side first so the near limbs are drawn on top
            for a, b in bones:
                s = {_side_of(names[a]), _side_of(names[b])} - {"c"}
                col = _TRUNK_COLOR if not s else (_RIGHT_COLOR if s == {"r"} else _LEFT_COLOR)
                ax.plot([uv[t, a, 0], uv[t, b, 0]], [uv[t, a, 1], uv[t, b, 1]], color=col, lw=2.0,
                        solid_capstyle="round")
            dyn = [k for k in range(len(names)) if k not in static]
            ax.scatter(uv[t, dyn, 0], uv[t, dyn, 1], s=9, c="k", zorder=3)
            st = sorted(static)
            ax.scatter(uv[t, st, 0], uv[t, st, 1], s=16, c=_STATIC_COLOR, marker="s", zorder=4)
            if huv is not None:
                ch = names.index("chest") if "chest" in names else None
                if ch is not None:
                    ax.plot([uv[t, ch, 0], huv[t, 0]], [uv[t, ch, 1], huv[t, 1]], color=_TRUNK_COLOR,
                            lw=2.0)
                ax.scatter([huv[t, 0]], [huv[t, 1]], s=120, facecolors="none", edgecolors="k", zorder=4)
            if r == 0:
                ax.set_title(f"t={t}", fontsize=8)
            if c == 0:
                ax.set_ylabel(vname, fontsize=9)
    note = {"flat": "trunk pitched so the support foot is flat", "floor": "trunk upright",
            "none": "frame {D}"}[ground]
    fig.suptitle(f"{title}   [blue = right, orange = left, crimson = static markers; {note}]", fontsize=9)
    _atomic_savefig(fig, path, dpi)
    plt.close("all")
    return path


def _safe_name(label: str) -> str:
    return "".join(ch if (ch.isalnum() or ch in "-_") else "_" for ch in label) or "motion"


def render_motions(dataset: dict, humanoid, path, n_frames: int = 8, pattern: int = 0,
                   ground="flat", dpi: int = 80, progress: bool = True) -> list[Path]:
    """Render one PNG per motion: ``<path>/<label>.png``, a strip of poses of one of its patterns.

    Args:
        dataset: ``{label: [Tensor[T_i, J], ...]}`` (e.g. :func:`~torchmimesis.data.load_motion_dir`).
        humanoid: the :class:`~torchmimesis.kinematics.Humanoid` to draw with.
        path: output folder (created).
        n_frames: poses per strip.
        pattern: which pattern of each motion to draw (index, clamped to the last one).
        ground: where the floor is, see :func:`skeleton_frames` (display only).
        dpi: resolution.
        progress: tqdm progress bar over the motions.

    Returns:
        The PNG paths written, in label order.
    """
    if not isinstance(dataset, dict) or not dataset:
        raise ValueError("dataset: expected a non-empty dict {label: [Tensor[T, J], ...]}")
    out = Path(path)
    out.mkdir(parents=True, exist_ok=True)
    from tqdm.auto import tqdm

    written = []
    labels = sorted(dataset)
    for label in tqdm(labels, desc="render", unit="motion", disable=not progress):
        pats = dataset[label]
        if not pats:
            raise ValueError(f"dataset[{label!r}]: no patterns")
        i = min(max(int(pattern), 0), len(pats) - 1)
        theta = torch.as_tensor(pats[i])
        title = f"{label}  (pattern {i} of {len(pats)}, {theta.shape[0]} frames)"
        written.append(render_pattern(theta, humanoid, out / f"{_safe_name(label)}.png", title=title,
                                      n_frames=n_frames, ground=ground, dpi=dpi))
    return written


def cli_render(args) -> int:
    """The ``torchmimesis render`` subcommand: one PNG per motion (label) into ``args.out``.

    ``args.data``: a folder of ``.beh`` files (grouped by their label) or None for the bundled
    synthetic motions (``synthetic_motions(seed=args.seed)``); ``args.device``: where forward
    kinematics runs; ``args.pattern``: which pattern of each motion (default 0);
    ``args.frames``: poses per strip (default 8); ``args.json``: print a JSON list of the files
    written (otherwise one path per line, with a tqdm bar on stderr).
    """
    from .data import load_motion_dir, synthetic_motions
    from .kinematics import Humanoid

    device = torch.device(args.device)
    if args.data:
        dataset = load_motion_dir(args.data)
    else:
        dataset = synthetic_motions(seed=args.seed)
    humanoid = Humanoid.default(device=device)
    files = render_motions(dataset, humanoid, args.out, n_frames=getattr(args, "frames", 8),
                           pattern=getattr(args, "pattern", 0), progress=not args.json)
    if args.json:
        print(json.dumps([str(f) for f in files]))
    else:
        for f in files:
            print(f)
    return 0
