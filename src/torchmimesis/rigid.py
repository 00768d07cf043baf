"""Rigid transforms between the demonstrator frame {D} and the camera frame {C}.

Frames: {D} has its origin at the waist marker, x forward, y to the demonstrator's left, z up;
{C} has x right, y down, z forward along the optical axis. ``T_CD`` [4, 4] maps {D} coordinates to
{C}: p_C = R p_D + t.

Pose convention (the one place it is defined): a pose (x, y, z, alpha, beta, gamma), metres and
degrees, is

    t = (x, y, z)                                  the waist in {C}
    R = (Ry(alpha) Rx(beta) Rz(gamma))^T  R0       R0 = Rx(90 deg) = [[1, 0, 0], [0, 0, -1], [0, 1, 0]]

with Rx, Ry, Rz the right-handed elementary rotations. R0 is the demonstrator standing upright in
profile, his forward axis pointing to the image's right (D x -> C +x, D y -> C +z, D z -> C -y):
the camera sees his right side. The three angles read:

* alpha: the demonstrator's yaw about his vertical axis z_D, counter-clockwise seen from above
  (he turns to his left): alpha = 0 profile facing the image's right; alpha = 90 his back to the
  camera; alpha = -90 facing the camera; 180 profile facing the image's left.
  (R0 Rz(alpha) = Ry(-alpha) R0.)
* beta: the camera's pitch about its x axis, i.e. the elevation of the optical axis above the
  demonstrator's horizontal plane; beta > 0 the camera looks up at him (his head leans away from
  the camera), beta < 0 it looks down.
* gamma: the camera's roll about its optical axis; gamma > 0 turns the camera's x axis towards its
  y axis (clockwise seen from behind the camera), so the scene turns counter-clockwise in the
  image.

Equivalently M = R0 R^T = Ry(alpha) Rx(beta) Rz(gamma) is the camera's orientation relative to a
level camera looking at the demonstrator's right side, as intrinsic pan (y), tilt (x), roll (z).
Ranges returned by `matrix_to_pose`: alpha, gamma in (-180, 180], beta in [-90, 90]. At the gimbal
lock |beta| = 90 (camera looking straight up or down) alpha and gamma both turn about the optical
axis; there gamma is set to 0 and alpha carries the whole angle.

The paper's three views (`PAPER_VIEWS`), "with respect to camera coordinate":
(0, 0.3, 1.0, -45, 0, 0) a level camera 1 m away, the demonstrator three-quarter facing it;
(0, 0.3, 1.0, 90, -45, 0) his back seen from above (camera looking down 45 deg);
(-0.2, 0.1, 1.1, 90, 53, 0) his back seen from below (camera looking up 53 deg, as a small
humanoid standing behind him does). Why this convention: the six static markers are coplanar
(the trunk plane x_D = 0), so any view whose trunk plane passes through the optical centre is
degenerate (the markers image onto a line and the pose has a mirror ambiguity). With alpha = 0
facing the camera the paper's second view would be exactly such a profile (x = 0, alpha = 90);
with R0 in profile it is a back view. No convention keeps all three views level: beta = -45 and
+53 at the same yaw must tilt one view down and the other up; this one keeps the demonstrator
upright in the image in all three.
"""
from __future__ import annotations


import torch

__all__ = ["pose_to_matrix", "matrix_to_pose", "transform_points", "invert_transform",
           "check_rigid", "skew", "so3_exp", "yaw_error_deg", "position_error", "position_error_mm",
           "nearest_rotation", "make_transform",
           "R0_PROFILE", "PAPER_VIEWS"]

#: Rotation of the demonstrator standing upright in profile (alpha = beta = gamma = 0):
#: D x -> C +x, D y -> C +z, D z -> C -y (columns are the images of D's axes) = Rx(90 deg).
R0_PROFILE = ((1.0, 0.0, 0.0), (0.0, 0.0, -1.0), (0.0, 1.0, 0.0))

