"""One demonstrator pose per sequence, and its hypotheses (the mirrored pose of the planar ambiguity).

The demonstrator's base does not move within a sequence (the data has no root motion) and the
trunk is rigid, so one pose ``T_CD`` serves every frame. :func:`sequence_poses` estimates it for
many sequences: :func:`planar_pose` (each static marker's pixels averaged over the sequence, the
homography of the coplanar static markers, Gauss-Newton on the distorted reprojection) where four
or more static markers were seen, else :func:`~torchmimesis.pose.estimate_pose` over the frames
with three visible, non-collinear static markers (batched), else per-frame poses combined by
:func:`robust_mean_pose`.

The six static markers are coplanar, so seen nearly face-on they cannot tell a trunk turned by
+yaw from one turned by -yaw about the line of sight. :func:`mirror_hypotheses` returns the other
solution (:func:`mirror_pose`, refined on the static markers) wherever it reprojects them about as
well; the recognizer keeps the pose under which the best symbol explains the whole observation
better. :func:`refine_pose_with_motion` refines a pose with every visible marker of a generated
motion (or with the static markers alone).
"""
from __future__ import annotations

import math

import torch
from torch import Tensor

from .checks import check_choice, check_float_dtype, check_float_tensor, check_int, check_number
from .observations import check_pose_matrix, check_sequence
from .p3p import p3p_poses
from .rigid import check_rigid, make_transform, nearest_rotation, skew, so3_exp, yaw_error_deg

__all__ = ["sequence_poses", "mirror_hypotheses", "planar_pose", "three_marker_pose", "mirror_pose", "refine_pose_with_motion",
           "robust_mean_pose", "PoseEstimator"]


def robust_mean_pose(Ts: Tensor) -> Tensor:
    """A robust mean of per-frame rigid transforms ``[F, 4, 4] -> [4, 4]``.

    Translations farther than ``max(3 MAD, 1 cm)`` from the median are dropped; the remaining
    translations are averaged and the rotations averaged by the chordal L2 mean (the mean matrix
    projected onto SO(3) by SVD).
    """
    check_float_tensor(Ts, "Ts", ndim=3, shape="[F, 4, 4]")
    if Ts.shape[1:] != (4, 4) or Ts.shape[0] < 1:
        raise ValueError(f"Ts must be a [F, 4, 4] tensor with F >= 1, got {list(Ts.shape)}")
    check_rigid(Ts, "Ts")
    t = Ts[:, :3, 3]
    med = t.median(0).values
    dev = (t - med).norm(dim=-1)
    mad = dev.median()
    keep = dev <= torch.clamp(3 * mad, min=0.01)
    if not bool(keep.any()):
        keep = torch.ones_like(keep)
    return make_transform(nearest_rotation(Ts[keep, :3, :3].mean(0)), t[keep].mean(0))


def _static_mean_pixels(uv: Tensor, visible: Tensor, humanoid, dtype=None):
    """Each static marker's visible pixels averaged over a sequence.

    Args:
        uv: ``[T, K, 2]``; visible: ``[T, K]``; dtype: of the result (default uv's).

    Returns:
        ``(count [S] long, mean_uv [S, 2], ss_within)``: frames each static marker was seen in,
        its mean pixel (0 where never seen), and the float sum of squared deviations of the
        visible pixels from their marker's mean (the part of a least-squares cost that no pose
        changes).
    """
    dt = dtype or uv.dtype
    sidx = humanoid.static_marker_indices.to(visible.device)
    vs = visible[:, sidx]
    cnt = vs.sum(0)  # [S]
    zero = torch.zeros((), dtype=dt, device=uv.device)
    u = uv[:, sidx].to(dt)
    mean_uv = torch.where(vs.unsqueeze(-1), u, zero).sum(0) / cnt.clamp_min(1).unsqueeze(-1).to(dt)  # [S, 2]
    ss_within = float(torch.where(vs.unsqueeze(-1), u - mean_uv, zero).square().sum())
    return cnt, mean_uv, ss_within


