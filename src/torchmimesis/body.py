"""The demonstrator's body: its overall scale and its segment lengths (pure functions).

A person in front of the robot is not the robot's model: people are 1.45-1.95 m tall with their
own proportions. These functions measure a :class:`~torchmimesis.kinematics.Humanoid` and make
other bodies from it by rewriting the URDF's joint origins (the joint axes, limits and markers
stay; joint angles mean the same thing on every body, so joint-space proto-symbols need no
retraining):

* :func:`body_scale`: one number, the size of a body relative to the bundled humanoid (the RMS
  distance of its zero-pose markers from their centroid, divided by the bundled humanoid's);
  exactly 1.0 for the bundled humanoid. The occlusion model sizes its capsules by it.
* :func:`scaled_urdf`: every origin offset multiplied by one factor (a similar body: every
  marker distance, at every pose, times the factor).
* :func:`segment_lengths` / :func:`segment_urdf`: the named segments of :data:`SEGMENTS` (both
  sides together) read and set in metres.

Segments (for the bundled humanoid's marker names):

===============  ==========================================================================
``upper_arm``    shoulder to elbow (the offsets below the shoulder joint, both arms)
``forearm``      elbow to wrist
``thigh``        hip to knee
``shank``        knee to ankle
``trunk_width``  left to right shoulder; every lateral (y) offset of the trunk's children
                 (hips, shoulders, arm and leg roots) by the same ratio
``trunk_height`` waist to the shoulders' height; every vertical (z) offset of the trunk's
                 children (chest, shoulders, head, arm roots) by the same ratio
===============  ==========================================================================
"""
from __future__ import annotations

import torch

from .checks import check_number
from .urdf import _read_urdf

__all__ = ["SEGMENTS", "HEAD_RADIUS", "body_scale", "body_height", "scaled_urdf", "segment_lengths", "segment_urdf",
           "check_scale_range", "random_body", "camera_height", "estimate_height",
           "scale_imitation"]

#: Limb segments: name -> ((proximal marker, distal marker) per side).
_LIMBS = {
    "upper_arm": (("l_shoulder", "l_elbow"), ("r_shoulder", "r_elbow")),
    "forearm": (("l_elbow", "l_wrist"), ("r_elbow", "r_wrist")),
    "thigh": (("l_hip", "l_knee"), ("r_hip", "r_knee")),
    "shank": (("l_knee", "l_ankle"), ("r_knee", "r_ankle")),
}
#: The segment names :func:`segment_urdf` and ``Humanoid.with_segment_lengths`` accept.
SEGMENTS = tuple(_LIMBS) + ("trunk_width", "trunk_height")
#: Radius (m) of the bundled humanoid's head (a sphere about the head point), times the body's
#: :func:`body_scale` for other bodies; the occlusion model's head sphere has this radius.
HEAD_RADIUS = 0.10

_REFERENCE = {}


def _spread(humanoid) -> float:
    """RMS distance (m) of the zero-pose markers from their centroid."""
    p = humanoid.marker_positions(torch.zeros(humanoid.n_joints, dtype=humanoid.dtype, device=humanoid.device))
    p = p.detach().to("cpu", torch.float64)
    return float((p - p.mean(0)).pow(2).sum(-1).mean().sqrt())


def body_scale(humanoid) -> float:
    """The size of ``humanoid`` relative to the bundled humanoid: exactly 1.0 for it (and for a
    body loaded from the same URDF), ``f`` for ``Humanoid.default().scaled(f)``.

    Raises:
        TypeError: ``humanoid`` is not a demonstrator model.
    """
    from .observations import check_humanoid

    check_humanoid(humanoid)
    if "ref" not in _REFERENCE:  # the bundled humanoid, through the model's own class
        _REFERENCE["ref"] = _spread(type(humanoid).default())
    s = _spread(humanoid) / _REFERENCE["ref"]
    return 1.0 if abs(s - 1.0) < 1e-12 else s


def body_height(humanoid) -> float:
    """Standing height (m) of ``humanoid``: from the lowest marker of the zero pose (the floor,
    under the toes) to the top of the head (the head point plus the head's radius, scaled by
    :func:`body_scale`), or to the highest marker when it has no head point."""
    p = humanoid.marker_positions(torch.zeros(humanoid.n_joints, dtype=humanoid.dtype, device=humanoid.device))
    z = p[:, 2].detach().double().cpu()
    head = humanoid.head_position() if hasattr(humanoid, "head_position") else None
    top = float(z.max()) if head is None else float(head[2]) + HEAD_RADIUS * body_scale(humanoid)
    return top - float(z.min())


