"""The demonstrator's pose from the whole body, for views that hide or flatten the trunk.

The static-marker pose (:mod:`torchmimesis.sequence_pose`) needs three visible, non-collinear
static markers in one frame, and the six are coplanar: a person seen from the side shows the
trunk plane edge-on, or hides half of it, even when the limbs are in plain sight. Then the pose
comes from every visible marker of a motion: :func:`whole_body_pose` fits one 6-DOF pose to all
visible markers of joint angles ``theta`` (a guess of the motion: the symbols' mean posture at
first, then the generated imitation, alternately; :meth:`torchmimesis.mimesis.Mimesis.estimate_poses`
runs the alternation), from upright starts at every yaw. :func:`trunk_edge_on` tells a pose whose
trunk plane is seen within a few degrees of edge-on.
"""
from __future__ import annotations

import math

import torch
from torch import Tensor

from .checks import check_float_tensor, check_int, check_number
from .observations import check_pose_matrix, check_sequence
from .rigid import pose_to_matrix

__all__ = ["whole_body_pose", "poses_or_whole_body", "trunk_edge_on", "MIN_BODY_MARKERS", "EDGE_ON_DEG"]

#: The fewest visible markers in one frame that a whole-body pose is tried with (the pose has six
#: degrees of freedom and the limbs' positions are themselves estimated).
MIN_BODY_MARKERS = 5
#: A trunk plane seen within this angle (degrees) of edge-on gives a pose the whole body refines.
EDGE_ON_DEG = 15.0


def _too_few(visible: Tensor) -> str:
    most = int(visible.sum(-1).max()) if visible.numel() else 0
    return (f"visible: too few markers for a pose: at most {most} visible in a frame and fewer than three "
            f"usable static markers; the whole-body pose needs {MIN_BODY_MARKERS} visible markers in a frame")


def whole_body_pose(uv: Tensor, visible: Tensor, theta: Tensor, humanoid, camera, noise_px: float = 1.0,
                    limb_sigma_m: float = 0.15, n_yaw: int = 12, iterations: int = 15, T0: Tensor | None = None):
    """One pose of a sequence from all its visible markers under the motion ``theta``.

    Every start (``n_yaw`` upright poses, the demonstrator turned by 0, 360/n_yaw, ... degrees,
    at the depth where the visible markers' spread matches their pixels' spread; or ``T0``) is
    refined by :func:`~torchmimesis.sequence_pose.refine_pose_with_motion` (static markers at
    the pixel noise, limb markers down-weighted by ``limb_sigma_m`` at their depth), and the one
    with the lowest weighted reprojection error wins.

    Args:
        uv: ``[T, K, 2]`` pixels; visible: bool ``[T, K]``; theta: ``[T, J]`` joint angles.
        humanoid, camera: the demonstrator model and the camera.
        noise_px: pixel noise std; limb_sigma_m: expected error (m) of the limb markers' model
            positions; n_yaw: upright starts (>= 1); iterations: Gauss-Newton steps per start.
        T0: optional ``[4, 4]`` start (then the yaw starts are skipped).

    Returns:
        ``(T_CD [4, 4], rms_px)``: the pose and the RMS pixel error of all visible markers.

    Raises:
        ValueError: no frame with ``MIN_BODY_MARKERS`` visible markers; bad shapes or options.
    """
    from .sequence_pose import refine_pose_with_motion

    check_sequence(uv, visible, humanoid.n_markers)
    check_float_tensor(theta, "theta", ndim=2, shape=f"[T, {humanoid.n_joints}]", finite=True)
    if tuple(theta.shape) != (uv.shape[0], humanoid.n_joints):
        raise ValueError(f"theta must have shape [{uv.shape[0]}, {humanoid.n_joints}], got {list(theta.shape)}")
    noise_px = check_number(noise_px, "noise_px", low=0.0)
    limb_sigma_m = check_number(limb_sigma_m, "limb_sigma_m", low=0.0, low_open=True)
    check_int(n_yaw, "n_yaw", low=1)
    check_int(iterations, "iterations", low=0)
    if T0 is not None:
        check_pose_matrix(T0, "T0")
    if int(visible.sum(-1).max()) < MIN_BODY_MARKERS:
        raise ValueError(_too_few(visible))
    dt = torch.float64
    th = theta.to(dtype=humanoid.dtype, device=humanoid.device)
    p = humanoid.marker_positions(th).to(dt).cpu()                        # [T, K, 3]
    vis = visible.cpu()
    P, U = p[vis], uv.cpu().to(dt)[vis]                                   # [n, 3], [n, 2]
    cam64 = camera.to(dtype=dt, device="cpu")
    f_px = float(cam64.focal) / float(cam64.pixel_size.reshape(-1)[0])
    h64 = humanoid if humanoid.dtype == dt and humanoid.device.type == "cpu" else humanoid.to(device="cpu", dtype=dt)
    if T0 is not None:
        starts = [T0.to("cpu", dt)]
    else:
        spread3 = float((P - P.mean(0)).pow(2).sum(-1).mean().sqrt())
        spread2 = float((U - U.mean(0)).pow(2).sum(-1).mean().sqrt())
        z0 = f_px * spread3 / max(spread2, 1e-6)
        ray = cam64.backproject(U.mean(0), check=False)
        ray = ray / ray[2] if bool(torch.isfinite(ray).all()) else torch.tensor([0.0, 0.0, 1.0], dtype=dt)
        starts = []
        for i in range(n_yaw):
            R = pose_to_matrix(torch.tensor([0.0, 0.0, 0.0, 360.0 * i / n_yaw - 180.0, 0.0, 0.0], dtype=dt))
            R[:3, 3] = ray * z0 - R[:3, :3] @ P.mean(0)
            starts.append(R)
    uv_c, vis_c, th_c = uv.cpu().to(dt), vis, th.cpu().to(dt)
    static = torch.zeros(humanoid.n_markers, dtype=torch.bool)
    static[humanoid.static_marker_indices.cpu()] = True
    is_static = static.unsqueeze(0).expand_as(vis)[vis]
    sig = max(noise_px, 0.5)
    best, best_cost = None, math.inf
    for T_start in starts:
        T1 = refine_pose_with_motion(T_start, uv_c, vis_c, th_c, h64, cam64, noise_px=noise_px,
                                     limb_sigma_m=limb_sigma_m, iterations=iterations)
        pc = P @ T1[:3, :3].T + T1[:3, 3]
        if not bool((pc[:, 2] > 0).all()):
            continue
        z = pc[:, 2]
        r2 = (cam64.project(pc, check=False) - U).square().sum(-1)
        s_limb = f_px * limb_sigma_m / z
        w2 = torch.where(is_static, torch.full_like(z, 1.0 / sig ** 2), 1.0 / (sig ** 2 + s_limb ** 2))
        cost = float((r2 * w2).sum())
        if math.isfinite(cost) and cost < best_cost:
            best, best_cost, rms = T1, cost, float(r2.mean().sqrt())
    if best is None:
        raise ValueError(_too_few(visible) + " (no start put the markers in front of the camera)")
    return best.to(dtype=uv.dtype if uv.dtype == torch.float64 else dt), rms


