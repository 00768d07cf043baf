"""Partly observed rows grouped by their mask, each group scored through the Schur complement of
its hidden block, tensor-only: a loop over the distinct masks eagerly and in TorchScript
(:func:`partial_schur`), a ``scan`` over windows of the mask-sorted rows with a ``while_loop``
over each window's runs of one mask in a ``torch.export`` graph (:func:`partial_schur_graph`).
Both give the exact marginal of the observed dimensions, as the library's scorer does.

Shapes: ``r`` rows of ``D`` dims, ``G = K N M`` Gaussians (``K`` symbols of ``N`` states with
``M`` mixture components), ``d`` observed and ``h`` hidden dims of a mask.
"""
from __future__ import annotations

from typing import List, Optional, Tuple

import torch
from torch import Tensor

from .export_mixture import mixture_block
from .export_checks import kernel_check

__all__ = ["schur_layout", "schur_group", "partial_schur", "partial_schur_graph"]


def schur_layout(mu: Tensor, P: Tensor, logdet: Tensor, log_w: Tensor) -> List[Tensor]:
    """The Gaussians ``mu [G, D]``, ``P [G, D, D]``, ``logdet [G]`` and ``log_w [K, N, M]`` (all
    float64) laid out Gaussian-minor, columns in the (M, K N) order of
    :func:`~torchmimesis.export_mixture.fold_mixture`, so every gather copies whole contiguous
    rows of length ``G``: ``[perm [G], muT [D, G], PT [D D, G], ld_p [G], lw_p [G], mcT [D, G],
    PmcT [D, G]]`` (``mcT`` the means centred at their mean, ``PmcT = P mc``)."""
    K, N, M = log_w.shape
    G, D = mu.shape
    KN = K * N
    perm = torch.arange(G, device=mu.device).view(KN, M).t().reshape(G)  # column (j, kn) <- Gaussian (kn, j)
    muT = mu.index_select(0, perm).t().contiguous()
    PT = P.reshape(G, D * D).index_select(0, perm).t().contiguous()
    ld_p = logdet.index_select(0, perm)
    lw_p = log_w.reshape(G).index_select(0, perm)
    mcT = muT - muT.mean(1, keepdim=True)
    PmcT = (PT.view(D, D, G) * mcT.unsqueeze(0)).sum(1)
    return [perm, muT, PT, ld_p, lw_p, mcT, PmcT]


def group_const(mk: Tensor, lw_p: Tensor, vis_w: Optional[Tensor], vis_c: Optional[Tensor], perm: Tensor) -> Tensor:
    """The constant of each column ``[G]`` for rows of mask ``mk [D]``: the log weights and the
    mask's visibility evidence (``vis_w [n, G]``, ``vis_c [G]`` or None; marker ``i`` seen when
    ``mk[2 i]``), floored at ``LOG_ZERO``."""
    const = lw_p
    if vis_w is not None and vis_c is not None:
        const = const + (mk[0::2].to(torch.float64) @ vis_w + vis_c).index_select(0, perm)
    return const.clamp(min=-1e30)  # LOG_ZERO (TorchScript takes no globals)


@torch.jit.unused
def _sizes_positive(d: int, h: int) -> None:
    """In a traced graph: tells the tracer that a group has observed and hidden dims (its
    factorization and solve then need no branch on an empty size)."""
    torch._check(d >= 1)
    torch._check(h >= 1)


def nothing_observed(const: Tensor, M: int, dtype: torch.dtype) -> Tensor:
    """``[K N]``: the state log-emission of a row with every dim hidden (density 1), from its
    group's constant ``const [G]`` in the (M, K N) order: the logsumexp over the mixture slots."""
    z = const.view(M, -1)
    zm = z.amax(0)
    return (torch.log(torch.exp(z - zm).sum(0)) + zm).to(dtype)


