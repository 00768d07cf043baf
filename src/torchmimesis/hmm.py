"""Gaussian-mixture HMMs with full covariances: batched EM (Baum-Welch), scoring, Viterbi, generation.

The math lives in pure functions that work on *stacked* parameters of K symbols at once
(``startprob [K, N]``, ``transmat [K, N, N]``, ``weights [K, N, M]``, ``means [K, N, M, D]``,
``covars [K, N, M, D, D]``):

- :func:`pad_by_symbol` lays variable-length sequences that each belong to one symbol out as one
  padded tensor ``X [S, T, K, D]`` (slot ``s`` of symbol ``k``) with ``lengths [S, K]``
  (0 = empty slot), so the E-step of all K symbols is ONE batched pass in which every sequence is
  scored only under its own symbol.
- :func:`e_step` returns ADDITIVE sufficient statistics (a dict of tensors, see
  :func:`sum_stats`): statistics of two halves of a data set summed equal those of the whole,
  so minibatches and ``torch.distributed.all_reduce`` work unchanged.
- :func:`m_step` maps statistics to parameters (exact maximum likelihood, plus ``reg_covar`` on
  the covariance diagonal, like scikit-learn's ``reg_covar`` / hmmlearn's ``min_covar``).
- :func:`init_params` is the initialization: a uniform segmentation of each sequence into the N
  states, then a seeded k-means per state for the M components.
- :func:`fit_em` runs the loop (relative-tolerance convergence, tqdm progress bar).

:class:`GaussianMixtureHMM` is a single HMM (``nn.Module``, parameters as buffers with
hmmlearn's names without the trailing underscore); it is a K = 1 view over the same machinery
as :class:`torchmimesis.ProtoSymbols`. Scoring and decoding go through the pure functions of
``torchmimesis.inference`` and ``torchmimesis.emissions``.
"""
from __future__ import annotations

import math
from typing import Sequence

import torch
from torch import Tensor, nn

TOPOLOGIES = ("left-to-right", "ergodic")
_TINY = 1e-300


# ----------------------------------------------------------------------------- checks

def _check_topology(topology: str, max_jump: int, n_states: int) -> None:
    if topology not in TOPOLOGIES:
        raise ValueError(f"topology must be one of {TOPOLOGIES}, got {topology!r}")
    if not isinstance(max_jump, int) or max_jump < 1:
        raise ValueError(f"max_jump must be an int >= 1, got {max_jump!r}")
    if not isinstance(n_states, int) or n_states < 1:
        raise ValueError(f"n_states must be an int >= 1, got {n_states!r}")


def min_frames(n_states: int, topology: str, max_jump: int) -> int:
    """Fewest frames in which a sequence can pass through all ``n_states`` states.

    1 for an ergodic topology; ``1 + ceil((N - 1) / max_jump)`` for left-to-right.
    """
    if topology == "ergodic":
        return 1
    return 1 + math.ceil((n_states - 1) / max_jump)


def allowed_transitions(n_states: int, topology: str = "left-to-right", max_jump: int = 1,
                        device=None) -> Tensor:
    """Bool ``[N, N]``: transitions the topology allows (left-to-right: ``i -> i..i+max_jump``)."""
    _check_topology(topology, max_jump, n_states)
    if topology == "ergodic":
        return torch.ones(n_states, n_states, dtype=torch.bool, device=device)
    i = torch.arange(n_states, device=device)
    d = i[None, :] - i[:, None]
    return (d >= 0) & (d <= max_jump)


def check_sequences(sequences, name: str, dim: int | None = None) -> list[Tensor]:
    """Validate a list of ``[T_i, D]`` float tensors (finite, ``T_i >= 1``, one D)."""
    if isinstance(sequences, Tensor):
        if sequences.dim() == 2:
            sequences = [sequences]
        elif sequences.dim() == 3:
            sequences = list(sequences)
        else:
            raise ValueError(f"{name} must be a list of [T, D] tensors, got a tensor of shape "
                             f"{tuple(sequences.shape)}")
    sequences = list(sequences)
    if len(sequences) == 0:
        raise ValueError(f"{name} is empty: expected at least one [T, D] sequence")
    out = []
    for i, s in enumerate(sequences):
        if not isinstance(s, Tensor):
            raise TypeError(f"{name}[{i}] must be a torch.Tensor [T, D], got {type(s).__name__}")
        if s.dim() != 2:
            raise ValueError(f"{name}[{i}] must have shape [T, D], got {tuple(s.shape)}")
        if s.shape[0] < 1:
            raise ValueError(f"{name}[{i}] has 0 frames: every sequence needs at least one")
        if not s.is_floating_point():
            raise TypeError(f"{name}[{i}] must be a floating tensor, got {s.dtype}")
        if dim is not None and s.shape[1] != dim:
            raise ValueError(f"{name}[{i}] has D = {s.shape[1]}, expected D = {dim}")
        dim = s.shape[1]
        if not torch.isfinite(s).all():
            raise ValueError(f"{name}[{i}] contains NaN or inf (training data must be complete)")
        out.append(s)
    return out