def _residual_jacobian(camera, pr: Tensor, pc: Tensor, w: Tensor) -> Tensor:
    """``[2n, 6]`` Jacobian of the weighted residuals ``(project(exp(skew(a)) R P + t + b) - U) w``
    with respect to the pose increment ``(a, b)`` at zero, from ``pr = R P [n, 3]`` (the markers
    turned into {C}), ``pc = pr + t [n, 3]`` and ``w [n]``: ``d pc / d(a, b) = [-skew(pr), I]``,
    and ``j^T (-skew(pr)) = (pr x j)^T`` for each row ``j`` of the projection's Jacobian."""
    Jp = camera.project_jacobian(pc) * w[:, None, None]  # [n, 2, 3]
    return torch.cat([torch.linalg.cross(pr.unsqueeze(-2).expand_as(Jp), Jp, dim=-1), Jp], -1).reshape(-1, 6)


def refine_pose_with_motion(T0: Tensor, uv: Tensor, visible: Tensor, theta: Tensor | None, humanoid, camera,
                            noise_px: float = 1.0, limb_sigma_m: float = 0.03, iterations: int = 8,
                            return_rms: bool = False):
    """Refine a demonstrator pose with every visible marker of a generated motion (Gauss-Newton).

    The six static markers are coplanar (the trunk's frontal plane), so the pose from them alone
    leaves the yaw ill-conditioned when the trunk is seen nearly face-on. The generated joint
    angles ``theta`` predict where the limb markers (knees, feet, elbows, wrists, which leave that
    plane) are in {D}; minimizing the reprojection error of all visible markers over the shared
    6-DOF pose, with the limb markers down-weighted by their expected model error
    ``limb_sigma_m`` (metres, turned into pixels at each marker's depth), constrains it.

    Args:
        T0: ``[4, 4]`` initial pose; uv ``[T, K, 2]``; visible ``[T, K]``; theta ``[T, J]`` or None
            (then only the static markers are used: a plain 6-DOF reprojection refinement).
        noise_px: pixel noise std of the observation (at least 0.5 px is used).

    Returns:
        ``[4, 4]`` refined T_CD (and the static markers' reprojection RMS in pixels when
        ``return_rms``).
    """
    check_pose_matrix(T0, "T0")
    check_sequence(uv, visible, humanoid.n_markers)
    if theta is not None:
        check_float_tensor(theta, "theta", ndim=2, shape=f"[T, {humanoid.n_joints}]", finite=True)
        if tuple(theta.shape) != (uv.shape[0], humanoid.n_joints):
            raise ValueError(f"theta must have shape [{uv.shape[0]}, {humanoid.n_joints}] (one row per frame of uv), "
                             f"got {list(theta.shape)}")
    check_number(noise_px, "noise_px", low=0.0)
    check_number(limb_sigma_m, "limb_sigma_m", low=0.0, low_open=True)
    check_int(iterations, "iterations", low=0)
    if not isinstance(return_rms, bool):
        raise TypeError(f"return_rms must be True or False, got {return_rms!r}")
    dt = T0.dtype
    uv, visible = uv.to(T0.device), visible.to(T0.device)
    prob = _static_problem(uv, visible, humanoid, dt) if theta is None else _motion_problem(uv, visible, theta, humanoid,
                                                                                              dt)
    return _refine(T0, prob, camera, noise_px, limb_sigma_m, iterations, return_rms)


def _static_problem(uv: Tensor, visible: Tensor, humanoid, dt) -> tuple:
    """The least squares over the static markers of ``uv [T, K, 2]`` / ``visible [T, K]``:
    ``(P [n, 3], U [n, 2], is_static [n], count_w [n], ss_within, n_obs)``.

    The static markers are fixed in {D} and seen by a camera that does not move:
    ``sum_t |u_t - f|^2 = sum_t |u_t - u_mean|^2 + n |u_mean - f|^2`` per marker, so the least
    squares over all frames is the one over the per-marker mean pixels weighted by ``sqrt(n)``
    (same minimizer, same RMS), at the cost of one frame.
    """
    cnt, mean_uv, ss_within = _static_mean_pixels(uv, visible, humanoid, dt)
    seen = cnt > 0
    P = humanoid.static_marker_positions().to(dt)[seen]  # [n, 3]
    is_static = torch.ones(P.shape[0], dtype=torch.bool, device=P.device)
    return P, mean_uv[seen], is_static, cnt[seen].to(dt).sqrt(), ss_within, int(cnt.sum())


