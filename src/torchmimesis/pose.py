"""The demonstrator's pose T_CD from the 2D pixels of his static (trunk) markers (paper V-A).

Two estimators, batched over any leading dims (no Python loop over frames):

``method="paper"`` follows section V-A. Each visible static marker's pixel is backprojected to a
ray d_i = (dx_i, dy_i, focal) (eq 5-7, 15). The rough scale k = min_ij D_model(i, j) / |d_i - d_j|
(eq 16) puts every marker at p_i = k d_i. Then per-marker scale factors are refined by successive
over-relaxation: sweeping over the markers, h* = argmin_h W(h) = sum_j (|h p_i - p_j|^2 -
D_model(i, j)^2)^2 (eq 17; the exact global minimiser of this quartic, from the roots of its
cubic derivative) and k_i <- k_i (1 + omega (h* - 1)) (eq 18 over-relaxed), until every |h* - 1| is
below `sor_tol`, plus after each sweep one exact common-scale step (the slow mode of the
marker-wise relaxation). W has a second local minimum for the nearly planar trunk (the depth-
flipped configuration), so the relaxation is restarted from the mirror image of its first
solution and the smaller total W wins. The frame follows eq 19-22 from the waist, left hip and chest (made the nearest
proper rotation, and mapped through the same frame of the model so that any model works); when one
of those three is hidden, any three or more visible non-collinear static markers give the
rotation and translation by Kabsch's least-squares fit between the model's static marker
positions and the recovered 3D points.

``method="refined"`` (default) runs a Levenberg-Marquardt refinement of the full 6-DOF pose
minimising the squared reprojection error of all visible static markers through the distorted
camera (analytic Jacobians, right-multiplied so(3) x R^3 update, Marquardt damping, at most
`lm_iterations` iterations with per-pose accept/reject): the maximum-likelihood pose under
isotropic Gaussian pixel noise. The six static markers are coplanar (the trunk plane), whose
reprojection error has a second, mirrored local minimum, so LM starts from three poses at once
(the paper's estimate, the mirror SOR solution, the rough-scale fit of eq 16), keeps the lowest
cost, and tries once more from the depth-flipped image of the best pose.

``reduce="sequence"`` treats the last batch dim of `uv` as the frames of one sequence with one
fixed pose (the data has no root motion): frames with fewer than three usable static markers are
skipped; "refined" runs a joint LM over every used frame's markers, started from the per-frame
refined pose that best explains the whole sequence; "paper" returns a robust mean of the per-frame
paper estimates (component-wise median of the translations, nearest rotation to the
element-wise median of the rotation matrices).

The per-sequence poses and their mirrored hypotheses are in :mod:`torchmimesis.sequence_pose`.

The pure pieces are in their own modules: the depths along the rays (eq 16-18,
:mod:`torchmimesis.pose_scales`), the frame and Kabsch's fit (eq 19-22,
:mod:`torchmimesis.pose_frame`), the Levenberg-Marquardt refinement and its multi-start
(:mod:`torchmimesis.pose_refine`); here the checks and the steps of :func:`estimate_pose`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import torch

from .camera import Camera
from .checks import check_bool_tensor, check_float_tensor, check_int, check_number
from .pose_frame import frame_from_three, kabsch
from .pose_refine import _lm, _lm_multi_start, _residuals
from .pose_scales import _necker_start, _total_w, rough_scale, sor_scales
from .rigid import check_rigid, make_transform, nearest_rotation

__all__ = ["estimate_pose", "PoseInfo", "reprojection_error"]


_PAPER_MARKERS = ("waist", "l_hip", "chest")


@dataclass
class PoseInfo:
    """Diagnostics of `estimate_pose` (shapes: [...] = the batch shape of the returned T_CD).

    Attributes:
        reprojection_rms_px: [...] RMS over used markers of the pixel distance between observed
            and reprojected static markers (NaN where invalid).
        n_markers: [...] long, static markers used per frame ("frame") or in total ("sequence").
        markers_used: [..., S] bool per frame ("frame") or [..., T, S] ("sequence").
        valid: [...] bool, False where no pose could be estimated (only with on_invalid="nan";
            the transform is all NaN there).
        n_frames: [...] long, frames used per sequence ("sequence"), else None.
        T_paper: [..., 4, 4] the paper method's estimate (the refined one's start).
        sor_sweeps: SOR sweeps run; lm_iterations: LM iterations run (0 for "paper").
        method, reduce: as requested.
    """
    reprojection_rms_px: torch.Tensor
    n_markers: torch.Tensor
    markers_used: torch.Tensor
    valid: torch.Tensor
    n_frames: torch.Tensor | None
    T_paper: torch.Tensor
    sor_sweeps: int
    lm_iterations: int
    method: str
    reduce: str


# ---------------------------------------------------------------------------------- checks
def _frames_str(idx, shape):
    idx = idx.flatten().nonzero()[:, 0].tolist()
    coords = [tuple(int(c) for c in torch.unravel_index(torch.tensor(i), shape)) if len(shape) > 1
              else int(i) for i in idx[:8]]
    more = f" and {len(idx) - 8} more" if len(idx) > 8 else ""
    return f"{coords}{more}"


def _model_geometry(model):
    """Pairwise distances [S, S] and per-subset degeneracy helper."""
    return torch.linalg.vector_norm(model[:, None] - model[None], dim=-1)


def _spread_rank2(points, mask):
    """Second singular value of the masked, centred point sets: [N, S, 3] -> [N]."""
    w = mask.to(points.dtype)
    n = w.sum(-1).clamp(min=1)
    c = (w[..., None] * points).sum(-2) / n[..., None]
    X = (points - c[..., None, :]) * w[..., None]
    return torch.linalg.svdvals(X)[..., 1]


def _check_static_model(humanoid) -> None:
    lacks = [a for a in ("static_marker_names", "static_marker_indices", "static_marker_positions")
             if not hasattr(humanoid, a)]
    if lacks:
        raise TypeError(f"humanoid: expected a Humanoid (lacks {', '.join(lacks)}), got {type(humanoid).__name__}")


# ---------------------------------------------------------------------------------- public
def estimate_pose(uv: torch.Tensor, visible: torch.Tensor, humanoid, camera: Camera,
                  method: str = "refined", reduce: str = "frame", return_info: bool = False,
                  on_invalid: str = "raise", omega: float = 1.2, sor_tol: float = 1e-10,
                  max_sweeps: int | None = None, lm_iterations: int = 50):
    """Estimate T_CD from the pixels of the visible static markers.

    Args:
        uv: [..., K, 2] pixels of all K = humanoid.n_markers markers (or of the S static ones).
        visible: [..., K] bool, True = observed (hidden markers' pixels are ignored, NaN allowed).
        humanoid: exposes `static_marker_names`, `static_marker_indices`, `static_marker_positions()`.
        camera: the calibrated `Camera` (same dtype and device as `uv`).
        method: "refined" (paper + 6-DOF Levenberg-Marquardt on the reprojection error) or "paper".
        reduce: "frame" (one pose per frame) or "sequence" (one pose per sequence; the last batch
            dim of `uv` is time; frames with fewer than 3 usable static markers are skipped).
        return_info: also return a `PoseInfo`.
        on_invalid: "raise" (ValueError naming the frames) or "nan" (NaN transform, valid=False)
            for frames ("frame") / sequences ("sequence") without three usable static markers.
        omega, sor_tol, max_sweeps: the SOR of eq 17-18 (max_sweeps None: 1000 for "paper",
            30 for "refined", whose LM needs only the right basin).
        lm_iterations: LM iteration limit (stops earlier once converged).

    Returns:
        T_CD [..., 4, 4] ("frame") or [...minus the time dim, 4, 4] ("sequence"), and the PoseInfo
        when `return_info`.

    Raises:
        ValueError: fewer than three visible static markers, only collinear or coincident static
            markers (in the model or as pixels), NaN pixels marked visible, pixels whose rays do
            not point in front of the camera, recovered points behind the camera, bad shapes.
        TypeError: non-tensor or non-float uv, non-bool visible, dtype mismatch with the camera.
    """
    omega = _check_options(method, reduce, on_invalid, omega, sor_tol, max_sweeps, lm_iterations, return_info)
    _check_inputs(uv, visible, humanoid, camera)
    names, uvf, visf, batch = _static_observations(uv, visible, humanoid, reduce)
    S = len(names)
    dt, dev = uv.dtype, uv.device
    uvz, rays = _static_rays(uvf, visf, batch, names, camera)
    model = humanoid.static_marker_positions().to(device=dev, dtype=dt)
    if tuple(model.shape) != (S, 3):
        raise ValueError(f"humanoid: static_marker_positions() should be [{S}, 3], "
                         f"got {list(model.shape)}")
    Dm = _model_geometry(model)
    scale = float(Dm.max()) if S > 1 else 1.0
    nvis, few, collinear, coincident = _unusable_frames(model, uvf, visf, scale)
    frame_invalid = few | collinear | coincident
    if reduce == "frame" and on_invalid == "raise" and bool(frame_invalid.any()):
        _raise_unusable(few, collinear, coincident, nvis, visf, names, batch)
    use = visf & ~frame_invalid[:, None]
    if max_sweeps is None:
        max_sweeps = 1000 if method == "paper" else 30
    paper = _paper_poses(rays, Dm, use, model, names, omega, sor_tol, max_sweeps)
    if reduce == "frame":
        return _frame_poses(paper, frame_invalid, use, uvz, model, camera, method, lm_iterations, batch,
                            return_info)
    return _sequence_poses(paper, frame_invalid, use, nvis, uvz, model, camera, method, on_invalid,
                           lm_iterations, batch, return_info)


# -------------------------------------------------------------------------- estimate_pose's steps
def _check_options(method, reduce, on_invalid, omega, sor_tol, max_sweeps, lm_iterations, return_info) -> float:
    """The options of :func:`estimate_pose`; returns ``omega`` as a float."""
    if method not in ("refined", "paper"):
        raise ValueError(f"method: expected 'refined' or 'paper', got {method!r}")
    if reduce not in ("frame", "sequence"):
        raise ValueError(f"reduce: expected 'frame' or 'sequence', got {reduce!r}")
    if on_invalid not in ("raise", "nan"):
        raise ValueError(f"on_invalid: expected 'raise' or 'nan', got {on_invalid!r}")
    omega = check_number(omega, "omega", low=0.0, high=2.0, low_open=True, high_open=True)
    check_number(sor_tol, "sor_tol", low=0.0)
    if max_sweeps is not None:
        check_int(max_sweeps, "max_sweeps", low=1)
    check_int(lm_iterations, "lm_iterations", low=0)
    if not isinstance(return_info, bool):
        raise TypeError(f"return_info must be True or False, got {return_info!r}")
    return omega


def _check_inputs(uv, visible, humanoid, camera) -> None:
    """The kinds, devices and dtypes of :func:`estimate_pose`'s pixels, visibility, body and camera."""
    if not isinstance(camera, Camera):
        raise TypeError(f"camera: expected a torchmimesis Camera, got {type(camera).__name__}")
    _check_static_model(humanoid)
    if not isinstance(uv, torch.Tensor) or not uv.is_floating_point():
        raise TypeError(f"uv: expected a floating-point tensor, got "
                        f"{getattr(uv, 'dtype', type(uv).__name__)}")
    if not isinstance(visible, torch.Tensor) or visible.dtype != torch.bool:
        raise TypeError(f"visible: expected a bool tensor, got "
                        f"{getattr(visible, 'dtype', type(visible).__name__)}")
    if uv.device != camera.device or visible.device != uv.device:
        raise ValueError(f"uv/visible/camera: device mismatch ({uv.device}, {visible.device}, "
                         f"{camera.device})")
    if uv.dtype != camera.dtype:
        raise TypeError(f"uv: has dtype {uv.dtype} but the camera has {camera.dtype}; "
                        f"use camera.to(dtype=...)")


def _static_observations(uv, visible, humanoid, reduce):
    """The static markers' pixels and visibility, flattened over the batch: ``(names, uvf [N, S, 2],
    visf [N, S], batch)``, ``batch`` the leading shape of ``uv`` (``N`` its product); bad shapes raise."""
    names = list(humanoid.static_marker_names)
    sidx = torch.as_tensor(humanoid.static_marker_indices, device=uv.device).long()
    S = len(names)
    n_markers = getattr(humanoid, "n_markers", None)
    if uv.ndim < 2 or uv.shape[-1] != 2:
        raise ValueError(f"uv: expected shape [..., K, 2], got {list(uv.shape)}")
    K = uv.shape[-2]
    if K not in (n_markers, S):
        raise ValueError(f"uv: expected {n_markers} markers (or the {S} static ones) in dim -2, "
                         f"got shape {list(uv.shape)}")
    if tuple(visible.shape) != tuple(uv.shape[:-1]):
        raise ValueError(f"visible: expected shape {list(uv.shape[:-1])} (uv without its last "
                         f"dim), got {list(visible.shape)}")
    if reduce == "sequence" and uv.ndim < 3:
        raise ValueError(f"uv: reduce='sequence' needs [..., T, K, 2], got {list(uv.shape)}")
    if reduce == "sequence" and uv.shape[-3] == 0:
        raise ValueError(f"uv: reduce='sequence' needs at least one frame (T >= 1), got shape {list(uv.shape)}")
    if K != S or n_markers == S:
        uv_s, vis = uv.index_select(-2, sidx), visible.index_select(-1, sidx)
    else:
        uv_s, vis = uv, visible
    batch = uv_s.shape[:-2]
    uvf = uv_s.reshape(-1, S, 2)
    visf = vis.reshape(-1, S)
    return names, uvf, visf, batch


def _static_rays(uvf, visf, batch, names, camera):
    """``(uvz [N, S, 2], rays [N, S, 3])``: the pixels with the hidden ones at the principal point,
    and their backprojected rays; NaN pixels marked visible or rays that miss raise."""
    bad = visf & ~torch.isfinite(uvf).all(-1)
    if bool(bad.any()):
        raise ValueError(f"uv: NaN or inf pixels marked visible at frames "
                         f"{_frames_str(bad.any(-1), batch)} (markers "
                         f"{sorted({names[j] for j in bad.nonzero()[:, 1].tolist()})}); "
                         "need finite pixels wherever visible is True")
    uvz = torch.where(visf[..., None], uvf, camera.center.expand_as(uvf))
    rays = camera.backproject(uvz, check=False)
    miss = visf & ~torch.isfinite(rays).all(-1)
    if bool(miss.any()):
        raise ValueError(
            f"uv: rays that miss: visible pixels at frames {_frames_str(miss.any(-1), batch)} lie "
            f"beyond the camera's backprojectable radius ({camera.backproject_limit_px():.1f} px "
            "from the principal point), so their rays would point at or behind the camera; need "
            "pixels that a point in front of the camera can produce")
    return uvz, rays


def _unusable_frames(model, uvf, visf, scale):
    """Frames without three usable static markers, each ``[N]`` bool: ``(nvis, few, collinear,
    coincident)``: fewer than three visible, collinear in the model, two visible pixels coincident
    (``nvis`` the visible count)."""
    N, S = visf.shape
    dev = visf.device
    nvis = visf.sum(-1)
    few = nvis < 3
    spread = _spread_rank2(model.expand(N, S, 3), visf)
    collinear = ~few & (spread < 1e-6 * max(scale, 1e-30))
    same = ((uvf[:, :, None] - uvf[:, None]).abs().amax(-1) < 1e-9) \
        & visf[:, :, None] & visf[:, None] & ~torch.eye(S, dtype=torch.bool, device=dev)
    coincident = same.flatten(1).any(-1)
    return nvis, few, collinear, coincident


def _raise_unusable(few, collinear, coincident, nvis, visf, names, batch):
    """The ValueError of ``reduce="frame"``, ``on_invalid="raise"``, naming the unusable frames."""
    S = len(names)
    msg = []
    if bool(coincident.any()):
        msg.append(f"coincident static markers: two visible static markers share a pixel at "
                   f"frames {_frames_str(coincident, batch)}")
    if bool(few.any()):
        msg.append(f"fewer than three visible static markers at frames {_frames_str(few, batch)} "
                   f"(found {', '.join(str(n) for n in sorted(set(nvis[few].tolist())))} of the {S} static "
                   "markers visible; 3 are needed)")
    if bool(collinear.any()):
        j = int(collinear.nonzero()[0, 0])
        seen = [names[s] for s in range(S) if bool(visf[j, s])]
        msg.append(f"only collinear (or coincident) static markers at frames "
                   f"{_frames_str(collinear, batch)} (e.g. {seen})")
    raise ValueError("uv/visible: " + "; ".join(msg) + "; need at least three visible, "
                     "non-collinear static markers per frame (or reduce='sequence' / "
                     "on_invalid='nan' to skip such frames)")


class _PaperPoses(NamedTuple):
    """The paper method's poses of every frame, ``[N, 3, 3]`` / ``[N, 3]`` (section V-A): its estimate
    ``(R_p, t_p)``, the mirror SOR solution's and the rough-scale fit's (the refinement's other
    starts), the rough 3D centroid ``c_rough [N, 3]`` and the SOR sweeps run."""
    R_p: torch.Tensor
    t_p: torch.Tensor
    R_alt: torch.Tensor
    t_alt: torch.Tensor
    R_rough: torch.Tensor
    t_rough: torch.Tensor
    c_rough: torch.Tensor
    sweeps: int


def _paper_poses(rays, Dm, use, model, names, omega, sor_tol, max_sweeps) -> _PaperPoses:
    """Eq 16-22 on every usable frame at once: the rough scale, the SOR from it and from the mirror
    image of its solution (the smaller W wins), then the frame of the waist, left hip and chest
    where all three are used, else Kabsch's fit."""
    dt = rays.dtype
    k0 = rough_scale(rays, Dm, use)
    k0 = torch.where(torch.isfinite(k0), k0, torch.ones_like(k0))
    kA, sweeps = sor_scales(rays, Dm, use, k0, omega=omega, tol=sor_tol, max_sweeps=max_sweeps)
    # W has a second (mirror) local minimum for a nearly planar trunk: restart the relaxation from
    # the mirror image of the first solution and keep the smaller W.
    kB, sw2 = sor_scales(rays, Dm, use, _necker_start(kA, rays, use), omega=omega, tol=sor_tol,
                         max_sweeps=max_sweeps)
    sweeps += sw2
    WA, WB = _total_w(kA, rays, Dm, use), _total_w(kB, rays, Dm, use)
    firstA = ~(WB < WA)
    k = torch.where(firstA[:, None], kA, kB)
    k_alt = torch.where(firstA[:, None], kB, kA)
    P = k[..., None] * rays                                                  # [N, S, 3]
    Rk, tk = kabsch(model, P, use)
    R_alt, t_alt = kabsch(model, k_alt[..., None] * rays, use)
    P_rough = k0[:, None, None] * rays                                       # eq 16 points
    R_rough, t_rough = kabsch(model, P_rough, use)
    wu = use.to(dt)
    c_rough = (wu[..., None] * P_rough).sum(1) / wu.sum(-1).clamp(min=1)[:, None]
    try:
        i0, i1, i2 = (names.index(n) for n in _PAPER_MARKERS)
        have3 = use[:, i0] & use[:, i1] & use[:, i2]
        Fm = frame_from_three(model[i0], model[i1], model[i2])
        if abs(float(torch.linalg.det(Fm))) < 1e-9:
            raise ValueError
        Ps = torch.where(have3[:, None, None], P, model.expand_as(P))      # safe where unused
        Fo = frame_from_three(Ps[:, i0], Ps[:, i1], Ps[:, i2])
        R3 = nearest_rotation(Fo @ torch.linalg.inv(Fm))
        t3 = Ps[:, i0] - (R3 @ model[i0])
        R_p = torch.where(have3[:, None, None], R3, Rk)
        t_p = torch.where(have3[:, None], t3, tk)
    except ValueError:
        R_p, t_p = Rk, tk
    return _PaperPoses(R_p, t_p, R_alt, t_alt, R_rough, t_rough, c_rough, sweeps)


def _frame_poses(paper: _PaperPoses, frame_invalid, use, uvz, model, camera, method, lm_iterations, batch,
                 return_info):
    """``reduce="frame"``: one pose per frame, refined (``method="refined"``) from the paper's pose
    and the other starts; NaN where the frame is unusable."""
    R_p, t_p, R_alt, t_alt, R_rough, t_rough, c_rough, sweeps = paper
    dt, dev = uvz.dtype, uvz.device
    S = use.shape[-1]
    nanR = torch.full_like(R_p, float("nan"))
    R_p = torch.where(frame_invalid[:, None, None], nanR, R_p)
    t_p = torch.where(frame_invalid[:, None], torch.full_like(t_p, float("nan")), t_p)
    T_paper = make_transform(R_p, t_p)
    w = use.to(dt)[:, None]                                              # [N, 1, S]
    uvg = uvz[:, None]
    if method == "refined":
        R0 = torch.where(frame_invalid[:, None, None], torch.eye(3, dtype=dt, device=dev), R_p)
        t0 = torch.where(frame_invalid[:, None], torch.tensor([0, 0, 1.0], dtype=dt, device=dev), t_p)
        R, t, cost, its = _lm_multi_start([(R0, t0), (R_alt, t_alt), (R_rough, t_rough)],
                                          frame_invalid, model, uvg, w, camera, lm_iterations,
                                          c_rough)
        R = torch.where(frame_invalid[:, None, None], nanR, R)
        t = torch.where(frame_invalid[:, None], torch.full_like(t, float("nan")), t)
        T = make_transform(R, t)
    else:
        T, its = T_paper, 0
        cost = _residuals(R_p, t_p, model, uvg, w, camera)[2]
    nused = use.sum(-1)
    rms = torch.sqrt(cost / nused.clamp(min=1).to(dt))
    rms = torch.where(frame_invalid, torch.full_like(rms, float("nan")), rms)
    T = torch.where(frame_invalid[:, None, None], torch.full_like(T, float("nan")), T)
    T_paper = torch.where(frame_invalid[:, None, None], torch.full_like(T, float("nan")), T_paper)
    T = T.reshape(*batch, 4, 4)
    if not return_info:
        return T
    info = PoseInfo(rms.reshape(batch), nused.reshape(batch), use.reshape(*batch, S),
                    (~frame_invalid).reshape(batch), None, T_paper.reshape(*batch, 4, 4),
                    sweeps, its, method, "frame")
    return T, info


def _sequence_poses(paper: _PaperPoses, frame_invalid, use, nvis, uvz, model, camera, method, on_invalid,
                    lm_iterations, batch, return_info):
    """``reduce="sequence"``: one pose per sequence (the last batch dim is time): "paper" the robust
    mean of the frames' paper poses, "refined" a joint LM over every used frame started from the
    refined frame pose that best explains the whole sequence."""
    R_p, t_p, R_alt, t_alt, R_rough, t_rough, c_rough, sweeps = paper
    dt, dev = uvz.dtype, uvz.device
    N, S = use.shape
    Tn = batch[-1]
    sb = batch[:-1]
    G = N // Tn
    useg = use.reshape(G, Tn, S)
    fvalid = ~frame_invalid.reshape(G, Tn)
    nfr = fvalid.sum(-1)
    seq_invalid = nfr == 0
    if on_invalid == "raise" and bool(seq_invalid.any()):
        most = int(nvis.reshape(G, Tn).max(-1).values[seq_invalid].max())
        raise ValueError(f"uv/visible: fewer than three visible, non-collinear static markers in "
                         f"every frame of sequences {_frames_str(seq_invalid, sb) if sb else [0]} "
                         f"(at most {most} of the {S} static markers visible in a frame); "
                         "need at least one frame with three")
    Rg, tg = R_p.reshape(G, Tn, 3, 3), t_p.reshape(G, Tn, 3)
    Rnan = torch.where(fvalid[..., None, None], Rg, torch.full_like(Rg, float("nan")))
    tnan = torch.where(fvalid[..., None], tg, torch.full_like(tg, float("nan")))
    Rmed = torch.nan_to_num(torch.nanmedian(Rnan, dim=1).values)
    Rmed = torch.where(seq_invalid[:, None, None], torch.eye(3, dtype=dt, device=dev), Rmed)
    R_seq_p = nearest_rotation(Rmed)
    t_seq_p = torch.nan_to_num(torch.nanmedian(tnan, dim=1).values, nan=1.0)
    T_paper = make_transform(R_seq_p, t_seq_p)
    uvg = uvz.reshape(G, Tn, S, 2)
    wg = useg.to(dt)
    if method == "refined":
        # per-frame refinement, then the frame pose that best explains the whole sequence
        Rf0 = torch.where(fvalid.reshape(-1)[:, None, None], R_p, torch.eye(3, dtype=dt, device=dev))
        tf0 = torch.where(fvalid.reshape(-1)[:, None], t_p, torch.tensor([0, 0, 1.0], dtype=dt, device=dev))
        Rf, tf, _, _ = _lm_multi_start([(Rf0, tf0), (R_alt, t_alt), (R_rough, t_rough)],
                                       frame_invalid, model, uvz[:, None], use.to(dt)[:, None],
                                       camera, lm_iterations, c_rough)
        Rf, tf = Rf.reshape(G, Tn, 3, 3), tf.reshape(G, Tn, 3)
        C = min(Tn, 32)
        cand = torch.linspace(0, Tn - 1, C, device=dev).round().long()
        # prefer valid frames: sort frames so valid ones come first, then take C spread ones
        order = torch.argsort((~fvalid).to(torch.int8), dim=1, stable=True)
        nv = nfr.clamp(min=1)
        pick = (cand[None].to(dt) / max(Tn - 1, 1) * (nv[:, None] - 1).to(dt)).round().long()
        ci = torch.gather(order, 1, pick)                                    # [G, C]
        Rc = torch.gather(Rf, 1, ci[..., None, None].expand(G, C, 3, 3))
        tc = torch.gather(tf, 1, ci[..., None].expand(G, C, 3))
        _, _, cc = _residuals(Rc.reshape(G * C, 3, 3), tc.reshape(G * C, 3), model,
                              uvg.repeat_interleave(C, 0), wg.repeat_interleave(C, 0), camera)
        cc = torch.where(torch.isfinite(cc), cc, torch.full_like(cc, math.inf)).reshape(G, C)
        best = cc.argmin(1)
        Rs0 = Rc[torch.arange(G, device=dev), best]
        ts0 = tc[torch.arange(G, device=dev), best]
        R, t, cost, its = _lm(Rs0, ts0, model, uvg, wg, camera, lm_iterations)
    else:
        R, t, its = R_seq_p, t_seq_p, 0
        cost = _residuals(R, t, model, uvg, wg, camera)[2]
    nused = useg.sum((1, 2))
    rms = torch.sqrt(cost / nused.clamp(min=1).to(dt))
    R = torch.where(seq_invalid[:, None, None], torch.full_like(R, float("nan")), R)
    t = torch.where(seq_invalid[:, None], torch.full_like(t, float("nan")), t)
    rms = torch.where(seq_invalid, torch.full_like(rms, float("nan")), rms)
    T = make_transform(R, t)
    T = torch.where(seq_invalid[:, None, None], torch.full_like(T, float("nan")), T).reshape(*sb, 4, 4)
    if not return_info:
        return T
    T_paper = torch.where(seq_invalid[:, None, None], torch.full_like(T_paper, float("nan")), T_paper)
    info = PoseInfo(rms.reshape(sb), nused.reshape(sb), useg.reshape(*batch, S),
                    (~seq_invalid).reshape(sb), nfr.reshape(sb), T_paper.reshape(*sb, 4, 4),
                    sweeps, its, method, "sequence")
    return T, info


def reprojection_error(T_CD: torch.Tensor, uv: torch.Tensor, visible: torch.Tensor, humanoid,
                       camera: Camera) -> torch.Tensor:
    """Pixel distance between observed and reprojected static markers.

    Args:
        T_CD: [..., 4, 4] rigid transform (checked); uv: [..., K, 2]; visible: [..., K] bool
            (K = humanoid.n_markers or the S static markers).

    Returns:
        [..., S] distances in pixels, NaN where not visible.
    """
    check_rigid(T_CD, "T_CD")
    _check_static_model(humanoid)
    if not isinstance(camera, Camera):
        raise TypeError(f"camera: expected a torchmimesis Camera, got {type(camera).__name__}")
    check_float_tensor(uv, "uv", shape="[..., K, 2]")
    if uv.ndim < 2 or uv.shape[-1] != 2:
        raise ValueError(f"uv: expected shape [..., K, 2], got {list(uv.shape)}")
    check_bool_tensor(visible, "visible", shape=uv.shape[:-1], like="uv's [..., K]")
    S = len(humanoid.static_marker_names)
    if uv.shape[-2] != S:
        sidx = torch.as_tensor(humanoid.static_marker_indices, device=uv.device).long()
        uv, visible = uv.index_select(-2, sidx), visible.index_select(-1, sidx)
    model = humanoid.static_marker_positions().to(device=uv.device, dtype=uv.dtype)
    p = torch.einsum("...ij,sj->...si", T_CD[..., :3, :3], model) + T_CD[..., None, :3, 3]
    pr = camera.project(p, check=False)
    d = torch.linalg.vector_norm(pr - uv, dim=-1)
    return torch.where(visible, d, torch.full_like(d, float("nan")))