def schur_group(mk: Tensor, xr: Tensor, muT: Tensor, PT: Tensor, mcT: Tensor, PmcT: Tensor, ld_p: Tensor,
                const: Tensor, iu0: Tensor, iu1: Tensor, M: int, log2pi: float, dtype: torch.dtype,
                cut: float) -> Tensor:
    """State log-emissions ``[n, K N]`` (in ``dtype``) of the rows ``xr [n, D]`` (float64, 0
    where hidden) that share the mask ``mk [D]`` (at least one dim observed and one hidden), from the layout of
    :func:`schur_layout`, the group's constant ``const [G]`` (:func:`group_const`) and the upper
    triangle ``iu0, iu1`` of ``D x D``.

    Only the hidden block (``h`` dims) is factorized: with ``L L^T = P_HH`` and
    ``Y = L^-1 P_HO``, the observed block's precision is the Schur complement ``P_OO - Y^T Y``
    and ``log|S_OO| = log|S| + log|P_HH|``; its quadratic-form weights are built straight from
    ``P``'s entries and ``Y`` (upper triangle only: the observed pairs of ``iu0, iu1``), centred
    at the observed part of the Gaussians' mean; then one
    :func:`~torchmimesis.export_mixture.mixture_block` scores the rows, the same work per row as
    a fully observed one. No branch on the mask's values, so the same code runs in an exported
    graph."""
    D = mk.shape[0]
    G = PT.shape[1]
    f64 = torch.float64
    obs = mk.nonzero().squeeze(1)
    hid = (~mk).nonzero().squeeze(1)
    d, h = obs.shape[0], hid.shape[0]
    if not torch.jit.is_scripting():
        _sizes_positive(d, h)
    pos = torch.cumsum(mk.long(), 0) - 1  # each observed dim's place among the observed
    pair = (mk.index_select(0, iu0) & mk.index_select(0, iu1)).nonzero().squeeze(1)
    j0, j1 = iu0.index_select(0, pair), iu1.index_select(0, pair)  # observed pairs, row-major as triu_indices(d, d)
    i0, i1 = pos.index_select(0, j0), pos.index_select(0, j1)
    hh = (hid.unsqueeze(1) * D + hid.unsqueeze(0)).reshape(-1)
    ho = (hid.unsqueeze(1) * D + obs.unsqueeze(0)).reshape(-1)
    L_H = torch.linalg.cholesky(PT.index_select(0, hh).t().reshape(G, h, h))
    Y = torch.linalg.solve_triangular(L_H, PT.index_select(0, ho).t().reshape(G, h, d), upper=False)
    Yt = Y.permute(1, 2, 0).contiguous()  # [h, d, G]
    mo = mcT.index_select(0, obs)  # [d, G]
    centre = muT.index_select(0, obs).mean(1)
    PuT = PT.index_select(0, j0 * D + j1) - (Yt.index_select(1, i0) * Yt.index_select(1, i1)).sum(0)
    P_OH = PT.index_select(0, (obs.unsqueeze(1) * D + hid.unsqueeze(0)).reshape(-1)).view(d, h, G)
    PmuT = PmcT.index_select(0, obs) - (P_OH * mcT.index_select(0, hid).unsqueeze(0)).sum(1) \
        - (Yt * (Yt * mo.unsqueeze(0)).sum(1, keepdim=True)).sum(0)  # (P_OO - Y^T Y) mc
    ld = ld_p + 2.0 * torch.log(torch.diagonal(L_H, dim1=-2, dim2=-1)).sum(-1)
    n_obs = mk.to(f64).sum()
    w_c = -0.5 * ((mo * PmuT).sum(0) + ld + n_obs * log2pi) + const
    off = (j0 != j1).to(f64).unsqueeze(1)
    W = torch.cat([-0.5 * PuT * (1.0 + off), PmuT, w_c.unsqueeze(0)], 0).to(dtype)  # [F_d, M K N]
    xs = (xr.index_select(1, obs) - centre).to(dtype)
    return mixture_block(xs, None, W, i0, i1, M, cut)


