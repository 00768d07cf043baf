"""The demonstrator's segment lengths, fitted with the pose to his 2D markers.

Every marker is a sum of joint origin offsets, each rotated by the joints above it, and every
named segment of :data:`~torchmimesis.body.SEGMENTS` scales its own offsets (a limb's along the
limb, the trunk's lateral or vertical components): under fixed joint angles the markers are
exactly affine in the segments' ratios to the model,

    p(theta, r) = p(theta, 1) + sum_k (r_k - 1) (p_k(theta) - p(theta, 1)),

with ``p_k`` the model with segment k twice as long (:func:`segment_basis`). :func:`fit_segments`
fits the six ratios and the 6-DOF pose to every visible marker of a sequence under the joint
angles of its imitation (Levenberg-Marquardt, central-difference Jacobians), with a prior
``N(1, ratio_sigma^2)`` on each ratio: one camera cannot tell a body ``s`` times larger at ``s``
times the distance (the toes, the only offset no segment scales, hardly tell it), so the prior
fixes the ratios' common level and the fitted body is the demonstrator divided by an unknown
scale. A segment the observation does not support (its posterior std above half the prior's:
its markers hidden or seen end-on) keeps the ratio 1.
"""
from __future__ import annotations

import math

import torch
from torch import Tensor

from .body import SEGMENTS, check_segments, segment_lengths
from .checks import check_float_tensor, check_int, check_number
from .observations import check_pose_matrix, check_sequence
from .rigid import make_transform, nearest_rotation, so3_exp

__all__ = ["segment_basis", "body_markers", "fit_segments", "body_from_ratios", "check_known_heights",
           "estimate_bodies", "imitate_through_bodies", "RATIO_SIGMA", "SUPPORT_FRACTION",
           "HEIGHT_NOISE", "CONTRADICTION_SIGMAS", "CAMERA_HEIGHT_STD_FACTOR"]

#: Prior std of each segment's ratio to the model (people's proportions differ by a few per cent;
#: the common scale is what the prior fixes).
RATIO_SIGMA = 0.1
#: A segment whose posterior std is above this fraction of the prior's is not supported by the
#: observation and keeps the model's length.
SUPPORT_FRACTION = 0.5

_BASIS: dict = {}


def segment_basis(humanoid) -> list:
    """The bodies ``humanoid.with_segment_lengths(k=2 x length)`` for each segment k of
    :data:`~torchmimesis.body.SEGMENTS` (cached per model)."""
    key = id(humanoid)
    hit = _BASIS.get(key)
    if hit is not None and hit[0] is humanoid:
        return hit[1]
    now = segment_lengths(humanoid)
    basis = [humanoid.with_segment_lengths(**{k: 2.0 * now[k]}) for k in SEGMENTS]
    if len(_BASIS) > 8:
        _BASIS.clear()
    _BASIS[key] = (humanoid, basis)
    return basis


def body_markers(humanoid, theta: Tensor, ratios: Tensor) -> Tensor:
    """Markers ``[..., K, 3]`` of the body with segment ratios ``ratios [6]`` (to ``humanoid``,
    in :data:`~torchmimesis.body.SEGMENTS` order) at joint angles ``theta [..., J]``."""
    p0 = humanoid.marker_positions(theta)
    out = p0.clone()
    for r, b in zip(ratios.to(p0).unbind(0), segment_basis(humanoid)):
        out = out + (r - 1.0) * (b.marker_positions(theta) - p0)
    return out


def body_from_ratios(humanoid, ratios: dict):
    """``humanoid`` with each named segment's length times ``ratios[name]``.

    Raises:
        TypeError: ``ratios`` not a dict; ValueError: an unknown segment name, a ratio that is not
        a positive finite number.
    """
    ratios = check_segments(ratios, "ratios", "ratio")
    now = segment_lengths(humanoid)
    return humanoid.with_segment_lengths(**{k: now[k] * v for k, v in ratios.items() if v != 1.0})


