"""The views the demonstrator is filmed from in the simulation: the paper's three poses, random
upright views (or side views), and the ``--views`` specification that names them.

A view is a ``[4, 4]`` T_CD ({D} -> {C}, ``rigid.py``'s convention); a set of views ``[V, 4, 4]``.
"""
from __future__ import annotations

import torch
from torch import Tensor

from .checks import check_int, check_number
from .rigid import PAPER_VIEWS, pose_to_matrix

__all__ = ["paper_views", "random_views", "parse_views"]


def paper_views(dtype=torch.float64, device="cpu") -> Tensor:
    """``[3, 4, 4]``: the paper's three demonstrator poses as T_CD."""
    return pose_to_matrix(torch.tensor(PAPER_VIEWS, dtype=dtype, device=device))


def random_views(n: int, humanoid, camera, seed: int = 0, distance=(2.0, 6.0), min_visible: int = 14,
                 dtype=torch.float64, device="cpu", side: bool = False) -> Tensor:
    """``[n, 4, 4]`` random upright views: any yaw, the waist 2-6 m in front of the camera.

    With ``side=True`` the yaw is within 20 degrees of the demonstrator's left or right side
    (the trunk plane seen nearly edge-on); the other draws are as without it.

    The demonstrator stands upright ({D} z = up = -y of the camera, up to a camera tilt of
    +-10 deg), turned by a uniform yaw, at a uniform distance in ``distance``, shifted across
    the field of view; a view is redrawn until at least ``min_visible`` markers of the zero pose
    project inside the image.

    Raises:
        ValueError: ``n`` below 1, a bad ``distance``, or no view found that shows
            ``min_visible`` markers (after ``1000 n`` draws).
    """
    check_int(n, "n", low=1)
    check_int(min_visible, "min_visible", low=0)
    if not isinstance(side, bool):
        raise TypeError(f"side must be True or False, got {side!r}")
    try:
        lo, hi = (check_number(v, "distance", low=0.0, low_open=True) for v in distance)
    except (TypeError, ValueError) as exc:
        raise type(exc)(f"distance: expected (near, far) in metres, 0 < near <= far; {exc}") from None
    if lo > hi:
        raise ValueError(f"distance: expected (near, far) with near <= far, got {distance!r}")
    g = torch.Generator().manual_seed(seed)
    p0 = humanoid.marker_positions(torch.zeros(humanoid.n_joints, dtype=humanoid.dtype,
                                               device=humanoid.device)).to(dtype=dtype, device="cpu")
    if min_visible > p0.shape[0]:
        raise ValueError(f"min_visible: the humanoid has {p0.shape[0]} markers, got min_visible={min_visible}")
    out = []
    tries = 0
    while len(out) < n:
        tries += 1
        if tries > 1000 * max(n, 1):
            raise ValueError(f"min_visible: no view in {tries - 1} draws puts {min_visible} markers inside the "
                             f"camera's image; lower min_visible or use a wider camera")
        u = torch.rand(5, generator=g, dtype=dtype)
        d = distance[0] + (distance[1] - distance[0]) * float(u[2])
        # rigid.py's convention: alpha = the demonstrator's yaw, beta = the camera's pitch (+-10 deg)
        # alpha = 0 shows the demonstrator's right side, 180 his left, -90 his front
        yaw = 360.0 * u[0] - 180.0
        if side:
            yaw = torch.where(u[0] < 0.5, 80.0 * u[0] - 20.0, 80.0 * u[0] + 120.0)   # 0 +- 20 or 180 +- 20
        pose = torch.stack([(u[3] - 0.5) * 0.3 * d, 0.1 + 0.2 * u[4], torch.tensor(d, dtype=dtype),
                            yaw, 20.0 * (u[1] - 0.5), torch.zeros((), dtype=dtype)])
        T = pose_to_matrix(pose)
        pC = p0 @ T[:3, :3].T + T[:3, 3]
        cam_pts = pC.to(dtype=camera.dtype, device=camera.device)
        if int(camera.in_view(cam_pts).sum()) >= min_visible:
            out.append(T)
    return torch.stack(out).to(device)


def parse_views(spec: str, humanoid, camera, seed: int) -> tuple[Tensor, str]:
    """``(T_CD [V, 4, 4], name)`` of ``"paper"`` (the paper's three views), ``"random:N"`` or
    ``"side:N"`` (N random views within 20 degrees of the demonstrator's side)."""
    if spec == "paper":
        return paper_views(), "paper"
    if isinstance(spec, str) and spec.startswith("side:"):
        n = spec.split(":", 1)[1]
        if not (n.isdigit() and int(n) >= 1):
            raise ValueError(f"views: expected 'paper', 'random:N' or 'side:N' with N >= 1, got {spec!r}")
        return random_views(int(n), humanoid, camera, seed=seed, side=True), f"side:{int(n)}"
    if isinstance(spec, str) and spec.startswith("random:"):
        try:
            n = int(spec.split(":", 1)[1])
        except ValueError:
            n = -1
        if n < 1:
            raise ValueError(f"views: expected 'paper' or 'random:N' with N >= 1, got {spec!r}")
        return random_views(n, humanoid, camera, seed=seed), spec
    raise ValueError(f"views: expected 'paper' or 'random:N', got {spec!r}")
