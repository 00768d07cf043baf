"""Baum-Welch (EM) for K Gaussian-mixture HMMs with full covariances, batched over the symbols.

Pure functions on *stacked* parameters of K symbols at once (``startprob [K, N]``,
``transmat [K, N, N]``, ``weights [K, N, M]``, ``means [K, N, M, D]``, ``covars [K, N, M, D, D]``),
used by both :class:`torchmimesis.hmm.GaussianMixtureHMM` (K = 1) and
:class:`torchmimesis.symbols.ProtoSymbols`:

- :func:`pad_by_symbol` lays variable-length sequences that each belong to one symbol out as one
  padded tensor ``X [S, T, K, D]`` (slot ``s`` of symbol ``k``) with ``lengths [S, K]``
  (0 = empty slot), so the E-step of all K symbols is ONE batched pass in which every sequence is
  scored only under its own symbol (:func:`own_component_log_prob`).
- :func:`e_step` returns ADDITIVE sufficient statistics (a dict of tensors, see
  :func:`sum_stats`): statistics of two halves of a data set summed equal those of the whole,
  so the E-step runs in chunks of sequences (``max_memory``) and over the ranks of a process
  group (one all-reduce per iteration, :mod:`torchmimesis.distributed`). The moments are taken
  about a per-symbol shift (the mean of its component means), so the covariances stay
  accurate under any constant offset of the data.
- :func:`m_step` maps statistics to parameters (exact maximum likelihood, plus ``reg_covar`` on
  the covariance diagonal, like scikit-learn's ``reg_covar`` / hmmlearn's ``min_covar``; every
  covariance positive definite).
- :func:`init_params` is the initialization: a uniform segmentation of each sequence into the N
  states, then a seeded k-means per state for the M components.
- :func:`fit_em` runs the loop (relative-tolerance convergence, a stop on any decrease, the
  best iterate returned, tqdm progress bar, a per-iteration callback and a resumable state).

The topology helpers shared by both classes live here too; the checks of data and options in
:mod:`torchmimesis.validate`.
"""
from __future__ import annotations

import math
from typing import Sequence

import torch
from torch import Tensor

from .checks import check_choice, check_int, check_number
from .gaussian import stacked_component_log_prob
from .inference import backward, forward
from .validate import check_n_iter, check_reg_covar, check_tol, check_update, data_limit

TOPOLOGIES = ("left-to-right", "ergodic")
_TINY = 1e-300


# ----------------------------------------------------------------------------- checks

def check_topology(topology: str, max_jump: int, n_states: int) -> None:
    """``topology`` is known and ``max_jump``, ``n_states`` are integers >= 1 (not bools).

    Raises:
        ValueError: an unknown topology or a value below 1.  TypeError: not an integer.
    """
    check_choice(topology, "topology", TOPOLOGIES)
    check_int(max_jump, "max_jump", low=1)
    check_int(n_states, "n_states", low=1)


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
    check_topology(topology, max_jump, n_states)
    if topology == "ergodic":
        return torch.ones(n_states, n_states, dtype=torch.bool, device=device)
    i = torch.arange(n_states, device=device)
    d = i[None, :] - i[:, None]
    return (d >= 0) & (d <= max_jump)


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

def _own_log_prob(X: Tensor, means: Tensor, covars: Tensor):
    """:func:`own_component_log_prob` in the ``[K, F = S*T, C = N*M]`` layout.

    Returns ``(log_comp [K, F, C], phi [K, F, D(D+1)/2 + D + 1], centre [K, D])``: the features
    of ``X - centre_k`` are reused for the statistics.
    """
    S, T, K, D = X.shape
    C = means.shape[1] * means.shape[2]
    return stacked_component_log_prob(X.permute(2, 0, 1, 3).reshape(K, S * T, D),
                                      means.reshape(K, C, D), covars.reshape(K, C, D, D))