def _motion_problem(uv: Tensor, visible: Tensor, theta: Tensor, humanoid, dt) -> tuple:
    """The least squares over every visible marker of the motion ``theta [T, J]``, as
    :func:`_static_problem`'s tuple (unit counts, no within-marker scatter)."""
    p = humanoid.marker_positions(theta.to(dtype=humanoid.dtype)).to(dt)  # [T, K, 3]
    static = torch.zeros(p.shape[1], dtype=torch.bool, device=p.device)
    static[humanoid.static_marker_indices.to(p.device)] = True
    vis = visible.to(p.device)
    P = p[vis]  # [n, 3]
    is_static = static.unsqueeze(0).expand_as(vis)[vis]
    return P, uv.to(dt)[vis], is_static, torch.ones(P.shape[0], dtype=dt, device=P.device), 0.0, None


def _refine(T0: Tensor, prob: tuple, camera, noise_px: float, limb_sigma_m: float, iterations: int,
            return_rms: bool):
    """:func:`refine_pose_with_motion` on a checked ``T0 [4, 4]`` and the least squares ``prob``
    (:func:`_static_problem`, :func:`_motion_problem`)."""
    P, U, is_static, count_w, ss_within, n_obs = prob
    dt = T0.dtype
    f_px = float(camera.focal) / float(camera.pixel_size.reshape(-1)[0]) if isinstance(camera.pixel_size, Tensor) \
        else float(camera.focal) / float(camera.pixel_size[0])
    sig = max(float(noise_px), 0.5)
    R, t = T0[:3, :3].clone(), T0[:3, 3].clone()
    fixed_w = bool(is_static.all())  # static markers only: the weights do not depend on the pose

    def weights(z):
        s_limb = f_px * limb_sigma_m / z.clamp_min(1e-3)
        return torch.where(is_static, torch.full_like(z, 1.0 / sig), 1.0 / torch.sqrt(sig ** 2 + s_limb ** 2)) * count_w

    lam = 1e-3
    if iterations:
        eye6 = torch.eye(6, dtype=dt, device=P.device)
        pr = P @ R.T  # [n, 3] the markers turned into {C}
        pc = pr + t
        e0 = camera.project(pc, check=False) - U  # [n, 2] pixel residuals of the current pose
        w = weights(pc[:, 2])
    moved = True
    for _ in range(iterations):
        if moved:  # a rejected step leaves the pose, its weights, residuals and normal equations as they were
            if not fixed_w:
                w = weights(pc[:, 2])
            r0 = (e0 * w.unsqueeze(-1)).reshape(-1)  # [2n]
            Jm = _residual_jacobian(camera, pr, pc, w)
            H = Jm.T @ Jm
            g = Jm.T @ r0
        step = -torch.linalg.solve(H + lam * torch.diag(torch.diagonal(H)) + 1e-12 * eye6, g)
        Rn = so3_exp(step[:3]) @ R
        prn = P @ Rn.T
        pcn = prn + (t + step[3:])
        e1 = camera.project(pcn, check=False) - U
        # one host read per step: finite, the step's size, the trial and the current cost
        fin, smax, c1, c0 = torch.stack([torch.isfinite(step).all().to(dt), step.abs().max(),
                                         (e1 * w.unsqueeze(-1)).square().sum(), r0.square().sum()]).tolist()
        if not fin:
            break
        moved = c1 < c0
        if moved:
            R, t, pr, pc, e0 = Rn, t + step[3:], prn, pcn, e1
            lam = max(lam / 3, 1e-6)
            if smax < 1e-9:
                break
        elif smax < 1e-10 or lam > 1e8:  # converged (radians, metres): at the rounding floor, no step lowers the cost
            break
        else:
            lam *= 10
    out = make_transform(nearest_rotation(R), t)
    if return_rms:
        pc = P[is_static] @ out[:3, :3].T + out[:3, 3]
        sq = (camera.project(pc, check=False) - U[is_static]).square().sum(-1) * count_w[is_static].square()
        n = n_obs if n_obs is not None else int(is_static.sum())
        rms = math.sqrt((float(sq.sum()) + ss_within) / max(n, 1))
        return out, rms
    return out


