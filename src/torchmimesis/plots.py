"""Figures: skeleton strips of motion patterns and the observation beside the imitation.

One skeleton drawer (:func:`draw_skeleton`) serves every figure: the strips of
``torchmimesis render`` (:func:`render_pattern`, :func:`render_motions`) and the figures of
``torchmimesis simulate --out`` (:func:`render_imitation`). Figures are ``matplotlib.figure.Figure``
objects (no display, no pyplot state) written through :func:`torchmimesis.files.atomic_write`.
"""
from __future__ import annotations

from pathlib import Path

import torch

from .checks import check_bool_tensor, check_float_tensor, check_int
from .files import atomic_write, ensure_folder, safe_file_name, safe_file_names

__all__ = ["render_motions", "render_pattern", "render_imitation", "draw_skeleton", "skeleton_frames",
           "bone_indices", "safe_file_name", "FRONT", "SIDE"]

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


def bone_indices(humanoid) -> list[tuple[int, int]]:
    """The humanoid's bones as pairs of marker indices (``humanoid.bones`` may name the markers)."""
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
    """``[3]`` the head point in {D} (CPU, float64), or None when the model has no head link."""
    head = humanoid.head_position()
    return None if head is None else torch.as_tensor(head).detach().to("cpu", torch.float64).reshape(3)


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


def _save_png(fig, path, dpi: int) -> Path:
    """Write ``fig`` as a PNG at ``path`` atomically (mode 0644 under the usual umask)."""
    return atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=dpi, format="png"))


def draw_skeleton(ax, points: torch.Tensor, bones, names=None, color=None, visible=None,
                  **line) -> None:
    """Draw the bones of one pose on a matplotlib axes, 2D or 3D.

    Args:
        ax: a matplotlib ``Axes`` (2D points) or ``Axes3D`` (3D points).
        points: marker positions ``[K, 2]`` or ``[K, 3]``.
        bones: pairs of marker indices ``[(a, b), ...]`` (:func:`bone_indices`).
        names: marker names ``[K]``; with ``color=None`` they pick the colour of each bone:
            right limbs blue, left limbs orange, the trunk grey.
        color: one colour for every bone (overrides ``names``).
        visible: bool ``[K]``; a bone with a hidden end is not drawn (None: all drawn).
        **line: passed to ``ax.plot`` (``lw``, ``ls``, ``solid_capstyle``, ...).
    """
    if points.ndim != 2 or points.shape[-1] not in (2, 3):
        raise ValueError(f"points: expected [K, 2] or [K, 3], got {tuple(points.shape)}")
    if color is None and names is None:
        raise ValueError("names: needed to colour the bones by side when color is None")
    for a, b in bones:
        if visible is not None and not (bool(visible[a]) and bool(visible[b])):
            continue
        if color is None:
            s = {_side_of(names[a]), _side_of(names[b])} - {"c"}
            col = _TRUNK_COLOR if not s else (_RIGHT_COLOR if s == {"r"} else _LEFT_COLOR)
        else:
            col = color
        xyz = [[points[a, d], points[b, d]] for d in range(points.shape[-1])]
        ax.plot(*xyz, color=col, **line)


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
    from matplotlib.figure import Figure

    check_int(n_frames, "n_frames", low=1)
    check_int(dpi, "dpi", low=1, high=2400)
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
    bones = bone_indices(humanoid)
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
            draw_skeleton(ax, uv[t], bones, names=names, lw=2.0, solid_capstyle="round")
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
    return _save_png(fig, path, dpi)


def render_motions(dataset: dict, humanoid, path, n_frames: int = 8, pattern: int = 0,
                   ground="flat", dpi: int = 80, progress: bool = True) -> list[Path]:
    """Render one PNG per motion: ``<path>/<label>.png``, a strip of poses of one of its patterns.

    The file names are :func:`~torchmimesis.files.safe_file_names` of the labels: inside
    ``path`` whatever a label holds, and distinct for distinct labels.

    Args:
        dataset: ``{label: [Tensor[T_i, J], ...]}`` (e.g. :func:`~torchmimesis.data.load_motion_dir`).
        humanoid: the :class:`~torchmimesis.kinematics.Humanoid` to draw with.
        path: output folder (created).
        n_frames: poses per strip.
        pattern: which pattern of each motion to draw (index >= 0, clamped to the last one).
        ground: where the floor is, see :func:`skeleton_frames` (display only).
        dpi: resolution.
        progress: tqdm progress bar over the motions.

    Returns:
        The PNG paths written, in label order.
    """
    if not isinstance(dataset, dict) or not dataset:
        raise ValueError("dataset: expected a non-empty dict {label: [Tensor[T, J], ...]}")
    check_int(pattern, "pattern", low=0)
    check_int(n_frames, "n_frames", low=1)
    out = ensure_folder(path)
    from tqdm.auto import tqdm

    written = []
    labels = sorted(dataset)
    stems = safe_file_names(labels)
    for label in tqdm(labels, desc="render", unit="motion", disable=not progress):
        pats = dataset[label]
        if not pats:
            raise ValueError(f"dataset[{label!r}]: no patterns")
        i = min(pattern, len(pats) - 1)
        theta = torch.as_tensor(pats[i])
        title = f"{label}  (pattern {i} of {len(pats)}, {theta.shape[0]} frames)"
        written.append(render_pattern(theta, humanoid, out / f"{stems[label]}.png", title=title,
                                      n_frames=n_frames, ground=ground, dpi=dpi))
    return written