def own_component_log_prob(X: Tensor, means: Tensor, covars: Tensor) -> Tensor:
    """Component log-densities of every sequence slot under ITS OWN symbol only.

    Args:
        X: ``[S, T, K, D]`` (see :func:`pad_by_symbol`).
        means: ``[K, N, M, D]``.  covars: ``[K, N, M, D, D]``.

    Returns:
        ``[S, T, K, N, M]``: ``log N(X[s, t, k] | means[k, n, m], covars[k, n, m])``, one batched
        matmul of quadratic features per symbol (:func:`torchmimesis.gaussian.stacked_component_log_prob`).
    """
    S, T, K, D = X.shape
    N, M = means.shape[1:3]
    lc = _own_log_prob(X, means, covars)[0]
    return lc.view(K, S, T, N, M).permute(1, 2, 0, 3, 4)


# ----------------------------------------------------------------------------- E-step / M-step

STAT_KEYS = ("start", "trans", "post", "sum_x", "sum_xx", "loglik", "n_seq", "n_frames", "shift")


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
        ``sum_x [K, N, M, D]`` (sum r (x - shift)), ``sum_xx [K, N, M, D, D]``
        (sum r (x - shift)(x - shift)^T), ``loglik [K]`` (total log-likelihood per symbol),
        ``n_seq [K]``, ``n_frames [K]``, and ``shift [K, D]``, the mean of each symbol's
        component means. The moments are taken about ``shift``, a function of the parameters
        only (the same for every minibatch, so the sums stay additive), which keeps the
        covariance ``sum_xx / n - (sum_x / n)(sum_x / n)^T`` accurate under any constant offset
        of the data; uncentred moments would lose every digit once the offset's square dwarfs
        the variance.
    """
    S, T, K, D = X.shape
    N, M = weights.shape[1], weights.shape[2]
    C = N * M
    t_idx = torch.arange(T, device=X.device)
    valid = t_idx[None, :, None] < lengths[:, None, :]                     # [S, T, K]
    log_comp, phi, centre = _own_log_prob(X, means, covars)               # [K, F, C]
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
    # moments of the centred frames: phi = [x_i x_j (i <= j), x_i, 1], one bmm for both
    nq = D * (D + 1) // 2
    mom = torch.bmm(Rk.transpose(1, 2), phi)                               # [K, C, nq + D + 1]
    tri, sxc = mom[..., :nq], mom[..., nq:nq + D]
    iu, ju = torch.triu_indices(D, D, device=X.device)
    sxxc = torch.zeros(K, C, D, D, dtype=X.dtype, device=X.device)
    sxxc[..., iu, ju] = tri
    sxxc[..., ju, iu] = tri
    return {
        "start": gamma[:, 0].sum(0),
        "trans": trans,
        "post": post.view(K, N, M),
        "sum_x": sxc.reshape(K, N, M, D),
        "sum_xx": sxxc.view(K, N, M, D, D),
        "loglik": loglik.sum(0),
        "n_seq": has.sum(0).to(X.dtype),
        "n_frames": lengths.sum(0).to(X.dtype),
        "shift": centre,
    }


def _e_step_chunks(X: Tensor, lengths: Tensor, params, rows: int) -> dict[str, Tensor]:
    """:func:`e_step` over chunks of ``rows`` sequence slots (each cut to its longest sequence),
    summed; one call when ``rows`` covers every slot."""
    if rows >= X.shape[0]:
        return e_step(X, lengths, *params)
    parts = []
    for i in range(0, X.shape[0], rows):
        lc = lengths[i:i + rows]
        parts.append(e_step(X[i:i + rows, :int(lc.max())], lc, *params))
    return sum_stats(*parts)


def sum_stats(*stats: dict[str, Tensor]) -> dict[str, Tensor]:
    """Add statistics dicts (minibatches; ``torch.distributed.all_reduce`` does the same per key,
    except ``shift``, which every part computed from the same parameters shares).

    Raises:
        ValueError: no statistics, or parts whose ``shift`` differs (computed from different
            parameters).
    """
    if not stats:
        raise ValueError("sum_stats needs at least one statistics dict")
    out = {k: v.clone() for k, v in stats[0].items()}
    for i, s in enumerate(stats[1:], 1):
        for k in out:
            if k == "shift":
                if not torch.equal(out[k], s[k]):
                    raise ValueError(f"stats[{i}] has another shift than stats[0]: statistics "
                                     f"can only be added when computed from the same parameters")
                continue
            out[k] = out[k] + s[k]
    return out


def _project_psd(cov: Tensor, reg_covar: float) -> Tensor:
    """``cov + reg_covar I`` with a positive definite guarantee.

    In exact arithmetic ``cov`` (a weighted sample covariance) is positive semi-definite; the
    rare matrix that rounding leaves with an eigenvalue below ``-reg_covar / 2`` has its negative
    eigenvalues set to 0 first, so every result has eigenvalues >= ``reg_covar / 2`` (>=
    ``reg_covar`` for a projected one). Matrices that need no projection are returned bit for bit.
    """
    D = cov.shape[-1]
    eye = torch.eye(D, dtype=cov.dtype, device=cov.device)
    out = cov + reg_covar * eye
    _, info = torch.linalg.cholesky_ex(cov + (0.5 * reg_covar) * eye)
    bad = info != 0
    if bool(bad.any()):
        c = cov[bad]
        ev, V = torch.linalg.eigh(c)
        fixed = (V * ev.clamp_min(0.0)[..., None, :]) @ V.transpose(-1, -2)
        out[bad] = 0.5 * (fixed + fixed.transpose(-1, -2)) + reg_covar * eye
    return out


def m_step(stats: dict[str, Tensor], startprob: Tensor, transmat: Tensor, weights: Tensor,
           means: Tensor, covars: Tensor, reg_covar: float = 1e-3,
           update: str = "stmcw") -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Maximum-likelihood parameters from additive statistics (pure; inputs are not modified).

    The current parameters are only used where the statistics carry no information (a state
    never visited, a component with zero responsibility): those keep their previous values, so
    degenerate data never produces NaN. ``reg_covar`` is added to every covariance diagonal
    and every new covariance is positive definite (see :func:`_project_psd`; with
    ``reg_covar = 0``, the exact ML step, semi-definite). ``update`` picks what is
    re-estimated, like hmmlearn's ``params`` (s, t, w, m, c); covariances re-estimated with
    the means held fixed are taken about those fixed means (the ML covariance given them).

    Args:
        stats: from :func:`e_step` (or :func:`sum_stats`).
        startprob ``[K, N]``, transmat ``[K, N, N]``, weights ``[K, N, M]``,
        means ``[K, N, M, D]``, covars ``[K, N, M, D, D]``: the current parameters.
        reg_covar: >= 0.  update: letters from ``"stmcw"``.

    Returns:
        ``(startprob, transmat, weights, means, covars)``.

    Raises:
        ValueError / TypeError: ``reg_covar`` negative, NaN or inf; ``update`` not letters of
            ``"stmcw"``.
    """
    reg_covar = check_number(reg_covar, "reg_covar", low=0.0)
    check_update(update)
    dt = means.dtype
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
    shift = stats["shift"].to(dt)[:, None, None, :]                        # [K, 1, 1, D]
    d = stats["sum_x"] / n                                                 # new mean - shift
    if "c" in update:
        if "m" not in update:          # about the fixed means: ML given them
            d_fix = d - (means - shift)
            extra = d_fix[..., :, None] * d_fix[..., None, :]
        else:
            extra = 0.0
        cov = stats["sum_xx"] / n[..., None] - d[..., :, None] * d[..., None, :] + extra
        cov = _project_psd(0.5 * (cov + cov.transpose(-1, -2)), reg_covar)
        covars = torch.where(ok[..., None, None], cov, covars)
    if "m" in update:
        means = torch.where(ok[..., None], shift + d, means)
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