def mirror_pose(T: Tensor) -> Tensor:
    """The other solution of the planar pose ambiguity: the trunk plane's normal (the {D} x axis
    in {C}) reflected about the line of sight to the waist, the waist kept in place.

    Seen nearly face-on, the coplanar static markers cannot tell a trunk turned by +yaw from one
    turned by -yaw about the line of sight; the two poses reproject the static markers almost
    equally well.
    """
    check_pose_matrix(T, "T")
    return _mirror_pose(T)


def _mirror_pose(T: Tensor) -> Tensor:
    """:func:`mirror_pose` of a checked ``T [4, 4]``."""
    R, t = T[:3, :3], T[:3, 3]
    v = t / t.norm()
    n = R[:, 0]
    n2 = 2 * (n @ v) * v - n
    axis = torch.linalg.cross(n, n2)
    s = axis.norm()
    c = (n * n2).sum().clamp(-1, 1)
    if float(s) < 1e-12:
        return T.clone()
    k = axis / s
    Kx = skew(k)
    ang = torch.atan2(s, c)
    Rot = torch.eye(3, dtype=T.dtype, device=T.device) + torch.sin(ang) * Kx + (1 - torch.cos(ang)) * Kx @ Kx
    out = T.clone()
    out[:3, :3] = Rot @ R
    return out


def planar_pose(uv: Tensor, visible: Tensor, humanoid, camera, iterations: int = 30):
    """Fast per-sequence pose from the coplanar static markers: average, homography, Gauss-Newton.

    The trunk is rigid and the demonstrator's base does not move, so each static marker's pixel
    is the same in every frame up to noise: its visible pixels are averaged first (noise / sqrt(T)).
    The static markers of the bundled humanoid lie in one plane (the trunk's frontal plane), so
    the pose follows in closed form from the plane-to-image homography of the averaged points
    (normalized DLT on the undistorted rays, then ``[r1 r2 t]`` decomposition), refined by
    Gauss-Newton on the distorted reprojection (:func:`refine_pose_with_motion` without a motion).
    The mirrored solution of the planar ambiguity is left to :func:`mirror_hypotheses`.

    Args:
        uv: ``[T, K, 2]``; visible: ``[T, K]``.

    Returns:
        ``T_CD [4, 4]``, or None when fewer than four static markers were ever seen or they are
        not coplanar (use ``estimate_pose`` then).

    Raises:
        TypeError / ValueError: uv, visible as for :func:`sequence_poses`; iterations not an int >= 0.
    """
    check_sequence(uv, visible, humanoid.n_markers)
    check_int(iterations, "iterations", low=0)
    return _planar_pose(uv, visible, humanoid, camera, iterations)


def _planar_pose(uv: Tensor, visible: Tensor, humanoid, camera, iterations: int):
    """:func:`planar_pose` of a checked sequence."""
    model = humanoid.static_marker_positions().to(uv.dtype)  # [S, 3]
    cnt, mean_uv, _ = _static_mean_pixels(uv, visible, humanoid)
    seen = cnt > 0
    if int(seen.sum()) < 4:
        return None
    P = model[seen]
    c0 = P.mean(0)
    U_, Sv, Vh = torch.linalg.svd(P - c0)
    if float(Sv[-1]) > 1e-6 * float(Sv[0]) or float(Sv[1]) < 1e-6 * float(Sv[0]):
        return None  # not coplanar, or collinear
    e1, e2 = Vh[0], Vh[1]
    n = torch.linalg.cross(e1, e2)
    ab = torch.stack([(P - c0) @ e1, (P - c0) @ e2], -1)  # [n, 2] in-plane coordinates
    rays = camera.backproject(mean_uv[seen].to(camera.focal.dtype)).to(uv.dtype)
    xy = rays[:, :2] / rays[:, 2:3]  # undistorted normalized image coordinates

    def normalizer(q):
        m = q.mean(0)
        s = math.sqrt(2) / (q - m).norm(dim=-1).mean().clamp_min(1e-12)
        N = torch.eye(3, dtype=q.dtype, device=q.device)
        N[0, 0] = N[1, 1] = s
        N[:2, 2] = -s * m
        return N

    Na, Nx = normalizer(ab), normalizer(xy)
    A_h = torch.cat([ab, torch.ones_like(ab[:, :1])], -1) @ Na.T
    X_h = torch.cat([xy, torch.ones_like(xy[:, :1])], -1) @ Nx.T
    zeros = torch.zeros_like(A_h)
    rows1 = torch.cat([A_h, zeros, -X_h[:, :1] * A_h], -1)
    rows2 = torch.cat([zeros, A_h, -X_h[:, 1:2] * A_h], -1)
    M = torch.cat([rows1, rows2], 0)
    Hn = torch.linalg.svd(M)[2][-1].reshape(3, 3)
    H = torch.linalg.inv(Nx) @ Hn @ Na
    lam = 0.5 * (H[:, 0].norm() + H[:, 1].norm())
    H = H / lam
    if float(H[2, 2]) < 0:  # the plane's origin must lie in front of the camera (t_z > 0)
        H = -H
    r1, r2, t = H[:, 0], H[:, 1], H[:, 2]
    R_ = torch.stack([r1, r2, torch.linalg.cross(r1, r2)], -1)
    Uo, _, Vo = torch.linalg.svd(R_)
    R_plane = Uo @ Vo
    if float(torch.det(R_plane)) < 0:
        return None
    B = torch.stack([e1, e2, n], -1)  # in-plane basis in {D}
    R = R_plane @ B.T
    T0 = torch.eye(4, dtype=uv.dtype, device=uv.device)
    T0[:3, :3] = R
    T0[:3, 3] = t - R @ c0
    # Gauss-Newton on every frame's static pixels (reduced to the count-weighted means)
    T1 = _refine(T0, _static_problem(uv, visible, humanoid, uv.dtype), camera, 1.0, 0.03, iterations, False)
    return T1 if bool(torch.isfinite(T1).all()) else None


