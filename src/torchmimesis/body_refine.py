"""The generated joint angles refined through the demonstrator's body (per-frame MAP).

The conditioned generation (:func:`torchmimesis.decode.conditioned_joints`) conditions each path
state's Gaussians on the observation through the linearised joint-to-feature moments of the
view, in the strategy's feature space. :func:`refine_joint_angles` takes it as the start of the
exact per-frame MAP: for each frame t and each mixture component m of its path state,

    min_theta  sum_visible |project(T_CD p(theta)) - uv|^2 / sigma_px^2
               + (theta - mu_m)^T Sigma_m^{-1} (theta - mu_m)

(Levenberg-Marquardt with the analytic kinematic and projection Jacobians, through the body
``p`` the markers were fitted with), and keeps the component with the highest posterior
``log w_m + log N(theta; mu_m, Sigma_m) + log p(uv | theta)``. The answer does not depend on
the feature space the symbols were scored in, so Strategies I and II then generate alike.
"""
from __future__ import annotations

import math

import torch
from torch import Tensor

from .checks import check_float_tensor, check_int, check_number
from .observations import check_pose_matrix, check_sequence

__all__ = ["refine_joint_angles"]


def refine_joint_angles(uv: Tensor, visible: Tensor, theta: Tensor, states: Tensor, T_CD: Tensor, body, camera,
                        joint_means: Tensor, joint_covars: Tensor, log_weights: Tensor, noise_px: float = 1.0,
                        iterations: int = 8) -> tuple[Tensor, Tensor]:
    """The per-frame MAP joint angles of one sequence under its path states.

    Args:
        uv: ``[T, K, 2]`` pixels; visible: bool ``[T, K]``; theta: ``[T, J]`` the start (the
            conditioned generation); states: ``[T]`` the path states of the recognized symbol;
        T_CD: ``[4, 4]`` pose; body: the :class:`~torchmimesis.kinematics.Humanoid` of the
            demonstrator; camera: the camera.
        joint_means: ``[N, M, J]``, joint_covars ``[N, M, J, J]``, log_weights ``[N, M]``: the
            recognized symbol's joint-space mixture.
        noise_px: pixel noise std (at least 0.5 px is used); iterations: LM steps.

    Returns:
        ``(theta [T, J], rms_px [])``: the refined joint angles and their reprojection RMS over
        the visible markers.

    Raises:
        ValueError: bad shapes or options.
    """
    check_sequence(uv, visible, body.n_markers)
    T_, J = uv.shape[0], body.n_joints
    check_float_tensor(theta, "theta", ndim=2, shape=f"[T, {J}]", finite=True)
    if tuple(theta.shape) != (T_, J):
        raise ValueError(f"theta must have shape [{T_}, {J}], got {list(theta.shape)}")
    if states.shape != (T_,) or states.is_floating_point():
        raise ValueError(f"states must be an integer [{T_}] tensor, got {states.dtype} {list(states.shape)}")
    check_pose_matrix(T_CD, "T_CD")
    check_float_tensor(joint_means, "joint_means", ndim=3, shape=f"[N, M, {J}]")
    noise_px = check_number(noise_px, "noise_px", low=0.0)
    check_int(iterations, "iterations", low=0)
    dt = torch.float64
    dev = "cpu"
    h = body if body.dtype == dt and body.device.type == dev else body.to(device=dev, dtype=dt)
    cam = camera.to(dtype=dt, device=dev)
    s = states.to(dev).clamp_min(0)
    mu = joint_means.to(dev, dt)[s]                                  # [T, M, J]
    S = joint_covars.to(dev, dt)[s]                                  # [T, M, J, J]
    lw = log_weights.to(dev, dt)[s]                                  # [T, M]
    M = mu.shape[1]
    S = 0.5 * (S + S.transpose(-1, -2))
    L, info = torch.linalg.cholesky_ex(S)
    if bool((info > 0).any()):
        raise ValueError("joint_covars: a path state's joint covariance is not positive definite")
    P_inv = torch.cholesky_inverse(L)                                # [T, M, J, J]
    logdet = 2.0 * torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1)
    U = uv.detach().to(dev, dt).unsqueeze(1).expand(T_, M, -1, 2)
    w = visible.to(dev).to(dt).unsqueeze(1).expand(T_, M, -1)        # [T, M, K]
    T = T_CD.detach().to(dev, dt)
    R, t = T[:3, :3], T[:3, 3]
    sig2 = max(noise_px, 0.5) ** 2
    K = body.n_markers

    def cost_and_parts(th):
        """th [T, M, J] -> cost [T, M], residuals [T, M, K, 2], Jacobian [T, M, 2K, J]."""
        flat = th.reshape(-1, J)
        p = h.marker_positions(flat)                                 # [TM, K, 3]
        pc = p @ R.T + t
        e = cam.project(pc, check=False).reshape(T_, M, K, 2) - U
        e = torch.where(w.unsqueeze(-1) > 0, e, torch.zeros_like(e))
        d = th - mu
        prior = (d.unsqueeze(-2) @ P_inv @ d.unsqueeze(-1))[..., 0, 0]
        c = (e.square().sum(-1) * w).sum(-1) / sig2 + prior
        c = torch.where(torch.isfinite(c), c, torch.full_like(c, math.inf))
        return c, e, pc

    def jac(th, pc):
        Jp = h.marker_jacobian(th.reshape(-1, J), method="analytic").reshape(-1, K, 3, J)   # [TM, K, 3, J]
        Jc = R @ Jp                                                  # rotate each marker's columns
        Ju = cam.project_jacobian(pc) @ Jc                           # [TM, K, 2, J]
        Ju = Ju * w.reshape(-1, K, 1, 1)
        Ju = torch.nan_to_num(Ju, nan=0.0)
        return Ju.reshape(T_, M, 2 * K, J)

    th = theta.detach().to(dev, dt).unsqueeze(1).expand(T_, M, J).clone()
    cost, e, pc = cost_and_parts(th)
    lam = torch.full((T_, M), 1e-3, dtype=dt)
    eye = torch.eye(J, dtype=dt)
    for _ in range(iterations):
        Ju = jac(th, pc)
        H = Ju.transpose(-1, -2) @ Ju / sig2 + P_inv
        g = (Ju.transpose(-1, -2) @ e.reshape(T_, M, 2 * K, 1))[..., 0] / sig2 + (P_inv @ (th - mu).unsqueeze(-1))[..., 0]
        Hd = H + lam[..., None, None] * torch.diag_embed(torch.diagonal(H, dim1=-2, dim2=-1)) + 1e-12 * eye
        step = -torch.linalg.solve(Hd, g.unsqueeze(-1))[..., 0]
        step = torch.nan_to_num(step, nan=0.0, posinf=0.0, neginf=0.0)
        cand = th + step
        c1, e1, pc1 = cost_and_parts(cand)
        better = c1 < cost
        th = torch.where(better.unsqueeze(-1), cand, th)
        cost = torch.where(better, c1, cost)
        e = torch.where(better[..., None, None], e1, e)
        pc = torch.where(better.reshape(-1, 1, 1), pc1, pc)
        lam = torch.where(better, (lam / 3).clamp_min(1e-6), lam * 10)
    # the component with the highest posterior: log w - 0.5 (cost + log det Sigma)
    score = lw - 0.5 * (cost + logdet)
    best = score.argmax(-1)
    out = th[torch.arange(T_), best]
    e_best = e[torch.arange(T_), best]
    vis = visible.to(dev)
    rms = e_best.square().sum(-1)[vis].mean().sqrt() if bool(vis.any()) else torch.tensor(0.0, dtype=dt)
    return out.to(theta), rms