def fit_segments(uv: Tensor, visible: Tensor, theta: Tensor, humanoid, camera, T0: Tensor, noise_px: float = 1.0,
                 ratio_sigma: float = RATIO_SIGMA, limb_sigma_m: float = 0.03, iterations: int = 12) -> dict:
    """The segment ratios and the pose that best reproject a sequence's visible markers.

    Args:
        uv: ``[T, K, 2]`` pixels; visible: bool ``[T, K]``; theta: ``[T, J]`` joint angles (the
            imitation's); humanoid, camera: the model body and the camera; T0: ``[4, 4]`` the
            starting pose.
        noise_px: pixel noise std (at least 0.5 px is used); ratio_sigma: prior std of each
            ratio; limb_sigma_m: expected error (m) of a limb marker under ``theta``, added to
            the pixel noise at the marker's depth.

    Returns:
        dict ``ratios [6]`` (1 for a segment the observation does not support), ``ratio_std
        [6]`` (posterior), ``supported`` (bool ``[6]``), ``T_CD [4, 4]``, ``rms_px`` (all visible
        markers under the fit), ``rms_px_model`` (under ``T0`` and the model body),
        ``camera_height`` (m, in the fitted body's units: the camera above the floor under its
        feet) and ``camera_height_std`` (its std from the fit's covariance, scaled by the misfit
        beyond the pixel noise).

    Raises:
        ValueError: bad shapes, options, or a start that puts markers behind the camera.
    """
    check_sequence(uv, visible, humanoid.n_markers)
    check_float_tensor(theta, "theta", ndim=2, shape=f"[T, {humanoid.n_joints}]", finite=True)
    if tuple(theta.shape) != (uv.shape[0], humanoid.n_joints):
        raise ValueError(f"theta must have shape [{uv.shape[0]}, {humanoid.n_joints}], got {list(theta.shape)}")
    check_pose_matrix(T0, "T0")
    noise_px = check_number(noise_px, "noise_px", low=0.0)
    ratio_sigma = check_number(ratio_sigma, "ratio_sigma", low=0.0, low_open=True)
    limb_sigma_m = check_number(limb_sigma_m, "limb_sigma_m", low=0.0, low_open=True)
    check_int(iterations, "iterations", low=0)
    dt = torch.float64
    h = humanoid if humanoid.dtype == dt and humanoid.device.type == "cpu" else humanoid.to(device="cpu", dtype=dt)
    cam = camera.to(dtype=dt, device="cpu")
    th = theta.detach().to("cpu", dt)
    vis = visible.cpu()
    p0 = h.marker_positions(th)                                              # [T, K, 3]
    D = torch.stack([b.marker_positions(th) - p0 for b in segment_basis(h)])  # [6, T, K, 3]
    P0, Dv = p0[vis], D[:, vis]                                              # [n, 3], [6, n, 3]
    U = uv.detach().to("cpu", dt)[vis]
    static = torch.zeros(h.n_markers, dtype=torch.bool)
    static[h.static_marker_indices.cpu()] = True
    is_static = static.unsqueeze(0).expand_as(vis)[vis]
    f_px = float(cam.focal) / float(cam.pixel_size.reshape(-1)[0])
    sig = max(noise_px, 0.5)
    T0 = T0.detach().to("cpu", dt)
    R, t = T0[:3, :3].clone(), T0[:3, 3].clone()
    z = (P0 @ R.T + t)[:, 2]
    if not bool((z > 0).all()):
        raise ValueError("T0: the starting pose puts markers behind the camera")
    w = torch.where(is_static, torch.full_like(z, 1.0 / sig), 1.0 / torch.sqrt(sig ** 2 + (f_px * limb_sigma_m / z) ** 2))
    n_par = 12

    def residuals(x, R, t, r):
        """``x [B, 12]`` increments (rotation, translation, ratios) -> ``[B, 2n + 6]``."""
        Rn = so3_exp(x[:, :3]) @ R
        rr = r + x[:, 6:]                                                    # [B, 6]
        P = P0 + torch.einsum("bk,knc->bnc", rr - 1.0, Dv)                   # [B, n, 3]
        pc = P @ Rn.transpose(-1, -2) + (t + x[:, 3:6]).unsqueeze(-2)
        e = ((cam.project(pc, check=False) - U) * w.unsqueeze(-1)).reshape(x.shape[0], -1)
        return torch.cat([e, (rr - 1.0) / ratio_sigma], 1)

    r = torch.ones(6, dtype=dt)
    eps = 1e-6
    E = torch.eye(n_par, dtype=dt) * eps
    probes = torch.cat([torch.zeros(1, n_par, dtype=dt), E, -E])
    lam = 1e-3
    cost0 = float(residuals(probes[:1], R, t, r)[0].square().sum())
    for _ in range(iterations):
        rr = residuals(probes, R, t, r)
        r0 = rr[0]
        Jm = ((rr[1:n_par + 1] - rr[n_par + 1:]) / (2 * eps)).T            # [2n + 6, 12]
        H = Jm.T @ Jm
        g = Jm.T @ r0
        step = -torch.linalg.solve(H + lam * torch.diag(torch.diagonal(H)) + 1e-12 * torch.eye(n_par, dtype=dt), g)
        if not bool(torch.isfinite(step).all()):
            break
        r1 = residuals(step.unsqueeze(0), R, t, r)[0]
        if float(r1.square().sum()) < float(r0.square().sum()):
            R = so3_exp(step[:3]) @ R
            t = t + step[3:6]
            r = r + step[6:]
            lam = max(lam / 3, 1e-6)
            if float(step.abs().max()) < 1e-9:
                break
        elif lam > 1e8:
            break
        else:
            lam *= 10
    rr = residuals(probes, R, t, r)
    Jm = ((rr[1:n_par + 1] - rr[n_par + 1:]) / (2 * eps)).T
    n_obs = rr.shape[1] - 6
    chi2 = float(rr[0, :n_obs].square().sum()) / max(n_obs - n_par, 1)    # misfit beyond the pixel noise
    cov = torch.linalg.inv(Jm.T @ Jm) * max(chi2, 1.0)                     # [12, 12] (rotation, translation, ratios)
    std = cov.diagonal()[6:].clamp_min(0).sqrt()
    supported = std < SUPPORT_FRACTION * ratio_sigma
    ratios = torch.where(supported, r, torch.ones_like(r))
    T = make_transform(nearest_rotation(R), t)
    zero_th = torch.zeros(h.n_joints, dtype=dt)
    floor0 = h.marker_positions(zero_th)                                     # [K, 3] zero pose
    Dz = torch.stack([b.marker_positions(zero_th) - floor0 for b in segment_basis(h)])

    def cam_height(x):
        """The camera's height above the floor of the returned body (the supported ratios; the
        others 1) under the increments ``x [12]``."""
        Rn = so3_exp(x[:3]) @ R
        c = -Rn.T @ (t + x[3:6])
        zero = floor0 + torch.einsum("k,knc->nc", torch.where(supported, r + x[6:], 1.0) - 1.0, Dz)
        return float(c[2] - zero[:, 2].min())

    g = torch.tensor([(cam_height(e) - cam_height(-e)) / (2 * eps) for e in E], dtype=dt)
    hc_std = float((g @ cov @ g).clamp_min(0).sqrt())

    def rms(T_, ratios_):
        P = P0 + torch.einsum("k,knc->nc", ratios_ - 1.0, Dv)
        pc = P @ T_[:3, :3].T + T_[:3, 3]
        return float((cam.project(pc, check=False) - U).square().sum(-1).mean().sqrt())

    return {"ratios": ratios, "ratio_std": std, "supported": supported, "T_CD": T, "rms_px": rms(T, ratios),
            "rms_px_model": rms(T0, torch.ones(6, dtype=dt)), "camera_height": cam_height(torch.zeros(n_par, dtype=dt)),
            "camera_height_std": hc_std}