# ----------------------------------------------------------------------------- URDF rewriting
def _rewrite(data: bytes, argname: str, fn) -> bytes:
    """``data`` (checked URDF bytes) with each joint's origin xyz replaced by ``fn(joint_name,
    (x, y, z))``."""
    from lxml import etree

    parser = etree.XMLParser(resolve_entities=False, no_network=True, load_dtd=False)
    root = etree.fromstring(data, parser)
    for j in root.iter("joint"):
        name = j.get("name")
        o = j.find("origin")
        xyz = (0.0, 0.0, 0.0)
        if o is not None and o.get("xyz") is not None:
            xyz = tuple(float(v) for v in o.get("xyz").split())
        new = fn(name, xyz)
        if new == xyz:
            continue
        if o is None:
            o = etree.SubElement(j, "origin")
        o.set("xyz", " ".join(repr(float(v)) for v in new))
    return etree.tostring(root, xml_declaration=True, encoding="utf-8")


def scaled_urdf(data, factor: float, argname: str = "urdf") -> bytes:
    """The URDF ``data`` with every joint origin offset multiplied by ``factor`` (> 0, finite).

    Raises:
        ValueError: ``factor`` not a positive finite number; a URDF that does not read.
    """
    factor = check_number(factor, "factor", low=0.0, low_open=True)
    model = _read_urdf(data, argname)
    return _rewrite(model.data, argname, lambda n, xyz: tuple(factor * v for v in xyz))


def _zero_pose(humanoid):
    p = humanoid.marker_positions(torch.zeros(humanoid.n_joints, dtype=humanoid.dtype, device=humanoid.device))
    names = list(humanoid.marker_names)
    return {n: p[i].detach().double().cpu() for i, n in enumerate(names)}


def _need(humanoid, segment, markers):
    missing = [m for m in markers if m not in humanoid.marker_names]
    if missing:
        raise ValueError(f"{segment}: the humanoid has no marker {missing[0]!r} (segments are defined on the "
                         f"bundled humanoid's marker names)")


def segment_lengths(humanoid) -> dict:
    """The named segments of :data:`SEGMENTS` in metres (the mean of the two sides for limbs).

    Raises:
        ValueError: the humanoid lacks a marker a segment is defined by.
    """
    p = _zero_pose(humanoid)
    out = {}
    for seg, sides in _LIMBS.items():
        _need(humanoid, seg, [m for s in sides for m in s])
        out[seg] = sum(float((p[b] - p[a]).norm()) for a, b in sides) / len(sides)
    _need(humanoid, "trunk_width", ("l_shoulder", "r_shoulder"))
    _need(humanoid, "trunk_height", ("waist", "l_shoulder", "r_shoulder"))
    out["trunk_width"] = float((p["l_shoulder"] - p["r_shoulder"]).norm())
    out["trunk_height"] = float((p["l_shoulder"][2] + p["r_shoulder"][2]) / 2 - p["waist"][2])
    return out


def _limb_joints(model, proximal: str, distal: str, zero_frames) -> list:
    """The joints between the ``proximal`` marker's frame and the ``distal`` marker: the path up
    from ``distal`` to the first joint whose child frame sits at the proximal marker (exclusive)."""
    out, cur = [], distal
    target = zero_frames[proximal]
    while cur in model.parent_joint:
        j = model.parent_joint[cur]
        if cur != distal and float((zero_frames[cur] - target).norm()) < 1e-9:
            return out
        out.append(j.name)
        cur = j.parent
    raise ValueError(f"segment {proximal}-{distal}: {proximal!r} is not on the path from the root to {distal!r}")


def _link_origins(model):
    """Every link's origin at the zero pose (float64 [3] tensors), in the root frame."""
    from .urdf import _rpy_matrix

    out = {model.root: (torch.eye(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64))}

    def frame(ln):
        if ln not in out:
            j = model.parent_joint[ln]
            R, t = frame(j.parent)
            out[ln] = (R @ torch.tensor(_rpy_matrix(j.rpy), dtype=torch.float64),
                       t + R @ torch.tensor(j.xyz, dtype=torch.float64))
        return out[ln]

    for ln in model.links:
        frame(ln)
    return {k: v[1] for k, v in out.items()}


