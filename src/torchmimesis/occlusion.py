"""The onboard camera's view of a demonstrator: self-occlusion, field of view, pixel noise.

:func:`observe` simulates what the camera sees: the markers of a joint-angle trajectory, moved
into the camera frame {C} by ``T_CD``, projected through the distorted camera, hidden by
self-occlusion (body parts as capsules), behind the camera or outside the image, with seeded
Gaussian pixel noise. Hidden markers get NaN pixels. :func:`visibility` is the same test on
marker positions in {D}, used by the recognizer's visibility evidence.

Occlusion model (:func:`body_capsules`), sized by the body (every length below times
:func:`~torchmimesis.body.body_scale`, 1 for the bundled humanoid, so a scaled demonstrator is
seen exactly as the model from proportionally farther away): each bone of ``humanoid.bones`` whose end markers are
not both static is a capsule along the segment between its two markers, with a radius from
:data:`CAPSULE_RADII` by limb part; the trunk is three capsules (left hip to left shoulder,
right hip to right shoulder, waist to above the chest) of radius :data:`TRUNK_RADIUS` and the
head a sphere of radius :data:`HEAD_RADIUS`; the trunk capsules' axes lie :data:`TRUNK_BACK`
behind the static markers, which thus sit near the trunk's front surface. A marker is hidden
when the segment from the camera origin to the marker, shortened by :data:`SIGHT_MARGIN` metres
at the marker end, passes closer than ``radius - OCCLUSION_TOL`` to the axis of a capsule that
is not attached to it and that does not contain the marker itself (body parts that touch, such
as a hand on the hip, do not hide each other). A limb capsule is attached to its two end
markers; a static marker to the trunk capsules it lies inside, and to a limb capsule that starts
on the trunk when it lies inside it, so the trunk hides the far shoulder and hip in a side view.
Markers sit on the skeleton (the body's mid-plane), so the trunk does not tell front from back:
the chest marker is seen from behind as well.
"""
from __future__ import annotations

from typing import Tuple

import torch
from torch import Tensor

from .body import HEAD_RADIUS, body_scale
from .checks import check_bool_tensor, check_finite, check_float_tensor, check_int, check_number
from .observations import check_camera, check_humanoid
from .rigid import check_rigid, transform_points

__all__ = [
    "observe",
    "visibility",
    "visibility_log_probs",
    "body_capsules",
    "occluded",
    "segment_segment_distance",
    "point_segment_distance",
    "CAPSULE_RADII",
    "DEFAULT_CAPSULE_RADIUS",
    "TRUNK_RADIUS",
    "TRUNK_BACK",
    "HEAD_RADIUS",
    "HEAD_ABOVE_SHOULDERS",
    "SIGHT_MARGIN",
    "OCCLUSION_TOL",
    "ATTACH_SLACK",
]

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
#: Height (m) of the head centre above the shoulder markers when the humanoid has no head point.
HEAD_ABOVE_SHOULDERS = 0.22
#: The sight segment stops this far (m) before the marker, so the body part a marker sits on
#: (or touches) does not hide it.
SIGHT_MARGIN = 0.02
#: A static marker lies on (is attached to) a trunk capsule, or a limb capsule that starts on the
#: trunk, when its distance to the capsule's axis is below ``(radius + SIGHT_MARGIN) * (1 +
#: ATTACH_SLACK)``: a person's proportions differ from the model's by several per cent (a wider
#: pelvis puts the waist farther from the hip joints), and a marker on a body part stays attached
#: to it. The nearest marker not attached to a capsule is over 0.05 m beyond that bound on the
#: bundled humanoid, so its attachments are those of the plain bound.
ATTACH_SLACK = 0.25
#: A sight line must pass this much (m) inside a capsule to count as blocked.
OCCLUSION_TOL = 1e-3


def _check_points(x, name: str, fn: str) -> Tensor:
    """``x``: a float32/float64 ``[..., 3]`` tensor (TypeError / ValueError naming ``fn``'s ``name``)."""
    check_float_tensor(x, f"{fn}: {name}", shape="[..., 3]")
    if x.dim() < 1 or x.shape[-1] != 3:
        raise ValueError(f"{fn}: {name} must be a [..., 3] tensor, got {list(x.shape)}")
    return x


def _closest_parameters(a: Tensor, b: Tensor, c: Tensor, e: Tensor, f: Tensor, rr: Tensor, eps: float):
    """:func:`closest_parameters` with ``tiny`` the smallest normal number of the inputs' dtype."""
    return closest_parameters(a, b, c, e, f, rr, eps, torch.finfo(a.dtype).tiny)


