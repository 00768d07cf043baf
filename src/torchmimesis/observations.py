"""What the camera pipeline takes in, checked at the door: the demonstrator model, the camera,
2D marker observations (one sequence or a batch) and demonstrator poses ``T_CD``.

Each check raises at once, naming the argument and what was expected (``TypeError`` for the
wrong kind of value, ``ValueError`` for the right kind out of range), so bad input never travels
into the geometry or the scoring. An observation is ``uv [T, K, 2]`` (float32 or float64 pixels)
with ``visible [T, K]`` (bool, True = observed): ``uv`` must be finite wherever ``visible`` is
True and may hold anything, NaN included, where it is False.
"""
from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor

from .checks import check_bool_tensor, check_finite, check_float_tensor, check_lengths
from .rigid import check_rigid

__all__ = ["check_humanoid", "check_camera", "check_sequence", "check_observation", "check_batch", "check_poses",
           "check_pose_matrix"]


def check_humanoid(humanoid, name: str = "humanoid") -> None:
    """``humanoid`` is a demonstrator model: a :class:`~torchmimesis.kinematics.Humanoid` or any
    object with its marker interface (TypeError naming ``name`` otherwise)."""
    need = ("n_joints", "n_markers", "marker_names", "static_marker_indices", "marker_positions",
            "static_marker_positions")
    missing = [a for a in need if not hasattr(humanoid, a)]
    if missing:
        raise TypeError(f"{name} must be a Humanoid (lacks {', '.join(missing)}), got {type(humanoid).__name__}")


def check_camera(camera, name: str = "camera") -> None:
    """``camera`` is a :class:`~torchmimesis.camera.Camera` (TypeError naming ``name`` otherwise)."""
    from .camera import Camera

    if not isinstance(camera, Camera):
        raise TypeError(f"{name} must be a torchmimesis Camera, got {type(camera).__name__}")


def check_sequence(uv, visible, n_markers: int, name: str = "uv") -> None:
    """One sequence: ``uv [T, K, 2]`` float32/float64 with T >= 1 and K = ``n_markers``, ``visible
    [T, K]`` bool, ``uv`` finite wherever ``visible`` is True. ``name`` names uv in the messages
    (``"uv[3]"`` names the mask ``"visible[3]"``)."""
    K = n_markers
    vname = "visible" + name[2:]
    check_float_tensor(uv, name, ndim=3, shape=f"[T, {K}, 2]")
    if uv.shape[-2:] != (K, 2):
        raise ValueError(f"{name} must have shape [T, {K}, 2], got {list(uv.shape)}")
    check_bool_tensor(visible, vname, shape=uv.shape[:-1], like=f"{name}'s [T, K]")
    if uv.shape[0] < 1:
        raise ValueError(f"{name} must have at least one frame (T >= 1), got shape {list(uv.shape)}")
    if not bool(torch.isfinite(uv[visible.to(uv.device)]).all()):
        check_finite(uv, name, where=visible.to(uv.device).unsqueeze(-1))


def check_observation(uv: Tensor, visible: Tensor, humanoid, camera, noise_px: float, name="uv") -> None:
    """One sequence to recognize: :func:`check_sequence` with K = ``humanoid.n_markers``, at least
    one visible marker, and visible pixels within reach of the camera's image (``5 %`` of its size
    plus ``5 noise_px`` outside it at most: a camera that does not match the observation)."""
    check_sequence(uv, visible, humanoid.n_markers, name)
    vname = "visible" + name[2:]
    if not visible.any():
        raise ValueError(f"{vname}: every marker is hidden in every frame; nothing to recognize")
    obs = uv[visible]
    W, H = (float(s) for s in camera.image_size)
    tol = 0.05 * max(W, H) + 5.0 * noise_px
    lo, hi = obs.min(0).values, obs.max(0).values
    if lo[0] < -tol or lo[1] < -tol or hi[0] > W + tol or hi[1] > H + tol:
        raise ValueError(
            f"{name}: visible pixels span u in [{lo[0]:.1f}, {hi[0]:.1f}], v in [{lo[1]:.1f}, {hi[1]:.1f}] "
            f"but the camera's image is {W:g} x {H:g}: camera does not match the observation")


