"""The camera model of the exported recognizers, tensor-only: the distorted projection
(eq 2-4), the back-projection (eq 5-7) and the marker pixels in a strategy's scored space, as
:mod:`torchmimesis.camera` and :func:`torchmimesis.view.observation_features` compute them.
"""
from __future__ import annotations

from typing import Tuple

import torch
from torch import Tensor

__all__ = ["project", "pixels_to_features"]


def project(p: Tensor, focal: Tensor, pixel_size: Tensor, center: Tensor, kappa: Tensor) -> Tensor:
    """Eq 2-4: ``p [..., 3]`` camera-frame points -> distorted pixels ``[..., 2]`` (NaN outside
    the camera's domain), as :func:`torchmimesis.camera.project_points` with ``check=False``."""
    z = p[..., 2]
    front = z > 0
    zs = torch.where(front, z, torch.ones_like(z))
    dxy = focal * p[..., :2] / zs.unsqueeze(-1)
    r2 = (dxy * dxy).sum(-1)
    disc = 1 - 4 * kappa * r2
    ok = front & (disc >= 0)
    q = torch.sqrt(torch.where(ok, disc, torch.ones_like(disc)))
    uv = 2 * dxy / ((1 + q).unsqueeze(-1) * pixel_size) + center
    return torch.where(ok.unsqueeze(-1), uv, torch.full_like(uv, float("nan")))


def _backproject(uv: Tensor, focal: Tensor, pixel_size: Tensor, center: Tensor, kappa: Tensor) -> Tensor:
    """Eq 5-7: pixels ``[..., 2]`` -> rays ``[..., 3]`` on the plane z = focal."""
    t = (uv - center) * pixel_size
    den = 1 + kappa * (t * t).sum(-1)
    ok = den > 0
    den = torch.where(ok, den, torch.ones_like(den))
    dxy = t / den.unsqueeze(-1)
    dxy = torch.where(ok.unsqueeze(-1), dxy, torch.full_like(dxy, float("nan")))
    f = focal.expand(dxy.shape[:-1]).to(dxy.dtype)
    return torch.cat([dxy, f.unsqueeze(-1)], dim=-1)


def pixels_to_features(uv: Tensor, visible: Tensor, strategy: str, focal: Tensor, pixel_size: Tensor,
                       center: Tensor, kappa: Tensor) -> Tuple[Tensor, Tensor]:
    """Marker pixels in a strategy's scored space, as :func:`torchmimesis.view.observation_features`
    followed by the view model's selection (rho dropped in Strategy II).

    Args:
        uv: ``[..., K, 2]`` pixels (anything where hidden); visible: bool ``[..., K]``.
        strategy: "I" (pixels), "II" (``(theta, phi)`` of eq 8 per marker) or "ray" (``(x/z, y/z)``).

    Returns:
        ``(x [..., 2K], mask [..., 2K])``; hidden entries are 0 and masked.
    """
    vis = visible.unsqueeze(-1)
    dt = focal.dtype
    uv0 = torch.where(vis, uv.to(dt), torch.zeros_like(uv, dtype=dt))
    if strategy == "I":
        x = uv0
    else:
        uv0 = torch.where(vis, uv0, center.expand(uv0.shape))
        rays = _backproject(uv0, focal, pixel_size, center, kappa)
        if strategy == "II":
            rx, ry, rz = rays[..., 0], rays[..., 1], rays[..., 2]
            x = torch.stack([torch.atan2(ry, rx), torch.atan2(torch.sqrt(rx * rx + ry * ry), rz)], -1)
        else:
            x = rays[..., :2] / rays[..., 2:3]
    m = vis.expand(x.shape)
    x = torch.where(m, x, torch.zeros_like(x))
    return x.flatten(-2), m.flatten(-2)