# ----------------------------------------------------------------------------- the imitation
#: Relative std of a known demonstrator height (a stated height, the head's top taken as
#: ``body_height`` defines it).
HEIGHT_NOISE = 0.03
#: A known height is reported as contradicting the observation beyond this many combined stds.
CONTRADICTION_SIGMAS = 3.0
#: The fit's covariance takes the generated joint angles as exact; on synthetic demonstrators
#: (bodies 0.85-1.15, 5 % jitter, random views, 1 px) the camera height's errors are about twice
#: the std it gives, so that std is taken this many times.
CAMERA_HEIGHT_STD_FACTOR = 2.0


def _per_sequence(value, B: int, name: str) -> list:
    """``value`` (None, a number, or a list of B numbers or None) as a list of B positive floats or
    None."""
    if value is None:
        return [None] * B
    if isinstance(value, (list, tuple)):
        if len(value) != B:
            raise ValueError(f"{name}: expected one value per sequence ({B}), got {len(value)}")
        return [None if v is None else check_number(v, f"{name}[{i}]", low=0.0, low_open=True)
                for i, v in enumerate(value)]
    v = check_number(value, name, low=0.0, low_open=True)
    return [v] * B


def check_known_heights(camera_height, height, B: int) -> tuple[list, list]:
    """The known camera heights and demonstrator heights (m) of B sequences, each None, one
    positive number for all, or a list of B (numbers or None).

    Raises:
        TypeError / ValueError naming the argument: not a positive finite number, not one per
        sequence.
    """
    return _per_sequence(camera_height, B, "camera_height"), _per_sequence(height, B, "height")