def check_batch(uv, visible, lengths, check) -> list:
    """A batch of observations as a list of ``(uv [T_i, K, 2], visible [T_i, K])``.

    Args:
        uv, visible: non-empty lists of ``[T_i, K, 2]`` / ``[T_i, K]``, or padded ``[B, T, K, 2]`` /
            ``[B, T, K]`` tensors (B >= 1).
        lengths: with padded tensors, ``[B]`` integers in ``[1, T]`` (a tensor or a list of ints;
            default all ``T``); must be None with lists.
        check: ``check(uv_i, visible_i, name=...)`` applied to every sequence (named ``uv[i]``
            in a batch of several).
    """
    if isinstance(uv, Tensor):
        check_float_tensor(uv, "uv", shape="[B, T, K, 2] (or a list of [T, K, 2] tensors)")
        if uv.dim() != 4:
            raise ValueError(f"uv must be a list of [T, K, 2] tensors or a padded [B, T, K, 2] tensor, "
                             f"got {list(uv.shape)}")
        check_bool_tensor(visible, "visible", shape=uv.shape[:-1], like="uv's [B, T, K]")
        Bn = uv.shape[0]
        if Bn == 0:
            raise ValueError("uv: the batch is empty (B = 0); give at least one sequence")
        lengths = check_lengths(lengths, Bn, uv.shape[1], device=torch.device("cpu")).tolist()
        seqs = [(uv[b, : lengths[b]], visible[b, : lengths[b]]) for b in range(Bn)]
    else:
        if lengths is not None:
            raise ValueError("lengths is only for a padded [B, T, K, 2] uv; lists carry their own lengths")
        if isinstance(uv, (str, bytes)) or not isinstance(uv, Sequence) \
                or isinstance(visible, (str, bytes)) or not isinstance(visible, Sequence):
            raise TypeError(f"uv and visible must be lists of tensors or padded tensors, got "
                            f"{type(uv).__name__} and {type(visible).__name__}")
        uv, visible = list(uv), list(visible)
        if len(uv) != len(visible) or len(uv) == 0:
            raise ValueError(f"uv and visible must be non-empty lists of the same length, got {len(uv)} and "
                             f"{len(visible)}")
        seqs = list(zip(uv, visible))
    for i, (u, v) in enumerate(seqs):
        check(u, v, name="uv" if len(seqs) == 1 else f"uv[{i}]")
    return seqs


def check_poses(T_CD, B: int, dtype, device) -> list:
    """``T_CD``: ``[B, 4, 4]`` tensor or a sequence of B ``[4, 4]`` rigid transforms (float32/64) ->
    a list of B ``[4, 4]`` in ``dtype`` on ``device``."""
    if isinstance(T_CD, Tensor):
        check_float_tensor(T_CD, "T_CD", shape="[B, 4, 4]")
        if T_CD.dim() != 3:
            raise ValueError(f"T_CD must be a [B, 4, 4] tensor (B = {B}, one pose per sequence) or a list of "
                             f"[4, 4], got shape {list(T_CD.shape)}")
        T_CD = list(T_CD.unbind(0))
    elif isinstance(T_CD, (str, bytes)) or not isinstance(T_CD, Sequence):
        raise TypeError(f"T_CD must be a [B, 4, 4] tensor or a list of [4, 4] tensors, got {type(T_CD).__name__}")
    if len(T_CD) != B:
        raise ValueError(f"T_CD must hold one [4, 4] pose per sequence: the batch size is {B}, got {len(T_CD)} "
                         "pose(s)")
    out = []
    for i, T in enumerate(T_CD):
        nm = "T_CD" if B == 1 else f"T_CD[{i}]"
        check_float_tensor(T, nm, ndim=2, shape="[4, 4]")
        check_rigid(T, nm, batched=False)
        out.append(T.to(device=device, dtype=dtype))
    return out


def check_pose_matrix(T, name: str = "T_CD") -> Tensor:
    """``T`` is one ``[4, 4]`` float32/float64 finite proper rigid transform; returned unchanged."""
    check_float_tensor(T, name, ndim=2, shape="[4, 4]")
    return check_rigid(T, name, batched=False)