# ----------------------------------------------------------------------------- layout

def pad_by_symbol(sequences: Sequence[Tensor], symbols: Sequence[int] | Tensor, n_symbols: int,
                  dtype=None, device=None) -> tuple[Tensor, Tensor]:
    """Lay sequences out per symbol in one padded tensor.

    Args:
        sequences: S_total tensors ``[T_i, D]``.
        symbols: the symbol index (``0..K-1``) of each sequence.
        n_symbols: K.

    Returns:
        ``X [S, T, K, D]`` (``X[s, :, k]`` is the s-th sequence of symbol k, zero padded) and
        ``lengths [S, K]`` long (0 where symbol k has fewer than s + 1 sequences).
    """
    symbols = [int(k) for k in (symbols.tolist() if isinstance(symbols, Tensor) else symbols)]
    if len(symbols) != len(sequences):
        raise ValueError(f"symbols has {len(symbols)} entries for {len(sequences)} sequences")
    dtype = dtype or sequences[0].dtype
    device = device or sequences[0].device
    counts = [0] * n_symbols
    slot = []
    for k in symbols:
        if not 0 <= k < n_symbols:
            raise ValueError(f"symbol index {k} outside 0..{n_symbols - 1}")
        slot.append(counts[k])
        counts[k] += 1
    S = max(counts)
    T = max(s.shape[0] for s in sequences)
    D = sequences[0].shape[1]
    X = torch.zeros(S, T, n_symbols, D, dtype=dtype, device=device)
    lengths = torch.zeros(S, n_symbols, dtype=torch.long, device=device)
    for seq, k, s in zip(sequences, symbols, slot):
        X[s, : seq.shape[0], k] = seq.to(dtype=dtype, device=device)
        lengths[s, k] = seq.shape[0]
    return X, lengths


# ----------------------------------------------------------------------------- emissions (own symbol)

def safe_cholesky(covars: Tensor) -> Tensor:
    """Cholesky factor of ``[..., D, D]``; matrices that are not numerically positive definite get
    growing diagonal jitter (relative to their mean diagonal) until they factor."""
    L, info = torch.linalg.cholesky_ex(covars)
    if bool((info == 0).all()):
        return L
    eye = torch.eye(covars.shape[-1], dtype=covars.dtype, device=covars.device)
    scale = torch.diagonal(covars, dim1=-2, dim2=-1).abs().mean(-1).clamp_min(1e-12)[..., None, None]
    jitter = 1e-10
    while True:
        bad = (info != 0)[..., None, None]
        fixed = torch.where(bad, covars + jitter * scale * eye, covars)
        L, info2 = torch.linalg.cholesky_ex(fixed)
        if bool((info2 == 0).all()) or jitter > 1e3:
            return L
        jitter *= 100.0


def _tri(D: int, device) -> tuple[Tensor, Tensor]:
    return tuple(torch.triu_indices(D, D, device=device))


def _own_log_prob_kfc(X: Tensor, means: Tensor, covars: Tensor):
    """Core of :func:`own_component_log_prob` in the ``[K, F = S*T, C = N*M]`` layout.

    Returns ``(log_comp [K, F, C], Xc [K, F, D], XXc [K, F, D(D+1)/2], centre [K, D])`` where
    ``Xc = x - centre_k`` and ``XXc`` the upper triangle of its outer products (reused for the
    statistics).
    """
    S, T, K, D = X.shape
    _, N, M, _ = means.shape
    C = N * M
    iu, ju = _tri(D, X.device)
    L = safe_cholesky(covars)                                              # [K, N, M, D, D]
    P = torch.cholesky_inverse(L.reshape(-1, D, D)).reshape(K, C, D, D)
    P = 0.5 * (P + P.transpose(-1, -2))
    Ptri = P[..., iu, ju] * torch.where(iu == ju, 1.0, 2.0).to(P.dtype)    # [K, C, D(D+1)/2]
    centre = means.reshape(K, C, D).mean(1)                                # [K, D]
    muc = means.reshape(K, C, D) - centre[:, None]
    Pmu = (P @ muc[..., None])[..., 0]                                     # [K, C, D]
    const = (Pmu * muc).sum(-1)                                            # [K, C]
    Xc = X.permute(2, 0, 1, 3).reshape(K, S * T, D) - centre[:, None]     # [K, F, D]
    # upper triangle, row by row (slices + cat: much faster than a gather on CPU)
    XXc = torch.cat([Xc[..., i:i + 1] * Xc[..., i:] for i in range(D)], -1)  # [K, F, D(D+1)/2]
    maha = torch.baddbmm(const[:, None], XXc, Ptri.transpose(1, 2))
    maha = torch.baddbmm(maha, Xc, Pmu.transpose(1, 2), alpha=-2.0).clamp_min_(0.0)
    logdet = 2.0 * torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1).reshape(K, C)
    log_comp = (maha.add_(logdet[:, None]).add_(D * math.log(2.0 * math.pi))).mul_(-0.5)
    return log_comp, Xc, XXc, centre