def partial_schur(x: Tensor, m: Tensor, mu: Tensor, P: Tensor, logdet: Tensor, log_w: Tensor,
                  vis_w: Optional[Tensor], vis_c: Optional[Tensor], log2pi: float, dtype: torch.dtype,
                  cut: float) -> Tensor:
    """State log-emissions of partly observed rows, grouped by mask (a loop, so eager and
    TorchScript only): ``x, m [r, D]`` (``x`` float64, 0 where hidden), the Gaussians
    ``mu [G, D]``, ``P [G, D, D]``, ``logdet [G]``, the log weights ``log_w [K, N, M]`` (all
    float64) and the visibility evidence ``vis_w [n, G]``, ``vis_c [G]`` or None ->
    ``[r, K N]`` in ``dtype``: one :func:`schur_group` per distinct mask."""
    if not torch.jit.is_scripting():  # eager only: a graph checks its own inputs
        kernel_check("partial_schur", x=x, m=m, mu=mu, P=P, logdet=logdet, log_w=log_w, vis_w=vis_w, vis_c=vis_c,
                     cut=cut)
    K, N, M = log_w.shape
    G, D = mu.shape
    KN = K * N
    r = x.shape[0]
    if r == 0:
        return torch.zeros(0, KN, dtype=dtype, device=x.device)
    perm, muT, PT, ld_p, lw_p, mcT, PmcT = schur_layout(mu, P, logdet, log_w)
    iu = torch.triu_indices(D, D, device=x.device)
    if D <= 62:  # masks as integer keys: a 1-D unique instead of a row-wise one
        bit = torch.pow(2, torch.arange(D, device=x.device, dtype=torch.long))
        ukey, inv, counts = torch.unique((m.long() * bit).sum(-1), return_inverse=True, return_counts=True)
        uniq = (torch.div(ukey.unsqueeze(1), bit.unsqueeze(0), rounding_mode="floor") % 2) == 1
    else:
        uniq, inv, counts = torch.unique(m, dim=0, return_inverse=True, return_counts=True)
    order = torch.argsort(inv, stable=True)  # the rows of each mask one contiguous run
    xo = x.index_select(0, order)
    res = torch.zeros(r, KN, dtype=dtype, device=x.device)
    ends = torch.cumsum(counts, 0)
    for u in range(uniq.shape[0]):
        e = int(ends[u])
        b = e - int(counts[u])
        mk = uniq[u]
        const = group_const(mk, lw_p, vis_w, vis_c, perm)
        if not bool(mk.any()):
            res[b:e] = nothing_observed(const, M, dtype).unsqueeze(0).expand(e - b, KN)
            continue
        res[b:e] = schur_group(mk, xo[b:e], muT, PT, mcT, PmcT, ld_p, const, iu[0], iu[1], M, log2pi, dtype, cut)
    return torch.empty_like(res).index_copy_(0, order, res)