#: The paper's three demonstrator poses (x, y, z [m], alpha, beta, gamma [deg]) in {C} (Figs. 5-7).
PAPER_VIEWS = ((0.0, 0.3, 1.0, -45.0, 0.0, 0.0),
               (0.0, 0.3, 1.0, 90.0, -45.0, 0.0),
               (-0.2, 0.1, 1.1, 90.0, 53.0, 0.0))


def _check_tensor(x, name, shape_tail):
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")
    if x.dtype not in (torch.float32, torch.float64):
        raise TypeError(f"{name}: expected a real floating-point tensor (float32 or float64), got dtype {x.dtype}")
    n = len(shape_tail)
    if x.ndim < n or tuple(x.shape[x.ndim - n:]) != tuple(shape_tail):
        want = ", ".join(["..."] + [str(s) for s in shape_tail])
        raise ValueError(f"{name}: expected shape [{want}], got {list(x.shape)}")


def _rot(axis, ang):
    c, s = torch.cos(ang), torch.sin(ang)
    o, z = torch.ones_like(ang), torch.zeros_like(ang)
    if axis == "x":
        rows = [[o, z, z], [z, c, -s], [z, s, c]]
    elif axis == "y":
        rows = [[c, z, s], [z, o, z], [-s, z, c]]
    else:
        rows = [[c, -s, z], [s, c, z], [z, z, o]]
    return torch.stack([torch.stack(r, -1) for r in rows], -2)