# ----------------------------------------------------------------------------- EM loop

def _nonfinite_cause(X: Tensor, lengths: Tensor, params, it: int, reg_covar: float) -> str:
    """Why an E-step gave a non-finite log-likelihood, for the error message."""
    valid = torch.arange(X.shape[1], device=X.device)[None, :, None] < lengths[:, None, :]
    amax = float(torch.where(valid[..., None], X.abs(), torch.zeros((), dtype=X.dtype,
                                                                    device=X.device)).max())
    covars = params[4]
    ev = torch.linalg.eigvalsh(0.5 * (covars + covars.transpose(-1, -2)))
    lo, hi = float(ev[..., 0].min()), float(ev[..., -1].max())
    return (f"EM's log-likelihood is not finite at iteration {it}: the data reach "
            f"{amax:.3g} in magnitude (limit {data_limit(X.dtype):.2g} in {X.dtype}) and the "
            f"covariances' eigenvalues span [{lo:.3g}, {hi:.3g}] with reg_covar = {reg_covar:g}; "
            f"rescale the data or raise reg_covar")


def fit_em(sequences: Sequence[Tensor], symbols: Sequence[int], params, n_iter: int = 20,
           tol: float = 1e-4, reg_covar: float = 1e-3, progress: bool = True,
           update: str = "stmcw", desc: str = "EM", reduce=None, callback=None,
           resume: dict | None = None, max_memory=None):
    """Baum-Welch for K symbols at once (one padded batch, one batched E-step per iteration).

    Each iteration evaluates the current parameters (E-step) and, unless it stops, re-estimates
    them (M-step). It stops when

    - the total log-likelihood gain is below ``tol * |previous|`` (``"tolerance"``: converged),
    - the log-likelihood decreased (``"decrease"``: not converged; EM's fixed-point map then
      works against the likelihood, through rounding or the ``reg_covar`` term),
    - or ``n_iter`` M-steps are done (``"n_iter"``: the last parameters are still evaluated).

    A change within rounding (``64 eps |loglik|``) counts as no change. The parameters returned
    are always the best iterate of the history, never worse than any evaluated one.

    Args:
        params: initial ``(startprob, transmat, weights, means, covars)`` stacked over K
            (``[K, N]``, ``[K, N, N]``, ``[K, N, M]``, ``[K, N, M, D]``, ``[K, N, M, D, D]``).
        n_iter: most M-steps (an integer >= 0; 0 evaluates the initial parameters only).
        tol: relative tolerance (``-inf``: never stop on it).
        reg_covar: > 0, added to every covariance diagonal.
        update: letters of ``"stmcw"``, the parameters re-estimated.
        reduce: None, or a :class:`torchmimesis.distributed.StatsReducer` that sums each
            iteration's statistics over the ranks of a process group (``sequences`` are then
            this rank's shard and every decision uses the reduced log-likelihood, so every rank
            takes the same steps).
        callback: None, or ``callback(state)`` called after every M-step with the loop's state,
            a dict: ``iteration`` (M-steps done), ``params`` (the new parameters, to be evaluated
            next), ``history``, ``per_symbol`` (list of ``[K]``), ``best`` and
            ``best_iteration`` (e.g. to write a checkpoint).
        resume: such a state: the loop continues from it exactly as it would have gone on
            (``params`` is then ignored), so a run resumed from a checkpoint ends with the same
            bits as an uninterrupted one.
        max_memory: None (one E-step over the whole padded batch), or a budget (bytes or a
            string such as ``"512MB"``): the E-step then runs over chunks of sequence slots whose
            working memory fits it (:func:`torchmimesis.chunking.em_bytes_per_frame`) and sums
            their additive statistics, equal to the one-batch statistics up to rounding.

    Returns:
        ``(params, history, per_symbol_history, info)``: ``history[i]`` is the total
        log-likelihood of the parameters after ``i`` M-steps (``history[0]``: the initial ones;
        hmmlearn's ``monitor_.history`` holds the same values without the last), so it has up to
        ``n_iter + 1`` entries; ``per_symbol_history [len(history), K]``; ``info`` a dict with
        ``converged`` (True only when the tolerance was met without a decrease),
        ``stop_reason`` (``"tolerance"``, ``"decrease"`` or ``"n_iter"``), ``best_iteration``
        (the index into ``history`` of the returned parameters), ``best_log_likelihood``
        (``history[best_iteration]``, the maximum) and ``n_iterations`` (M-steps done).

    Raises:
        TypeError / ValueError: ``n_iter`` not an integer >= 0, ``tol`` NaN, ``reg_covar`` not a
            finite number > 0, ``update`` not letters of ``"stmcw"``, or an E-step whose
            log-likelihood is not finite (the message gives the data's magnitude and the
            covariances' eigenvalue range).
    """
    n_iter = check_n_iter(n_iter)
    tol = check_tol(tol)
    reg_covar = check_reg_covar(reg_covar)
    check_update(update)
    K = params[0].shape[0]
    X, lengths = pad_by_symbol(sequences, symbols, K, dtype=params[3].dtype,
                               device=params[3].device)
    rows = X.shape[0]
    if max_memory is not None:
        from .chunking import em_bytes_per_frame, rows_per_chunk
        per_row = em_bytes_per_frame(K, params[0].shape[1], params[2].shape[2], X.shape[3]) * X.shape[1] * K
        rows = rows_per_chunk(per_row, max_memory)
    noise = 64.0 * torch.finfo(X.dtype).eps
    history: list[float] = []
    per_symbol: list[Tensor] = []
    best, best_it, stop = params, 0, "n_iter"
    if resume is not None:
        history, per_symbol = list(resume["history"]), list(resume["per_symbol"])
        best, best_it, params = resume["best"], int(resume["best_iteration"]), resume["params"]
    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=n_iter + 1, initial=len(history), desc=desc, leave=False)
    try:
        for it in range(len(history), n_iter + 1):
            try:
                stats = _e_step_chunks(X, lengths, params, rows)
            except Exception as e:
                if reduce is not None:        # the other ranks stop at this iteration too
                    reduce.fail(it)
                if not isinstance(e, ValueError):
                    raise
                raise ValueError(_nonfinite_cause(X, lengths, params, it, reg_covar)
                                 + f" ({e})") from None
            if reduce is not None:
                stats = reduce(stats, it)
            ll = float(stats["loglik"].sum())
            if not math.isfinite(ll):
                raise ValueError(_nonfinite_cause(X, lengths, params, it, reg_covar))
            per_symbol.append(stats["loglik"].detach().cpu())
            history.append(ll)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loglik=f"{ll:.6g}")
            if it == 0:
                best, best_it = params, 0
            else:
                best_ll = history[best_it]
                gain = ll - best_ll
                if abs(gain) <= noise * abs(best_ll):
                    gain = 0.0
                if gain < 0:
                    stop = "decrease"
                    break
                if ll >= best_ll:
                    best, best_it = params, it
                if gain < tol * abs(history[it - 1]):
                    stop = "tolerance"
                    break
            if it == n_iter:
                break
            params = m_step(stats, *params, reg_covar=reg_covar, update=update)
            if callback is not None:
                callback({"iteration": it + 1, "params": params, "history": list(history),
                          "per_symbol": list(per_symbol), "best": best,
                          "best_iteration": best_it})
    finally:
        if bar is not None:
            bar.close()
    hist_k = torch.stack(per_symbol)
    info = {"converged": stop == "tolerance", "stop_reason": stop, "best_iteration": best_it,
            "best_log_likelihood": history[best_it], "n_iterations": len(history) - 1}
    return best, history, hist_k, info