def partial_schur_graph(x: Tensor, m: Tensor, mu: Tensor, P: Tensor, logdet: Tensor, log_w: Tensor,
                        vis_w: Optional[Tensor], vis_c: Optional[Tensor], log2pi: float, dtype: torch.dtype,
                        cut: float, window: int = 1024) -> Tensor:
    """:func:`partial_schur` as a ``torch.export`` graph (``D <= 62``; the row count ``r`` may be
    data-dependent, zero included): the rows sorted by their mask (as an integer key) and cut into
    windows of ``window`` rows, one ``scan`` step per window and, inside it, one ``while_loop``
    iteration per run of rows of one mask, each a :func:`schur_group`. A mask is factorized once
    per window it appears in (the distinct masks plus at most one per window), and each loop's
    carried output is one window's rows, so no per-mask copy of the whole result is made.
    One stand-in row, sorted last and repeated to fill the last window, is never scored, so the
    graph never meets an empty batch and no padding row costs a product; rows with nothing
    observed are scored apart (their constant)."""
    if not torch.jit.is_scripting():  # eager only: a graph checks its own inputs
        kernel_check("partial_schur", x=x, m=m, mu=mu, P=P, logdet=logdet, log_w=log_w, vis_w=vis_w, vis_c=vis_c,
                     cut=cut)
    from torch._higher_order_ops.scan import scan_op
    from torch._higher_order_ops.while_loop import while_loop

    K, N, M = log_w.shape
    G, D = mu.shape
    if D > 62:
        raise ValueError(f"m must have at most 62 dims (masks are integer keys), got {D}")
    KN = K * N
    dev = x.device
    perm, muT, PT, ld_p, lw_p, mcT, PmcT = schur_layout(mu, P, logdet, log_w)
    iu = torch.triu_indices(D, D, device=dev)
    iu0, iu1 = iu[0].clone(), iu[1].clone()  # no two closure inputs of a loop may alias
    bit = torch.pow(2, torch.arange(D, device=dev, dtype=torch.long))
    r = x.shape[0]
    none = ~m.any(-1, keepdim=True)  # [r, 1]: rows with nothing observed, scored apart
    lb_none = nothing_observed(group_const(torch.zeros(D, dtype=torch.bool, device=dev), lw_p, vis_w, vis_c, perm),
                               M, dtype)
    if D == 1:  # no row is partly observed
        return lb_none.unsqueeze(0).expand(r, KN).clone()
    stand = (torch.arange(D, device=dev) > 0).unsqueeze(0)  # [1, D]: any valid mask
    xs = torch.cat([x, torch.zeros(1, D, dtype=x.dtype, device=dev)], 0)
    pad_key = 2 ** D  # above every mask's key: the stand-in sorts last and pads each window's end
    key = torch.cat([(torch.where(none, stand, m).long() * bit).sum(-1), bit.new_full((1,), pad_key)])  # [r + 1]
    order = torch.argsort(key, stable=True)
    # (sizes are taken from tensors and index ranges built from them, so the graph holds no
    # arithmetic on data-dependent sizes, which the program's serializer cannot write)
    n_win = (torch.div(key[:1].new_full((1,), r), window, rounding_mode="floor") + 1).item()
    torch._check(n_win >= 1)
    slots = torch.ones(n_win, window, dtype=torch.long, device=dev).view(-1).cumsum(0) - 1
    # the sorted rows, the last one repeated up to a whole number of windows
    src = order.index_select(0, slots.clamp(max=r))
    kw = key.index_select(0, src).view(n_win, window)
    xw = xs.index_select(0, src).view(n_win, window, D)

    has_vis = vis_w is not None and vis_c is not None
    consts = [bit, perm, muT, PT, mcT, PmcT, ld_p, lw_p, iu0, iu1]
    consts += [vis_w, vis_c] if vis_w is not None and vis_c is not None else []

    def one_window(c: Tensor, k_w: Tensor, x_w: Tensor, *cs: Tensor):
        # every tensor the step reads comes in as an argument (a closure would be baked in)
        bit, perm, muT, PT, mcT, PmcT, ld_p, lw_p, iu0, iu1 = cs[:10]
        vw = cs[10] if has_vis else None
        vc = cs[11] if has_vis else None
        first = torch.cat([torch.ones(1, dtype=torch.bool, device=dev), k_w[1:] != k_w[:-1]])
        run = first.long().cumsum(0) - 1  # [window]: each row's run
        n_run = run[-1:] + 1 - (k_w[-1:] == pad_key).long()  # the padding run is not scored
        bits = (torch.div(k_w.unsqueeze(1), bit, rounding_mode="floor") % 2) == 1  # [window, D]: the masks

        def more(i: Tensor, o: Tensor):
            return (i < n_run).squeeze(0)

        def one_run(i: Tensor, o: Tensor):
            here = run == i
            sel = here.nonzero().squeeze(1)
            mk = (bits & here.unsqueeze(1)).any(0)  # [D]: the run's mask
            const = group_const(mk, lw_p, vw, vc, perm)
            val = schur_group(mk, x_w.index_select(0, sel), muT, PT, mcT, PmcT, ld_p, const, iu0, iu1, M, log2pi,
                              dtype, cut)
            return i + 1, o.index_copy(0, sel, val)

        _, o = while_loop(more, one_run, (torch.zeros((), dtype=torch.long, device=dev),
                                          torch.zeros(window, KN, dtype=dtype, device=dev)))
        return c.clone(), o

    _, ys = scan_op(one_window, [torch.zeros((), dtype=dtype, device=dev)], [kw, xw], tuple(consts))
    place = torch.empty_like(order).index_copy_(0, order, torch.ones_like(order).cumsum(0) - 1)  # row -> sorted slot
    res = ys.reshape(-1, KN).index_select(0, place.narrow(0, 0, r))
    return torch.where(none, lb_none, res)
