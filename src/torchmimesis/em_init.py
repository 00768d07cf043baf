"""The initialization of Baum-Welch: a uniform segmentation of each sequence into the N states,
then a seeded k-means (k-means++ seeding) per state for the M components, batched over every
(symbol, state) group.
"""
from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor

from .checks import check_number
from .em import allowed_transitions
from .em_steps import _TINY

__all__ = ["init_params"]


def _kmeans_batched(P: Tensor, valid: Tensor, n_clusters: int, generator: torch.Generator,
                    n_iter: int = 25) -> tuple[Tensor, Tensor]:
    """Seeded k-means++ then Lloyd iterations, batched over G groups.

    Args:
        P: ``[G, F, D]`` points (padded), ``valid [G, F]`` bool; every group has >= 1 valid point.

    Returns:
        centers ``[G, C, D]`` and labels ``[G, F]`` (-1 on padding).
    """
    G, F, D = P.shape
    vf = valid.to(P.dtype)
    u = torch.rand(G, n_clusters, generator=generator, dtype=torch.float64).to(P.device)
    # k-means++ seeding (first centre: uniform among valid points)
    centers = []
    prob = vf / vf.sum(-1, keepdim=True)
    d2 = None
    for c in range(n_clusters):
        if d2 is not None:
            w = d2 * vf
            tot = w.sum(-1, keepdim=True)
            prob = torch.where(tot > 0, w / tot.clamp_min(_TINY), vf / vf.sum(-1, keepdim=True))
        cdf = prob.to(torch.float64).cumsum(-1)
        idx = torch.searchsorted(cdf, (u[:, c:c + 1] * cdf[:, -1:]).contiguous()).clamp_max(F - 1)
        # never pick a padded point
        last_valid = (valid.long().sum(-1, keepdim=True) - 1)
        idx = torch.minimum(idx, last_valid)
        ctr = P.gather(1, idx[..., None].expand(G, 1, D))[:, 0]
        centers.append(ctr)
        dc = ((P - ctr[:, None]) ** 2).sum(-1)
        d2 = dc if d2 is None else torch.minimum(d2, dc)
    C = torch.stack(centers, 1)                                            # [G, C, D]
    labels = torch.zeros(G, F, dtype=torch.long, device=P.device)
    for _ in range(n_iter):
        dist = ((P[:, :, None] - C[:, None]) ** 2).sum(-1)                # [G, F, C]
        new = dist.argmin(-1)
        oh = torch.nn.functional.one_hot(new, n_clusters).to(P.dtype) * vf[..., None]
        cnt = oh.sum(1)                                                    # [G, C]
        sums = torch.einsum("gfc,gfd->gcd", oh, P)
        C = torch.where(cnt[..., None] > 0, sums / cnt.clamp_min(1)[..., None], C)
        if torch.equal(new, labels):
            break
        labels = new
    labels = torch.where(valid, labels, torch.full_like(labels, -1))
    return C, labels


def init_params(sequences: Sequence[Tensor], symbols: Sequence[int], n_symbols: int, n_states: int,
                n_mix: int, topology: str = "left-to-right", max_jump: int = 1, seed: int = 0,
                reg_covar: float = 1e-3, dtype=torch.float64, device="cpu"):
    """Initial parameters: uniform segmentation of each sequence into the N states, then seeded
    k-means (k-means++ seeding) per state for the M components.

    Means are the k-means centres; each component's covariance is its state's frame covariance
    (the symbol's covariance when a state has fewer than 2 frames) plus ``reg_covar``;
    weights are uniform; transitions are the segmentation's counts plus one pseudo-count per
    allowed transition; left-to-right starts in state 0, ergodic starts uniformly.

    Returns:
        ``(startprob [K, N], transmat [K, N, N], weights [K, N, M], means [K, N, M, D],
        covars [K, N, M, D, D])``.
    """
    reg_covar = check_number(reg_covar, "reg_covar", low=0.0)
    K, N, M = n_symbols, n_states, n_mix
    D = sequences[0].shape[1]
    gen = torch.Generator(device="cpu").manual_seed(int(seed))
    allowed = allowed_transitions(N, topology, max_jump, device=device)
    eye = torch.eye(D, dtype=dtype, device=device)
    groups: list[list[Tensor]] = [[] for _ in range(K * N)]
    per_symbol: list[list[Tensor]] = [[] for _ in range(K)]
    counts = torch.zeros(K, N, N, dtype=dtype, device=device)
    for seq, k in zip(sequences, symbols):
        seq = seq.to(dtype=dtype, device=device)
        L = seq.shape[0]
        st = (torch.arange(L, device=device) * N) // L                      # uniform segmentation
        for n in torch.unique(st).tolist():
            groups[k * N + n].append(seq[st == n])
        per_symbol[k].append(seq)
        if L > 1:
            counts[k].index_put_((st[:-1], st[1:]), torch.ones(L - 1, dtype=dtype, device=device),
                                 accumulate=True)
    sym_mean, sym_cov = [], []
    for k in range(K):
        allk = torch.cat(per_symbol[k])
        mu = allk.mean(0)
        c = (allk - mu).T @ (allk - mu) / max(allk.shape[0] - 1, 1)
        sym_mean.append(mu)
        sym_cov.append(c)
    F = max([sum(g.shape[0] for g in grp) for grp in groups] + [1])
    P = torch.zeros(K * N, F, D, dtype=dtype, device=device)
    valid = torch.zeros(K * N, F, dtype=torch.bool, device=device)
    covs = torch.empty(K * N, D, D, dtype=dtype, device=device)
    for g, grp in enumerate(groups):
        k = g // N
        if grp:
            pts = torch.cat(grp)
        else:                                   # a state no frame was assigned to (T < N)
            pts = sym_mean[k][None]
        P[g, : pts.shape[0]] = pts
        valid[g, : pts.shape[0]] = True
        if pts.shape[0] >= 2:
            c = pts - pts.mean(0)
            covs[g] = c.T @ c / (pts.shape[0] - 1)
        else:
            covs[g] = sym_cov[k]
    C, _ = _kmeans_batched(P, valid, M, gen)
    means = C.view(K, N, M, D)
    covars = (0.5 * (covs + covs.transpose(-1, -2)) + reg_covar * eye).view(K, N, 1, D, D)
    covars = covars.expand(K, N, M, D, D).clone()
    weights = torch.full((K, N, M), 1.0 / M, dtype=dtype, device=device)
    counts = (counts + 1.0) * allowed.to(dtype)
    transmat = counts / counts.sum(-1, keepdim=True)
    if topology == "ergodic":
        startprob = torch.full((K, N), 1.0 / N, dtype=dtype, device=device)
    else:
        startprob = torch.zeros(K, N, dtype=dtype, device=device)
        startprob[:, 0] = 1.0
    return startprob, transmat, weights, means, covars