def own_component_log_prob(X: Tensor, means: Tensor, covars: Tensor) -> Tensor:
    """Component log-densities of every sequence slot under ITS OWN symbol only.

    Args:
        X: ``[S, T, K, D]`` (see :func:`pad_by_symbol`).
        means: ``[K, N, M, D]``.  covars: ``[K, N, M, D, D]``.

    Returns:
        ``[S, T, K, N, M]``: ``log N(X[s, t, k] | means[k, n, m], covars[k, n, m])``.

    The Mahalanobis term is the quadratic form ``xc^T P xc - 2 (P muc)^T xc + muc^T P muc``
    with ``P = Sigma^-1`` and every vector centred on its symbol's mean of means: two batched
    matmuls per symbol stack (``[K, S*T, D*D] x [K, D*D, N*M]`` and ``[K, S*T, D] x
    [K, D, N*M]``); nothing of size ``S*T*N*M*D`` is materialized.
    """
    S, T, K, D = X.shape
    N, M = means.shape[1:3]
    lc = _own_log_prob_kfc(X, means, covars)[0]
    return lc.view(K, S, T, N, M).permute(1, 2, 0, 3, 4)


# ----------------------------------------------------------------------------- E-step / M-step

STAT_KEYS = ("start", "trans", "post", "sum_x", "sum_xx", "loglik", "n_seq", "n_frames")