def three_marker_pose(uv: Tensor, visible: Tensor, humanoid, camera, iterations: int = 30):
    """Per-sequence pose from the same three static markers seen in every usable frame.

    Where fewer than four static markers were ever seen, the usable frames (three visible,
    non-collinear static markers) all show the same three, fixed in {D} and seen by a camera that
    does not move. Their pixels are averaged over the sequence (noise / sqrt(T)), the poses that
    put the three on the averaged pixels' rays come in closed form (:func:`~torchmimesis.p3p.p3p_poses`,
    usually two), the one whose markers lie at the most nearly equal distances from the camera is
    kept (a trunk seen from metres away spans a few per cent of its distance), and it is refined
    by Gauss-Newton on every frame's static pixels (:func:`refine_pose_with_motion` without a
    motion, whose count-weighted mean form has the same minimizer as the sum over all frames).
    The mirrored solution is left to :func:`mirror_hypotheses`.

    Args:
        uv: ``[T, K, 2]``; visible: ``[T, K]`` (frames without three usable static markers may be
            present: they are skipped).

    Returns:
        ``(T_CD [4, 4], rms_px)`` (the static markers' reprojection RMS over every used
        observation), or None when no frame has three visible, non-collinear static markers, the
        usable frames do not all show the same static markers, or no pose is found.

    Raises:
        TypeError / ValueError: uv, visible as for :func:`sequence_poses`; iterations not an int >= 0.
    """
    from .pose import estimate_pose

    check_sequence(uv, visible, humanoid.n_markers)
    check_int(iterations, "iterations", low=0)
    sidx = humanoid.static_marker_indices.to(visible.device)
    model = humanoid.static_marker_positions().to(uv.dtype)
    good = _usable_frames(visible, humanoid, model)
    if not bool(good.any()):
        return None
    vs = visible[:, sidx] & good.unsqueeze(-1)  # [T, S]
    first = vs[good][0]
    if not bool((vs[good] == first).all()):
        return None
    uv_g = uv[good].to(camera.dtype)
    vis_g = visible[good] & torch.zeros_like(visible[good]).index_fill_(-1, sidx, True)
    cnt, mean_uv, _ = _static_mean_pixels(uv_g, vis_g, humanoid, camera.dtype)
    rays = camera.backproject(mean_uv[first], check=False)
    P = model[first].to(rays.dtype)
    cand = p3p_poses(rays, P) if bool(torch.isfinite(rays).all() & (rays[:, 2] > 0).all()) else rays.new_zeros(0, 4, 4)
    if cand.shape[0] > 0:
        # of P3P's solutions (usually two, all fitting the averaged pixels exactly), the one whose
        # three markers lie at the most nearly equal distances, as the relaxation's equal-scale
        # start prefers: a trunk seen from metres away spans a few per cent of its distance
        d = (P @ cand[:, :3, :3].transpose(-1, -2) + cand[:, None, :3, 3]).norm(dim=-1)  # [N, 3]
        T0 = cand[int((d.std(-1) / d.mean(-1)).argmin())].to(uv.dtype)
    else:
        uv1 = torch.where(first.unsqueeze(-1), mean_uv, camera.center.reshape(-1)[:2].to(mean_uv))
        T0 = estimate_pose(uv1.unsqueeze(0), first.unsqueeze(0), humanoid, camera, method="refined",
                           reduce="frame", on_invalid="nan")[0].to(uv.dtype)
        if not bool(torch.isfinite(T0).all()):
            return None
    T1, rms = refine_pose_with_motion(T0, uv_g.to(uv.dtype), vis_g, None, humanoid, camera, noise_px=1.0,
                                      iterations=iterations, return_rms=True)
    if not (bool(torch.isfinite(T1).all()) and math.isfinite(rms)):
        return None
    return T1, rms