def render_imitation(uv: torch.Tensor, visible: torch.Tensor, theta: torch.Tensor, humanoid, path,
                     theta_observed: torch.Tensor | None = None, image_size=(640, 480),
                     title_2d: str = "2D observation", title_3d: str = "generated 3D motion",
                     n_frames: int = 6, dpi: int = 90) -> Path:
    """The observed 2D markers beside the imitated 3D motion, a few frames of each.

    Left: the visible markers and bones of ``n_frames`` evenly spaced frames in the image (one
    colour per frame, dark to light). Right: the generated motion's skeleton at the same frames,
    side by side in 3D, and (dashed grey) the observed demonstrator's when ``theta_observed`` is
    given.

    Args:
        uv: observed markers ``[T, K, 2]`` (pixels).
        visible: bool ``[T, K]``.
        theta: generated joint angles ``[T, J]``.
        humanoid: the :class:`~torchmimesis.kinematics.Humanoid` (markers, bones).
        path: output PNG file (written atomically).
        theta_observed: the demonstrator's joint angles ``[T, J]`` (None: not drawn).
        image_size: ``(width, height)`` of the image in pixels.
        title_2d, title_3d: panel titles.
        n_frames: frames drawn (first and last included).
        dpi: resolution.

    Returns:
        The path written.
    """
    from matplotlib import colormaps
    from matplotlib.figure import Figure

    check_float_tensor(uv, "uv", ndim=3, shape="[T, K, 2]")
    if uv.shape[-1] != 2 or uv.shape[0] == 0:
        raise ValueError(f"uv: expected [T, K, 2] with T >= 1, got {tuple(uv.shape)}")
    check_bool_tensor(visible, "visible", shape=uv.shape[:2], like="uv[..., 0]")
    check_float_tensor(theta, "theta", ndim=2, shape="[T, J]")
    if theta.shape[0] != uv.shape[0]:
        raise ValueError(f"theta: expected [{uv.shape[0]}, J], got {tuple(theta.shape)}")
    if theta_observed is not None:
        check_float_tensor(theta_observed, "theta_observed", ndim=2, shape="[T, J]")
        if tuple(theta_observed.shape) != tuple(theta.shape):
            raise ValueError(f"theta_observed: expected {tuple(theta.shape)} (the shape of theta), got "
                             f"{tuple(theta_observed.shape)}")
    check_int(n_frames, "n_frames", low=1)
    check_int(dpi, "dpi", low=1, high=2400)
    uv, vis = uv.detach().cpu(), visible.detach().cpu()
    W, H = (float(v) for v in (image_size.tolist() if isinstance(image_size, torch.Tensor) else image_size))
    bones = bone_indices(humanoid)
    T = uv.shape[0]
    frames = sorted(set(int(round(x)) for x in torch.linspace(0, T - 1, n_frames).tolist()))
    cmap = colormaps["viridis"]
    colors = [cmap(j / max(1, len(frames) - 1)) for j in range(len(frames))]

    def markers(th):
        with torch.no_grad():
            return humanoid.marker_positions(th.to(dtype=humanoid.dtype, device=humanoid.device)).detach().cpu()

    fig = Figure(figsize=(11, 4.6))
    ax = fig.add_subplot(1, 2, 1)
    for col, f in zip(colors, frames):
        draw_skeleton(ax, uv[f], bones, color=col, visible=vis[f], lw=1.2)
        ax.scatter(uv[f, vis[f], 0], uv[f, vis[f], 1], s=8, color=col)
    ax.set_xlim(0, W)
    ax.set_ylim(H, 0)
    ax.set_aspect("equal")
    ax.set_title(title_2d)
    ax3 = fig.add_subplot(1, 2, 2, projection="3d")
    p = markers(theta)
    p_obs = None if theta_observed is None else markers(theta_observed)
    for j, (col, f) in enumerate(zip(colors, frames)):
        off = torch.tensor([0.0, 1.0 * j, 0.0], dtype=p.dtype)
        draw_skeleton(ax3, p[f] + off, bones, color=col, lw=1.5)
        if p_obs is not None:
            draw_skeleton(ax3, p_obs[f] + off, bones, color="0.7", lw=0.8, ls="--")
    ax3.set_title(title_3d)
    ax3.set_box_aspect((1, 0.8 * max(1, len(frames)), 1.6))
    ax3.view_init(elev=12, azim=-70)
    ax3.set_xticks([])
    ax3.set_yticks([])
    fig.tight_layout()
    return _save_png(fig, path, dpi)