def _band_offsets(transmat: Tensor) -> list[int] | None:
    """Forward offsets ``j - i`` that carry probability when all are >= 0 and few (a
    left-to-right band), else None (dense)."""
    N = transmat.shape[-1]
    i = torch.arange(N, device=transmat.device)
    d = (i[None, :] - i[:, None]).expand_as(transmat)
    nz = transmat > 0
    if bool((d[nz] < 0).any()):
        return None
    offs = sorted(set(torch.unique(d[nz]).tolist()))
    return offs if len(offs) <= max(1, N // 4) else None


def _expected_transitions(log_alpha: Tensor, lbb: Tensor, log_A: Tensor, loglik: Tensor,
                          valid_next: Tensor) -> Tensor:
    """``sum_{s,t} xi_t(i, j)`` ``[K, N, N]`` in log space (exact at any dynamic range).

    ``log xi_t(i,j) = log alpha_t(i) + log A_ij + log b_{t+1}(j) + log beta_{t+1}(j) - log P``;
    ``lbb = log b + log beta`` ``[S, T, K, N]``; ``valid_next [S, T-1, K]`` marks t+1 inside
    the sequence. Left-to-right bands only touch their few diagonals.
    """
    S, T, K, N = log_alpha.shape
    ninf = torch.tensor(-math.inf, dtype=log_alpha.dtype, device=log_alpha.device)
    la = torch.where(valid_next[..., None], log_alpha[:, :-1] - loglik[:, None, :, None], ninf)
    lb1 = lbb[:, 1:]
    offs = _band_offsets(torch.exp(log_A))
    if offs is None:                       # dense: chunks of frames bound the [.., N, N] memory
        la_f, lb_f = la.flatten(0, 1), lb1.flatten(0, 1)                   # [F, K, N]
        step = max(1, (1 << 23) // (K * N * N))
        parts = [torch.logsumexp(la_f[i:i + step, :, :, None] + lb_f[i:i + step, :, None, :], 0)
                 for i in range(0, la_f.shape[0], step)]
        return torch.exp(torch.logsumexp(torch.stack(parts), 0) + log_A)
    out = torch.zeros(K, N, N, dtype=log_alpha.dtype, device=log_alpha.device)
    i = torch.arange(N, device=log_alpha.device)
    for o in offs:
        n = N - o
        lx = torch.logsumexp((la[..., :n] + lb1[..., o:]).flatten(0, 1), dim=0)   # [K, n]
        out[:, i[:n], i[:n] + o] = torch.exp(lx + log_A[:, i[:n], i[:n] + o])
    return out


def e_step(X: Tensor, lengths: Tensor, startprob: Tensor, transmat: Tensor, weights: Tensor,
           means: Tensor, covars: Tensor) -> dict[str, Tensor]:
    """One batched E-step for K symbols.

    Args:
        X: ``[S, T, K, D]`` padded per symbol, ``lengths [S, K]`` (0 = empty slot).
        startprob ``[K, N]``, transmat ``[K, N, N]``, weights ``[K, N, M]``,
        means ``[K, N, M, D]``, covars ``[K, N, M, D, D]``.

    Returns:
        Additive statistics: ``start [K, N]`` (sum of gamma at t = 0), ``trans [K, N, N]``
        (expected transition counts), ``post [K, N, M]`` (sum of component responsibilities r),
        ``sum_x [K, N, M, D]`` (sum r x), ``sum_xx [K, N, M, D, D]`` (sum r x x^T),
        ``loglik [K]`` (total log-likelihood per symbol), ``n_seq [K]``, ``n_frames [K]``.
    """
    from .inference import backward, forward

    S, T, K, D = X.shape
    N, M = weights.shape[1], weights.shape[2]
    C = N * M
    t_idx = torch.arange(T, device=X.device)
    valid = t_idx[None, :, None] < lengths[:, None, :]                     # [S, T, K]
    log_comp, Xc, XXc, centre = _own_log_prob_kfc(X, means, covars)       # [K, F, C]
    log_wc = log_comp.add_(torch.log(weights).reshape(K, 1, C)).view(K, S * T, N, M)
    # log-sum-exp over the M components by hand: the shifted exponentials are reused for r
    mx = log_wc.amax(-1, keepdim=True)
    mx = torch.where(torch.isfinite(mx), mx, torch.zeros_like(mx))
    e = log_wc.sub_(mx).exp_()                                             # [K, F, N, M]
    esum = e.sum(-1)                                                       # [K, F, N]
    log_bk = torch.log(esum) + mx[..., 0]                                  # [K, F, N]
    log_b = log_bk.view(K, S, T, N).permute(1, 2, 0, 3)                    # [S, T, K, N]
    log_b = torch.where(valid[..., None], log_b, torch.zeros((), dtype=X.dtype, device=X.device))
    # log b = 0 on padding keeps alpha's total mass (rows of A sum to 1) and beta = 1 there, so
    # no per-slot lengths are needed by forward/backward; padded transitions are dropped below.
    log_pi = torch.log(startprob)
    log_A = torch.log(transmat)
    log_alpha, loglik = forward(log_b, log_pi, log_A, None)               # [S, T, K, N], [S, K]
    log_beta = backward(log_b, log_A, None)
    has = lengths > 0                                                      # [S, K]
    loglik = torch.where(has, loglik, torch.zeros_like(loglik))
    log_gamma = log_alpha + log_beta - loglik[:, None, :, None]
    zero = torch.zeros((), dtype=X.dtype, device=X.device)
    gamma = torch.where(valid[..., None], torch.exp(log_gamma), zero)     # [S, T, K, N]
    if T > 1:
        trans = _expected_transitions(log_alpha, log_b + log_beta, log_A, loglik, valid[:, 1:])
    else:
        trans = torch.zeros_like(transmat)
    # component responsibilities r = gamma * softmax over components, layout [K, F, C]
    gk = gamma.permute(2, 0, 1, 3).reshape(K, S * T, N)
    Rk = e.mul_((gk / esum.clamp_min(torch.finfo(X.dtype).tiny))[..., None]).reshape(K, S * T, C)
    post = Rk.sum(1)                                                       # [K, C]
    RkT = Rk.transpose(1, 2)
    sxc = torch.bmm(RkT, Xc)                                               # [K, C, D]
    iu, ju = _tri(D, X.device)
    sxxc = torch.zeros(K, C, D, D, dtype=X.dtype, device=X.device)
    tri = torch.bmm(RkT, XXc)                                              # [K, C, D(D+1)/2]
    sxxc[..., iu, ju] = tri
    sxxc[..., ju, iu] = tri
    # back to uncentred (additive, centre-free) statistics
    c = centre[:, None]                                                    # [K, 1, D]
    outer = sxc[..., :, None] * c[..., None, :]
    sum_xx = (sxxc + outer + outer.transpose(-1, -2)
              + post[..., None, None] * (c[..., :, None] * c[..., None, :]))
    sum_x = sxc + post[..., None] * c
    return {
        "start": gamma[:, 0].sum(0),
        "trans": trans,
        "post": post.view(K, N, M),
        "sum_x": sum_x.view(K, N, M, D),
        "sum_xx": sum_xx.view(K, N, M, D, D),
        "loglik": loglik.sum(0),
        "n_seq": has.sum(0).to(X.dtype),
        "n_frames": lengths.sum(0).to(X.dtype),
    }


def sum_stats(*stats: dict[str, Tensor]) -> dict[str, Tensor]:
    """Add statistics dicts (minibatches; ``torch.distributed.all_reduce`` does the same per key)."""
    out = {k: v.clone() for k, v in stats[0].items()}
    for s in stats[1:]:
        for k in out:
            out[k] = out[k] + s[k]
    return out


def m_step(stats: dict[str, Tensor], startprob: Tensor, transmat: Tensor, weights: Tensor,
           means: Tensor, covars: Tensor, reg_covar: float = 1e-3,
           update: str = "stmcw") -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Maximum-likelihood parameters from additive statistics (pure; inputs are not modified).

    The current parameters are only used where the statistics carry no information (a state
    never visited, a component with zero responsibility): those keep their previous values, so
    degenerate data never produces NaN. ``reg_covar`` is added to every covariance diagonal.
    ``update`` picks what is re-estimated, like hmmlearn's ``params`` (s, t, w, m, c).

    Returns:
        ``(startprob, transmat, weights, means, covars)``.
    """
    dt = means.dtype
    eye = torch.eye(means.shape[-1], dtype=dt, device=means.device)
    if "s" in update:
        tot = stats["start"].sum(-1, keepdim=True)
        startprob = torch.where(tot > _TINY, stats["start"] / tot.clamp_min(_TINY), startprob)
    if "t" in update:
        row = stats["trans"].sum(-1, keepdim=True)
        transmat = torch.where(row > _TINY, stats["trans"] / row.clamp_min(_TINY), transmat)
    post = stats["post"]                                                  # [K, N, M]
    if "w" in update:
        tot = post.sum(-1, keepdim=True)
        weights = torch.where(tot > _TINY, post / tot.clamp_min(_TINY), weights)
    ok = (post > 1e-10 * post.sum((-1, -2), keepdim=True).clamp_min(_TINY)) & (post > _TINY)
    n = post.clamp_min(_TINY)[..., None]
    new_means = stats["sum_x"] / n
    if "c" in update:
        cov = stats["sum_xx"] / n[..., None] - new_means[..., :, None] * new_means[..., None, :]
        cov = 0.5 * (cov + cov.transpose(-1, -2)) + reg_covar * eye
        covars = torch.where(ok[..., None, None], cov, covars)
    if "m" in update:
        means = torch.where(ok[..., None], new_means, means)
    return startprob, transmat, weights, means, covars


# ----------------------------------------------------------------------------- initialization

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


# ----------------------------------------------------------------------------- EM loop

def fit_em(sequences: Sequence[Tensor], symbols: Sequence[int], params, n_iter: int = 20,
           tol: float = 1e-4, reg_covar: float = 1e-3, progress: bool = True,
           update: str = "stmcw", desc: str = "EM"):
    """Baum-Welch for K symbols at once (one padded batch, one batched E-step per iteration).

    Args:
        params: initial ``(startprob, transmat, weights, means, covars)`` stacked over K.
        tol: stop when the total log-likelihood gain is below ``tol * |loglik|`` (relative).

    Returns:
        ``(params, history, per_symbol_history, converged)``: history is the total
        log-likelihood at the start of every iteration (as hmmlearn's ``monitor_.history``),
        per_symbol_history ``[iterations, K]``.
    """
    startprob, transmat, weights, means, covars = params
    K = startprob.shape[0]
    X, lengths = pad_by_symbol(sequences, symbols, K, dtype=means.dtype, device=means.device)
    history: list[float] = []
    per_symbol: list[Tensor] = []
    converged = False
    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=n_iter, desc=desc, leave=False)
    try:
        for it in range(n_iter):
            stats = e_step(X, lengths, startprob, transmat, weights, means, covars)
            ll = float(stats["loglik"].sum())
            if not math.isfinite(ll):
                raise FloatingPointError(f"EM log-likelihood became {ll} at iteration {it}")
            per_symbol.append(stats["loglik"].detach().cpu())
            prev = history[-1] if history else None
            history.append(ll)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loglik=f"{ll:.6g}")
            if prev is not None and ll - prev < tol * abs(prev):
                converged = True
                break
            startprob, transmat, weights, means, covars = m_step(
                stats, startprob, transmat, weights, means, covars, reg_covar=reg_covar,
                update=update)
    finally:
        if bar is not None:
            bar.close()
    hist_k = torch.stack(per_symbol) if per_symbol else torch.zeros(0, K)
    return (startprob, transmat, weights, means, covars), history, hist_k, converged


# ----------------------------------------------------------------------------- generation (pure)

def sample_hmm(startprob: Tensor, transmat: Tensor, weights: Tensor, means: Tensor, covars: Tensor,
               n_frames: int, generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
    """Sample one sequence from one HMM (``startprob [N]``, ..., ``covars [N, M, D, D]``).

    Returns:
        ``x [T, D]`` and ``states [T]`` (long). Random numbers are drawn on the CPU from
        ``generator`` (same generator state -> same sample on every device).
    """
    if not isinstance(n_frames, int) or n_frames < 1:
        raise ValueError(f"n_frames must be an int >= 1, got {n_frames!r}")
    dev, dt = means.device, means.dtype
    D = means.shape[-1]
    pi = startprob.detach().cpu().double()
    A = transmat.detach().cpu().double()
    W = weights.detach().cpu().double()
    states = torch.empty(n_frames, dtype=torch.long)
    comps = torch.empty(n_frames, dtype=torch.long)
    s = int(torch.multinomial(pi, 1, generator=generator))
    for t in range(n_frames):
        if t > 0:
            s = int(torch.multinomial(A[s], 1, generator=generator))
        states[t] = s
        comps[t] = int(torch.multinomial(W[s], 1, generator=generator))
    z = torch.randn(n_frames, D, generator=generator, dtype=torch.float64).to(device=dev, dtype=dt)
    states, comps = states.to(dev), comps.to(dev)
    L = safe_cholesky(covars[states, comps])
    x = means[states, comps] + (L @ z[..., None])[..., 0]
    return x, states


def expected_state_path(startprob: Tensor, transmat: Tensor, n_frames: int | None = None) -> Tensor:
    """Deterministic state path of one HMM from the durations A implies.

    Starts in ``argmax(startprob)``; each state i lasts its expected duration
    ``1 / (1 - a_ii)`` frames (at least 1), then the path moves to the most likely other state
    ``argmax_{j != i} a_ij``; it stops at an absorbing state, a state already visited, or after
    N states. An absorbing or final state gets the mean duration of the others. With
    ``n_frames`` the durations are rescaled to that total (each state keeps >= 1 frame where
    possible).

    Returns:
        ``states [T]`` long.
    """
    A = transmat.detach().cpu().double()
    N = A.shape[0]
    s = int(torch.argmax(startprob.detach().cpu()))
    order, durs = [], []
    seen = set()
    while s not in seen and len(order) < N:
        seen.add(s)
        order.append(s)
        stay = float(A[s, s])
        durs.append(1.0 / (1.0 - stay) if stay < 1.0 - 1e-9 else float("nan"))
        row = A[s].clone()
        row[s] = -1.0
        nxt = int(torch.argmax(row))
        if row[nxt] <= 0:
            break
        s = nxt
    finite = [d for d in durs if math.isfinite(d)]
    fill = sum(finite) / len(finite) if finite else 1.0
    durs = [d if math.isfinite(d) else fill for d in durs]
    total = sum(durs)
    target = total if n_frames is None else float(n_frames)
    if n_frames is not None and (not isinstance(n_frames, int) or n_frames < 1):
        raise ValueError(f"n_frames must be an int >= 1, got {n_frames!r}")
    # integer durations by cumulative rounding (sum is exact)
    edges = [round(target * sum(durs[: i + 1]) / total) for i in range(len(durs))]
    edges = [max(1, e) for e in edges] if n_frames is None else edges
    states, start = [], 0
    for s, e in zip(order, edges):
        states += [s] * max(0, e - start)
        start = max(start, e)
    if not states:
        states = [order[0]]
    if n_frames is not None:
        states = (states + [states[-1]] * n_frames)[:n_frames]
    return torch.tensor(states, dtype=torch.long, device=transmat.device)


# ----------------------------------------------------------------------------- module

class GaussianMixtureHMM(nn.Module):
    """One HMM with full-covariance Gaussian-mixture outputs (a K = 1 view of ProtoSymbols).

    Parameters are buffers, read and set with hmmlearn's names without the trailing underscore:
    ``.startprob [N]``, ``.transmat [N, N]``, ``.weights [N, M]``, ``.means [N, M, D]``,
    ``.covars [N, M, D, D]``.

    Args:
        n_states: N.  n_mix: M.  dim: D.
        topology: ``"left-to-right"`` (transitions ``i -> i..i+max_jump``) or ``"ergodic"``.
        max_jump: largest forward jump of the left-to-right topology.
        dtype, device: of the parameters.

    Example:
        >>> hmm = GaussianMixtureHMM(5, 2, 3).fit([torch.randn(40, 3, dtype=torch.float64)],
        ...                                      progress=False)
        >>> hmm.log_likelihood(torch.randn(2, 30, 3, dtype=torch.float64)).shape
        torch.Size([2])
    """

    def __init__(self, n_states: int, n_mix: int, dim: int, topology: str = "left-to-right",
                 max_jump: int = 1, dtype=torch.float64, device="cpu"):
        super().__init__()
        _check_topology(topology, max_jump, n_states)
        for name, v in (("n_mix", n_mix), ("dim", dim)):
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be an int >= 1, got {v!r}")
        self.n_states, self.n_mix, self.dim = n_states, n_mix, dim
        self.topology, self.max_jump = topology, max_jump
        N, M, D = n_states, n_mix, dim
        f = dict(dtype=dtype, device=device)
        allowed = allowed_transitions(N, topology, max_jump, device=device).to(dtype)
        start = torch.zeros(N, **f)
        if topology == "ergodic":
            start += 1.0 / N
        else:
            start[0] = 1.0
        self.register_buffer("startprob", start)
        self.register_buffer("transmat", allowed / allowed.sum(-1, keepdim=True))
        self.register_buffer("weights", torch.full((N, M), 1.0 / M, **f))
        self.register_buffer("means", torch.zeros(N, M, D, **f))
        self.register_buffer("covars", torch.eye(D, **f).expand(N, M, D, D).clone())
        self.fit_history: list[float] = []
        self.converged = False

    # -- construction
    @classmethod
    def from_params(cls, startprob: Tensor, transmat: Tensor, weights: Tensor, means: Tensor,
                    covars: Tensor, topology: str | None = None, max_jump: int = 1
                    ) -> "GaussianMixtureHMM":
        """Build from parameters (hmmlearn shapes). The topology tag is inferred from the zeros
        of ``transmat`` when not given (it only matters for re-fitting's initialization)."""
        means = torch.as_tensor(means)
        if means.dim() != 3:
            raise ValueError(f"means must have shape [N, M, D], got {tuple(means.shape)}")
        N, M, D = means.shape
        f = dict(dtype=means.dtype, device=means.device)
        if topology is None:
            tm = torch.as_tensor(transmat)
            topology = "ergodic" if bool((torch.tril(tm, -1) > 0).any()) else "left-to-right"
            if topology == "left-to-right" and N > 1:
                d = torch.arange(N)[None, :] - torch.arange(N)[:, None]
                nz = (tm.cpu() > 0) & (d > 0)
                max_jump = max(1, int(d[nz].max()) if nz.any() else 1)
        hmm = cls(N, M, D, topology=topology, max_jump=max_jump, **f)
        hmm.set_params(startprob, transmat, weights, means, covars)
        return hmm

    def set_params(self, startprob, transmat, weights, means, covars) -> "GaussianMixtureHMM":
        """Set all parameters (checked) from tensors or arrays of hmmlearn's shapes."""
        f = dict(dtype=self.means.dtype, device=self.means.device)
        N, M, D = self.n_states, self.n_mix, self.dim
        vals = {}
        for name, v, shape in (("startprob", startprob, (N,)), ("transmat", transmat, (N, N)),
                               ("weights", weights, (N, M)), ("means", means, (N, M, D)),
                               ("covars", covars, (N, M, D, D))):
            v = torch.as_tensor(v).to(**f)
            if tuple(v.shape) != shape:
                raise ValueError(f"{name} must have shape {list(shape)}, got {list(v.shape)}")
            if not torch.isfinite(v).all():
                raise ValueError(f"{name} contains NaN or inf")
            vals[name] = v
        check_stochastic(vals["startprob"], "startprob")
        check_stochastic(vals["transmat"], "transmat")
        check_stochastic(vals["weights"], "weights")
        check_covars(vals["covars"], "covars")
        for k, v in vals.items():
            setattr(self, k, v.clone())
        return self

    def _stacked(self):
        return (self.startprob[None], self.transmat[None], self.weights[None], self.means[None],
                self.covars[None])

    def as_symbols(self, name: str = "hmm"):
        """This HMM as a one-symbol :class:`torchmimesis.ProtoSymbols` (shares no storage)."""
        from .symbols import ProtoSymbols
        p = [t.clone() for t in self._stacked()]
        return ProtoSymbols(*p, names=[name], space="joint",
                            meta={"topology": self.topology, "max_jump": self.max_jump})

    # -- training
    def fit(self, sequences, n_iter: int = 20, tol: float = 1e-4, seed: int = 0,
            progress: bool = True, reg_covar: float = 1e-3, init: bool = True,
            update: str = "stmcw") -> "GaussianMixtureHMM":
        """Baum-Welch on a list of ``[T_i, D]`` sequences (one padded batch).

        Args:
            sequences: list of ``[T_i, D]`` tensors (or one ``[T, D]`` / ``[B, T, D]`` tensor).
            n_iter: maximum EM iterations.  tol: relative convergence tolerance.
            seed: seeds the k-means initialization (same seed -> same model).
            progress: tqdm bar.  reg_covar: added to every covariance diagonal.
            init: False starts from the current parameters (hmmlearn's ``init_params=""``).
            update: which parameters EM re-estimates (hmmlearn's ``params``: s, t, w, m, c).

        Returns:
            self, with ``.fit_history`` (total log-likelihood at the start of each iteration)
            and ``.converged``.
        """
        seqs = check_sequences(sequences, "sequences", self.dim)
        need = min_frames(self.n_states, self.topology, self.max_jump)
        shortest = min(s.shape[0] for s in seqs)
        if init and shortest < need:
            raise ValueError(
                f"n_states={self.n_states} needs sequences of at least {need} frames with a "
                f"left-to-right topology and max_jump={self.max_jump} (it cannot skip states), "
                f"but the shortest sequence has {shortest}: use fewer states, a larger max_jump "
                f"or topology='ergodic'")
        f = dict(dtype=self.means.dtype, device=self.means.device)
        syms = [0] * len(seqs)
        if init:
            params = init_params(seqs, syms, 1, self.n_states, self.n_mix, self.topology,
                                 self.max_jump, seed=seed, reg_covar=reg_covar, **f)
        else:
            params = self._stacked()
        params, hist, _, conv = fit_em(seqs, syms, params, n_iter=n_iter, tol=tol,
                                       reg_covar=reg_covar, progress=progress, update=update)
        for name, v in zip(("startprob", "transmat", "weights", "means", "covars"), params):
            setattr(self, name, v[0].clone())
        self.fit_history = hist
        self.converged = conv
        return self

    # -- inference
    def log_likelihood(self, x: Tensor, mask: Tensor | None = None,
                       lengths: Tensor | None = None) -> Tensor:
        """``log p(x)`` per sequence, ``x [B, T, D]`` (mask ``[B, T, D]`` True = observed;
        missing dims marginalized; padded frames beyond ``lengths [B]`` ignored) -> ``[B]``."""
        return self.as_symbols().log_likelihood(x, mask, lengths)[:, 0]

    def score(self, x, mask=None, lengths=None) -> Tensor:
        """Alias of :meth:`log_likelihood`."""
        return self.log_likelihood(x, mask, lengths)

    def viterbi(self, x: Tensor, mask: Tensor | None = None, lengths: Tensor | None = None
                ) -> Tensor:
        """Most likely state path ``[B, T]`` (long, -1 on padding)."""
        sym = torch.zeros(x.shape[0], dtype=torch.long, device=x.device) if x.dim() == 3 else 0
        return self.as_symbols().viterbi(x, mask, lengths, symbol=sym)

    def sample(self, n_frames: int, generator: torch.Generator | None = None
               ) -> tuple[Tensor, Tensor]:
        """Classical generation by sampling: ``(x [T, D], states [T])``."""
        return sample_hmm(self.startprob, self.transmat, self.weights, self.means, self.covars,
                          n_frames, generator)

    def expected_trajectory(self, n_frames: int | None = None) -> tuple[Tensor, Tensor]:
        """Deterministic classical generation: expected durations from A, mixture means.
        Returns ``(y [T, D], states [T])``."""
        states = expected_state_path(self.startprob, self.transmat, n_frames)
        y = (self.weights[..., None] * self.means).sum(-2)[states]
        return y, states

    def generate(self, x: Tensor, mask: Tensor | None = None, lengths: Tensor | None = None,
                 method: str = "responsibility", means: Tensor | None = None,
                 cross_covars: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Observation-conditioned generation g(lambda, x); see
        :meth:`torchmimesis.ProtoSymbols.generate` (``means [N, M, D']`` to emit elsewhere)."""
        ps = self.as_symbols()
        sym = torch.zeros(x.shape[0], dtype=torch.long, device=x.device)
        return ps.generate(x, mask, lengths, symbol=sym, method=method,
                           means=None if means is None else means[None],
                           cross_covars=None if cross_covars is None else cross_covars[None])

    def extra_repr(self) -> str:
        return (f"n_states={self.n_states}, n_mix={self.n_mix}, dim={self.dim}, "
                f"topology={self.topology!r}, max_jump={self.max_jump}")


def check_stochastic(p: Tensor, name: str, atol: float | None = None) -> None:
    """Non-negative and summing to 1 along the last dim (else ValueError naming ``name``)."""
    if atol is None:
        atol = 1e-6 if p.dtype == torch.float64 else 1e-4
    if bool((p < 0).any()):
        raise ValueError(f"{name} has negative probabilities")
    s = p.sum(-1)
    if not bool(torch.allclose(s, torch.ones_like(s), atol=atol, rtol=0)):
        raise ValueError(f"{name} must sum to 1 along its last dimension (max error "
                         f"{float((s - 1).abs().max()):.3g})")


def check_covars(c: Tensor, name: str) -> None:
    """Symmetric positive definite ``[..., D, D]`` (else ValueError naming ``name``)."""
    tol = 1e-8 if c.dtype == torch.float64 else 1e-4
    scale = c.abs().amax(dim=(-1, -2), keepdim=True).clamp_min(1e-30)
    if bool(((c - c.transpose(-1, -2)).abs() > tol * scale).any()):
        raise ValueError(f"{name} must be symmetric")
    _, info = torch.linalg.cholesky_ex(c)
    if bool((info != 0).any()):
        raise ValueError(f"{name} must be positive definite ({int((info != 0).sum())} matrices "
                         f"are not)")