def _scale(fit: dict, body, camera_height, height) -> dict:
    """The overall scale of the fitted ``body`` from what is known, with a warning where the known
    demonstrator height contradicts the known camera height beyond their noise."""
    from .body import body_height

    out = {"scale": None, "height_m": None, "from": None}
    h_body = body_height(body)
    if camera_height is not None:
        hc = fit["camera_height"]
        if not hc > 1e-6:
            raise ValueError(f"camera_height: the fitted pose puts the camera {hc:.3f} m above the floor; a known "
                             f"camera height cannot scale it")
        s = camera_height / hc
        out.update(scale=s, height_m=s * h_body, **{"from": "camera_height"})
        if height is not None:
            rel = math.sqrt((CAMERA_HEIGHT_STD_FACTOR * fit["camera_height_std"] / hc) ** 2 + HEIGHT_NOISE ** 2)
            out["height_std_m"] = rel * s * h_body
            if abs(math.log(height / (s * h_body))) > CONTRADICTION_SIGMAS * rel:
                out["warning"] = (f"height: the known {height:.3f} m contradicts the {s * h_body:.3f} m the known "
                                  f"camera height gives (std {rel * s * h_body:.3f} m); the camera height's "
                                  f"scale is kept")
    elif height is not None:
        out.update(scale=height / h_body, height_m=height, **{"from": "height"})
    if out["scale"] is not None and not 0.5 < out["scale"] < 2.0:
        what = "camera_height" if out["from"] == "camera_height" else "height"
        raise ValueError(f"{what}: the known {camera_height if what == 'camera_height' else height} m makes the "
                         f"demonstrator {out['scale']:.2f} times the model body; expected within (0.5, 2) "
                         f"(a height in metres?)")
    return out


def _reprojection_rms(uv, visible, theta, body, camera, T_CD) -> float:
    dt = torch.float64
    h = body if body.dtype == dt and body.device.type == "cpu" else body.to(device="cpu", dtype=dt)
    cam = camera.to(dtype=dt, device="cpu")
    T = T_CD.detach().to("cpu", dt)
    vis = visible.cpu()
    p = h.marker_positions(theta.detach().to("cpu", dt))[vis]
    e = cam.project(p @ T[:3, :3].T + T[:3, 3], check=False) - uv.detach().to("cpu", dt)[vis]
    return float(e.square().sum(-1).mean().sqrt())


def _child(mim, body):
    """A recognizer of ``mim``'s symbols, camera and options for ``body`` (a few kept per
    recognizer: the last bodies fitted)."""
    import dataclasses

    cache = mim.__dict__.setdefault("_body_children", {})
    key = (str(mim.device),) + tuple(round(v, 6) for v in segment_lengths(body).values())
    child = cache.pop(key, None)
    if child is None:
        cfg = dataclasses.replace(mim.config, body_fit=False, progress=False)
        child = type(mim)(mim.joint_symbols, body, mim.camera, cfg)
    cache[key] = child
    while len(cache) > 4:
        cache.pop(next(iter(cache)))
    return child