def closest_parameters(a: Tensor, b: Tensor, c: Tensor, e: Tensor, f: Tensor, rr: Tensor, eps: float,
                       tiny: float) -> Tuple[Tensor, Tensor]:
    """Ericson's closest-point parameters ``(s, t)`` of segments ``p0 + s d1`` and ``q0 + t d2`` from
    their dot products: ``a = d1.d1``, ``b = d1.d2``, ``c = d1.r``, ``e = d2.d2``, ``f = d2.r``,
    ``rr = r.r`` with ``r = p0 - q0`` (broadcasting), branch-free; degenerate (point) and parallel
    segments handled. ``tiny``: the floor of the point-segment threshold (the dtype's smallest
    normal number). Tensor-only, so TorchScript and ``torch.export`` compile it too."""
    # a segment is a point when its squared length is below eps times the squared scale of the
    # configuration (relative, so sub-micron segments far from anything else are still segments)
    scale = torch.maximum(torch.maximum(a, e), rr)
    thr = torch.clamp(eps * scale, min=tiny)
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
    for name, t in (("p0", p0), ("p1", p1), ("q0", q0), ("q1", q1)):
        _check_points(t, name, "segment_segment_distance")
    check_number(eps, "eps", low=0.0)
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
        _check_points(t, name, "point_segment_distance")
    check_number(eps, "eps", low=0.0)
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
          ``extra_D``: ``[E, 3]`` those extra points in {D};
          ``scale``: the body's :func:`~torchmimesis.body.body_scale` (every length above is the
            bundled humanoid's times it).
    """
    names = list(humanoid.marker_names)
    K = len(names)
    scale = body_scale(humanoid)      # 1.0 for the bundled humanoid: its capsules as tabulated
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
        radii.append(r * scale)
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
        head_D[2] = top + HEAD_ABOVE_SHOULDERS * scale
    # the trunk: three capsules whose axes lie TRUNK_BACK behind the static markers, so the
    # markers sit on the front of the trunk (not buried in its middle): left side, right side,
    # centre (waist to neck); endpoints are extra points K + 1, ... (K is the head centre)
    back = torch.tensor([-TRUNK_BACK * scale, 0.0, 0.0], dtype=dt, device=dev)
    neck_D = head_D.clone()
    neck_D[2] = head_D[2] - HEAD_RADIUS * scale
    extra = [head_D]

    def add_extra(p):
        extra.append(p)
        return K + len(extra) - 1

    sp = {names[i]: static_pts[j] for j, i in enumerate(sidx)}
    for na, nb in [("l_hip", "l_shoulder"), ("r_hip", "r_shoulder")]:
        if na in sp and nb in sp:
            caps_a.append(add_extra(sp[na] + back))
            caps_b.append(add_extra(sp[nb] + back))
            radii.append(TRUNK_RADIUS * scale)
            cap_names.append(f"trunk:{na}-{nb}")
            attach.append(set())
    bottom = sp["waist"] if "waist" in sp else static_pts[static_pts[:, 2].argmin()]
    caps_a.append(add_extra(bottom + back))
    caps_b.append(add_extra(neck_D + back))
    radii.append(TRUNK_RADIUS * scale)
    cap_names.append("trunk:centre")
    attach.append(set())
    caps_a.append(K)
    caps_b.append(K)
    radii.append(HEAD_RADIUS * scale)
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
    inside = d_rest < (r_t + SIGHT_MARGIN * scale) * (1.0 + ATTACH_SLACK)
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
        "scale": scale,
    }


def _check_capsules(capsules) -> None:
    keys = ("a", "b", "radius", "attached", "extra_D")
    if not isinstance(capsules, dict) or any(k not in capsules for k in keys):
        raise TypeError(f"capsules must be the dict of body_capsules(humanoid) (keys {list(keys)}), got "
                        f"{type(capsules).__name__}")


def occluded(p_C: Tensor, extra_C: Tensor, capsules: dict, margin: float = SIGHT_MARGIN,
             tol: float = OCCLUSION_TOL) -> Tensor:
    """Self-occlusion test of every marker against every capsule, vectorized.

    Args:
        p_C: ``[T, K, 3]`` markers in the camera frame.
        extra_C: ``[T, E, 3]`` the extra capsule points (``capsules["extra_D"]``) in the camera frame.
        capsules: the output of :func:`body_capsules`.
        margin, tol: :data:`SIGHT_MARGIN` and :data:`OCCLUSION_TOL` (m) for the bundled humanoid;
            both are multiplied by the capsules' ``scale`` (the body's size), so a scaled body
            seen from proportionally farther away is seen exactly as the model.

    Returns:
        bool ``[T, K]``: True where some capsule not attached to the marker blocks the segment
        from the camera origin to the marker.
    """
    check_float_tensor(p_C, "p_C", ndim=3, shape="[T, K, 3]")
    check_float_tensor(extra_C, "extra_C", ndim=3, shape="[T, E, 3]")
    if p_C.shape[-1] != 3 or extra_C.shape[-1] != 3 or extra_C.shape[0] != p_C.shape[0]:
        raise ValueError(f"p_C must be [T, K, 3] and extra_C [T, E, 3] with the same T, got {list(p_C.shape)} "
                         f"and {list(extra_C.shape)}")
    _check_capsules(capsules)
    check_number(margin, "margin", low=0.0)
    check_number(tol, "tol")
    scale = float(capsules.get("scale", 1.0))   # lengths are the bundled body's: sized like the capsules
    margin, tol = margin * scale, tol * scale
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
    check_camera(camera)
    check_float_tensor(p_D, "p_D", ndim=3, shape="[P, K, 3]")
    if p_D.shape[-1] != 3:
        raise ValueError(f"p_D must be a [P, K, 3] tensor, got {list(p_D.shape)}")
    check_float_tensor(T_CD, "T_CD", ndim=2, shape="[4, 4]")
    check_rigid(T_CD, "T_CD", batched=False, atol=1e-5)
    if not isinstance(occlusion, bool):
        raise TypeError(f"occlusion must be True or False, got {occlusion!r}")
    check_int(chunk, "chunk", low=1)
    if occlusion and capsules is None:
        if humanoid is None:
            raise ValueError("visibility: give capsules (body_capsules(humanoid)) or humanoid when occlusion=True")
        capsules = body_capsules(humanoid)
    if occlusion:
        _check_capsules(capsules)
    T = T_CD.to(p_D)
    if p_D.shape[0] == 0:
        return torch.zeros(p_D.shape[:2], dtype=torch.bool, device=p_D.device)
    out = []
    for s in range(0, p_D.shape[0], chunk):
        p_C = transform_points(T, p_D[s: s + chunk])
        vis = camera.in_view(p_C)
        if occlusion:
            extra_C = transform_points(T, capsules["extra_D"].to(p_D)).unsqueeze(0).expand(p_C.shape[0], -1, 3)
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
    check_bool_tensor(visible, "visible")
    if visible.dim() < 2 or visible.shape[-2] == 0:
        raise ValueError(f"visible must be a bool [..., S, K] tensor with S >= 1 samples, got {list(visible.shape)}")
    prior = check_number(prior, "prior", low=0.0, low_open=True)
    S = visible.shape[-2]
    p = (visible.sum(-2).to(torch.float64) + prior) / (S + 2.0 * prior)
    return torch.log(p), torch.log1p(-p)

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
        With T = 0 frames both are empty (``[0, K, 2]`` and ``[0, K]``).

    Raises:
        TypeError: joint_angles or T_CD not a float32/float64 tensor (complex, integer and bool
            are refused), noise_px not a number, occlusion not a bool, generator not a
            ``torch.Generator``.
        ValueError: wrong shapes, NaN/inf joint angles, T_CD not a finite proper rigid
            transform, noise_px negative or not finite.
    """
    check_humanoid(humanoid)
    check_camera(camera)
    J = humanoid.n_joints
    check_float_tensor(joint_angles, "joint_angles", ndim=2, shape=f"[T, {J}]")
    if joint_angles.shape[-1] != J:
        raise ValueError(f"joint_angles must have shape [T, {J}], got {list(joint_angles.shape)}")
    check_finite(joint_angles, "joint_angles")
    check_float_tensor(T_CD, "T_CD", ndim=2, shape="[4, 4]")
    check_rigid(T_CD, "T_CD", batched=False, atol=1e-5)
    noise_px = check_number(noise_px, "noise_px", low=0.0)
    if not isinstance(occlusion, bool):
        raise TypeError(f"occlusion must be True or False, got {occlusion!r}")
    if generator is not None and not isinstance(generator, torch.Generator):
        raise TypeError(f"generator must be a torch.Generator or None, got {type(generator).__name__}")
    theta = joint_angles.to(dtype=humanoid.dtype, device=humanoid.device)
    T = T_CD.to(dtype=humanoid.dtype, device=humanoid.device)
    p_D = humanoid.marker_positions(theta)  # [T, K, 3]
    p_C = transform_points(T, p_D)
    visible = visibility(p_D, T, camera, humanoid=humanoid, occlusion=occlusion)
    uv = camera.project(p_C, check=False)  # NaN where not projectable (masked below)
    visible = visible & torch.isfinite(uv).all(-1)
    if noise_px > 0:
        noise = torch.randn(uv.shape, generator=generator, dtype=uv.dtype,
                            device=generator.device if generator is not None else uv.device)
        uv = uv + noise_px * noise.to(uv.device)
    uv = torch.where(visible.unsqueeze(-1), uv, torch.full_like(uv, float("nan")))
    return uv, visible

