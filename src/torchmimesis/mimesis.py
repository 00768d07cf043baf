"""Mimesis from one camera: observe a demonstrator, recognize the motion, imitate it in 3D.

The pieces (paper sections II and VI, DESIGN sections 1, 2, 5 and 6):

* :func:`observe` simulates what the onboard camera sees: the 16 markers of a joint-angle
  trajectory, moved into the camera frame {C} by ``T_CD``, projected through the distorted
  camera, hidden by self-occlusion (body parts as capsules), behind the camera or outside the
  image, with seeded Gaussian pixel noise. Hidden markers get NaN pixels.
* :class:`Mimesis` holds proto-symbols (joint space), the humanoid and the camera. It converts
  the symbols once to the demonstrator's Cartesian marker space {D}; per view (the pose
  ``T_CD`` estimated from the static markers) it converts them to the observation space and
  caches the result. :meth:`Mimesis.imitate` recognizes a sequence of 2D marker observations
  by the masked forward algorithm over all symbols and generates the imitation in joint
  space: the paper's output (each Viterbi state's joint-space mixture mean) and the
  conditional mean of the joint angles given the observed markers.

Strategies (``strategy=``):

* ``"I"`` (paper Strategy I): symbols in image space (32-D pixels), observations as they are.
* ``"II"`` (paper Strategy II): observations backprojected to rays and written in camera
  spherical coordinates (rho, theta, phi) of eq 8 with rho missing; symbols in the same space.
* ``"ray"``: the well-conditioned ray parameterization of DESIGN section 5 (the undistorted
  normalized image coordinates ``(x/z, y/z)`` of each marker), compared with eq 8.

Occlusion model (:func:`body_capsules`): each bone of ``humanoid.bones`` whose end markers are
not both static is a capsule along the segment between its two markers, with a radius from
:data:`CAPSULE_RADII` by limb part; the trunk is three capsules (left hip to left shoulder,
right hip to right shoulder, waist to above the chest) of radius :data:`TRUNK_RADIUS` and the
head a sphere of radius :data:`HEAD_RADIUS`; the trunk capsules' axes lie :data:`TRUNK_BACK`
behind the static markers, which thus sit near the trunk's front surface. A marker is hidden when the segment from the camera
origin to the marker, shortened by :data:`SIGHT_MARGIN` metres at the marker end, passes closer
than ``radius - OCCLUSION_TOL`` to the axis of a capsule that is not attached to it and that
does not contain the marker itself (body parts that touch, such as a hand on the hip, do not
hide each other) (a limb
capsule is attached to its two end markers; a static marker to the trunk capsules it lies
inside, and to a limb capsule that starts on the trunk when it lies inside it, so the trunk
hides the far shoulder and hip in a side view). Markers sit on the
skeleton (the body's mid-plane), so the trunk does not tell front from back: the chest marker is
seen from behind as well.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any, Sequence

import torch
from torch import Tensor

from .pose import mirror_pose, planar_pose, refine_pose_with_motion, robust_mean_pose
from .rigid import position_error, yaw_error_deg

__all__ = [
    "observe",
    "visibility",
    "visibility_log_probs",
    "body_capsules",
    "segment_segment_distance",
    "point_segment_distance",
    "Mimesis",
    "Imitation",
    "ViewScorer",
    "refine_pose_with_motion",
    "refine_joints_map",
    "mirror_pose",
    "planar_pose",
    "yaw_error_deg",
    "position_error_mm",
    "CAPSULE_RADII",
    "TRUNK_RADIUS",
    "HEAD_RADIUS",
    "SIGHT_MARGIN",
    "OCCLUSION_TOL",
]

# --------------------------------------------------------------------------------------
# Occlusion geometry
# --------------------------------------------------------------------------------------

#: Capsule radius (m) of a limb bone, chosen by the name of its distal marker.
CAPSULE_RADII = {
    "elbow": 0.055,   # upper arm
    "wrist": 0.045,   # forearm
    "knee": 0.075,    # thigh
    "ankle": 0.055,   # shank
    "toe": 0.045,     # foot
}
#: Radius (m) of a limb bone whose distal marker name is not in CAPSULE_RADII.
DEFAULT_CAPSULE_RADIUS = 0.05
#: Radius (m) of each of the three trunk capsules (a slab about 0.2 m deep).
TRUNK_RADIUS = 0.10
#: The trunk capsules' axes lie this far (m) behind the static markers ({D} -x): the markers
#: sit near the front surface of a trunk about 0.2 m deep.
TRUNK_BACK = 0.07
#: Radius (m) of the head sphere.
HEAD_RADIUS = 0.10
#: Height (m) of the head centre above the shoulder markers when the humanoid has no head point.
HEAD_ABOVE_SHOULDERS = 0.22
#: The sight segment stops this far (m) before the marker, so the body part a marker sits on
#: (or touches) does not hide it.
SIGHT_MARGIN = 0.02
#: A sight line must pass this much (m) inside a capsule to count as blocked.
OCCLUSION_TOL = 1e-3


def _closest_parameters(a: Tensor, b: Tensor, c: Tensor, e: Tensor, f: Tensor, rr: Tensor, eps: float):
    """Ericson's closest-point parameters ``(s, t)`` of segments ``p0 + s d1`` and ``q0 + t d2`` from
    their dot products: ``a = d1.d1``, ``b = d1.d2``, ``c = d1.r``, ``e = d2.d2``, ``f = d2.r``,
    ``rr = r.r`` with ``r = p0 - q0`` (broadcasting), branch-free; degenerate (point) and parallel
    segments handled."""
    # a segment is a point when its squared length is below eps times the squared scale of the
    # configuration (relative, so sub-micron segments far from anything else are still segments)
    scale = torch.maximum(torch.maximum(a, e), rr)
    thr = torch.clamp(eps * scale, min=torch.finfo(scale.dtype).tiny)
    seg_p = a > thr
    seg_q = e > thr
    one = torch.ones((), dtype=scale.dtype, device=scale.device)
    a_safe = torch.where(seg_p, a, one)
    e_safe = torch.where(seg_q, e, one)
    denom = a * e - b * b
    denom_ok = denom > eps * a * e
    s = torch.where(denom_ok, ((b * f - c * e) / torch.where(denom_ok, denom, one)).clamp(0, 1), 0.0 * denom)
    t = (b * s + f) / e_safe
    # clamp t and recompute s where t left [0, 1]
    s_t0 = (-c / a_safe).clamp(0, 1)
    s_t1 = ((b - c) / a_safe).clamp(0, 1)
    s = torch.where(t < 0, s_t0, torch.where(t > 1, s_t1, s))
    t = t.clamp(0, 1)
    # degenerate second segment (a point): t = 0, s from the projection of q0
    s = torch.where(seg_q, s, s_t0)
    t = torch.where(seg_q, t, 0.0 * t)
    # degenerate first segment: s = 0, t from the projection of p0
    t = torch.where(seg_p, t, (f / e_safe).clamp(0, 1) * seg_q)
    s = torch.where(seg_p, s, 0.0 * s)
    return s, t


def segment_segment_distance(p0: Tensor, p1: Tensor, q0: Tensor, q1: Tensor, eps: float = 1e-12) -> Tensor:
    """Shortest distance between segments ``[p0, p1]`` and ``[q0, q1]`` (batched, broadcasting).

    Ericson's closed form (Real-Time Collision Detection, 5.1.9) written branch-free with
    ``torch.where`` so every pair of segments is handled in one vectorized pass. Degenerate
    segments (points: squared length below ``eps`` times the configuration's squared scale) and
    parallel segments are handled.

    Args:
        p0, p1: ``[..., 3]`` ends of the first segments.
        q0, q1: ``[..., 3]`` ends of the second segments (broadcast against the first).

    Returns:
        ``[...]`` distances.
    """
    d1 = p1 - p0
    d2 = q1 - q0
    r = p0 - q0
    a = (d1 * d1).sum(-1)
    e = (d2 * d2).sum(-1)
    f = (d2 * r).sum(-1)
    c = (d1 * r).sum(-1)
    b = (d1 * d2).sum(-1)
    s, t = _closest_parameters(a, b, c, e, f, (r * r).sum(-1), eps)
    cp = p0 + d1 * s.unsqueeze(-1)
    cq = q0 + d2 * t.unsqueeze(-1)
    return (cp - cq).norm(dim=-1)


def point_segment_distance(p: Tensor, q0: Tensor, q1: Tensor, eps: float = 1e-12) -> Tensor:
    """Distance from points ``p`` to segments ``[q0, q1]`` (batched, broadcasting).

    The special case of :func:`segment_segment_distance` with a point as first segment (the same
    result, about a third of its work): the projection parameter ``t = (p - q0).d / |d|^2`` clamped
    to ``[0, 1]``; a segment shorter than ``eps`` times the squared scale is its first end.

    Args:
        p: ``[..., 3]`` points; q0, q1: ``[..., 3]`` segment ends (broadcast against ``p``).

    Returns:
        ``[...]`` distances.
    """
    for name, t in (("p", p), ("q0", q0), ("q1", q1)):
        if not isinstance(t, Tensor) or t.dim() < 1 or t.shape[-1] != 3:
            raise ValueError(f"point_segment_distance: {name} must be a [..., 3] tensor, got "
                             f"{list(t.shape) if isinstance(t, Tensor) else type(t).__name__}")
    d = q1 - q0
    r = p - q0
    e = (d * d).sum(-1)
    scale = torch.maximum(e, (r * r).sum(-1))
    seg = e > torch.clamp(eps * scale, min=torch.finfo(e.dtype).tiny)
    t = ((r * d).sum(-1) / torch.where(seg, e, torch.ones_like(e))).clamp(0, 1) * seg
    return (r - d * t.unsqueeze(-1)).norm(dim=-1)


def _sight_and_marker_distances(end: Tensor, p: Tensor, qa: Tensor, qb: Tensor, eps: float = 1e-12):
    """Distances of every capsule axis ``[qa, qb]`` (``[T, C, 3]``) to every sight segment from the
    origin to ``end`` and to every marker ``p`` (``[T, K, 3]`` each): ``([T, K, C], [T, K, C])``.

    :func:`segment_segment_distance` (first segment from the origin) and
    :func:`point_segment_distance`, with every dot product between a marker and a capsule as one
    batched matmul and the rest on scalars (the squared distance expanded), instead of
    ``[T, K, C, 3]`` elementwise tensors. Tested against both.
    """
    d2 = qb - qa  # [T, C, 3]
    e = (d2 * d2).sum(-1).unsqueeze(1)  # [T, 1, C]
    qq = (qa * qa).sum(-1).unsqueeze(1)
    f = -(d2 * qa).sum(-1).unsqueeze(1)  # d2 . (p0 - q0) with p0 = 0
    a = (end * end).sum(-1).unsqueeze(-1)  # [T, K, 1]
    b = torch.bmm(end, d2.transpose(1, 2))  # [T, K, C]
    c = -torch.bmm(end, qa.transpose(1, 2))  # d1 . (p0 - q0)
    s, t = _closest_parameters(a, b, c, e, f, qq, eps)
    tiny = torch.finfo(a.dtype).tiny
    one = torch.ones((), dtype=a.dtype, device=a.device)
    # |s d1 - qa - t d2|^2
    dd = s * s * a + qq + t * t * e + 2.0 * s * c - 2.0 * s * t * b - 2.0 * t * f
    d_sight = dd.clamp_min(0.0).sqrt()
    # marker to axis: r = p - qa
    pq = torch.bmm(p, qa.transpose(1, 2))  # [T, K, C]
    rr = ((p * p).sum(-1).unsqueeze(-1) - 2.0 * pq + qq).clamp_min(0.0)
    rd = torch.bmm(p, d2.transpose(1, 2)) + f  # r . d2
    seg = e > torch.clamp(eps * torch.maximum(e, rr), min=tiny)
    tm = (rd / torch.where(seg, e, one)).clamp(0, 1) * seg
    d_marker = (rr - 2.0 * tm * rd + tm * tm * e).clamp_min(0.0).sqrt()
    return d_sight, d_marker


def _marker_index(humanoid, m) -> int:
    if isinstance(m, str):
        try:
            return list(humanoid.marker_names).index(m)
        except ValueError:
            raise ValueError(f"humanoid.bones names an unknown marker {m!r}") from None
    return int(m)


def body_capsules(humanoid):
    """The occluding body parts of a humanoid as capsules between marker points.

    Returns:
        dict with
          ``a``, ``b``: LongTensor ``[C]`` indices into the extended point list
            (the K markers, then the head centre (index K) and the trunk capsules' ends);
          ``radius``: ``[C]`` radii in metres (humanoid dtype/device);
          ``attached``: bool ``[K, C]``, True where capsule c cannot hide marker k (a limb
            capsule's two end markers; a static marker and the trunk capsules it lies inside);
          ``names``: list of C capsule names;
          ``extra_D``: ``[E, 3]`` those extra points in {D}.
    """
    names = list(humanoid.marker_names)
    K = len(names)
    static = set(int(i) for i in humanoid.static_marker_indices.tolist())
    dev, dt = humanoid.device, humanoid.dtype

    def idx(n):
        return names.index(n) if n in names else None

    caps_a, caps_b, radii, cap_names, attach = [], [], [], [], []
    for bone in humanoid.bones:
        ia, ib = _marker_index(humanoid, bone[0]), _marker_index(humanoid, bone[1])
        if ia in static and ib in static:
            continue  # covered by the trunk capsules
        distal = ia if ib in static else ib
        dname = names[distal]
        r = DEFAULT_CAPSULE_RADIUS
        for key, val in CAPSULE_RADII.items():
            if key in dname:
                r = val
                break
        caps_a.append(ia)
        caps_b.append(ib)
        radii.append(r)
        cap_names.append(f"{names[ia]}-{names[ib]}")
        attach.append({ia, ib})
    # trunk: left side, right side, centre (waist to the head's base)
    static_pts = humanoid.static_marker_positions()  # [S, 3]
    sidx = [int(i) for i in humanoid.static_marker_indices.tolist()]
    head_D = None
    if hasattr(humanoid, "head_position"):
        hp = humanoid.head_position()
        if hp is not None:
            head_D = torch.as_tensor(hp, dtype=dt, device=dev).reshape(3)
    if head_D is None:
        top = static_pts[:, 2].max()
        head_D = torch.tensor([0.0, 0.0, 0.0], dtype=dt, device=dev)
        head_D[2] = top + HEAD_ABOVE_SHOULDERS
    # the trunk: three capsules whose axes lie TRUNK_BACK behind the static markers, so the
    # markers sit on the front of the trunk (not buried in its middle): left side, right side,
    # centre (waist to neck); endpoints are extra points K + 1, ... (K is the head centre)
    back = torch.tensor([-TRUNK_BACK, 0.0, 0.0], dtype=dt, device=dev)
    neck_D = head_D.clone()
    neck_D[2] = head_D[2] - HEAD_RADIUS
    extra = [head_D]

    def add_extra(p):
        extra.append(p)
        return K + len(extra) - 1

    sp = {names[i]: static_pts[j] for j, i in enumerate(sidx)}
    for na, nb in [("l_hip", "l_shoulder"), ("r_hip", "r_shoulder")]:
        if na in sp and nb in sp:
            caps_a.append(add_extra(sp[na] + back))
            caps_b.append(add_extra(sp[nb] + back))
            radii.append(TRUNK_RADIUS)
            cap_names.append(f"trunk:{na}-{nb}")
            attach.append(set())
    bottom = sp["waist"] if "waist" in sp else static_pts[static_pts[:, 2].argmin()]
    caps_a.append(add_extra(bottom + back))
    caps_b.append(add_extra(neck_D + back))
    radii.append(TRUNK_RADIUS)
    cap_names.append("trunk:centre")
    attach.append(set())
    caps_a.append(K)
    caps_b.append(K)
    radii.append(HEAD_RADIUS)
    cap_names.append("head")
    attach.append(set())
    C = len(caps_a)
    attached = torch.zeros(K, C, dtype=torch.bool, device=dev)
    for c, s_ in enumerate(attach):
        for k in s_:
            attached[k, c] = True
    # a static marker is attached to a trunk/head capsule only when it lies inside it (the
    # body part it sits on); the others of the trunk can hide it (e.g. the far shoulder in a
    # side view)
    rest = humanoid.marker_positions(torch.zeros(humanoid.n_joints, dtype=dt, device=dev))  # [K, 3]
    extra_D = torch.stack(extra)
    pts = torch.cat([rest, extra_D])
    a_t = torch.tensor(caps_a, dtype=torch.long, device=dev)
    b_t = torch.tensor(caps_b, dtype=torch.long, device=dev)
    r_t = torch.tensor(radii, dtype=dt, device=dev)
    trunk = torch.tensor([n.startswith("trunk") or n == "head" for n in cap_names], dtype=torch.bool, device=dev)
    sp_ = static_pts.unsqueeze(1)  # [S, 1, 3]
    d_rest = point_segment_distance(sp_, pts[a_t].unsqueeze(0), pts[b_t].unsqueeze(0))  # [S, C]
    inside = d_rest < r_t + SIGHT_MARGIN
    for j, k in enumerate(sidx):
        attached[k, trunk] = inside[j, trunk]
        for c in range(C):
            if not bool(trunk[c]) and (caps_a[c] in static or caps_b[c] in static):
                # a limb capsule starting on the trunk (thigh, upper arm): attached to its own
                # end marker and to the static markers inside it at the joint (the waist between
                # the hips)
                attached[k, c] = attached[k, c] or bool(inside[j, c])
    return {
        "a": torch.tensor(caps_a, dtype=torch.long, device=dev),
        "b": torch.tensor(caps_b, dtype=torch.long, device=dev),
        "radius": torch.tensor(radii, dtype=dt, device=dev),
        "attached": attached,
        "names": cap_names,
        "extra_D": extra_D,  # [E, 3]: head centre (K), then the trunk capsules' ends
    }


def _transform(T: Tensor, p: Tensor) -> Tensor:
    """p_C = R p + t for T [4,4] and p [..., 3]."""
    return p @ T[:3, :3].transpose(-1, -2) + T[:3, 3]


def occluded(p_C: Tensor, extra_C: Tensor, capsules: dict, margin: float = SIGHT_MARGIN,
             tol: float = OCCLUSION_TOL) -> Tensor:
    """Self-occlusion test of every marker against every capsule, vectorized.

    Args:
        p_C: ``[T, K, 3]`` markers in the camera frame.
        extra_C: ``[T, E, 3]`` the extra capsule points (``capsules["extra_D"]``) in the camera frame.
        capsules: the output of :func:`body_capsules`.

    Returns:
        bool ``[T, K]``: True where some capsule not attached to the marker blocks the segment
        from the camera origin to the marker.
    """
    pts = torch.cat([p_C, extra_C], dim=-2)  # [T, K+2, 3]
    qa = pts[:, capsules["a"]]  # [T, C, 3]
    qb = pts[:, capsules["b"]]
    dist_m = p_C.norm(dim=-1, keepdim=True).clamp_min(1e-12)  # [T, K, 1]
    end = p_C * (1.0 - margin / dist_m).clamp_min(0.0)  # shortened sight segment end
    d, d_marker = _sight_and_marker_distances(end, p_C, qa, qb)  # [T, K, C] each
    blocked = d < (capsules["radius"] - tol)
    # a marker inside (touching) a capsule is not hidden by it: the crude capsules overlap where
    # body parts touch (a hand on the hip, an elbow at the trunk)
    blocked = blocked & ~capsules["attached"] & (d_marker >= capsules["radius"])
    return blocked.any(-1)


def visibility(p_D: Tensor, T_CD: Tensor, camera, capsules: dict | None = None, humanoid=None,
               occlusion: bool = True, chunk: int = 4096) -> Tensor:
    """Which markers the camera sees: the test of :func:`observe` on marker positions in {D}.

    Args:
        p_D: ``[P, K, 3]`` marker positions in the demonstrator frame {D}.
        T_CD: ``[4, 4]`` rigid transform {D} -> {C}.
        camera: the :class:`~torchmimesis.camera.Camera`.
        capsules: :func:`body_capsules` of the humanoid (or give ``humanoid``).
        occlusion: apply the self-occlusion model (else only the camera's field of view).
        chunk: configurations tested at once (bounds the ``[chunk, K, C]`` distance tensors).

    Returns:
        bool ``[P, K]``: True where marker k of configuration p is in view and not occluded.
    """
    if not isinstance(p_D, Tensor) or p_D.dim() != 3 or p_D.shape[-1] != 3:
        raise ValueError(f"p_D must be a [P, K, 3] tensor, got "
                         f"{list(p_D.shape) if isinstance(p_D, Tensor) else type(p_D).__name__}")
    _check_T(T_CD)
    if occlusion and capsules is None:
        if humanoid is None:
            raise ValueError("visibility: give capsules (body_capsules(humanoid)) or humanoid when occlusion=True")
        capsules = body_capsules(humanoid)
    T = T_CD.to(p_D)
    out = []
    for s in range(0, p_D.shape[0], chunk):
        p_C = _transform(T, p_D[s: s + chunk])
        vis = camera.in_view(p_C)
        if occlusion:
            extra_C = _transform(T, capsules["extra_D"].to(p_D)).unsqueeze(0).expand(p_C.shape[0], -1, 3)
            vis = vis & ~occluded(p_C, extra_C, capsules)
        out.append(vis)
    return torch.cat(out)


def visibility_log_probs(visible: Tensor, prior: float = 0.5) -> tuple[Tensor, Tensor]:
    """Bernoulli log-probabilities of each marker being seen, from sampled visibility patterns.

    Args:
        visible: bool ``[..., S, K]``: S sampled configurations per Gaussian (from
            :func:`visibility`).
        prior: Beta(prior, prior) pseudo-counts, so no probability is 0 or 1
            (``p = (n_seen + prior) / (S + 2 prior)``).

    Returns:
        ``(log p_seen, log p_hidden)``, each ``[..., K]``.
    """
    if visible.dtype != torch.bool or visible.dim() < 2:
        raise ValueError(f"visible must be a bool [..., S, K] tensor, got {visible.dtype} {list(visible.shape)}")
    if not (prior > 0 and math.isfinite(prior)):
        raise ValueError(f"prior must be a finite number > 0, got {prior}")
    S = visible.shape[-2]
    p = (visible.sum(-2).to(torch.float64) + prior) / (S + 2.0 * prior)
    return torch.log(p), torch.log1p(-p)


def _check_T(T_CD: Tensor, name: str = "T_CD") -> None:
    if not isinstance(T_CD, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor [4, 4], got {type(T_CD).__name__}")
    if T_CD.shape != (4, 4):
        raise ValueError(f"{name} must have shape [4, 4], got {list(T_CD.shape)}")
    if not torch.isfinite(T_CD).all():
        raise ValueError(f"{name} must be finite")
    R = T_CD[:3, :3]
    eye = torch.eye(3, dtype=R.dtype, device=R.device)
    if (R.transpose(0, 1) @ R - eye).abs().max() > 1e-5 or torch.det(R) < 0:
        raise ValueError(f"{name} must be a rigid transform (orthonormal rotation with det +1)")


def observe(humanoid, joint_angles: Tensor, T_CD: Tensor, camera, noise_px: float = 0.0,
            occlusion: bool = True, generator: torch.Generator | None = None):
    """Simulate the camera's view of a demonstrator performing ``joint_angles``.

    Args:
        humanoid: the :class:`~torchmimesis.kinematics.Humanoid` of the demonstrator.
        joint_angles: ``[T, J]`` joint angles (radians).
        T_CD: ``[4, 4]`` rigid transform from {D} to {C}.
        camera: the :class:`~torchmimesis.camera.Camera`.
        noise_px: standard deviation (pixels) of the Gaussian noise added to visible markers.
        occlusion: apply the self-occlusion model (module docstring); markers behind the
            camera or outside the image are always hidden.
        generator: ``torch.Generator`` for the noise (reproducible when seeded).

    Returns:
        ``(uv [T, K, 2], visible [T, K])``: pixels (NaN where hidden) and the visibility mask.
    """
    if not isinstance(joint_angles, Tensor):
        raise TypeError(f"joint_angles must be a torch.Tensor [T, {humanoid.n_joints}], got {type(joint_angles).__name__}")
    if joint_angles.dim() != 2 or joint_angles.shape[-1] != humanoid.n_joints:
        raise ValueError(f"joint_angles must have shape [T, {humanoid.n_joints}], got {list(joint_angles.shape)}")
    _check_T(T_CD)
    if noise_px < 0 or not math.isfinite(noise_px):
        raise ValueError(f"noise_px must be a finite number >= 0, got {noise_px}")
    theta = joint_angles.to(dtype=humanoid.dtype, device=humanoid.device)
    T = T_CD.to(dtype=humanoid.dtype, device=humanoid.device)
    p_D = humanoid.marker_positions(theta)  # [T, K, 3]
    p_C = _transform(T, p_D)
    visible = visibility(p_D, T, camera, humanoid=humanoid, occlusion=occlusion)
    try:
        uv = camera.project(p_C, check=False)  # NaN where not projectable (masked below)
    except TypeError:
        uv = camera.project(torch.where(visible.unsqueeze(-1), p_C, torch.tensor([0.0, 0.0, 1.0], dtype=p_C.dtype,
                                                                                  device=p_C.device)))
    visible = visible & torch.isfinite(uv).all(-1)
    if noise_px > 0:
        noise = torch.randn(uv.shape, generator=generator, dtype=uv.dtype,
                            device=generator.device if generator is not None else uv.device)
        uv = uv + noise_px * noise.to(uv.device)
    uv = torch.where(visible.unsqueeze(-1), uv, torch.full_like(uv, float("nan")))
    return uv, visible


# --------------------------------------------------------------------------------------
# Metrics (Table I)
# --------------------------------------------------------------------------------------

def position_error_mm(T_est: Tensor, T_true: Tensor) -> Tensor:
    """Distance between the estimated and the true waist positions, in mm.

    Args:
        T_est, T_true: ``[..., 4, 4]``.

    Returns:
        ``[...]`` millimetres (``rigid.position_error`` in metres, times 1000).
    """
    return position_error(T_est, T_true) * 1000.0


# --------------------------------------------------------------------------------------
# Mimesis
# --------------------------------------------------------------------------------------

STRATEGIES = ("I", "II", "ray")


@dataclasses.dataclass
class Imitation:
    """The result of :meth:`Mimesis.imitate` for one sequence.

    Attributes:
        label: name of the recognized proto-symbol.
        index: its index in ``symbols.names``.
        scores: ``[K]`` log-likelihood of the observation under every symbol.
        states: ``[T]`` Viterbi state path under the recognized symbol.
        joint_angles: ``[T, J]`` generated joint angles: the conditional mean given the observed
            markers (per mixture component, responsibility-weighted), optionally smoothed.
        joint_angles_paper: ``[T, J]`` the paper's output: each path state's joint-space
            mixture mean.
        T_CD: ``[4, 4]`` the demonstrator pose estimated from the static markers.
        diagnostics: dict (strategy, frames used by the pose, reprojection RMS, cache hit, ...).
    """

    label: str
    index: int
    scores: Tensor
    states: Tensor
    joint_angles: Tensor
    joint_angles_paper: Tensor
    T_CD: Tensor
    diagnostics: dict = dataclasses.field(default_factory=dict)


def _gaussian_smooth(x: Tensor, lengths: Tensor, sigma: float) -> Tensor:
    """Gaussian temporal smoothing of ``x [B, T, J]`` within each sequence's length (edge-normalized)."""
    if sigma <= 0:
        return x
    B, T, J = x.shape
    half = max(1, int(math.ceil(3 * sigma)))
    k = torch.arange(-half, half + 1, dtype=x.dtype, device=x.device)
    w = torch.exp(-0.5 * (k / sigma) ** 2)
    valid = (torch.arange(T, device=x.device).unsqueeze(0) < lengths.unsqueeze(1)).to(x.dtype)  # [B, T]
    xv = (x * valid.unsqueeze(-1)).permute(0, 2, 1).reshape(B * J, 1, T)
    num = torch.nn.functional.conv1d(torch.nn.functional.pad(xv, (half, half)), w.view(1, 1, -1))
    den = torch.nn.functional.conv1d(torch.nn.functional.pad(valid.unsqueeze(1), (half, half)), w.view(1, 1, -1))
    out = num.reshape(B, J, T).permute(0, 2, 1) / den.clamp_min(1e-12).permute(0, 2, 1)
    return torch.where(valid.unsqueeze(-1) > 0, out, x)


def wrap_angle(a: Tensor) -> Tensor:
    """Angles wrapped into ``[-pi, pi)``."""
    return torch.remainder(a + math.pi, 2 * math.pi) - math.pi


class ViewScorer:
    """Masked Gaussian log-densities against one view's converted symbols, fast for short sequences.

    The full covariances ``S = covars + noise_covar`` of all G = K N M components are factorized
    once per view (precision ``P = S^-1`` and ``log det S``, cached with the view). A frame whose
    missing dimensions are ``m`` then needs only the small block ``P_mm``: with the missing
    residual set to zero (``r_m = 0``),

        r_o^T S_oo^-1 r_o = r^T P r - (P_m. r)^T P_mm^-1 (P_m. r),
        log det S_oo     = log det S + log det P_mm,

    (Schur complements), so each distinct mask costs one batched Cholesky of ``[G, |m|, |m|]``
    with ``|m|`` the few hidden dimensions, instead of one of the observed block (its factor is
    folded into the hidden rows of P, ``W = L_mm^-1 P_m.``, so the correction is ``|W r|^2``). The result
    equals :func:`torchmimesis.emissions.gmm_component_log_prob` (``missing="marginal"``; with
    ``missing="paper"`` the correction is dropped and the full ``log det S`` and D are used)
    and is tested against it. ``circular`` marks angle dimensions (the longitudes of eq 8) whose
    residuals are wrapped into ``[-pi, pi)``, so a longitude observed at -pi + e is near a mean of
    pi - e (the cut of atan2).
    """

    def __init__(self, means: Tensor, covars: Tensor, circular: Tensor | None = None):
        from .emissions import cholesky_safe

        self.circular = circular  # bool [D]: angle dims whose residual is wrapped into [-pi, pi)

        self.lead = tuple(means.shape[:-1])
        D = means.shape[-1]
        self.D = D
        self.mu = means.reshape(-1, D)
        self.ref = None
        if circular is not None:
            # wrapped residuals do not see a common rotation of a longitude: measure each longitude
            # from the circular mean of its means (so the cut of [-pi, pi) lies opposite them and few
            # residuals need wrapping), and keep the means in [-pi, pi)
            circular = circular.to(self.mu.device)
            c = torch.atan2(torch.sin(self.mu).mean(0), torch.cos(self.mu).mean(0))
            self.ref = torch.where(circular, c, torch.zeros_like(c))  # [D]
            self.mu = torch.where(circular, wrap_angle(self.mu - self.ref), self.mu)
            self.circular = circular
        L = cholesky_safe(covars.reshape(-1, D, D))
        self.P = torch.cholesky_inverse(L)
        self.P = 0.5 * (self.P + self.P.transpose(-1, -2))
        self.logdet = 2.0 * torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1)  # [G]
        self.Pflat = self.P.reshape(-1, D * D)  # [G, D^2]: x^T P_g x of every g in one GEMM
        # per distinct mask: (missing dims m, W = L_mm^-1 P_m. with P_mm = L_mm L_mm^T, P mu_o,
        # mu_o^T P mu_o, constant, W mu_o), LRU, at most mask_cache_numel factor entries (16 MB in
        # float64); occlusion patterns repeat within a view, so most masks are factorized once per view
        self._mask_cache: dict = {}
        self._mask_cache_numel = 0
        self.mask_cache_numel = 1 << 21

    def component_log_prob(self, x: Tensor, mask: Tensor, missing: str = "marginal",
                           chunk_frames: int = 256) -> Tensor:
        """``x [B, T, D]``, ``mask [B, T, D]`` -> ``[B, T, K, N, M]`` (0 where every dim is masked).

        With ``x_o = m * x`` and ``mu_o = m * mu`` (the frame's mask m), the quadratic form is
        ``x_o^T P x_o - 2 x_o^T (P mu_o) + mu_o^T P mu_o``: the first term of every frame and
        component is one GEMM (``[F, D^2] @ [D^2, G]``), the other two one GEMM per distinct mask
        with factors cached per mask, so no ``[F, G, D]`` residual is ever formed (float64 only:
        below it the expanded form cancels, and every component takes the residual path).
        Longitude residuals need wrapping only for the components with an observed longitude at
        least pi from their mean; those take the residual path (:meth:`_chunk_residual`).
        """
        from .emissions import group_masks

        B, T, D = x.shape
        F = B * T
        xr = x.reshape(F, D)
        if self.ref is not None:  # longitudes measured from the same reference as the means
            xr = torch.where(self.circular, wrap_angle(xr - self.ref), xr)
        mr = mask.reshape(F, D)
        G = self.mu.shape[0]
        out = torch.empty(F, G, dtype=self.mu.dtype, device=self.mu.device)
        log2pi = math.log(2 * math.pi)
        unique, order, counts = group_masks(mr)
        cnt = counts.tolist()
        zero = torch.zeros((), dtype=xr.dtype, device=xr.device)
        # per distinct mask: the constant, P mu_o and mu_o^T P mu_o, and (marginal) the missing
        # rows of P premultiplied by the inverse Cholesky factor of P_mm (W), so the Schur
        # correction (P_m. r)^T P_mm^-1 (P_m. r) is |W r|^2: one GEMM over all components
        groups = []
        start = 0
        for g, n in enumerate(cnt):
            m_g = unique[g]
            mkey = (missing, tuple(m_g.tolist()))
            hit = self._mask_cache.get(mkey)
            if hit is not None:  # this view has scored this mask before: reuse its factors
                self._mask_cache[mkey] = self._mask_cache.pop(mkey)  # LRU
                groups.append((start, start + n) + hit)
                start += n
                continue
            n_obs = int(m_g.sum())
            miss = (~m_g).nonzero().squeeze(-1)
            W = Pmu = c_mu = Wmu = None
            if n_obs == 0:
                const = None
            else:
                mu_o = torch.where(m_g, self.mu, zero)  # [G, D]
                Pmu = torch.einsum("gde,ge->gd", self.P, mu_o)  # [G, D]
                c_mu = (Pmu * mu_o).sum(-1)  # [G]
                if miss.numel() and missing == "marginal":
                    P_m = self.P[:, miss, :]  # [G, dm, D]
                    Pmm_L = torch.linalg.cholesky(P_m[:, :, miss])  # [G, dm, dm]
                    # W = L_mm^-1 P_m. (with zeroed observed-missing coupling handled by r_m = 0):
                    # the Schur correction is |W r|^2
                    W = torch.linalg.solve_triangular(Pmm_L, P_m, upper=False)  # [G, dm, D]
                    Wmu = torch.einsum("gad,gd->ga", W, mu_o)  # [G, dm]
                    logdet_oo = self.logdet + 2.0 * torch.log(torch.diagonal(Pmm_L, dim1=-2, dim2=-1)).sum(-1)
                    const = logdet_oo + n_obs * log2pi
                else:
                    const = self.logdet + (D if missing == "paper" else n_obs) * log2pi
            entry = (miss, W, Pmu, c_mu, const, Wmu)
            groups.append((start, start + n) + entry)
            self._mask_cache[mkey] = entry
            self._mask_cache_numel += _entry_numel(entry)
            while self._mask_cache_numel > self.mask_cache_numel and len(self._mask_cache) > 1:
                self._mask_cache_numel -= _entry_numel(self._mask_cache.pop(next(iter(self._mask_cache))))
            start += n
        if self.circular is not None:
            mu_c = self.mu[:, self.circular]  # [G, Dc]
        for s in range(0, F, chunk_frames):
            e = min(s + chunk_frames, F)
            sel = order[s:e]
            ms = mr[sel]
            xm = torch.where(ms, xr[sel], zero)  # [f, D]
            if xm.dtype != torch.float64:
                # below float64 the expanded form x^T P x - 2 x^T P mu + mu^T P mu cancels
                # catastrophically on pixel-scale data: residuals first, per component
                self._chunk_residual(xm, ms, sel, s, e, groups, out, torch.arange(G, device=xm.device))
                continue
            wrap = None
            if self.circular is not None:  # components with |x - mu| >= pi on an observed longitude
                xc, mc = xm[:, self.circular], ms[:, self.circular]
                big = torch.finfo(xm.dtype).max
                x_hi = torch.where(mc, xc, torch.full_like(xc, -big)).max(0).values  # [Dc]
                x_lo = torch.where(mc, xc, torch.full_like(xc, big)).min(0).values
                far = torch.maximum(x_hi - mu_c, mu_c - x_lo) >= math.pi  # [G, Dc] (unseen: False)
                wrap = far.any(-1).nonzero().squeeze(-1)
            q_all = (xm.unsqueeze(-1) * xm.unsqueeze(-2)).reshape(e - s, D * D) @ self.Pflat.T  # [f, G]
            for g0, g1, miss, W, Pmu, c_mu, const, Wmu in groups:
                a, b = max(g0, s), min(g1, e)
                if a >= b:
                    continue
                rows = sel[a - s:b - s]
                if const is None:
                    out[rows] = 0.0
                    continue
                xg = xm[a - s:b - s]  # [f, D]
                qg = q_all[a - s:b - s] - 2.0 * (xg @ Pmu.T) + c_mu  # [f, G]
                if W is not None:
                    dm = miss.numel()
                    z = (xg @ W.reshape(G * dm, D).T).reshape(b - a, G, dm) - Wmu  # [f, G, dm] = L_mm^-1 P_mo r_o
                    qg = qg - z.square().sum(-1)
                out[rows] = -0.5 * (qg + const)
            if wrap is not None and wrap.numel():
                self._chunk_residual(xm, ms, sel, s, e, groups, out, wrap)
        return out.reshape(B, T, *self.lead)

    def _chunk_residual(self, xm, ms, sel, s, e, groups, out, comps):
        """The per-component residual path for the components ``comps`` of a chunk of frames (those
        with an observed longitude at least pi from their mean; all of them below float64), with
        wrapped longitude residuals. Laid out ``[Gw, f, D]`` so every product is one batched GEMM."""
        zero = torch.zeros((), dtype=xm.dtype, device=xm.device)
        mu, P = self.mu[comps], self.P[comps]
        r = torch.where(ms.unsqueeze(0), xm.unsqueeze(0) - mu.unsqueeze(1), zero)  # [Gw, f, D]
        if self.circular is not None:
            r = torch.where(self.circular, wrap_angle(r), r)
        Pr = torch.bmm(r, P)  # (P r)^T, P symmetric
        q = (Pr * r).sum(-1)  # [Gw, f]
        for g0, g1, miss, W, Pmu, c_mu, const, Wmu in groups:
            a, b = max(g0, s), min(g1, e)
            if a >= b or const is None:
                continue
            rows = sel[a - s:b - s]
            qg = q[:, a - s:b - s]  # [Gw, fg]
            if W is not None:
                z = torch.bmm(r[:, a - s:b - s], W[comps].transpose(-1, -2))  # [Gw, fg, dm] = L_mm^-1 P_mo r_o
                qg = qg - z.square().sum(-1)
            out[rows[:, None], comps[None, :]] = -0.5 * (qg.transpose(0, 1) + const[comps])


def _entry_numel(entry) -> int:
    """Cached factor entries of one mask of :class:`ViewScorer` (its W, P mu_o and W mu_o)."""
    return sum(0 if t is None else t.numel() for t in (entry[1], entry[2], entry[5]))


def _call(fn, *args, **kwargs):
    """Call ``fn`` with only the keyword arguments its signature accepts (None values dropped)."""
    import inspect

    try:
        params = inspect.signature(fn).parameters
    except (TypeError, ValueError):  # pragma: no cover
        return fn(*args, **{k: v for k, v in kwargs.items() if v is not None})
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
        return fn(*args, **{k: v for k, v in kwargs.items() if v is not None})
    return fn(*args, **{k: v for k, v in kwargs.items() if k in params and v is not None})


def _spans_plane(model: Tensor, vis: Tensor) -> Tensor:
    """bool ``[T]``: the visible static markers (``vis [T, S]``) of ``model [S, 3]`` are not collinear."""
    w = vis.to(model.dtype).unsqueeze(-1)  # [T, S, 1]
    n = w.sum(-2).clamp_min(1.0)
    c = (model * w).sum(-2) / n  # [T, 3]
    X = (model.unsqueeze(0) - c.unsqueeze(-2)) * w  # [T, S, 3]
    sv = torch.linalg.svdvals(X)  # [T, 3]
    return sv[:, 1] > 1e-6 * sv[:, 0].clamp_min(1e-12)


def _static_frames_error(n_static: Tensor, lengths: Tensor | None = None) -> str:
    frames = list(range(n_static.shape[0])) if lengths is None else list(range(int(lengths)))
    counts = n_static[: len(frames)].tolist()
    shown = ", ".join(f"{f}:{c}" for f, c in list(zip(frames, counts))[:20])
    more = "" if len(frames) <= 20 else f", ... ({len(frames)} frames)"
    return (f"visible: no frame has the 3 visible, non-collinear static markers the pose needs; "
            f"frames (frame:visible static markers) {shown}{more}")


class Mimesis:
    """Recognize and imitate a demonstrator's motion from one camera's 2D marker observations.

    The symbols are converted once from joint space to the demonstrator's Cartesian marker
    space {D} (``conversion`` = "jacobian" (eq 9-11), "monte_carlo" (eq 12-14) or
    "unscented"); for each view (the pose estimated from the static markers, rounded to
    ``cache_resolution``) they are then moved into {C} (eq 23-25) and to the strategy's
    observation space, and the result is cached (at most ``cache_size`` views).

    Args:
        symbols: :class:`~torchmimesis.symbols.ProtoSymbols` in joint space (or already in
            "cartesian" space, with ``meta["marker_names"]`` and the joint moments).
        humanoid: the :class:`~torchmimesis.kinematics.Humanoid` the symbols belong to.
        camera: the :class:`~torchmimesis.camera.Camera` that made the observations.
        strategy: default strategy of :meth:`imitate`: "I", "II" or "ray".
        noise_px: measurement noise (pixels) assumed when scoring, at least ``min_noise_px``
            so every emission is a proper density; in spherical and ray space it is converted
            to radians by the focal length.
        conversion: the joint-to-Cartesian conversion method.
        view_conversion: the camera-to-observation-space method; None (default): "jacobian"
            after a Jacobian conversion, else the particles / sigma points cached by the
            Monte Carlo / unscented conversion are projected (no forward kinematics per view).
        n_particles: particles per Gaussian for Monte Carlo conversions.
        smoothing: std (frames) of the Gaussian temporal smoothing of the conditioned
            generation (0: off).
        pose_method: "planar" (default: :func:`planar_pose`, the static markers' pixels averaged
            over the sequence, a homography and Gauss-Newton; falls back to ``estimate_pose``
            when fewer than four static markers were seen), or "refined" / "paper"
            (``estimate_pose``'s methods, per-sequence).
        missing: "marginal" (exact) or "paper" (residual set to zero), the scoring rule.
        cache_size: number of converted views kept.
        cache_resolution: ``(metres, degrees)``: the view key rounds the estimated pose to this.
        scorer: "schur" (default: :class:`ViewScorer`, the per-view precision and a small
            Cholesky per distinct mask, fastest for short sequences) or "emissions"
            (``emissions.gmm_component_log_prob``, one Cholesky of the observed block per mask).
        refine_joints: refine the conditioned joint angles per frame by Gauss-Newton on the exact
            reprojection of the visible markers under the path state's joint Gaussian
            (:func:`refine_joints_map`).
        recognition_noise_px: if larger than ``noise_px``, the recognition scores use emissions
            with this pixel noise (broader, more tolerant of a pattern unlike the training ones),
            while the Viterbi path and the conditioned generation keep ``noise_px``.
        generation: "viterbi" (default, the paper's: the conditioned Gaussians of the Viterbi
            path's states) or "posterior" (the conditional mean under every state, weighted by
            the forward-backward state posteriors).
        pose_hypotheses: also try the mirrored solution of the planar pose ambiguity
            (:func:`mirror_pose`) where it reprojects the static markers about as well, and keep
            the pose under which the best symbol explains the observation better.
        mirror_screen_stride: a mirrored pose is scored in full only when it passes a cheap screen
            (default 4; 0: no screen, every plausible mirror is scored): on every
            ``mirror_screen_stride``-th frame, the best state's log emission over all symbols is
            summed for each pose (a bag-of-frames score, an upper bound on what the left-to-right
            path can reach there), in the strategy's space, but in ray space for Strategy II (the
            longitude cut of eq 8 makes a wrong pose's per-frame scores unreliable and slow); a
            mirror that scores below the kept pose is dropped (:meth:`mirror_screen_scores`).
        pose_refinement: rounds of :func:`refine_pose_with_motion` (0 = off): the pose is refined
            with all visible markers of the generated motion, then the sequence is imitated again
            under the refined pose.
        visibility_evidence: also score which markers are hidden (default True): per view, each
            Gaussian's ``visibility_samples`` joint-space samples are put through the occlusion
            model of :func:`observe` (:func:`visibility`), giving each state a Bernoulli
            probability of seeing each marker (:func:`visibility_log_probs`); the log-probability
            of the observed visible/hidden pattern is added to the emissions (recognition, the
            Viterbi path and the components' responsibilities). Turn it off for data whose gaps
            come from tracking failures rather than self-occlusion.
        visibility_samples: samples per Gaussian for ``visibility_evidence``.
        visibility_resolution: ``(metres, degrees)``: a view within this distance of a view
            already modelled reuses its visibility model (:meth:`visibility_model`).
        visibility_weight: multiplier of the visibility log-probability (1: the Bernoulli model
            as it is; markers' visibilities are treated as independent given the component).
        seed: seed of the Monte Carlo conversions (and of the visibility samples, ``seed + 2``).
    """

    def __init__(self, symbols, humanoid, camera, strategy: str = "I", noise_px: float = 1.0,
                 conversion: str = "jacobian", view_conversion: str | None = None, n_particles: int = 2000,
                 smoothing: float = 0.0, pose_method: str = "planar", missing: str = "marginal",
                 cache_size: int = 64, cache_resolution: tuple[float, float] = (5e-4, 0.02),
                 min_noise_px: float = 0.5, scorer: str = "schur", pose_refinement: int = 0,
                 pose_hypotheses: bool = True, mirror_screen_stride: int = 4, generation: str = "viterbi",
                 recognition_noise_px: float | None = None, refine_joints: bool = False,
                 visibility_evidence: bool = True, visibility_samples: int = 16, visibility_weight: float = 1.0,
                 visibility_resolution: tuple[float, float] = (0.03, 3.0), seed: int = 0, progress: bool = False):
        if strategy not in STRATEGIES:
            raise ValueError(f"strategy must be one of {STRATEGIES}, got {strategy!r}")
        if conversion not in ("jacobian", "monte_carlo", "unscented"):
            raise ValueError(f"conversion must be 'jacobian', 'monte_carlo' or 'unscented', got {conversion!r}")
        if not (noise_px >= 0 and math.isfinite(noise_px)):
            raise ValueError(f"noise_px must be a finite number >= 0, got {noise_px}")
        self.humanoid = humanoid
        self.camera = camera
        self.strategy = strategy
        self.noise_px = float(noise_px)
        self.min_noise_px = float(min_noise_px)
        self.conversion = conversion
        self.view_conversion = view_conversion
        self.n_particles = int(n_particles)
        self.smoothing = float(smoothing)
        if pose_method not in ("planar", "refined", "paper"):
            raise ValueError(f"pose_method must be 'planar', 'refined' or 'paper', got {pose_method!r}")
        self.pose_method = pose_method
        self._ep_method = "refined" if pose_method == "planar" else pose_method
        self.missing = missing
        self.cache_size = int(cache_size)
        self.cache_resolution = cache_resolution
        self.seed = int(seed)
        self.progress = progress
        if scorer not in ("schur", "emissions"):
            raise ValueError(f"scorer must be 'schur' or 'emissions', got {scorer!r}")
        self.scorer = scorer
        self.pose_refinement = int(pose_refinement)
        self.pose_hypotheses = bool(pose_hypotheses)
        if isinstance(mirror_screen_stride, bool) or not isinstance(mirror_screen_stride, int) or mirror_screen_stride < 0:
            raise ValueError(f"mirror_screen_stride must be an int >= 0 (0: no screen), got {mirror_screen_stride!r}")
        self.mirror_screen_stride = int(mirror_screen_stride)
        if generation not in ("viterbi", "posterior"):
            raise ValueError(f"generation must be 'viterbi' or 'posterior', got {generation!r}")
        self.generation = generation
        self.recognition_noise_px = recognition_noise_px
        self.refine_joints = bool(refine_joints)
        if int(visibility_samples) < 1:
            raise ValueError(f"visibility_samples must be >= 1, got {visibility_samples}")
        if not (visibility_weight >= 0 and math.isfinite(visibility_weight)):
            raise ValueError(f"visibility_weight must be a finite number >= 0, got {visibility_weight}")
        self.visibility_evidence = bool(visibility_evidence)
        self.visibility_samples = int(visibility_samples)
        self.visibility_weight = float(visibility_weight)
        self.visibility_resolution = (float(visibility_resolution[0]), float(visibility_resolution[1]))
        if not all(r > 0 and math.isfinite(r) for r in self.visibility_resolution):
            raise ValueError(f"visibility_resolution must be two finite numbers > 0 (metres, degrees), "
                             f"got {visibility_resolution}")
        self._vis_points = None
        self._capsules = None
        self._vis_cache: list = []
        self._cache: dict = {}
        self.cache_hits = 0
        self.cache_misses = 0
        self.seconds_converting = 0.0  # wall time of every view conversion so far (cache misses)
        self.names = list(symbols.names)
        self._check_symbols(symbols)
        if symbols.space == "joint":
            self.joint_symbols = symbols
            self.cartesian = self._to_cartesian(symbols)
        else:
            self.joint_symbols = None
            self.cartesian = symbols
        for attr in ("joint_means", "joint_covars", "cross_covars"):
            if getattr(self.cartesian, attr, None) is None:
                raise ValueError(f"symbols: the cartesian symbols lack {attr} (needed for generation)")
        self.dtype = self.cartesian.means.dtype
        self.device = self.cartesian.means.device
        self.camera_dtype = getattr(camera, "dtype", self.dtype)
        # joint-space mixture means per state (the paper's output): [K, N, J]
        w = self.cartesian.weights.to(self.dtype)
        self.joint_state_means = (w.unsqueeze(-1) * self.cartesian.joint_means).sum(-2)
        self.log_pi = torch.log(self.cartesian.startprob.to(self.dtype))
        self.log_A = torch.log(self.cartesian.transmat.to(self.dtype))
        self.log_w = torch.log(w)

    # ----------------------------------------------------------------------------- checks
    def _check_symbols(self, symbols) -> None:
        h = self.humanoid
        meta = getattr(symbols, "meta", None) or {}
        if symbols.space == "joint":
            if symbols.dim != h.n_joints:
                raise ValueError(f"symbols: joint-space symbols have {symbols.dim} dims but the humanoid has "
                                 f"{h.n_joints} joints (symbols from a different humanoid?)")
        elif symbols.space == "cartesian":
            if symbols.dim != 3 * h.n_markers:
                raise ValueError(f"symbols: cartesian symbols have {symbols.dim} dims, expected 3 x {h.n_markers} "
                                 f"markers (symbols from a different humanoid?)")
        else:
            raise ValueError(f"symbols: expected space 'joint' or 'cartesian', got {symbols.space!r}")
        names = meta.get("marker_names")
        if names is not None and list(names) != list(h.marker_names):
            raise ValueError(f"symbols: converted for markers {list(names)} but the humanoid's markers are "
                             f"{list(h.marker_names)} (symbols from a different humanoid)")
        jn = meta.get("joint_names")
        if jn is not None and len(jn) != h.n_joints:
            raise ValueError(f"symbols: {len(jn)} joints in symbols.meta but the humanoid has {h.n_joints}")

    def _check_obs(self, uv: Tensor, visible: Tensor, name="uv") -> None:
        K = self.humanoid.n_markers
        if not isinstance(uv, Tensor) or not isinstance(visible, Tensor):
            raise TypeError(f"{name} and visible must be torch.Tensors")
        if uv.dim() != 3 or uv.shape[-2:] != (K, 2):
            raise ValueError(f"{name} must have shape [T, {K}, 2], got {list(uv.shape)}")
        if visible.shape != uv.shape[:-1]:
            raise ValueError(f"visible must have shape {list(uv.shape[:-1])} (= uv's [T, K]), got {list(visible.shape)}")
        if visible.dtype != torch.bool:
            raise TypeError(f"visible must be a bool tensor, got {visible.dtype}")
        if uv.shape[0] < 1:
            raise ValueError(f"{name} must have at least one frame")
        if not visible.any():
            raise ValueError("visible: every marker is hidden in every frame; nothing to recognize")
        obs = uv[visible]
        if not torch.isfinite(obs).all():
            raise ValueError(f"{name}: NaN or inf pixels where visible is True")
        size = getattr(self.camera, "image_size", None)
        if size is not None:
            W, H = (float(s) for s in (size.tolist() if isinstance(size, Tensor) else size))
            tol = 0.05 * max(W, H) + 5.0 * self.noise_px
            lo, hi = obs.min(0).values, obs.max(0).values
            if lo[0] < -tol or lo[1] < -tol or hi[0] > W + tol or hi[1] > H + tol:
                raise ValueError(
                    f"{name}: visible pixels span u in [{lo[0]:.1f}, {hi[0]:.1f}], v in [{lo[1]:.1f}, {hi[1]:.1f}] "
                    f"but the camera's image is {W:g} x {H:g}: camera does not match the observation")

    # ------------------------------------------------------------------------ conversions
    def _to_cartesian(self, symbols):
        from . import convert

        gen = torch.Generator(device=symbols.means.device).manual_seed(self.seed)
        cart = _call(convert.symbols_to_cartesian, symbols, self.humanoid, method=self.conversion,
                     n_samples=self.n_particles, generator=gen, progress=self.progress)
        meta = dict(getattr(cart, "meta", None) or {})
        if "marker_names" not in meta:
            meta["marker_names"] = list(self.humanoid.marker_names)
            try:
                cart.meta = meta
            except Exception:  # pragma: no cover
                pass
        return cart

    def _noise_for(self, strategy: str) -> float:
        """Measurement noise std in the strategy's units (pixels or radians)."""
        npx = max(self.noise_px, self.min_noise_px)
        if strategy == "I":
            return npx
        cam = self.camera
        f = float(getattr(cam, "focal"))
        s = getattr(cam, "pixel_size")
        s = float(s[0] if isinstance(s, (tuple, list)) else (s.reshape(-1)[0] if isinstance(s, Tensor) else s))
        return npx * s / f  # radians per pixel near the optical axis

    def view_key(self, T_CD: Tensor) -> tuple:
        """The cache key of a view: the pose (x, y, z, alpha, beta, gamma) rounded to ``cache_resolution``."""
        from .rigid import matrix_to_pose

        pose = matrix_to_pose(T_CD.detach().to(torch.float64).cpu())
        qm, qd = self.cache_resolution
        q = torch.cat([torch.round(pose[:3] / qm), torch.round(pose[3:] / qd)])
        return tuple(int(v) for v in q.tolist())

    def _key_matrix(self, key: tuple) -> Tensor:
        from .rigid import pose_to_matrix

        qm, qd = self.cache_resolution
        k = torch.tensor(key, dtype=torch.float64)
        pose = torch.cat([k[:3] * qm, k[3:] * qd])
        return pose_to_matrix(pose).to(dtype=self.dtype, device=self.device)

    def symbols_for_view(self, T_CD: Tensor, strategy: str | None = None):
        """The symbols converted to the strategy's observation space for the view ``T_CD`` (cached).

        Returns:
            ``(symbols, key, hit)``: the converted ProtoSymbols, the view key, and whether it
            came from the cache.
        """
        strategy = strategy or self.strategy
        key = self.view_key(T_CD)
        ck = (strategy,) + key
        if ck in self._cache:
            self.cache_hits += 1
            self._cache[ck] = self._cache.pop(ck)  # LRU: move to the end
            return self._cache[ck], key, True
        self.cache_misses += 1
        import time

        from . import convert

        t_start = time.perf_counter()

        T_view = self._key_matrix(key)
        cam_syms = _call(convert.symbols_transform, self.cartesian, T_view)
        noise = self._noise_for(strategy)
        method = self.view_conversion
        if method is None:
            method = "jacobian" if self.conversion == "jacobian" else None  # None: the particle cache
        gen = torch.Generator(device=self.device).manual_seed(self.seed + 1)
        if strategy == "I":
            out = _call(convert.symbols_to_image, cam_syms, self.camera, method=method, noise_px=noise,
                        n_samples=self.n_particles, generator=gen, progress=False)
        elif strategy == "II":
            out = _call(convert.symbols_to_spherical, cam_syms, param="spherical", method=method,
                        noise_rad=noise, n_samples=self.n_particles, generator=gen, progress=False)
        else:
            out = _call(convert.symbols_to_spherical, cam_syms, param="ray", method=method,
                        noise_rad=noise, n_samples=self.n_particles, generator=gen, progress=False)
        if self.visibility_evidence and self.visibility_weight > 0:
            object.__setattr__(out, "_h6_logvis", self.visibility_model(T_view))
        self._cache[ck] = out
        while len(self._cache) > self.cache_size:
            self._cache.pop(next(iter(self._cache)))
        self.seconds_converting += time.perf_counter() - t_start
        return out, key, False

    def visibility_model(self, T_CD: Tensor) -> tuple[Tensor, Tensor]:
        """Per-marker visibility log-probabilities of every Gaussian for the view ``T_CD``:
        ``(log p_seen, log p_hidden)``, each ``[K, N, M, n_markers]``.

        Computed (:func:`visibility` on the Gaussians' joint-space samples, in float32) at most
        once per neighbourhood of views and shared by the strategies: a cached model is reused for
        a view whose position and angles all lie within ``visibility_resolution`` (metres,
        degrees) of the view it was computed for (seen-probabilities change slowly with the view,
        and one view costs about 0.05-0.15 s of occlusion tests on a CPU core).
        """
        from .rigid import matrix_to_pose

        pose = matrix_to_pose(T_CD.detach().to(torch.float64).cpu())
        tm, td = self.visibility_resolution
        for j, (p0, model) in enumerate(self._vis_cache):
            d_ang = torch.remainder(pose[3:] - p0[3:] + 180.0, 360.0) - 180.0
            if bool((pose[:3] - p0[:3]).abs().max() <= tm) and bool(d_ang.abs().max() <= td):
                self._vis_cache.append(self._vis_cache.pop(j))  # LRU: move to the end
                return model
        model = self._visibility_model(T_CD)
        self._vis_cache.append((pose, model))
        while len(self._vis_cache) > self.cache_size:
            self._vis_cache.pop(0)
        return model

    def _visibility_model(self, T_view: Tensor) -> tuple[Tensor, Tensor]:
        h = self.humanoid
        vdt = torch.float32
        if self._vis_points is None:  # the joint-space samples' markers in {D}, drawn once
            from .emissions import cholesky_safe

            jm = self.cartesian.joint_means.to(device=h.device, dtype=h.dtype)  # [K, N, M, J]
            L = cholesky_safe(self.cartesian.joint_covars.to(device=h.device, dtype=h.dtype))
            S = self.visibility_samples
            gen = torch.Generator(device=h.device).manual_seed(self.seed + 2)
            z = torch.randn(*jm.shape[:-1], S, jm.shape[-1], generator=gen, dtype=h.dtype, device=h.device)
            theta = jm.unsqueeze(-2) + torch.einsum("knmij,knmsj->knmsi", L, z)  # [K, N, M, S, J]
            self._vis_points = h.marker_positions(theta.reshape(-1, theta.shape[-1])).to(vdt)  # [K*N*M*S, n, 3]
            self._capsules = {k: (v.to(vdt) if isinstance(v, Tensor) and v.is_floating_point() else v)
                              for k, v in body_capsules(h).items()}
        K, N, M = self.cartesian.joint_means.shape[:3]
        cam = self.camera
        if getattr(cam, "dtype", vdt) != vdt:
            cam = cam.to(dtype=vdt)
        vis = visibility(self._vis_points, T_view.to(device=h.device, dtype=vdt), cam,
                         capsules=self._capsules, chunk=512)
        lp, lq = visibility_log_probs(vis.reshape(K, N, M, self.visibility_samples, -1))
        return lp.to(device=self.device, dtype=self.dtype), lq.to(device=self.device, dtype=self.dtype)

    def _visibility_term(self, syms, mask: Tensor) -> Tensor | None:
        """``visibility_weight`` x log P(visible pattern | component): ``[B, T, K, N, M]`` (None if off)."""
        lv = getattr(syms, "_h6_logvis", None)
        if lv is None or not self.visibility_evidence or self.visibility_weight == 0:
            return None
        lp, lq = lv
        K, N, M, n = lp.shape
        vis = mask[..., 0::2].to(lp.dtype)  # [B, T, n]: each marker's first coordinate
        term = vis @ (lp - lq).reshape(-1, n).transpose(0, 1) + lq.sum(-1).reshape(-1)  # [B, T, K*N*M]
        return self.visibility_weight * term.reshape(*vis.shape[:-1], K, N, M)

    # ------------------------------------------------------------------------ observations
    def observation_features(self, uv: Tensor, visible: Tensor, strategy: str) -> tuple[Tensor, Tensor]:
        """The observation in the strategy's space: ``(x [..., D], mask [..., D])``.

        "I": pixels (32-D); "II": camera spherical (rho, theta, phi) of the backprojected rays,
        rho always missing (48-D); "ray": ``(x/z, y/z)`` of the backprojected rays (32-D).
        Hidden markers' entries are set to 0 and masked.
        """
        uv0 = torch.where(visible.unsqueeze(-1), uv, torch.zeros_like(uv)).to(self.dtype)
        if strategy == "I":
            x = uv0
            m = visible.unsqueeze(-1).expand(*visible.shape, 2)
        else:
            # backproject a safe pixel for hidden markers (the image centre) so no NaN appears
            size = getattr(self.camera, "image_size", None)
            centre = getattr(self.camera, "center", None)
            if centre is not None:
                c = torch.as_tensor(centre.tolist() if isinstance(centre, Tensor) else centre, dtype=self.dtype,
                                    device=uv0.device)
                uv0 = torch.where(visible.unsqueeze(-1), uv0, c.expand_as(uv0))
            rays = self.camera.backproject(uv0)
            if strategy == "II":
                from .camera import cartesian_to_spherical

                x = cartesian_to_spherical(rays)
                m = visible.unsqueeze(-1).expand(*visible.shape, 3).clone()
                m[..., 0] = False
            else:
                x = rays[..., :2] / rays[..., 2:3]
                m = visible.unsqueeze(-1).expand(*visible.shape, 2)
        x = torch.where(m, x, torch.zeros_like(x))
        return x.reshape(*x.shape[:-2], -1), m.reshape(*m.shape[:-2], -1)

    # ------------------------------------------------------------------------------- pose
    def estimate_sequence_pose(self, uv: Tensor, visible: Tensor) -> tuple[Tensor, dict]:
        """One robust demonstrator pose for a sequence from its frames with >= 3 visible static markers.

        Per-frame poses from ``estimate_pose`` are combined robustly: frames whose translation
        lies more than 3 median absolute deviations (and 1 cm) from the median are dropped, then
        the translations are averaged and the rotations averaged by their chordal mean (SVD
        projection of the mean matrix onto SO(3)).

        Args:
            uv: ``[T, K, 2]``; visible: ``[T, K]``.

        Returns:
            ``(T_CD [4, 4], diagnostics)``.

        Raises:
            ValueError: no frame has three visible static markers (the message lists the frames).
        """
        from .pose import estimate_pose

        h = self.humanoid
        sidx = h.static_marker_indices.to(visible.device)
        vs = visible[:, sidx]
        n_static = vs.sum(-1)
        good = (n_static >= 3) & _spans_plane(h.static_marker_positions().to(self.dtype), vs)
        if not bool(good.any()):
            raise ValueError(_static_frames_error(n_static.cpu()))
        frames = torch.nonzero(good).squeeze(-1)
        uv_g = torch.where(visible[frames].unsqueeze(-1), uv[frames], torch.zeros_like(uv[frames]))
        uv_g = uv_g.to(dtype=self.camera_dtype, device=self.device)
        diag: dict = {"pose_frames": int(frames.numel()), "pose_frames_skipped": int(good.numel() - frames.numel())}
        try:
            T_CD, info = estimate_pose(uv_g, visible[frames].to(self.device), h, self.camera, method=self._ep_method,
                                       reduce="sequence", return_info=True)
            rms = getattr(info, "reprojection_rms_px", None)
            if isinstance(rms, Tensor):
                diag["pose_reprojection_rms_px"] = float(rms)
        except (TypeError, RuntimeError, ValueError) as exc:
            # per-frame poses (degenerate frames give NaN), combined by a robust mean
            try:
                Ts = estimate_pose(uv_g, visible[frames].to(self.device), h, self.camera, method=self._ep_method,
                                   reduce="frame", on_invalid="nan")
            except (TypeError, RuntimeError, ValueError):
                raise ValueError(f"visible: the pose could not be estimated from the static markers ({exc})") from None
            ok = torch.isfinite(Ts).flatten(-2).all(-1)
            if not bool(ok.any()):
                raise ValueError(f"visible: the pose could not be estimated in any frame ({exc})") from None
            T_CD = robust_mean_pose(Ts[ok])
            diag["pose_fallback"] = str(exc)[:200]
        return T_CD.to(self.dtype), diag

    def estimate_poses(self, uv: list, visible: list) -> tuple[list, list]:
        """Per-sequence poses of many sequences in one batched ``estimate_pose`` call.

        Sequences are padded with frames whose markers are all hidden (``reduce="sequence"``
        skips frames without three usable static markers); a sequence whose batched estimate
        fails is redone alone by :meth:`estimate_sequence_pose`, whose ValueError names the
        sequence and its frames.

        Returns:
            ``(list of T_CD [4, 4], list of diagnostics dicts)``.
        """
        from .pose import estimate_pose

        h = self.humanoid
        sidx = h.static_marker_indices.to(self.device)
        model = h.static_marker_positions().to(self.dtype)
        B = len(uv)
        Tm = max(int(u.shape[0]) for u in uv)
        K = h.n_markers
        U = torch.zeros(B, Tm, K, 2, dtype=self.camera_dtype, device=self.device)
        V = torch.zeros(B, Tm, K, dtype=torch.bool, device=self.device)
        n_good = []
        for b, (u, v) in enumerate(zip(uv, visible)):
            v = v.to(self.device)
            vs = v[:, sidx]
            good = (vs.sum(-1) >= 3) & _spans_plane(model, vs)
            n_good.append(int(good.sum()))
            vv = v & good.unsqueeze(-1)
            U[b, : u.shape[0]] = torch.where(vv.unsqueeze(-1), u.to(U), torch.zeros((), dtype=U.dtype, device=U.device))
            V[b, : u.shape[0]] = vv
        poses, diags = [None] * B, [None] * B
        if self.pose_method == "planar":
            for b in range(B):
                if n_good[b] == 0:
                    continue
                Tp = planar_pose(U[b], V[b], h, self.camera)
                if Tp is not None:
                    poses[b] = Tp.to(self.dtype)
                    diags[b] = {"pose_frames": n_good[b], "pose_frames_skipped": int(uv[b].shape[0]) - n_good[b],
                                "pose_method": "planar"}
        ok_idx = [b for b in range(B) if n_good[b] > 0 and poses[b] is None]
        if ok_idx and (B > 1 or self.pose_method == "planar"):
            try:
                T_all, info = estimate_pose(U[ok_idx], V[ok_idx], h, self.camera, method=self._ep_method,
                                            reduce="sequence", return_info=True, on_invalid="nan")
                rms = getattr(info, "reprojection_rms_px", None)
                for j, b in enumerate(ok_idx):
                    if bool(torch.isfinite(T_all[j]).all()):
                        poses[b] = T_all[j].to(self.dtype)
                        diags[b] = {"pose_frames": n_good[b], "pose_frames_skipped": int(uv[b].shape[0]) - n_good[b]}
                        if isinstance(rms, Tensor):
                            diags[b]["pose_reprojection_rms_px"] = float(rms[j])
            except (TypeError, RuntimeError, ValueError):
                pass
        for b in range(B):
            if poses[b] is None:
                try:
                    poses[b], diags[b] = self.estimate_sequence_pose(uv[b], visible[b])
                except ValueError as exc:
                    raise ValueError(f"{'uv' if B == 1 else f'uv[{b}]'}: {exc}") from None
        return poses, diags

    # ------------------------------------------------------------------ scoring + generation
    def _run(self, syms, x: Tensor, mask: Tensor, lengths: Tensor):
        """Score ``x [B, T, D]`` against all symbols, Viterbi-decode and generate, for one view."""
        return self._generate(syms, self._score(syms, x, mask, lengths))

    def _score(self, syms, x: Tensor, mask: Tensor, lengths: Tensor, run_forward: bool = True) -> dict:
        """Recognition scores of ``x [B, T, D]`` against all symbols of one view (forward algorithm).

        Returns a dict with ``loglik [B, K]`` and what :meth:`_generate` reuses (the component
        log-densities, emissions, prepared moments), so a hypothesis that loses is never decoded.
        """
        from .emissions import gmm_component_log_prob
        from .inference import forward

        dt = self.dtype
        prep = getattr(syms, "_h6_prepared", None)
        if prep is None:
            means = syms.means.to(dt)
            S = syms.covars.to(dt)
            nc = getattr(syms, "noise_covar", None)
            if nc is not None:
                S = S + nc.to(dt)
            cross = syms.cross_covars.to(dt)
            keep = None
            if syms.space == "spherical":
                # rho is never observed: marginalize it out once (the theta/phi sub-block, exact)
                D0 = means.shape[-1]
                keep = torch.tensor([d for d in range(D0) if d % 3 != 0], device=means.device)
                means, S, cross = means[..., keep], S[..., keep[:, None], keep], cross[..., keep]
            prep = (means, S, cross, keep)
            object.__setattr__(syms, "_h6_prepared", prep)
        means, S, cross, keep = prep
        if keep is not None:
            x, mask = x[..., keep], mask[..., keep]
        B, T, D = x.shape
        if self.scorer == "emissions":
            comp = gmm_component_log_prob(x, means, S, mask, missing=self.missing)  # [B, T, K, N, M]
        else:
            scorer = getattr(syms, "_h6_scorer", None)
            if scorer is None:
                scorer = ViewScorer(means, S, circular=self._circular(syms))
                object.__setattr__(syms, "_h6_scorer", scorer)
            comp = scorer.component_log_prob(x, mask, missing=self.missing)
        vterm = self._visibility_term(syms, mask)
        if vterm is not None:
            comp = comp + vterm
        t_idx = torch.arange(T, device=x.device)
        pad = t_idx.unsqueeze(0) >= lengths.unsqueeze(1)  # [B, T]
        comp = comp.masked_fill(pad[..., None, None, None], 0.0)
        log_b = torch.logsumexp(comp + self.log_w, dim=-1)  # [B, T, K, N]
        extra = self._recognition_extra_variance(syms)
        # run_forward=False: the caller runs one forward pass over several views' emissions
        loglik = forward(log_b, self.log_pi, self.log_A, lengths)[1] if run_forward or extra > 0 else None
        if extra > 0:
            # recognition with broader emissions (model mismatch between patterns), generation
            # with the measurement noise
            scorer_r = getattr(syms, "_h6_scorer_rec", None)
            if scorer_r is None:
                scorer_r = ViewScorer(means, S + extra * torch.eye(D, dtype=S.dtype, device=S.device),
                                      circular=self._circular(syms))
                object.__setattr__(syms, "_h6_scorer_rec", scorer_r)
            comp_r = scorer_r.component_log_prob(x, mask, missing=self.missing)
            if vterm is not None:
                comp_r = comp_r + vterm
            comp_r = comp_r.masked_fill(pad[..., None, None, None], 0.0)
            _, loglik = forward(torch.logsumexp(comp_r + self.log_w, dim=-1), self.log_pi, self.log_A, lengths)
        return {"x": x, "mask": mask, "lengths": lengths, "comp": comp, "log_b": log_b, "loglik": loglik,
                "means": means, "S": S, "cross": cross}

    def _generate(self, syms, sc: dict, rows: Tensor | None = None):
        """Viterbi-decode and generate the imitation of the scored sequences ``rows`` (default all)."""
        from .emissions import condition_gaussian
        from .inference import viterbi

        dt = self.dtype
        x, mask, lengths, comp, log_b, loglik = (sc[k] for k in ("x", "mask", "lengths", "comp", "log_b", "loglik"))
        means, S, cross = sc["means"], sc["S"], sc["cross"]
        if rows is not None:
            x, mask, lengths, comp, log_b, loglik = (v[rows] for v in (x, mask, lengths, comp, log_b, loglik))
        B, T, D = x.shape
        t_idx = torch.arange(T, device=x.device)
        index = loglik.argmax(-1)  # [B]
        # the Viterbi path under each sequence's recognized symbol only (one pass per symbol)
        states = torch.full((B, T), -1, dtype=torch.long, device=x.device)  # -1 on padding
        for k in index.unique().tolist():
            rk = (index == k).nonzero().squeeze(-1)
            path_k, _ = viterbi(log_b[rk][:, :, k:k + 1], self.log_pi[k:k + 1], self.log_A[k:k + 1], lengths[rk])
            states[rk] = path_k[:, 0]
        s = states.clamp_min(0)
        kk = index.view(B, 1).expand(B, T)
        # gathered per-frame parameters of the path states: [B, T, M, ...]
        cc = cross[kk, s]  # [B, T, M, J, D]
        jm = syms.joint_means.to(dt)[kk, s]  # [B, T, M, J]
        mx = means[kk, s]  # [B, T, M, D]
        Sx = S[kk, s]  # [B, T, M, D, D]
        M_ = mx.shape[2]
        xb = x.unsqueeze(2).expand(B, T, M_, D)
        circ = self._circular(syms)
        if circ is not None:  # longitudes: the observation taken on the branch nearest each mean
            xb = torch.where(circ, mx + wrap_angle(xb - mx), xb)
        mb = mask.unsqueeze(2).expand(B, T, M_, D)
        cond, _ = condition_gaussian(jm, mx, cc, Sx, xb, mb)
        comp_path = comp[torch.arange(B)[:, None], t_idx[None, :], kk, s]  # [B, T, M]
        resp = torch.softmax(comp_path + self.log_w[kk, s], dim=-1)  # [B, T, M]
        theta_cond = (resp.unsqueeze(-1) * cond).sum(-2)
        if self.generation == "posterior":
            theta_cond = self._posterior_generation(log_b, comp, index, x, mask, lengths, means, S, cross, syms)
        theta_paper = self.joint_state_means.to(dt)[kk, s]
        theta_cond = _gaussian_smooth(theta_cond, lengths, self.smoothing)
        prior = None
        if self.refine_joints:
            mi = resp.argmax(-1)  # [B, T] dominant component of each path state
            pm = jm.gather(2, mi[..., None, None].expand(B, T, 1, jm.shape[-1])).squeeze(2)
            jc = syms.joint_covars.to(dt)[kk, s]  # [B, T, M, J, J]
            J_ = jc.shape[-1]
            pc = jc.gather(2, mi[..., None, None, None].expand(B, T, 1, J_, J_)).squeeze(2)
            prior = (pm, pc)
        return index, loglik, states, theta_cond, theta_paper, prior

    def _posterior_generation(self, log_b, comp, index, x, mask, lengths, means, S, cross, syms):
        """E[theta_t | x_1..T] under the recognized symbol: the conditioned component means weighted
        by the state posteriors (forward-backward) and the components' responsibilities."""
        from .emissions import condition_gaussian
        from .inference import posteriors

        B, T, D = x.shape
        log_gamma, _, _ = posteriors(log_b, self.log_pi, self.log_A, lengths)  # [B, T, K, N]
        out = torch.zeros(B, T, syms.joint_means.shape[-1], dtype=x.dtype, device=x.device)
        circ = self._circular(syms)
        for b in range(B):
            k = int(index[b])
            L = int(lengths[b])
            lg = log_gamma[b, :L, k]  # [L, N]
            lw = comp[b, :L, k] + self.log_w[k]  # [L, N, M]
            w = torch.softmax((lg.unsqueeze(-1) + torch.log_softmax(lw, -1)).reshape(L, -1), -1).reshape(lw.shape)
            mx = means[k].unsqueeze(0)  # [1, N, M, D]
            xb = x[b, :L, None, None, :].expand(L, *mx.shape[1:])
            if circ is not None:
                xb = torch.where(circ, mx + wrap_angle(xb - mx), xb)
            mb = mask[b, :L, None, None, :].expand_as(xb)
            cond, _ = condition_gaussian(syms.joint_means[k].to(x.dtype).unsqueeze(0).expand(L, -1, -1, -1),
                                         mx.expand(L, -1, -1, -1), cross[k].unsqueeze(0).expand(L, -1, -1, -1, -1),
                                         S[k].unsqueeze(0).expand(L, -1, -1, -1, -1), xb, mb)
            out[b, :L] = (w.unsqueeze(-1) * cond).sum((1, 2))
        return out

    def _recognition_extra_variance(self, syms) -> float:
        """Variance added to the emissions for recognition only (``recognition_noise_px``)."""
        if self.recognition_noise_px is None:
            return 0.0
        base = max(self.noise_px, self.min_noise_px)
        e = self.recognition_noise_px ** 2 - base ** 2
        if e <= 0:
            return 0.0
        if syms.space in ("spherical", "ray"):
            e = e * (self._noise_for("II") / base) ** 2
        return float(e)

    def _circular(self, syms):
        """bool ``[2K]`` marking the longitude dims of spherical-space symbols once rho is dropped
        ((theta, phi) per marker; None for other spaces)."""
        if syms.space != "spherical":
            return None
        D = 2 * (syms.means.shape[-1] // 3)
        c = torch.zeros(D, dtype=torch.bool, device=syms.means.device)
        c[0::2] = True
        return c

    def mirror_screen_scores(self, uv: Tensor, visible: Tensor, T_CD: Tensor, T_mirror: Tensor,
                             strategy: str | None = None, stride: int | None = None) -> tuple[float, float]:
        """Bag-of-frames scores of two candidate poses of one sequence (the mirrored-pose screen).

        On the frames ``0, stride, 2 stride, ...`` of ``uv [T, K, 2]`` / ``visible [T, K]``, the sum
        of each frame's best log emission ``max_{k, n} log b_{k,n}(x_t)`` (all symbols and states,
        visibility evidence included) under the symbols converted for ``T_CD`` and for
        ``T_mirror`` (``[4, 4]`` each), in the strategy's space (ray space for "II").

        Returns:
            ``(score of T_CD, score of T_mirror)`` (floats, nats).
        """
        strategy = strategy or self.strategy
        if strategy not in STRATEGIES:
            raise ValueError(f"strategy must be one of {STRATEGIES}, got {strategy!r}")
        stride = self.mirror_screen_stride if stride is None else stride
        if isinstance(stride, bool) or not isinstance(stride, int) or stride < 1:
            raise ValueError(f"stride must be an int >= 1, got {stride!r}")
        self._check_obs(uv, visible)
        space = "ray" if strategy == "II" else strategy
        x, m = self.observation_features(uv[::stride].to(self.device), visible[::stride].to(self.device), space)
        return self._bag_score(x, m, T_CD, space), self._bag_score(x, m, T_mirror, space)

    def _bag_score(self, x: Tensor, m: Tensor, T_CD: Tensor, space: str) -> float:
        """``sum_t max_{k, n} log b_{k,n}(x_t)`` of features ``x``/``m [T, D]`` in ``space`` under
        the symbols converted for ``T_CD`` (the mirror screen's score)."""
        syms, _, _ = self.symbols_for_view(T_CD, space)
        L = torch.tensor([x.shape[0]], dtype=torch.long, device=self.device)
        sc = self._score(syms, x.unsqueeze(0), m.unsqueeze(0), L, run_forward=False)
        return float(sc["log_b"][0].flatten(1).max(-1).values.sum())

    # ---------------------------------------------------------------------------- imitate
    def imitate(self, uv: Tensor, visible: Tensor, strategy: str | None = None) -> Imitation:
        """Recognize one observed sequence and generate its imitation.

        Args:
            uv: ``[T, K, 2]`` marker pixels (anything where hidden).
            visible: bool ``[T, K]``.
            strategy: "I", "II" or "ray" (default: the constructor's).

        Returns:
            :class:`Imitation`.
        """
        return self.imitate_batch([uv], [visible], strategy=strategy)[0]

    def imitate_batch(self, uv, visible, lengths: Tensor | None = None, strategy: str | None = None,
                      T_CD: Sequence[Tensor] | Tensor | None = None, T_CD_estimated: bool = False
                      ) -> list[Imitation]:
        """Recognize and imitate many sequences; sequences that share a view are scored together.

        Args:
            uv: list of ``[T_i, K, 2]`` or a padded ``[B, T, K, 2]`` tensor.
            visible: list of ``[T_i, K]`` or ``[B, T, K]``.
            lengths: ``[B]`` valid frames of a padded batch (default: all).
            strategy: "I", "II" or "ray" (default: the constructor's).
            T_CD: optional poses ``[B, 4, 4]`` (skips the pose estimation): known ones (for
                studies), or estimates from :meth:`estimate_poses` with ``T_CD_estimated=True``
                (then the mirrored-pose hypotheses and the motion refinement still apply).

        Returns:
            list of B :class:`Imitation`.
        """
        import time

        strategy = strategy or self.strategy
        if strategy not in STRATEGIES:
            raise ValueError(f"strategy must be one of {STRATEGIES}, got {strategy!r}")
        if isinstance(uv, Tensor):
            if uv.dim() != 4:
                raise ValueError(f"uv must be a list of [T, K, 2] tensors or a padded [B, T, K, 2] tensor, got {list(uv.shape)}")
            if not isinstance(visible, Tensor) or visible.shape != uv.shape[:-1]:
                raise ValueError(f"visible must have shape {list(uv.shape[:-1])}")
            Bn = uv.shape[0]
            if lengths is None:
                lengths = torch.full((Bn,), uv.shape[1], dtype=torch.long)
            if lengths.shape != (Bn,) or (lengths < 1).any() or (lengths > uv.shape[1]).any():
                raise ValueError(f"lengths must be [B] with 1 <= lengths <= T = {uv.shape[1]}")
            seqs = [(uv[b, : int(lengths[b])], visible[b, : int(lengths[b])]) for b in range(Bn)]
        else:
            uv, visible = list(uv), list(visible)
            if len(uv) != len(visible) or len(uv) == 0:
                raise ValueError("uv and visible must be non-empty lists of the same length")
            seqs = list(zip(uv, visible))
        for i, (u, v) in enumerate(seqs):
            self._check_obs(u, v, name="uv" if len(seqs) == 1 else f"uv[{i}]")
        t0 = time.perf_counter()
        if T_CD is not None:
            poses = [T_CD[i].to(device=self.device, dtype=self.dtype) for i in range(len(seqs))]
            diags = [{"pose": "given"} for _ in seqs]
        else:
            poses, diags = self.estimate_poses([u for u, _ in seqs], [v for _, v in seqs])
        t_pose = time.perf_counter() - t0
        estimated = T_CD is None or T_CD_estimated
        # candidate poses: each sequence's estimate, plus (pose_hypotheses) the other solution of
        # the planar ambiguity (the mirrored pose, refined on the static markers) where it
        # reprojects the static markers about as well; the pose whose best symbol explains the
        # whole observation better wins (the limbs decide). Every candidate is only scored (the
        # forward algorithm); the Viterbi path and the generation run for the winners alone.
        cands = [(i, poses[i]) for i in range(len(seqs))]
        static_rms: dict = {}  # each sequence's static-marker reprojection RMS under its estimate
        if self.pose_hypotheses and estimated:
            for i, (u, v) in enumerate(seqs):
                _, rms0 = refine_pose_with_motion(poses[i], u, v, None, self.humanoid, self.camera,
                                                  noise_px=self.noise_px, iterations=0, return_rms=True)
                T1, rms1 = refine_pose_with_motion(mirror_pose(poses[i]), u, v, None, self.humanoid, self.camera,
                                                   noise_px=self.noise_px, iterations=6, return_rms=True)
                static_rms[i] = rms0
                if rms1 < 1.5 * rms0 + 2.0 * max(self.noise_px, 0.1) and float(yaw_error_deg(T1, poses[i])) > 2.0:
                    cands.append((i, T1))
        feats = [self.observation_features(u.to(self.device), v.to(self.device), strategy) for u, v in seqs]
        entries: list = []  # one per view: its candidates, converted symbols and scores
        where: dict = {}  # candidate -> (entry, row)

        def score(cidx):
            """Score the candidates ``cidx``, those that share a view in one batch (no forward pass)."""
            by_view: dict = {}
            for c in cidx:
                by_view.setdefault(self.view_key(cands[c][1]), []).append(c)
            for key, members in by_view.items():
                t1 = time.perf_counter()
                syms, _, hit = self.symbols_for_view(cands[members[0]][1], strategy)
                t_conv = time.perf_counter() - t1
                t2 = time.perf_counter()
                fm = [feats[cands[c][0]] for c in members]
                Lm = torch.tensor([f[0].shape[0] for f in fm], dtype=torch.long, device=self.device)
                x = torch.zeros(len(members), int(Lm.max()), fm[0][0].shape[-1], dtype=self.dtype, device=self.device)
                m = torch.zeros(x.shape, dtype=torch.bool, device=self.device)
                for j, (xf, mf) in enumerate(fm):
                    x[j, : xf.shape[0]] = xf
                    m[j, : mf.shape[0]] = mf
                sc = self._score(syms, x, m, Lm, run_forward=False)
                for j, c in enumerate(members):
                    where[c] = (len(entries), j)
                entries.append({"key": key, "members": members, "syms": syms, "hit": hit, "t_conv": t_conv,
                                "sc": sc, "t_score": time.perf_counter() - t2})

        score(range(len(seqs)))  # the kept poses first: the mirror screen reads their emissions
        mirrors = list(range(len(seqs), len(cands)))
        screened_out: set = set()
        if self.mirror_screen_stride > 0 and mirrors:
            st = self.mirror_screen_stride
            space = "ray" if strategy == "II" else strategy
            keep = []
            for c in mirrors:
                i, T1 = cands[c]
                if space == strategy:  # the kept pose's every st-th frame, from its full scoring
                    e, j = where[i]
                    sc0 = entries[e]["sc"]
                    s0 = float(sc0["log_b"][j, : int(sc0["lengths"][j]) : st].flatten(1).max(-1).values.sum())
                    xs, ms = feats[i][0][::st], feats[i][1][::st]
                else:
                    u, v = seqs[i]
                    xs, ms = self.observation_features(u[::st].to(self.device), v[::st].to(self.device), space)
                    s0 = self._bag_score(xs, ms, poses[i], space)
                if self._bag_score(xs, ms, T1, space) >= s0:
                    keep.append(c)
                else:
                    screened_out.add(i)
            mirrors = keep
        score(mirrors)
        # one forward pass over every candidate of every view (the pass is a loop over frames)
        t2 = time.perf_counter()
        pending = [e for e in entries if e["sc"]["loglik"] is None]
        if pending:
            from .inference import forward

            lbs = [e["sc"]["log_b"] for e in pending]
            Tm = max(lb.shape[1] for lb in lbs)
            lb_all = torch.cat([torch.nn.functional.pad(lb, (0, 0, 0, 0, 0, Tm - lb.shape[1])) for lb in lbs])
            ll_all = forward(lb_all, self.log_pi, self.log_A, torch.cat([e["sc"]["lengths"] for e in pending]))[1]
            start = 0
            for e, lb in zip(pending, lbs):
                e["sc"]["loglik"] = ll_all[start:start + lb.shape[0]]
                start += lb.shape[0]
        t_fw = (time.perf_counter() - t2) / max(len(where), 1)
        cand_ll: dict = {}
        for e in entries:
            e["t_score"] += t_fw * len(e["members"])
            for c, best in zip(e["members"], e["sc"]["loglik"].max(-1).values.tolist()):
                cand_ll[c] = best
        chosen = list(range(len(seqs)))  # the candidate kept for each sequence
        for c in mirrors:
            i = cands[c][0]
            if cand_ll[c] > cand_ll[chosen[i]]:
                chosen[i] = c
        chosen_set = set(chosen)
        plausible = {cands[c][0] for c in range(len(seqs), len(cands))}  # screened out or not
        results: list = [None] * len(seqs)
        for e in entries:
            key, members = e["key"], e["members"]
            rows = [j for j, c in enumerate(members) if c in chosen_set]
            if not rows:
                continue
            syms, hit, t_conv, sc, t_score = e["syms"], e["hit"], e["t_conv"], e["sc"], e["t_score"]
            t2 = time.perf_counter()
            sel = None if len(rows) == len(members) else torch.tensor(rows, dtype=torch.long, device=self.device)
            index, loglik, states, th_c, th_p, prior = self._generate(syms, sc, sel)
            Lm = sc["lengths"] if sel is None else sc["lengths"][sel]
            if prior is not None:
                for j, r_ in enumerate(rows):
                    i, Tp = cands[members[r_]]
                    L = int(Lm[j])
                    u, v = seqs[i]
                    th_c[j, :L] = refine_joints_map(th_c[j, :L], u.to(self.device), v.to(self.device), Tp,
                                                    self.humanoid, self.camera, prior[0][j, :L], prior[1][j, :L],
                                                    noise_px=self.noise_px)
            t_run = t_score + time.perf_counter() - t2
            for j, r_ in enumerate(rows):
                c = members[r_]
                i, Tp = cands[c]
                L = int(Lm[j])
                d = dict(diags[i])
                d.update({"strategy": strategy, "view_key": key, "cache_hit": hit, "space": syms.space,
                          "seconds_pose": t_pose / len(seqs), "seconds_conversion": t_conv,
                          "seconds_recognition_generation": t_run / len(members),
                          "log_likelihood": float(loglik[j, index[j]])})
                if i in static_rms:
                    d["pose_rms_px"] = static_rms[i]
                if i in plausible:
                    d["pose_mirror_tried"] = True
                if i in screened_out:
                    d["pose_mirror_screened_out"] = True
                if c >= len(seqs):
                    d["pose_mirror_chosen"] = True
                results[i] = Imitation(label=self.names[int(index[j])], index=int(index[j]), scores=loglik[j],
                                       states=states[j, :L], joint_angles=th_c[j, :L],
                                       joint_angles_paper=th_p[j, :L], T_CD=Tp, diagnostics=d)
        if self.pose_refinement > 0 and estimated:
            for _ in range(self.pose_refinement):
                refined = [refine_pose_with_motion(r.T_CD, u, v, r.joint_angles, self.humanoid, self.camera,
                                                   noise_px=self.noise_px)
                           for r, (u, v) in zip(results, seqs)]
                again = self.imitate_batch([u for u, _ in seqs], [v for _, v in seqs], strategy=strategy,
                                           T_CD=refined)
                for r0, r1 in zip(results, again):
                    r1.diagnostics.update({k: v for k, v in r0.diagnostics.items() if k.startswith("pose")})
                    r1.diagnostics["T_CD_static"] = r0.diagnostics.get("T_CD_static", r0.T_CD)
                    r1.diagnostics["pose_refined_with_motion"] = True
                results = again
        return results


def refine_joints_map(theta0: Tensor, uv: Tensor, visible: Tensor, T_CD: Tensor, humanoid, camera,
                      prior_mean: Tensor, prior_covar: Tensor, noise_px: float = 1.0, iterations: int = 4) -> Tensor:
    """Per-frame MAP joint angles: Gauss-Newton on the exact (nonlinear) reprojection of all visible
    markers under the state's joint-space Gaussian prior.

    ``min_theta |proj(T_CD fk(theta)) - uv|^2 / sigma^2 + (theta - mu)^T Sigma^-1 (theta - mu)``
    per frame, started at ``theta0`` (the linear-Gaussian conditional mean), clamped to the joint
    limits. It removes what the conversion's linearization (or sigma-point fit) leaves.

    Args:
        theta0: ``[T, J]``; uv ``[T, K, 2]``; visible ``[T, K]``; T_CD ``[4, 4]``;
        prior_mean ``[T, J]``, prior_covar ``[T, J, J]``: the path state's dominant component.

    Returns:
        ``[T, J]``.
    """
    dt = theta0.dtype
    sig = max(float(noise_px), 0.5)
    R, t = T_CD[:3, :3].to(dt), T_CD[:3, 3].to(dt)
    lo, hi = (v.to(dt) for v in humanoid.joint_limits)
    P = torch.linalg.inv(prior_covar.to(dt))  # [T, J, J]
    w = visible.to(dt).repeat_interleave(2, -1)  # [T, 2K]
    y = torch.where(visible.unsqueeze(-1), uv.to(dt), torch.zeros((), dtype=dt, device=uv.device)).reshape(uv.shape[0], -1)
    th = theta0.clone()
    J = th.shape[-1]
    K = humanoid.n_markers
    zero = torch.zeros((), dtype=dt, device=th.device)

    def proj(pc):
        try:
            return camera.project(pc, check=False)
        except TypeError:
            return camera.project(pc)

    for _ in range(iterations):
        pD = humanoid.marker_positions(th)  # [T, K, 3]
        pC = pD @ R.T + t
        u0 = proj(pC)  # [T, K, 2]
        if not bool(torch.isfinite(u0[visible]).all()):
            break
        # hidden markers carry no residual: zero them (one behind the camera projects to NaN)
        u0 = torch.where(visible.unsqueeze(-1), u0, zero)
        dP = torch.where(visible[..., None, None], camera.project_jacobian(pC), zero)  # [T, K, 2, 3]
        try:
            JD = humanoid.marker_jacobian(th, method="analytic")
        except TypeError:
            JD = humanoid.marker_jacobian(th)
        JD = JD.reshape(th.shape[0], K, 3, J)
        Jr = torch.einsum("tkab,bc,tkcj->tkaj", dP, R, JD).reshape(th.shape[0], 2 * K, J)  # [T, 2K, J]
        r = (u0.reshape(th.shape[0], -1) - y) * w
        Jw = Jr * w.unsqueeze(-1)
        H = Jw.transpose(1, 2) @ Jw / sig ** 2 + P
        g = (Jw.transpose(1, 2) @ r.unsqueeze(-1)).squeeze(-1) / sig ** 2 + (P @ (th - prior_mean).unsqueeze(-1)).squeeze(-1)
        step = torch.linalg.solve(H, -g.unsqueeze(-1)).squeeze(-1)
        if not bool(torch.isfinite(step).all()):
            break
        th = torch.minimum(torch.maximum(th + step, lo), hi)
    return th
