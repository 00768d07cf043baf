"""The decoder: the Viterbi path under the recognized proto-symbol, then the imitation in joint space.

A proto-symbol's A, pi and mixture weights are the same in every space, so a state path found on
the observation indexes the joint-space Gaussians directly (paper section VI). Two outputs per
frame:

* the paper's: each path state's joint-space mixture mean (:func:`state_means`);
* the conditioned generation: per mixture component of the path state, the conditional mean of
  the joint angles given the observed marker dims (Gaussian conditioning with the converted
  cross-covariance ``Cov(theta, x)``), weighted by the components' responsibilities for the frame
  (:func:`conditioned_joints`), optionally smoothed in time (:func:`gaussian_smooth`).

Longitudes (Strategy II) are taken on the branch nearest each component's mean before conditioning.
"""
from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from .checks import check_bool_tensor, check_float_tensor, check_lengths, check_number, check_tensor
from .gaussian import condition_gaussian, wrap_angle
from .gaussian_scorer import GaussianScorer
from .inference import viterbi

__all__ = ["recognized_path", "conditioned_joints", "state_means", "gaussian_smooth", "decode", "Decoder",
           "MAX_SMOOTHING"]

#: The largest temporal smoothing std (frames): the kernel has ``6 sigma + 1`` taps.
MAX_SMOOTHING = 1e4


def _check_index(index, B: int, K: int, name: str = "index") -> None:
    check_tensor(index, name, ndim=1, shape=f"[B] = [{B}]")
    if index.is_floating_point() or index.dtype == torch.bool or index.shape != (B,):
        raise TypeError(f"{name} must be an integer [B] = [{B}] tensor of symbols in [0, {K}), got dtype "
                        f"{index.dtype} and shape {list(index.shape)}")
    if B and (int(index.min()) < 0 or int(index.max()) >= K):
        raise ValueError(f"{name} must hold symbols in [0, {K}), got {index.tolist()}")


def gaussian_smooth(x: Tensor, lengths: Tensor, sigma: float) -> Tensor:
    """Gaussian temporal smoothing of ``x [B, T, J]`` within each sequence's ``lengths [B]``
    (integers in ``[1, T]``, a tensor or a list of ints; edge-normalized; std ``sigma`` frames, 0:
    unchanged)."""
    check_float_tensor(x, "x", ndim=3, shape="[B, T, J]")
    lengths = check_lengths(lengths, x.shape[0], x.shape[1], device=x.device)
    sigma = check_number(sigma, "sigma", low=0.0, high=MAX_SMOOTHING)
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


def recognized_path(log_b: Tensor, index: Tensor, log_pi: Tensor, log_A: Tensor, lengths: Tensor) -> Tensor:
    """The Viterbi path of each sequence under its recognized symbol only.

    Args:
        log_b: ``[B, T, K, N]`` state log emissions; index: ``[B]`` recognized symbols;
        log_pi: ``[K, N]``; log_A: ``[K, N, N]``; lengths: ``[B]``.

    Returns:
        ``[B, T]`` long states, -1 on padding (one Viterbi pass per distinct recognized symbol).
    """
    check_float_tensor(log_b, "log_b", ndim=4, shape="[B, T, K, N]")
    B, T, K, N = log_b.shape
    check_float_tensor(log_pi, "log_pi", ndim=2, shape=f"[K, N] = [{K}, {N}]")
    check_float_tensor(log_A, "log_A", ndim=3, shape=f"[K, N, N] = [{K}, {N}, {N}]")
    if log_pi.shape != (K, N) or log_A.shape != (K, N, N):
        raise ValueError(f"log_pi must be [K, N] = [{K}, {N}] and log_A [K, N, N], got {list(log_pi.shape)} "
                         f"and {list(log_A.shape)}")
    _check_index(index, B, K)
    lengths = check_lengths(lengths, B, T, device=log_b.device)
    states = torch.full((B, T), -1, dtype=torch.long, device=log_b.device)
    for k in index.unique().tolist():
        rk = (index == k).nonzero().squeeze(-1)
        path_k, _ = viterbi(log_b[rk][:, :, k:k + 1], log_pi[k:k + 1], log_A[k:k + 1], lengths[rk])
        states[rk] = path_k[:, 0]
    return states