def make_transform(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """[..., 3, 3] rotation and [..., 3] translation -> [..., 4, 4] homogeneous transform."""
    _check_tensor(R, "R", (3, 3))
    _check_tensor(t, "t", (3,))
    shape = torch.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = torch.zeros(*shape, 4, 4, dtype=R.dtype, device=R.device)
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1
    return T


def pose_to_matrix(pose: torch.Tensor) -> torch.Tensor:
    """(x, y, z, alpha, beta, gamma) in metres and degrees -> T_CD (module docstring convention).

    Args:
        pose: [..., 6].

    Returns:
        [..., 4, 4] T_CD, differentiable in `pose`.
    """
    _check_tensor(pose, "pose", (6,))
    if not bool(torch.isfinite(pose).all()):
        raise ValueError("pose: expected finite values, found NaN or inf")
    a, b, g = torch.deg2rad(pose[..., 3:]).unbind(-1)
    M = _rot("y", a) @ _rot("x", b) @ _rot("z", g)
    R0 = torch.tensor(R0_PROFILE, dtype=pose.dtype, device=pose.device)
    return make_transform(M.transpose(-1, -2) @ R0, pose[..., :3])


def matrix_to_pose(T: torch.Tensor, check: bool = True) -> torch.Tensor:
    """Inverse of `pose_to_matrix`: T_CD [..., 4, 4] -> [..., 6] (x, y, z, alpha, beta, gamma).

    alpha, gamma in (-180, 180], beta in [-90, 90]; at the gimbal lock (|beta| = 90 within 1e-6
    deg-ish) gamma is 0. With ``check`` the rotation must be rigid (`check_rigid`).
    """
    if check:
        check_rigid(T, "T")
    else:
        _check_tensor(T, "T", (4, 4))
    R0 = torch.tensor(R0_PROFILE, dtype=T.dtype, device=T.device)
    M = R0 @ T[..., :3, :3].transpose(-1, -2)            # = Ry(a) Rx(b) Rz(g)
    cb = torch.hypot(M[..., 1, 0], M[..., 1, 1])
    b = torch.atan2(-M[..., 1, 2], cb)
    lock = cb < 1e-9
    a = torch.where(lock, torch.atan2(-M[..., 2, 0], M[..., 0, 0]), torch.atan2(M[..., 0, 2], M[..., 2, 2]))
    g = torch.where(lock, torch.zeros_like(b), torch.atan2(M[..., 1, 0], M[..., 1, 1]))
    ang = torch.rad2deg(torch.stack([a, b, g], -1))
    ang = torch.where(ang <= -180, ang + 360, ang)        # (-180, 180]
    return torch.cat([T[..., :3, 3], ang], -1)


def transform_points(T: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """Apply rigid transforms to points: R p + t.

    Args:
        T: [..., 4, 4].
        p: [..., N, 3] (or [3] with T [4, 4]); T's batch dims broadcast against p's dims before N.

    Returns:
        [..., N, 3].
    """
    _check_tensor(T, "T", (4, 4))
    _check_tensor(p, "p", (3,))
    if p.ndim == 1:
        return T[..., :3, :3] @ p + T[..., :3, 3]
    R, t = T[..., :3, :3], T[..., :3, 3]
    return p @ R.transpose(-1, -2) + t[..., None, :]


def invert_transform(T: torch.Tensor) -> torch.Tensor:
    """[..., 4, 4] rigid transform -> its inverse [R^T, -R^T t]."""
    _check_tensor(T, "T", (4, 4))
    Rt = T[..., :3, :3].transpose(-1, -2)
    return make_transform(Rt, -(Rt @ T[..., :3, 3:])[..., 0])


def check_rigid(T: torch.Tensor, name: str = "T", *, dtype: torch.dtype | None = None, device=None,
                batched: bool = True, atol: float | None = None) -> torch.Tensor:
    """Raise unless T is a finite proper rigid transform; return T unchanged.

    Args:
        T: ``[..., 4, 4]`` (``[4, 4]`` only when ``batched=False``), floating point.
        name: the argument's name in the error messages.
        dtype, device: when given, T must have them (a view and the symbols it converts, say).
        batched: accept leading batch dimensions.
        atol: tolerance of the checks below (default 1e-6 for float64, 1e-4 for lower precision).

    Checks: last row (0, 0, 0, 1), R^T R = I and det R = +1, within `atol`.

    Raises:
        TypeError: T is not a floating-point tensor.
        ValueError: wrong shape, dtype or device, NaN or inf, or not rigid (the message says
            what was found).
    """
    if not batched and isinstance(T, torch.Tensor) and T.shape != (4, 4):
        raise ValueError(f"{name}: expected a [4, 4] homogeneous transform, got shape {list(T.shape)}")
    _check_tensor(T, name, (4, 4))
    if dtype is not None and T.dtype != dtype:
        raise ValueError(f"{name}: dtype {T.dtype} does not match the expected {dtype}; pass "
                         f"{name}.to({dtype})")
    if device is not None and T.device != torch.device(device):
        raise ValueError(f"{name}: on {T.device} but {torch.device(device)} is expected")
    if not bool(torch.isfinite(T).all()):
        raise ValueError(f"{name}: expected a finite rigid transform, found NaN or inf")
    if atol is None:
        atol = 1e-6 if T.dtype == torch.float64 else 1e-4
    elif isinstance(atol, bool) or not isinstance(atol, (int, float)) or not atol >= 0 or atol == float("inf"):
        raise ValueError(f"atol: expected a finite tolerance >= 0, got {atol!r}")
    R = T[..., :3, :3]
    eye = torch.eye(3, dtype=T.dtype, device=T.device)
    orth = (R.transpose(-1, -2) @ R - eye).abs().amax(dim=(-1, -2))
    det = torch.linalg.det(R)
    row = T[..., 3, :] - torch.tensor([0, 0, 0, 1], dtype=T.dtype, device=T.device)
    row = row.abs().amax(-1)
    problems = []
    if orth.numel() and float(orth.max()) > atol:
        problems.append(f"R^T R deviates from the identity by up to {float(orth.max()):.3g}")
    if det.numel() and float((det - 1).abs().max()) > atol:
        problems.append(f"det R = {float(det.flatten()[(det - 1).abs().flatten().argmax()]):.6g}")
    if row.numel() and float(row.max()) > atol:
        problems.append(f"the last row deviates from (0, 0, 0, 1) by up to {float(row.max()):.3g}")
    if problems:
        raise ValueError(f"{name}: not a rigid transform: " + "; ".join(problems)
                         + f" (tolerance {atol:g}); need a proper rotation (R^T R = I, det R = +1) "
                         "and last row (0, 0, 0, 1)")
    return T


def skew(w: torch.Tensor) -> torch.Tensor:
    """The cross-product matrix: ``skew(w) @ v = w x v``.

    Args:
        w: ``[..., 3]``.

    Returns:
        ``[..., 3, 3]`` ``[[0, -w_z, w_y], [w_z, 0, -w_x], [-w_y, w_x, 0]]``; differentiable.
    """
    _check_tensor(w, "w", (3,))
    x, y, z = w.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([torch.stack([o, -z, y], -1), torch.stack([z, o, -x], -1),
                        torch.stack([-y, x, o], -1)], -2)


def so3_exp(w: torch.Tensor) -> torch.Tensor:
    """The rotation of each rotation vector, in closed form (Rodrigues): ``exp(skew(w))``.

    ``I + sin(th)/th K + (1 - cos(th))/th^2 K^2`` with ``K = skew(w)``, ``th = |w|``; below
    ``th = 1e-8`` the two coefficients are their Taylor series (``1 - th^2/6``, ``1/2 - th^2/24``),
    exact to rounding there.

    Args:
        w: ``[..., 3]`` rotation vectors (radians).

    Returns:
        ``[..., 3, 3]`` rotations; differentiable.
    """
    _check_tensor(w, "w", (3,))
    th = torch.linalg.vector_norm(w, dim=-1)
    small = th < 1e-8
    ths = torch.where(small, torch.ones_like(th), th)
    A = torch.where(small, 1 - th ** 2 / 6, torch.sin(ths) / ths)
    Bc = torch.where(small, 0.5 - th ** 2 / 24, (1 - torch.cos(ths)) / ths ** 2)
    K = skew(w)
    eye = torch.eye(3, dtype=w.dtype, device=w.device)
    return eye + A[..., None, None] * K + Bc[..., None, None] * (K @ K)


def nearest_rotation(M: torch.Tensor) -> torch.Tensor:
    """[..., 3, 3] -> the closest proper rotation in the Frobenius norm (polar factor, via SVD)."""
    _check_tensor(M, "M", (3, 3))
    U, _, Vh = torch.linalg.svd(M)
    d = torch.sign(torch.linalg.det(U @ Vh))
    d = torch.where(d == 0, torch.ones_like(d), d)
    D = torch.ones(*M.shape[:-2], 3, dtype=M.dtype, device=M.device)
    D[..., 2] = d
    return (U * D[..., None, :]) @ Vh


def yaw_error_deg(T_est: torch.Tensor, T_true: torch.Tensor) -> torch.Tensor:
    """Yaw error (deg, [0, 180]) between two T_CD [..., 4, 4]: the angle, in the true
    demonstrator's horizontal plane, between his true forward axis x_D and the estimated forward
    axis projected onto that plane, i.e. |atan2(Q[1, 0], Q[0, 0])| with Q = R_true^T R_est.
    For a pure difference in alpha (same beta, gamma) it is |alpha_est - alpha_true| wrapped.
    NaN where either rotation holds a NaN or inf (a failed estimate is never a finite error).
    """
    _check_tensor(T_est, "T_est", (4, 4))
    _check_tensor(T_true, "T_true", (4, 4))
    Q = T_true[..., :3, :3].transpose(-1, -2) @ T_est[..., :3, :3]
    err = torch.rad2deg(torch.atan2(Q[..., 1, 0], Q[..., 0, 0]).abs())
    ok = torch.isfinite(T_est[..., :3, :3]).flatten(-2).all(-1) & torch.isfinite(T_true[..., :3, :3]).flatten(-2).all(-1)
    return torch.where(ok, err, torch.full_like(err, float("nan")))


def position_error(T_est: torch.Tensor, T_true: torch.Tensor) -> torch.Tensor:
    """Distance (m) between the estimated and the true waist positions in {C}: [..., 4, 4] -> [...]."""
    _check_tensor(T_est, "T_est", (4, 4))
    _check_tensor(T_true, "T_true", (4, 4))
    return torch.linalg.vector_norm(T_est[..., :3, 3] - T_true[..., :3, 3], dim=-1)




def position_error_mm(T_est: torch.Tensor, T_true: torch.Tensor) -> torch.Tensor:
    """Distance between the estimated and the true waist positions in {C}, in millimetres
    (Table I): [..., 4, 4] -> [...], `position_error` times 1000."""
    return position_error(T_est, T_true) * 1000.0
