"""The poses of three points seen along three rays (the perspective-three-point problem, closed form).

Three model points ``P [3, 3]`` (in {D}) seen along the unit rays ``f [3, 3]`` (in {C}) fix the
rigid transform ``T_CD`` up to at most four solutions. :func:`p3p_poses` follows Grunert's
elimination: with the depths ``s_i`` along the rays and ``s_2 = u s_1``, ``s_3 = v s_1``, the
three distance constraints ``|s_i f_i - s_j f_j| = |P_i - P_j|`` reduce to one quartic in ``v``
(its real roots from the companion matrix's eigenvalues), each root gives ``u`` and ``s_1``;
the depths are polished by Newton steps on the three constraints and the transform follows by
the SVD alignment of the model points to the points ``s_i f_i``. Pure math: tensors in, tensors
out, float64 advised.
"""
from __future__ import annotations

import torch
from torch import Tensor

from .checks import check_float_tensor, check_int

__all__ = ["p3p_poses"]


def _align(model: Tensor, points: Tensor) -> Tensor:
    """``model [N, 3, 3]``, ``points [N, 3, 3]`` -> ``[N, 4, 4]``: the rotation and translation
    taking the model points onto the points in the least-squares sense (SVD, det +1)."""
    cm, cp = model.mean(-2, keepdim=True), points.mean(-2, keepdim=True)
    H = (model - cm).transpose(-1, -2) @ (points - cp)  # [N, 3, 3]
    U, _, Vh = torch.linalg.svd(H)
    d = torch.sign(torch.linalg.det(Vh.transpose(-1, -2) @ U.transpose(-1, -2)))
    D = torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), d], -1))
    R = Vh.transpose(-1, -2) @ D @ U.transpose(-1, -2)
    t = cp.squeeze(-2) - (R @ cm.squeeze(-2).unsqueeze(-1)).squeeze(-1)
    T = torch.zeros(model.shape[0], 4, 4, dtype=model.dtype, device=model.device)
    T[:, :3, :3] = R
    T[:, :3, 3] = t
    T[:, 3, 3] = 1
    return T


def p3p_poses(rays: Tensor, model: Tensor, newton_steps: int = 3) -> Tensor:
    """Every pose that puts three model points on three rays.

    Args:
        rays: ``[3, 3]`` viewing directions in {C} (normalized here), one row per point, in front
            of the camera (z > 0).
        model: ``[3, 3]`` the points in {D}, not collinear.
        newton_steps: Newton steps on the depths after the quartic (0: none).

    Returns:
        ``[N, 4, 4]`` the transforms ``T_CD`` (0 <= N <= 4) with every point in front of the camera,
        ordered by their depth residual (best first).

    Raises:
        TypeError / ValueError: rays or model not finite float ``[3, 3]`` tensors; collinear or
            coincident model points; rays not in front of the camera; newton_steps not an int >= 0.
    """
    check_int(newton_steps, "newton_steps", low=0)
    check_float_tensor(rays, "rays", ndim=2, shape="[3, 3]", finite=True)
    check_float_tensor(model, "model", ndim=2, shape="[3, 3]", finite=True)
    if tuple(rays.shape) != (3, 3) or tuple(model.shape) != (3, 3):
        raise ValueError(f"rays and model must be [3, 3] (one row per point), got {list(rays.shape)} and "
                         f"{list(model.shape)}")
    if not bool((rays[:, 2] > 0).all()):
        raise ValueError("rays: expected directions in front of the camera (z > 0)")
    scale = float((model - model.mean(0)).norm(dim=-1).max())
    if float(torch.linalg.cross(model[1] - model[0], model[2] - model[0]).norm()) <= 1e-9 * max(scale, 1e-30) ** 2:
        raise ValueError("model: expected three non-collinear points")
    dt, dev = rays.dtype, rays.device
    f = rays / rays.norm(dim=-1, keepdim=True)
    a2 = (model[1] - model[2]).square().sum()  # opposite point 1
    b2 = (model[0] - model[2]).square().sum()  # opposite point 2
    c2 = (model[0] - model[1]).square().sum()  # opposite point 3
    ca, cb, cg = f[1] @ f[2], f[0] @ f[2], f[0] @ f[1]  # cos alpha, beta, gamma
    p = (a2 - c2) / b2
    q = (a2 + c2) / b2
    A4 = (p - 1) ** 2 - 4 * c2 / b2 * ca ** 2
    A3 = 4 * (p * (1 - p) * cb - (1 - q) * ca * cg + 2 * c2 / b2 * ca ** 2 * cb)
    A2 = 2 * (p ** 2 - 1 + 2 * p ** 2 * cb ** 2 + 2 * (b2 - c2) / b2 * ca ** 2 - 4 * q * ca * cb * cg
              + 2 * (b2 - a2) / b2 * cg ** 2)
    A1 = 4 * (-p * (1 + p) * cb + 2 * a2 / b2 * cg ** 2 * cb - (1 - q) * ca * cg)
    A0 = (1 + p) ** 2 - 4 * a2 / b2 * cg ** 2
    coef = torch.stack([A3, A2, A1, A0]) / A4
    C = torch.zeros(4, 4, dtype=dt, device=dev)
    C[0] = -coef
    C[1, 0] = C[2, 1] = C[3, 2] = 1
    ev = torch.linalg.eigvals(C)
    tol = 1e-6 * ev.abs().clamp_min(1.0)
    v = ev.real[(ev.imag.abs() <= tol) & (ev.real > 0)]
    if v.numel() == 0:
        return torch.zeros(0, 4, 4, dtype=dt, device=dev)
    u = ((p - 1) * v ** 2 - 2 * p * cb * v + 1 + p) / (2 * (cg - v * ca))
    s1 = (b2 / (1 + v ** 2 - 2 * v * cb)).clamp_min(0).sqrt()
    s = torch.stack([s1, u * s1, v * s1], -1)  # [N, 3] depths
    ok = torch.isfinite(s).all(-1) & (s > 0).all(-1)
    s = s[ok]
    pairs = ((0, 1, c2, cg), (0, 2, b2, cb), (1, 2, a2, ca))

    def constraints(s):
        return torch.stack([s[:, i] ** 2 + s[:, j] ** 2 - 2 * s[:, i] * s[:, j] * cij - d2 for i, j, d2, cij in pairs], -1)

    for _ in range(newton_steps):
        J = torch.zeros(s.shape[0], 3, 3, dtype=dt, device=dev)
        for r, (i, j, _, cij) in enumerate(pairs):
            J[:, r, i] = 2 * s[:, i] - 2 * s[:, j] * cij
            J[:, r, j] = 2 * s[:, j] - 2 * s[:, i] * cij
        step, info = torch.linalg.solve_ex(J, constraints(s).unsqueeze(-1))
        good = (info == 0) & torch.isfinite(step).all((-1, -2))
        s = torch.where(good.unsqueeze(-1), s - step.squeeze(-1), s)
    res = constraints(s).abs().amax(-1) / max(float(b2), 1e-300)
    s = s[res.argsort()]
    if s.numel() == 0:
        return torch.zeros(0, 4, 4, dtype=dt, device=dev)
    pts = s.unsqueeze(-1) * f.unsqueeze(0)  # [N, 3, 3]
    T = _align(model.to(dt).expand(s.shape[0], 3, 3), pts)
    # the same depth triple can come from two numerically close roots: keep one of each
    keep = [0]
    for k in range(1, T.shape[0]):
        if all(float((T[k] - T[m]).abs().max()) > 1e-9 * max(scale, 1.0) for m in keep):
            keep.append(k)
    return T[keep]