def conditioned_joints(x: Tensor, mask: Tensor, comp: Tensor, index: Tensor, states: Tensor, *, means: Tensor,
                       covars: Tensor, cross: Tensor, joint_means: Tensor, log_weights: Tensor,
                       circular: Tensor | None = None, scorer=None) -> Tensor:
    """E[theta_t | observed x_t] under each frame's path state: the components' conditional means
    weighted by their responsibilities.

    Args:
        x: ``[B, T, D]`` features; mask: bool ``[B, T, D]``; comp: ``[B, T, K, N, M]`` component
            log densities; index: ``[B]``; states: ``[B, T]`` (-1 on padding).
        means ``[K, N, M, D]``, covars ``[K, N, M, D, D]`` (noise included), cross
            ``[K, N, M, J, D]``, joint_means ``[K, N, M, J]``, log_weights ``[K, N, M]``: the view's
            moments; circular: bool ``[D]`` longitude dims or None.
        scorer: None, or the :class:`~torchmimesis.gaussian_scorer.GaussianScorer` of these
            ``means`` / ``covars`` that scored ``x``: the observed blocks' solves then come from
            its per-mask factors (:meth:`~torchmimesis.gaussian_scorer.GaussianScorer.solve_observed`)
            instead of one factorization per frame and component.

    Returns:
        ``[B, T, J]`` joint angles.
    """
    check_float_tensor(x, "x", ndim=3, shape="[B, T, D]")
    B, T, D = x.shape
    check_bool_tensor(mask, "mask", shape=x.shape, like="x")
    check_tensor(states, "states", ndim=2, shape=f"[B, T] = [{B}, {T}]")
    if states.shape != (B, T) or states.is_floating_point() or states.dtype == torch.bool:
        raise ValueError(f"states must be an integer [B, T] = [{B}, {T}] tensor, got {states.dtype} "
                         f"{list(states.shape)}")
    for nm, t, nd in (("means", means, 4), ("covars", covars, 5), ("cross", cross, 5), ("joint_means", joint_means, 4),
                      ("log_weights", log_weights, 3), ("comp", comp, 5)):
        check_float_tensor(t, nm, ndim=nd)
    _check_index(index, B, means.shape[0])
    if means.dim() != 4 or means.shape[-1] != D or comp.shape != (B, T) + tuple(means.shape[:3]):
        raise ValueError(f"means must be [K, N, M, D = {D}] and comp [B, T, K, N, M], got {list(means.shape)} "
                         f"and {list(comp.shape)}")
    t_idx = torch.arange(T, device=x.device)
    s = states.clamp_min(0)
    kk = index.view(B, 1).expand(B, T)
    cc = cross[kk, s]  # [B, T, M, J, D]: the path states' parameters, gathered per frame
    jm = joint_means[kk, s]  # [B, T, M, J]
    mx = means[kk, s]  # [B, T, M, D]
    M_ = mx.shape[2]
    xb = x.unsqueeze(2).expand(B, T, M_, D)
    if circular is not None:  # longitudes: the observation taken on the branch nearest each mean
        xb = torch.where(circular, mx + wrap_angle(xb - mx), xb)
    mb = mask.unsqueeze(2).expand(B, T, M_, D)
    if scorer is None:
        cond, _ = condition_gaussian(jm, mx, cc, covars[kk, s], xb, mb)
    else:
        N = means.shape[1]
        flat = (kk * N + s).unsqueeze(-1) * M_ + torch.arange(M_, device=x.device)  # [B, T, M]
        v = scorer.solve_observed((xb - mx).reshape(-1, D), mb.reshape(-1, D), flat.reshape(-1))
        cond = jm + (cc @ v.reshape(B, T, M_, D, 1)).squeeze(-1)  # the hidden dims' v is zero
    comp_path = comp[torch.arange(B, device=x.device)[:, None], t_idx[None, :], kk, s]  # [B, T, M]
    resp = torch.softmax(comp_path + log_weights[kk, s], dim=-1)  # [B, T, M]
    return (resp.unsqueeze(-1) * cond).sum(-2)