def _model_recognizer(mim):
    """``mim`` without the body fit: a shallow copy (the same symbols and view cache)."""
    import copy
    import dataclasses

    base = mim.__dict__.get("_model_recognizer")
    if (base is None or base.config != dataclasses.replace(mim.config, body_fit=False) or base.views is not mim.views
            or base.cartesian is not mim.cartesian):
        base = copy.copy(mim)
        base.__dict__.pop("_body_children", None)
        base.__dict__.pop("_model_recognizer", None)
        base.config = dataclasses.replace(mim.config, body_fit=False)
        mim.__dict__["_model_recognizer"] = base
    return base


def imitate_through_bodies(mim, seqs: list, strategy: str, T_CD, T_CD_estimated: bool, max_memory, camera_height,
                           height) -> list:
    """:meth:`Mimesis.imitate_batch <torchmimesis.mimesis.Mimesis.imitate_batch>` of checked
    ``seqs`` (``(uv, visible)`` pairs) with the model body, then :func:`estimate_bodies`."""
    cams, heights = check_known_heights(camera_height, height, len(seqs))
    results = _model_recognizer(mim).imitate_batch([u for u, _ in seqs], [v for _, v in seqs], strategy=strategy,
                                                   T_CD=T_CD, T_CD_estimated=T_CD_estimated, max_memory=max_memory)
    return estimate_bodies(mim, seqs, results, strategy, cams, heights)


def estimate_bodies(mim, seqs: list, results: list, strategy: str, camera_height=None, height=None) -> list:
    """The imitations of ``seqs`` (``(uv [T, K, 2], visible [T, K])`` pairs) through each
    demonstrator's fitted body.

    Per sequence: the segment ratios and the pose are fitted to its markers under the model-body
    imitation ``results[i]``'s joint angles (:func:`fit_segments`); where the observation supports
    some ratio, the joint-space symbols are converted through the fitted body (the ratios' posterior
    mean under their prior, which shrinks a ratio the data hardly tell towards 1) and the sequence
    is imitated again under the fitted pose; then the joint angles are refined through the body
    (:func:`~torchmimesis.body_refine.refine_joint_angles`).
    The result is kept only when it reprojects the visible markers better than the model body's;
    otherwise ``results[i]`` is returned with ``body["fitted"] = False``.

    Returns:
        list of :class:`~torchmimesis.mimesis.Imitation` with ``body``: ``humanoid`` (the body,
        in metres when a scale is known, else divided by the unknown scale), ``segments`` (its
        lengths, m), ``ratios`` / ``ratio_std`` / ``supported`` (per segment, to the model),
        ``fitted`` (whether the fitted body was used), ``reprojection_rms_px`` and
        ``model_reprojection_rms_px``, and ``scale``, ``height_m``, ``from`` (None unless a
        height is known), ``warning`` (a known height that contradicts the known camera height).

    Raises:
        ValueError: bad known heights (naming them), or heights that make an implausible body.
    """
    import dataclasses

    from .body import camera_height as _camera_height
    from .body_refine import refine_joint_angles
    from .decode import gaussian_smooth
    from .sequence_pose import refine_pose_with_motion

    cams, heights = check_known_heights(camera_height, height, len(seqs))
    model, camera = mim.humanoid, mim.camera
    C = mim.cartesian
    noise = mim.config.noise_px
    out = []
    for (u, v), r0, ch, hh in zip(seqs, results, cams, heights):
        try:
            fit = fit_segments(u, v, r0.joint_angles.to(model.dtype), model, camera, r0.T_CD, noise_px=noise)
        except ValueError as exc:       # the imitation puts markers behind the camera: the model body
            out.append(_model_body(r0, model, camera, ch, hh, str(exc)))
            continue
        use_body = bool(fit["supported"].any())
        body, r1, T1 = model, r0, r0.T_CD
        if use_body:
            body = body_from_ratios(model, dict(zip(SEGMENTS, fit["ratios"].tolist())))
            T1 = fit["T_CD"].to(r0.T_CD)
            r1 = _child(mim, body).imitate_batch([u], [v], strategy=strategy, T_CD=[T1])[0]
        k = r1.index
        th, _ = refine_joint_angles(u, v, r1.joint_angles.to(model.dtype), r1.states, T1, body, camera,
                                    C.joint_means[k], C.joint_covars[k], torch.log(C.weights[k].to(C.joint_means)),
                                    noise_px=noise)
        if mim.config.smoothing > 0:
            th = gaussian_smooth(th.unsqueeze(0), [th.shape[0]], mim.config.smoothing)[0]
        # the pose again under the refined joint angles: the fit's pose took the model-body
        # imitation's joint angles, whose errors tilt it, and the tilt times the distance is the
        # camera's error in height (the scale a known camera height gives)
        T1 = refine_pose_with_motion(T1, u, v, th.to(model.dtype), body, camera, noise_px=noise)
        rms = _reprojection_rms(u, v, th, body, camera, T1)
        rms0 = _reprojection_rms(u, v, r0.joint_angles, model, camera, r0.T_CD)
        accepted = rms < rms0
        if accepted:
            fit = dict(fit, camera_height=_camera_height(T1, body))
        else:
            body, r1, T1, th, rms = model, r0, r0.T_CD, r0.joint_angles, rms0
        info = {"ratios": dict(zip(SEGMENTS, fit["ratios"].tolist())),
                "ratio_std": dict(zip(SEGMENTS, fit["ratio_std"].tolist())),
                "supported": [s for s, ok in zip(SEGMENTS, fit["supported"].tolist()) if ok],
                "fitted": accepted and body is not model, "reprojection_rms_px": rms,
                "model_reprojection_rms_px": rms0}
        info.update(_scale(fit if accepted else _model_fit(fit, u, v, r0, model, camera, noise), body, ch, hh))
        T_out = T1.clone()
        if info["scale"] is not None:
            T_out[:3, 3] = T_out[:3, 3] * info["scale"]
            body = body.scaled(info["scale"])
        info["humanoid"] = body
        info["segments"] = segment_lengths(body)
        d = dict(r1.diagnostics)
        d.update({"body_fitted": info["fitted"], "body_reprojection_rms_px": rms,
                  "body_model_reprojection_rms_px": rms0})
        if "warning" in info:
            d["body_warning"] = info["warning"]
        out.append(dataclasses.replace(r1, joint_angles=th.to(r1.joint_angles), T_CD=T_out, diagnostics=d,
                                       body=info))
    return out