def check_segments(table, name: str, unit: str) -> dict:
    """``table``: a dict ``{segment: positive finite number}`` over :data:`SEGMENTS` (lengths or
    ratios); returned with float values. TypeError / ValueError naming ``name`` otherwise."""
    if not isinstance(table, dict):
        raise TypeError(f"{name}: expected a dict {{segment: {unit}}}, got {type(table).__name__}")
    for k in table:
        if k not in SEGMENTS:
            raise ValueError(f"{name}: unknown segment {k!r}; expected one of {list(SEGMENTS)}")
    return {k: check_number(v, f"{name}[{k!r}]", low=0.0, low_open=True) for k, v in table.items()}


def segment_urdf(humanoid, lengths: dict) -> bytes:
    """The URDF of ``humanoid`` with the named segments set to ``lengths`` (metres).

    Args:
        humanoid: a :class:`~torchmimesis.kinematics.Humanoid` with the bundled marker names.
        lengths: ``{segment: metres}`` with segments from :data:`SEGMENTS`; the others keep
            their length.

    Raises:
        TypeError: ``lengths`` not a dict; ValueError: an unknown segment name, a length that is
        not a positive finite number, a segment the humanoid's markers do not define.
    """
    lengths = check_segments(lengths, "lengths", "metres")
    model = humanoid._urdf
    now = segment_lengths(humanoid)
    frames = _link_origins(model)
    factor = {}                                   # joint name -> (fx, fy, fz)
    for seg, sides in _LIMBS.items():
        if seg not in lengths:
            continue
        for a, b in sides:
            f = lengths[seg] / float((frames[b] - frames[a]).norm())
            for jn in _limb_joints(model, a, b, frames):
                factor[jn] = (f, f, f)
    fy = lengths["trunk_width"] / now["trunk_width"] if "trunk_width" in lengths else 1.0
    fz = lengths["trunk_height"] / now["trunk_height"] if "trunk_height" in lengths else 1.0
    if fy != 1.0 or fz != 1.0:
        for j in model.joints:
            if j.parent == model.root:
                f0 = factor.get(j.name, (1.0, 1.0, 1.0))
                factor[j.name] = (f0[0], f0[1] * fy, f0[2] * fz)
    return _rewrite(model.data, "humanoid", lambda n, xyz: tuple(v * f for v, f in zip(xyz, factor.get(n, (1.0,) * 3))))


def check_scale_range(lo: float, hi: float, name: str = "body_scale") -> tuple:
    """``(lo, hi)`` with 0.5 < lo <= hi < 2 (ValueError naming ``name`` otherwise)."""
    lo = check_number(lo, name, low=0.5, high=2.0, low_open=True, high_open=True)
    hi = check_number(hi, name, low=0.5, high=2.0, low_open=True, high_open=True)
    if lo > hi:
        raise ValueError(f"{name}: expected LOW:HIGH with LOW <= HIGH, got {lo}:{hi}")
    return lo, hi


def random_body(humanoid, scale_range=(1.0, 1.0), jitter: float = 0.0, generator=None):
    """A demonstrator drawn around ``humanoid``: uniform scale in ``scale_range``, then each named
    segment of :data:`SEGMENTS` varied by a uniform factor in ``[1 - jitter, 1 + jitter]``.

    Returns:
        ``(body, scale)``: the new :class:`~torchmimesis.kinematics.Humanoid` and the drawn scale.

    Raises:
        ValueError: a scale range outside (0.5, 2); ``jitter`` outside [0, 0.5).
    """
    lo, hi = check_scale_range(*scale_range)
    jitter = check_number(jitter, "jitter", low=0.0, high=0.5, high_open=True)
    u = torch.rand(1 + len(SEGMENTS), generator=generator, dtype=torch.float64)
    s = lo + (hi - lo) * float(u[0])
    body = humanoid.scaled(s) if s != 1.0 else humanoid
    if jitter > 0:
        now = segment_lengths(body)
        new = {k: now[k] * (1.0 + jitter * (2.0 * float(u[i + 1]) - 1.0)) for i, k in enumerate(SEGMENTS)}
        body = body.with_segment_lengths(**new)
    return body, s