def state_means(joint_means: Tensor, weights: Tensor) -> Tensor:
    """Each state's joint-space mixture mean ``[K, N, J]`` (the paper's output) from
    ``joint_means [K, N, M, J]`` and the mixture ``weights [K, N, M]``."""
    check_float_tensor(joint_means, "joint_means", ndim=4, shape="[K, N, M, J]")
    check_float_tensor(weights, "weights", ndim=3, shape="[K, N, M]")
    if weights.shape != joint_means.shape[:3]:
        raise ValueError(f"weights must have shape [K, N, M] = {list(joint_means.shape[:3])}")
    return (weights.unsqueeze(-1) * joint_means).sum(-2)


def decode(x: Tensor, mask: Tensor, lengths: Tensor, comp: Tensor, log_b: Tensor, loglik: Tensor, *,
           log_pi: Tensor, log_A: Tensor, means: Tensor, covars: Tensor, cross: Tensor, joint_means: Tensor,
           log_weights: Tensor, joint_state_means: Tensor, circular: Tensor | None = None,
           smoothing: float = 0.0, scorer=None) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Recognize, find the path and generate: the whole decoder as one pure function.

    Args:
        x, mask: ``[B, T, D]``; lengths: ``[B]``; comp: ``[B, T, K, N, M]``; log_b: ``[B, T, K, N]``;
        loglik: ``[B, K]`` the symbols' log-likelihoods; log_pi ``[K, N]``, log_A ``[K, N, N]``;
        the view's moments as :func:`conditioned_joints`; joint_state_means: ``[K, N, J]``;
        smoothing: std (frames) of the temporal smoothing of the conditioned generation;
        scorer: as :func:`conditioned_joints`.

    Returns:
        ``(index [B], states [B, T], joints [B, T, J], joints_paper [B, T, J])``.
    """
    check_float_tensor(loglik, "loglik", ndim=2, shape="[B, K]")
    if loglik.shape[-1] == 0:
        raise ValueError("loglik must have at least one symbol (K >= 1)")
    index = loglik.argmax(-1)
    states = recognized_path(log_b, index, log_pi, log_A, lengths)
    theta = conditioned_joints(x, mask, comp, index, states, means=means, covars=covars, cross=cross,
                               joint_means=joint_means, log_weights=log_weights, circular=circular, scorer=scorer)
    B, T = states.shape
    theta_paper = joint_state_means[index.view(B, 1).expand(B, T), states.clamp_min(0)]
    return index, states, gaussian_smooth(theta, lengths, smoothing), theta_paper


class Decoder(nn.Module):
    """The decoder stage of one view: ``forward(x, mask, lengths, comp, log_b, loglik) -> (index,
    states, joints, joints_paper)`` (:func:`decode`).

    Args:
        view: the :class:`~torchmimesis.view.ViewModel` whose moments are conditioned on.
        log_pi: ``[K, N]``; log_A: ``[K, N, N]``; joint_state_means: ``[K, N, J]``.
        smoothing: std (frames) of the temporal smoothing (0: off).
    """

    def __init__(self, view, log_pi: Tensor, log_A: Tensor, joint_state_means: Tensor, smoothing: float = 0.0):
        super().__init__()
        self.view = view
        self.register_buffer("log_pi", log_pi)
        self.register_buffer("log_A", log_A)
        self.register_buffer("joint_state_means", joint_state_means)
        self.smoothing = check_number(smoothing, "smoothing", low=0.0, high=MAX_SMOOTHING)

    def forward(self, x: Tensor, mask: Tensor, lengths: Tensor, comp: Tensor, log_b: Tensor, loglik: Tensor):
        v = self.view
        return decode(x, mask, lengths, comp, log_b, loglik, log_pi=self.log_pi, log_A=self.log_A, means=v.means,
                      covars=v.covars, cross=v.cross, joint_means=v.joint_means, log_weights=v.log_weights,
                      joint_state_means=self.joint_state_means, circular=v.circular, smoothing=self.smoothing,
                      scorer=v.scorer if isinstance(getattr(v, "scorer", None), GaussianScorer) else None)