def _model_body(r0, model, camera, camera_height_m, height, reason: str):
    """``r0`` as it is, with the model body (where no fit could be made: ``reason``)."""
    import dataclasses

    from .body import camera_height as _camera_height

    info = {"ratios": dict.fromkeys(SEGMENTS, 1.0), "ratio_std": dict.fromkeys(SEGMENTS, float("nan")),
            "supported": [], "fitted": False, "reprojection_rms_px": float("nan"),
            "model_reprojection_rms_px": float("nan")}
    info.update(_scale({"camera_height": _camera_height(r0.T_CD, model), "camera_height_std": 0.0}, model,
                       camera_height_m, height))
    T = r0.T_CD.clone()
    body = model
    if info["scale"] is not None:
        T[:3, 3] = T[:3, 3] * info["scale"]
        body = model.scaled(info["scale"])
    info["humanoid"], info["segments"] = body, segment_lengths(body)
    d = dict(r0.diagnostics, body_fitted=False, body_fit_error=reason[:200])
    if "warning" in info:
        d["body_warning"] = info["warning"]
    return dataclasses.replace(r0, T_CD=T, diagnostics=d, body=info)


def _model_fit(fit: dict, uv, visible, r0, model, camera, noise) -> dict:
    """The camera height (and its std) under the model body and ``r0``'s pose, where the fitted
    body was not kept (no step taken; the ratios held at 1 by a rigid prior)."""
    return fit_segments(uv, visible, r0.joint_angles.to(model.dtype), model, camera, r0.T_CD, noise_px=noise,
                        ratio_sigma=1e-6, iterations=0)