# ----------------------------------------------------------------------------------------
# Sequences: one pose each, and the mirrored hypotheses
# ----------------------------------------------------------------------------------------

def _spans_plane(model: Tensor, vis: Tensor) -> Tensor:
    """bool ``[T]``: the visible static markers (``vis [T, S]``) of ``model [S, 3]`` are not collinear."""
    w = vis.to(model.dtype).unsqueeze(-1)  # [T, S, 1]
    n = w.sum(-2).clamp_min(1.0)
    c = (model * w).sum(-2) / n  # [T, 3]
    X = (model.unsqueeze(0) - c.unsqueeze(-2)) * w  # [T, S, 3]
    sv = torch.linalg.svdvals(X)  # [T, 3]
    return sv[:, 1] > 1e-6 * sv[:, 0].clamp_min(1e-12)


def _static_frames_error(n_static: Tensor) -> str:
    counts = n_static.tolist()
    shown = ", ".join(f"{f}:{c}" for f, c in list(enumerate(counts))[:20])
    more = "" if len(counts) <= 20 else f", ... ({len(counts)} frames)"
    most = max(counts) if counts else 0
    return (f"visible: no frame has the 3 visible, non-collinear static markers the pose needs (at most "
            f"{most} visible in a frame); frames (frame:visible static markers) {shown}{more}")


def _usable_frames(visible: Tensor, humanoid, model: Tensor) -> Tensor:
    """bool ``[T]``: frames of ``visible [T, K]`` with three or more visible, non-collinear static markers."""
    vs = visible[:, humanoid.static_marker_indices.to(visible.device)]
    return (vs.sum(-1) >= 3) & _spans_plane(model, vs)


def _one_sequence_pose(uv: Tensor, visible: Tensor, humanoid, camera, method: str, dtype, device
                       ) -> tuple[Tensor, dict]:
    """One robust pose of one sequence from its frames with three usable static markers.

    ``estimate_pose(reduce="sequence")`` over those frames; when it fails, per-frame poses
    (degenerate frames NaN) combined by :func:`robust_mean_pose`.

    Raises:
        ValueError: no frame has three visible, non-collinear static markers (the message lists
            each frame's count), or no frame gives a pose.
    """
    from .pose import estimate_pose

    h = humanoid
    model = h.static_marker_positions().to(dtype)
    good = _usable_frames(visible, h, model)
    if not bool(good.any()):
        n_static = visible[:, h.static_marker_indices.to(visible.device)].sum(-1)
        raise ValueError(_static_frames_error(n_static.cpu()))
    frames = torch.nonzero(good).squeeze(-1)
    uv_g = torch.where(visible[frames].unsqueeze(-1), uv[frames], torch.zeros_like(uv[frames]))
    uv_g = uv_g.to(dtype=camera.dtype, device=device)
    vis_g = visible[frames].to(device)
    diag: dict = {"pose_frames": int(frames.numel()), "pose_frames_skipped": int(good.numel() - frames.numel())}
    try:
        T_CD, info = estimate_pose(uv_g, vis_g, h, camera, method=method, reduce="sequence", return_info=True)
        diag["pose_reprojection_rms_px"] = float(info.reprojection_rms_px)
    except (RuntimeError, ValueError) as exc:
        try:
            Ts = estimate_pose(uv_g, vis_g, h, camera, method=method, reduce="frame", on_invalid="nan")
        except (RuntimeError, ValueError):
            raise ValueError(f"visible: the pose could not be estimated from the static markers ({exc})") from None
        ok = torch.isfinite(Ts).flatten(-2).all(-1)
        if not bool(ok.any()):
            raise ValueError(f"visible: the pose could not be estimated in any frame ({exc})") from None
        T_CD = robust_mean_pose(Ts[ok])
        diag["pose_fallback"] = str(exc)[:200]
    return T_CD.to(dtype), diag


