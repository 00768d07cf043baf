"""The rigid pose from the static markers' recovered 3D points (paper V-A, eq 19-22): the frame of
the waist, left hip and chest, and Kabsch's least-squares fit when one of those is hidden.

Shapes: ``N`` point sets (frames), ``S`` static markers.
"""
from __future__ import annotations

import torch

from .checks import check_float_tensor
from .pose_scales import _check_sets
from .rigid import nearest_rotation

__all__ = ["frame_from_three", "kabsch"]


def frame_from_three(p0, p1, p2):
    """Eq 19-22: [..., 3] waist p0, left hip p1, chest p2 -> [..., 3, 3] [e_x e_y e_z] (columns),
    e_y = (p1 - p0)/|.|, e_z = (p2 - p0)/|.|, e_x = e_y x e_z (not orthonormalised)."""
    for name, p in (("p0", p0), ("p1", p1), ("p2", p2)):
        check_float_tensor(p, name, shape="[..., 3]")
        if p.dim() < 1 or p.shape[-1] != 3:
            raise ValueError(f"{name} must have shape [..., 3], got {list(p.shape)}")
    ey = (p1 - p0) / torch.linalg.vector_norm(p1 - p0, dim=-1, keepdim=True)
    ez = (p2 - p0) / torch.linalg.vector_norm(p2 - p0, dim=-1, keepdim=True)
    ex = torch.linalg.cross(ey, ez)
    return torch.stack([ex, ey, ez], -1)


def kabsch(model: torch.Tensor, points: torch.Tensor, mask: torch.Tensor):
    """Least-squares rigid fit points ~ R model + t over the masked markers.

    Args:
        model: [S, 3]; points: [N, S, 3]; mask: [N, S] bool (>= 3 non-collinear markers per row
            for a unique fit).

    Returns:
        (R [N, 3, 3], t [N, 3]).
    """
    _check_sets(points, "points", mask, model, "model", "[S, 3]")
    w = mask.to(points.dtype)
    n = w.sum(-1).clamp(min=1)
    pts = torch.where(mask[..., None], points, torch.zeros_like(points))
    mc = (w[..., None] * model).sum(1) / n[:, None]
    pc = (w[..., None] * pts).sum(1) / n[:, None]
    M = ((w[..., None] * (pts - pc[:, None]))[..., :, None] * (model - mc[:, None])[..., None, :]).sum(1)
    R = nearest_rotation(M)
    t = pc - (R @ mc[..., None])[..., 0]
    return R, t