def camera_height(T_CD, humanoid) -> float:
    """Height (m) of the camera above the floor under ``humanoid``'s feet (the lowest marker of
    its zero pose) for the pose ``T_CD [4, 4]`` ({D} z is up)."""
    from .rigid import check_rigid

    check_rigid(T_CD, "T_CD", batched=False, atol=1e-5)
    T = T_CD.detach().to("cpu", torch.float64)
    c_D = -T[:3, :3].T @ T[:3, 3]
    p = humanoid.marker_positions(torch.zeros(humanoid.n_joints, dtype=humanoid.dtype, device=humanoid.device))
    return float(c_D[2]) - float(p[:, 2].min())


def estimate_height(T_CD, humanoid, known_camera_height: float) -> tuple:
    """The demonstrator's scale and height from a pose estimated with the model ``humanoid``
    when the camera's height above the floor is known.

    One camera cannot tell a demonstrator s times the model at s times the distance from the
    model itself: the pose found with the model body is the true pose with its translation
    divided by s. The camera's known height fixes s: the model-body pose puts the camera
    ``camera_height(T_CD, humanoid)`` above the model's floor, s times less than the truth.

    Returns:
        ``(scale, height_m)``: s and s times the model's :func:`body_height`.

    Raises:
        ValueError: ``known_camera_height`` not positive and finite; a pose that puts the camera
        at or below the floor (nothing to scale), or so near it that the known height makes the
        demonstrator less than half or more than twice ``humanoid`` (the pose, not the body, is
        wrong: the same bounds as a known height in ``Mimesis.imitate``).
    """
    known_camera_height = check_number(known_camera_height, "known_camera_height", low=0.0, low_open=True)
    h = camera_height(T_CD, humanoid)
    if not h > 1e-6:
        raise ValueError(f"T_CD: the pose puts the camera {h:.3f} m above the floor; a known camera height "
                         f"cannot scale it")
    s = known_camera_height / h
    if not 0.5 < s < 2.0:
        raise ValueError(f"known_camera_height: {known_camera_height:.3f} m against the {h:.3f} m the pose puts the "
                         f"camera above the floor makes the demonstrator {s:.2f} times the body; expected within "
                         f"(0.5, 2)")
    return s, s * body_height(humanoid)


def scale_imitation(imitation, humanoid, camera_height: float | None = None, height: float | None = None,
                    noise: float = 0.05):
    """An :class:`~torchmimesis.mimesis.Imitation` with the demonstrator's body estimated from a
    known height: ``body = {"scale", "height_m", "from"}`` and ``T_CD``'s translation in metres
    (times the scale). The joint angles are the same for every body and are kept.

    Args:
        imitation: the result of ``Mimesis.imitate`` with the model ``humanoid``.
        camera_height: the camera's height (m) above the floor, or None.
        height: the demonstrator's height (m), or None. With both, the scale comes from the
            camera height and a demonstrator height that differs from the estimate by more than
            ``noise`` (relative) is reported in ``body["warning"]``.

    Raises:
        ValueError: neither height given, or one that is not positive and finite.
    """
    import dataclasses

    if camera_height is None and height is None:
        raise ValueError("camera_height, height: give the camera's or the demonstrator's height (m); one camera "
                         "cannot tell the demonstrator's scale from his distance")
    noise = check_number(noise, "noise", low=0.0)
    if camera_height is not None:
        s, h_est = estimate_height(imitation.T_CD, humanoid, camera_height)
        body = {"scale": s, "height_m": h_est, "from": "camera_height"}
        if height is not None:
            height = check_number(height, "height", low=0.0, low_open=True)
            if abs(h_est - height) > noise * height:
                body["warning"] = (f"height: the known {height:.3f} m differs from the {h_est:.3f} m the camera "
                                   f"height gives by more than {100 * noise:g} %")
    else:
        height = check_number(height, "height", low=0.0, low_open=True)
        s = height / body_height(humanoid)
        body = {"scale": s, "height_m": height, "from": "height"}
    T = imitation.T_CD.clone()
    T[:3, 3] = T[:3, 3] * s
    return dataclasses.replace(imitation, T_CD=T, body=body)