def sequence_poses(uv: list, visible: list, humanoid, camera, method: str = "planar", dtype=torch.float64,
                   device="cpu") -> tuple[list, list]:
    """One demonstrator pose per sequence.

    Args:
        uv: list of B ``[T_i, K, 2]`` pixels; visible: list of B bool ``[T_i, K]``.
        humanoid, camera: the demonstrator model and the camera.
        method: "planar" (:func:`planar_pose` where four or more static markers were seen, the
            batched ``estimate_pose(method="refined")`` for the others), "refined" or "paper"
            (``estimate_pose``'s methods for every sequence).
        dtype, device: of the returned poses.

    Returns:
        ``(poses, diagnostics)``: lists of B ``T_CD [4, 4]`` and B dicts (frames used, method,
        reprojection RMS where known).

    Raises:
        TypeError: uv not float32/float64 tensors (complex, integer refused), visible not bool.
        ValueError: an empty list, a sequence of zero frames, wrong shapes, NaN/inf pixels where
            visible; naming the sequence (``uv[b]``) where no frame has three visible,
            non-collinear static markers (with how many were visible).
    """
    from .pose import estimate_pose

    check_choice(method, "method", ("planar", "refined", "paper"))
    check_float_dtype(dtype)
    if not isinstance(uv, (list, tuple)) or not isinstance(visible, (list, tuple)):
        raise TypeError(f"uv and visible must be lists of [T_i, K, 2] and [T_i, K] tensors, got "
                        f"{type(uv).__name__} and {type(visible).__name__}")
    if len(uv) != len(visible) or not uv:
        raise ValueError(f"uv and visible must be non-empty lists of the same length ([T_i, K, 2] and [T_i, K]), "
                         f"got {len(uv)} and {len(visible)}")
    K = humanoid.n_markers
    for b, (u, v) in enumerate(zip(uv, visible)):
        check_sequence(u, v, K, f"uv[{b}]")
    ep_method = "refined" if method == "planar" else method
    h = humanoid
    model = h.static_marker_positions().to(dtype)
    B = len(uv)
    Tm = max(int(u.shape[0]) for u in uv)
    U = torch.zeros(B, Tm, K, 2, dtype=camera.dtype, device=device)
    V = torch.zeros(B, Tm, K, dtype=torch.bool, device=device)
    n_good = []
    for b, (u, v) in enumerate(zip(uv, visible)):
        v = v.to(device)
        good = _usable_frames(v, h, model)
        n_good.append(int(good.sum()))
        vv = v & good.unsqueeze(-1)
        U[b, : u.shape[0]] = torch.where(vv.unsqueeze(-1), u.to(U), torch.zeros((), dtype=U.dtype, device=U.device))
        V[b, : u.shape[0]] = vv
    poses, diags = [None] * B, [None] * B
    if method == "planar":
        for b in range(B):
            if n_good[b] == 0:
                continue
            Tp = _planar_pose(U[b], V[b], h, camera, 30)
            if Tp is not None:
                poses[b] = Tp.to(dtype)
                diags[b] = {"pose_frames": n_good[b], "pose_frames_skipped": int(uv[b].shape[0]) - n_good[b],
                            "pose_method": "planar"}
        for b in range(B):
            if n_good[b] == 0 or poses[b] is not None:
                continue
            res = three_marker_pose(U[b], V[b], h, camera)
            if res is not None:
                poses[b] = res[0].to(dtype)
                diags[b] = {"pose_frames": n_good[b], "pose_frames_skipped": int(uv[b].shape[0]) - n_good[b],
                            "pose_solver": "three_marker", "pose_reprojection_rms_px": float(res[1])}
    todo = [b for b in range(B) if n_good[b] > 0 and poses[b] is None]
    if todo and (B > 1 or method == "planar"):
        try:
            T_all, info = estimate_pose(U[todo], V[todo], h, camera, method=ep_method, reduce="sequence",
                                        return_info=True, on_invalid="nan")
            for j, b in enumerate(todo):
                if bool(torch.isfinite(T_all[j]).all()):
                    poses[b] = T_all[j].to(dtype)
                    diags[b] = {"pose_frames": n_good[b], "pose_frames_skipped": int(uv[b].shape[0]) - n_good[b],
                                "pose_reprojection_rms_px": float(info.reprojection_rms_px[j])}
        except (RuntimeError, ValueError):
            pass  # each sequence is redone alone below, whose error names it
    for b in range(B):
        if poses[b] is None:
            try:
                poses[b], diags[b] = _one_sequence_pose(uv[b], visible[b], h, camera, ep_method, dtype, device)
            except ValueError as exc:
                raise ValueError(f"{'uv' if B == 1 else f'uv[{b}]'}: {exc}") from None
    return poses, diags


