"""The one-product-per-row core of the exported recognizers' emissions, tensor-only: the folded
weight matrix of ``G = K N M`` weighted Gaussian components (:func:`fold_mixture`) and the
state log-emissions of rows through one matrix product and an in-place mixture logsumexp
(:func:`mixture_block`, in cache-sized blocks :func:`mixture_blocks`).

Shapes: ``r`` rows of ``D`` dims, ``F = D(D+1)/2 + D + 1`` features, ``K`` symbols of ``N``
states with ``M`` mixture components.
"""
from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor
from .export_checks import kernel_check

__all__ = ["fold_mixture", "mixture_block", "mixture_blocks"]


def _quad_features_into(xb: Tensor, ph: Tensor) -> None:
    """The quadratic features ``[x_i x_j (i <= j), x_i, 1]`` of the rows ``xb [D, R]``
    (feature-major) written into ``ph [D (D + 1) / 2 + D + 1, R]``, one product block at a time
    (no gathered copies of the rows)."""
    D = xb.shape[0]
    o = 0
    for i in range(D):
        torch.mul(xb[i:i + 1], xb[i:], out=ph[o:o + D - i])
        o += D - i
    ph[o:o + D] = xb
    ph[o + D] = 1.0


def fold_mixture(Wq: Tensor, log_w: Tensor, vis_w: Optional[Tensor] = None,
                 vis_c: Optional[Tensor] = None) -> Tensor:
    """The weight matrix of :func:`mixture_block`, float64: ``Wq [F, G]`` (the quadratic-form
    weights of :func:`quad_weights`, ``G = K N M`` columns in (K, N, M) order) with the log
    mixture weights ``log_w [K, N, M]`` (a zero weight as :data:`LOG_ZERO`) and the constant of
    the visibility evidence ``vis_c [G]`` folded into its constant row (the last), the
    evidence's per-marker weights ``vis_w [n, G]`` appended as rows, and the columns reordered
    to (M, K N): ``[F (+ n), M K N]``. One product of a frame's features with it gives every
    weighted component log-density (visibility evidence included), each mixture slot one
    contiguous block of ``K N`` columns."""
    if not torch.jit.is_scripting():  # eager only: a graph checks its own inputs
        kernel_check("fold_mixture", Wq=Wq, log_w=log_w, vis_w=vis_w, vis_c=vis_c)
    G = Wq.shape[1]
    K, N, M = log_w.shape
    W = Wq.to(torch.float64).clone()
    W[-1] = W[-1] + log_w.to(torch.float64).reshape(G).clamp(min=-1e30)  # LOG_ZERO (TorchScript takes no globals)
    if vis_w is not None and vis_c is not None:
        W[-1] = W[-1] + vis_c.to(torch.float64)
        W = torch.cat([W, vis_w.to(torch.float64)], 0)
    return W.reshape(-1, K * N, M).transpose(1, 2).reshape(-1, M * K * N).contiguous()


def mixture_block(xc: Tensor, extra: Optional[Tensor], W: Tensor, iu0: Tensor, iu1: Tensor, M: int,
                  cut: float, out: Optional[Tensor] = None) -> Tensor:
    """State log-emissions of fully observed rows: ``xc [r, D]`` (centred frames), ``extra
    [r, n]`` or None (the visibility indicators), ``W`` of :func:`fold_mixture` ``[F (+ n),
    M K N]`` -> ``[r, K N]``.

    The features are built feature-major (each product one contiguous row of ``[F, r]``) and
    given to the matrix product as a transposed view; the mixture logsumexp runs on the product
    in place, one ``[r, K N]`` slab per mixture slot (the max slab contributes exactly 1, the
    others are floored at ``exp(-cut)``, which keeps ``exp`` off the CPU's slow denormal path
    and changes nothing at the float's resolution). With ``out [r, K N]`` (eagerly and in
    TorchScript, not in an exported graph) the features and the result are written in place.
    The feature rows are ordered ``[x_i x_j (i <= j, row-major), x_i, 1, extra]`` (the order of
    ``iu0, iu1``, :func:`torch.triu_indices`)."""
    if not torch.jit.is_scripting():  # eager only: a graph checks its own inputs
        kernel_check("mixture_block", xc=xc, extra=extra, W=W, iu0=iu0, iu1=iu1, M=M, cut=cut, out=out)
    r, D = xc.shape
    xt = xc.t().contiguous()  # [D, r]
    if out is None:
        parts = [xt.index_select(0, iu0) * xt.index_select(0, iu1), xt, torch.ones(1, r, dtype=xc.dtype, device=xc.device)]
        if extra is not None:
            parts.append(extra.t())
        phi = torch.cat(parts, 0)
    else:  # eagerly and in TorchScript: each product block written in place
        n = 0 if extra is None else extra.shape[1]
        phi = torch.empty(W.shape[0], r, dtype=xc.dtype, device=xc.device)
        nq = D * (D + 1) // 2 + D + 1
        _quad_features_into(xt, phi[:nq])
        if extra is not None:
            phi[nq:nq + n] = extra.t()
    Z = torch.mm(phi.t(), W)  # [r, M K N]
    if M == 1:
        return Z if out is None else out.copy_(Z)
    KN = Z.shape[1] // M
    Z3 = Z.view(r, M, KN)
    m = Z3.amax(1, keepdim=True)  # [r, 1, K N]
    e = Z3.sub_(m).clamp_(min=-cut).exp_()
    if out is None:
        s = e[:, 0] + e[:, 1]
    else:  # eagerly and in TorchScript: straight into the caller's rows
        s = torch.add(e[:, 0], e[:, 1], out=out)
    for j in range(2, M):
        s.add_(e[:, j])
    return s.log_().add_(m.squeeze(1))


def mixture_blocks(xc: Tensor, vis: Optional[Tensor], W: Tensor, iu0: Tensor, iu1: Tensor, M: int,
                   cut: float) -> Tensor:
    """:func:`mixture_block` over ``xc [R, D]`` (``vis [R, n]`` or None) in blocks of 1024 rows
    (65536 on a GPU), so each block's product and logsumexp stay in cache -> ``[R, K N]``."""
    if not torch.jit.is_scripting():  # eager only: a graph checks its own inputs
        kernel_check("mixture_blocks", xc=xc, extra=vis, W=W, iu0=iu0, iu1=iu1, M=M, cut=cut)
    R = xc.shape[0]
    step = 65536 if xc.is_cuda else 1024
    if R <= step:
        return mixture_block(xc, vis, W, iu0, iu1, M, cut)
    out = torch.empty(R, W.shape[1] // M, dtype=xc.dtype, device=xc.device)
    for s in range(0, R, step):
        e = min(s + step, R)
        v: Optional[Tensor] = None
        if vis is not None:
            v = vis[s:e]
        mixture_block(xc[s:e], v, W, iu0, iu1, M, cut, out[s:e])
    return out