def trunk_edge_on(T_CD: Tensor, humanoid, limit_deg: float = EDGE_ON_DEG) -> bool:
    """Whether the trunk plane (the static markers' best-fit plane) is seen within ``limit_deg``
    of edge-on from the camera under the pose ``T_CD [4, 4]``."""
    check_pose_matrix(T_CD, "T_CD")
    limit_deg = check_number(limit_deg, "limit_deg", low=0.0, high=90.0)
    S = humanoid.static_marker_positions().to("cpu", torch.float64)
    c = S.mean(0)
    n = torch.linalg.svd(S - c).Vh[-1]                                   # plane normal in {D}
    T = T_CD.detach().to("cpu", torch.float64)
    nC, cC = T[:3, :3] @ n, T[:3, :3] @ c + T[:3, 3]
    sin_angle = abs(float(nC @ cC)) / max(float(cC.norm()), 1e-12)      # the sight line against the plane
    return math.degrees(math.asin(min(1.0, sin_angle))) < limit_deg


def poses_or_whole_body(uv: list, visible: list, estimate, imitate, theta0: Tensor, humanoid, camera,
                        noise_px: float = 1.0, rounds: int = 2) -> tuple[list, list]:
    """One pose per sequence: the static markers' where they give one, else the whole body's.

    ``estimate(uv_list, visible_list) -> (poses, diagnostics)`` is the static-marker pose
    (:func:`~torchmimesis.sequence_pose.sequence_poses`), tried on the whole batch and, when it
    raises, on each sequence alone. A sequence it cannot pose gets :func:`whole_body_pose` under
    the mean posture ``theta0 [J]``, then ``rounds`` alternations of the imitation
    (``imitate(uv, visible, T_CD) -> joint angles [T, J]``, the conditioned generation under the
    pose) and the whole-body pose under the generated motion. Its diagnostics say
    ``pose_method: "whole_body"`` (with the static pose's error and the rounds run).

    Raises:
        ValueError: naming the sequence (``uv[b]``) when neither way finds a pose: fewer than
            three usable static markers in every frame and fewer than ``MIN_BODY_MARKERS``
            visible markers in every frame.
    """
    def flagged(poses, diags):
        for T, d in zip(poses, diags):
            d.setdefault("pose_method", "static_markers")
            d["pose_trunk_edge_on"] = trunk_edge_on(T, humanoid)
        return poses, diags

    if hasattr(uv, "__len__") and hasattr(visible, "__len__") and len(uv) != len(visible):
        raise ValueError(f"uv and visible must hold one entry per sequence, got {len(uv)} uv and "
                         f"{len(visible)} visible")
    try:
        return flagged(*estimate(uv, visible))
    except ValueError:
        pass
    B = len(uv)
    poses, diags = [], []
    for b, (u, v) in enumerate(zip(uv, visible)):
        try:
            p, d = flagged(*estimate([u], [v]))
            poses.append(p[0])
            diags.append(d[0])
            continue
        except ValueError as exc:
            static_error = str(exc)
        try:
            th0 = theta0.to(dtype=humanoid.dtype, device=humanoid.device).expand(u.shape[0], -1).contiguous()
            T, rms = whole_body_pose(u, v, th0, humanoid, camera, noise_px=noise_px)
            for _ in range(rounds):
                th = imitate(u, v, T.to(dtype=th0.dtype)).to(dtype=humanoid.dtype, device=humanoid.device)
                T, rms = whole_body_pose(u, v, th, humanoid, camera, noise_px=noise_px, limb_sigma_m=0.03, T0=T)
        except ValueError as exc:
            name = "uv" if B == 1 else f"uv[{b}]"
            raise ValueError(f"{name}: {static_error.split(': ', 1)[-1]}; {exc}") from None
        poses.append(T.to(dtype=theta0.dtype))
        diags.append({"pose_method": "whole_body", "pose_rounds": rounds, "pose_reprojection_rms_px": rms,
                      "pose_static_error": static_error[:200], "pose_frames": int(u.shape[0])})
    return poses, diags