def mirror_hypotheses(poses: list, uv: list, visible: list, humanoid, camera, noise_px: float = 1.0,
                      iterations: int = 6) -> tuple[list, list]:
    """The mirrored pose of each sequence where it is a plausible alternative.

    The mirror of each estimate (:func:`mirror_pose`) is refined on the static markers
    (``iterations`` Gauss-Newton steps of :func:`refine_pose_with_motion`) and kept when its
    static-marker reprojection RMS is below ``1.5 rms0 + 2 max(noise_px, 0.1)`` (``rms0``: the
    estimate's own) and it differs from the estimate by more than 2 degrees of yaw.

    Args:
        poses: B ``[4, 4]`` estimates; uv, visible: the B sequences (``[T_i, K, 2]``, ``[T_i, K]``).
        noise_px: the observation's pixel noise std.

    Returns:
        ``(hypotheses, static_rms)``: a list of ``(b, T_mirror [4, 4])`` and the B estimates'
        static-marker reprojection RMS (pixels).
    """
    for nm, v in (("poses", poses), ("uv", uv), ("visible", visible)):
        if not isinstance(v, (list, tuple)):
            raise TypeError(f"{nm} must be a list (one entry per sequence), got {type(v).__name__}")
    if not (len(poses) == len(uv) == len(visible)):
        raise ValueError(f"poses, uv and visible must have one entry per sequence, got {len(poses)}, {len(uv)} "
                         f"and {len(visible)}")
    check_number(noise_px, "noise_px", low=0.0)
    check_int(iterations, "iterations", low=0)
    hyps, rms = [], []
    for b, (T0, u, v) in enumerate(zip(poses, uv, visible)):
        check_pose_matrix(T0, "T0")
        check_sequence(u, v, humanoid.n_markers)
        prob = _static_problem(u.to(T0.device), v.to(T0.device), humanoid, T0.dtype)
        _, rms0 = _refine(T0, prob, camera, noise_px, 0.03, 0, True)
        T1, rms1 = _refine(_mirror_pose(T0), prob, camera, noise_px, 0.03, iterations, True)
        rms.append(rms0)
        if rms1 < 1.5 * rms0 + 2.0 * max(noise_px, 0.1) and float(yaw_error_deg(T1, T0)) > 2.0:
            hyps.append((b, T1))
    return hyps, rms


class PoseEstimator(torch.nn.Module):
    """The pose stage: ``forward(uv [T, K, 2], visible [T, K]) -> T_CD [4, 4]`` for one sequence
    (:func:`sequence_poses` with the stage's method)."""

    def __init__(self, humanoid, camera, method: str = "planar", dtype=torch.float64):
        super().__init__()
        check_choice(method, "method", ("planar", "refined", "paper"))
        check_float_dtype(dtype)
        self.humanoid, self.camera, self.method, self.dtype = humanoid, camera, method, dtype

    def forward(self, uv: Tensor, visible: Tensor) -> Tensor:
        return sequence_poses([uv], [visible], self.humanoid, self.camera, self.method, self.dtype,
                              uv.device)[0][0]
