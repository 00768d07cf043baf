"""The math of the proto-symbol space, as pure functions on stacked HMM parameters.

K HMMs of one padded shape: ``startprob [K, N]``, ``transmat [K, N, N]``, ``weights [K, N, M]``,
``means [K, N, M, D]``, ``covars [K, N, M, D, D]`` (the scoring covariances).

Distances between HMMs (nats per frame):

- :func:`kl_from_scores`: the Monte Carlo divergence rate of Juang and Rabiner,
  ``D(a||b) = E_{O ~ a}[log p(O | a) - log p(O | b)] / T``, symmetrised, with its standard error,
  from the scores of :func:`sample_symbols`' sequences against every symbol;
- :func:`bhattacharyya_matrix`: the closed form between aligned states of left-to-right HMMs of
  equal N, weighted by the expected state occupancy (:func:`component_bhattacharyya` for every
  component pair at once, :func:`coupling_bound` for the mixtures).

The map: :func:`classical_mds` of the squared dissimilarities, :func:`mds_stress`, and
:func:`locate_points` (Gower's out-of-sample placement). Synthesis: :func:`blend_symbols` (the
state-wise interpolation of K symbols), :func:`median_state_path` (the state path of a blend's
expected motion) and :func:`barycentric_weights` (a point of the map back to weights over its
nearest symbols).
"""
from __future__ import annotations

import hashlib
import math

import torch
from torch import Tensor

from .checks import check_int
from .generation import expected_state_path

__all__ = ["symbol_seed", "sample_symbols", "kl_from_scores", "gaussian_bhattacharyya",
           "component_bhattacharyya", "coupling_bound", "mixture_bhattacharyya", "state_occupancy", "bhattacharyya_matrix", "classical_mds",
           "mds_stress", "locate_points", "moment_match", "spd_function", "blend_symbols",
           "barycentric_weights", "state_distributions", "median_state_path"]


# ----------------------------------------------------------------------------- sampling

def symbol_seed(seed: int, name: str) -> int:
    """The seed of one symbol's samples: from ``seed`` and the symbol's name, never its position,
    so the distances do not depend on the order of the symbols."""
    h = hashlib.sha256(f"{int(seed)}:{name}".encode()).digest()
    return int.from_bytes(h[:8], "little") & ((1 << 63) - 1)


def sample_symbols(startprob: Tensor, transmat: Tensor, weights: Tensor, means: Tensor,
                   covars: Tensor, n_samples: int, n_frames: int, seeds) -> Tensor:
    """``n_samples`` sequences of ``n_frames`` frames from each of K HMMs, all at once.

    Random numbers are drawn on the CPU, symbol k's from a generator seeded by ``seeds[k]`` (same
    seeds -> same samples on every device); states and components by inverse CDF of one uniform
    per frame, outputs as ``mu + L z`` with ``L`` the Cholesky factor of the component's covariance.

    Returns:
        ``x [K, S, T, D]`` on the parameters' device and dtype.
    """
    K, N, M, D = means.shape
    S, T = n_samples, n_frames
    dev, dt = means.device, means.dtype
    u_s, u_c, z = [], [], []
    for k in range(K):
        g = torch.Generator().manual_seed(int(seeds[k]))
        u_s.append(torch.rand(S, T, generator=g, dtype=torch.float64))
        u_c.append(torch.rand(S, T, generator=g, dtype=torch.float64))
        z.append(torch.randn(S, T, D, generator=g, dtype=torch.float64))
    u_s = torch.stack(u_s).permute(2, 0, 1)[..., None].contiguous().to(dev)  # [T, K, S, 1]
    u_c = torch.stack(u_c).to(dev)
    z = torch.stack(z).to(device=dev, dtype=dt)                             # [K, S, T, D]
    cdf_pi = startprob.double().cumsum(-1)                                  # [K, N]
    cdf_A = transmat.double().cumsum(-1)                                    # [K, N, N]
    cdf_w = weights.double().cumsum(-1)                                     # [K, N, M]
    kk = torch.arange(K, device=dev)[:, None].expand(K, S)
    # a uniform above the last CDF value (rounding) falls on the last state with mass
    s = torch.searchsorted(cdf_pi[:, None, :].expand(K, S, N).contiguous(), u_s[0])[..., 0].clamp_max(N - 1)
    states = [s]
    for t in range(1, T):
        row = cdf_A[kk, s]                                                  # [K, S, N]
        s = torch.searchsorted(row, u_s[t])[..., 0].clamp_max(N - 1)
        states.append(s)
    states = torch.stack(states, -1)                                        # [K, S, T]
    kt = torch.arange(K, device=dev)[:, None, None].expand(K, S, T)
    comp = torch.searchsorted(cdf_w[kt, states].contiguous(), u_c[..., None].contiguous())[..., 0].clamp_max(M - 1)
    L = torch.linalg.cholesky(0.5 * (covars + covars.transpose(-1, -2)))   # [K, N, M, D, D]
    x = torch.empty(K, S, T, D, dtype=dt, device=dev)
    for k in range(K):  # one symbol at a time keeps the gathered factors small
        Lk = L[k][states[k], comp[k]]                                       # [S, T, D, D]
        x[k] = means[k][states[k], comp[k]] + (Lk @ z[k][..., None])[..., 0]
    return x


def kl_from_scores(scores: Tensor, n_frames: int) -> tuple[Tensor, Tensor]:
    """Symmetrised Monte Carlo divergence rates from the scores of sampled sequences.

    Args:
        scores: ``[K, S, K]``: ``scores[a, s, b] = log p(O_{a,s} | b)`` for the s-th sequence
            sampled from symbol a.
        n_frames: T, the frames of every sequence.

    Returns:
        ``(D [K, K], se [K, K])``: ``D = (D(a||b) + D(b||a)) / 2`` in nats per frame and its Monte
        Carlo standard error ``sqrt(se_ab^2 + se_ba^2) / 2`` (the two directions use independent
        samples). A negative estimate, possible only between symbols closer than their Monte
        Carlo error, is set to 0; the diagonal is 0.
    """
    K, S, _ = scores.shape
    own = scores.diagonal(dim1=0, dim2=2).transpose(0, 1)                  # [K, S]: log p(O_a | a)
    v = (own[:, :, None] - scores) / float(n_frames)                        # [K, S, K]
    d = v.mean(1)
    se = v.std(1, unbiased=True) / math.sqrt(S) if S > 1 else torch.full_like(d, float("nan"))
    D = (0.5 * (d + d.T)).clamp_min(0.0)
    se = 0.5 * torch.sqrt(se ** 2 + se.T ** 2)
    eye = torch.eye(K, dtype=torch.bool, device=scores.device)
    return D.masked_fill(eye, 0.0), se.masked_fill(eye, 0.0)


# ----------------------------------------------------------------------------- Bhattacharyya

def gaussian_bhattacharyya(mu1: Tensor, cov1: Tensor, mu2: Tensor, cov2: Tensor,
                           logdet1: Tensor | None = None, logdet2: Tensor | None = None) -> Tensor:
    """Bhattacharyya distance between Gaussians ``[..., D]``, ``[..., D, D]`` (broadcast) -> ``[...]``:
    ``(mu1 - mu2)^T S^-1 (mu1 - mu2) / 8 + log(det S / sqrt(det S1 det S2)) / 2``, ``S = (S1 + S2) / 2``
    (``logdet1``, ``logdet2``: the log-determinants of ``cov1``, ``cov2`` when already known)."""
    S = 0.5 * (cov1 + cov2)  # exactly S1 when S1 = S2 (halving is exact), so a Gaussian against itself is 0
    ld1 = _logdet(cov1) if logdet1 is None else logdet1
    ld2 = _logdet(cov2) if logdet2 is None else logdet2
    return _bhattacharyya_from_sum(S, mu1 - mu2, ld1, ld2)


def _bhattacharyya_from_sum(S: Tensor, diff: Tensor, ld1: Tensor, ld2: Tensor) -> Tensor:
    """The Gaussian Bhattacharyya distance from ``S = (S1 + S2) / 2 [..., D, D]``, ``diff = mu1 - mu2``
    (broadcast to ``S``'s batch) and the two log-determinants: one batched Cholesky factor ``S = U^T U``
    gives both the quadratic form ``|diff^T U^-1|^2`` and ``log det S``. ``S``, a temporary of the
    caller, is overwritten by ``U`` (no second buffer of the pairs' size)."""
    info = torch.empty(S.shape[:-2], dtype=torch.int32, device=S.device)
    U, info = torch.linalg.cholesky_ex(S, upper=True, out=(S, info))
    if bool((info != 0).any()):
        raise ValueError("covariances: (S1 + S2) / 2 is not positive definite")
    diff = diff.expand(U.shape[:-1])[..., None, :]
    w = torch.linalg.solve_triangular(U, diff, upper=True, left=False)[..., 0, :]  # diff^T U^-1
    ld = 2 * torch.log(torch.diagonal(U, dim1=-2, dim2=-1)).sum(-1)
    return 0.125 * (w * w).sum(-1) + 0.5 * (ld - 0.5 * (ld1 + ld2))


def _logdet(S: Tensor) -> Tensor:
    return 2 * torch.log(torch.diagonal(torch.linalg.cholesky(S), dim1=-2, dim2=-1)).sum(-1)


def component_bhattacharyya(mu1: Tensor, cov1: Tensor, mu2: Tensor, cov2: Tensor,
                            logdet1: Tensor | None = None, logdet2: Tensor | None = None) -> Tensor:
    """Bhattacharyya distances between every component of one mixture and every component of another.

    Args:
        mu1 ``[..., M1, D]``, cov1 ``[..., M1, D, D]``; mu2 ``[..., M2, D]``, cov2 ``[..., M2, D, D]``
        (one leading shape); logdet1 ``[..., M1]``, logdet2 ``[..., M2]`` when known.

    Returns:
        ``[..., M1, M2]``: all ``M1 x M2`` pairs from one batched Cholesky factorisation of their
        ``(S1 + S2) / 2``.
    """
    ld1 = _logdet(cov1) if logdet1 is None else logdet1
    ld2 = _logdet(cov2) if logdet2 is None else logdet2
    S = cov1[..., :, None, :, :] + cov2[..., None, :, :, :]                 # [..., M1, M2, D, D]
    S.mul_(0.5)
    diff = mu1[..., :, None, :] - mu2[..., None, :, :]                      # [..., M1, M2, D]
    return _bhattacharyya_from_sum(S, diff, ld1[..., :, None], ld2[..., None, :])


def coupling_bound(w1: Tensor, w2: Tensor, DB: Tensor, n_iter: int = 30) -> Tensor:
    """The Bhattacharyya distance bound of :func:`mixture_bhattacharyya` from the component distances
    ``DB [..., M1, M2]`` and the weights ``w1 [..., M1]``, ``w2 [..., M2]`` -> ``[...]``."""
    # The updates in probabilities: BC^2 scaled by its largest entry per row (G, for the row updates)
    # and per column (H, for the column updates), factors each normalisation cancels. An entry that
    # underflows to 0 is below exp(-372) of its row's or column's largest, so the couplings keep a
    # valid (sub-)coupling, whose bound differs by terms far below double precision.
    tiny = torch.finfo(DB.dtype).tiny
    G = torch.exp(-2.0 * (DB - DB.amin(-1, keepdim=True)))
    H = torch.exp(-2.0 * (DB - DB.amin(-2, keepdim=True)))
    pi, om = w1[..., :, None], w2[..., None, :]
    phi = pi * om
    psi = phi
    for _ in range(n_iter):
        r = psi * G
        phi = pi * r / r.sum(-1, keepdim=True).clamp_min(tiny)
        c = phi * H
        psi = om * c / c.sum(-2, keepdim=True).clamp_min(tiny)
    best = torch.logsumexp(0.5 * (torch.log(phi) + torch.log(psi)) - DB, dim=(-2, -1))
    if w1.shape[-1] == w2.shape[-1]:
        diag = DB.diagonal(dim1=-2, dim2=-1)
        matched = torch.logsumexp(0.5 * (torch.log(w1) + torch.log(w2)) - diag, -1)
        best = torch.maximum(best, matched)
    return (-best).clamp_min(0.0)


def mixture_bhattacharyya(w1: Tensor, mu1: Tensor, cov1: Tensor, w2: Tensor, mu2: Tensor,
                          cov2: Tensor, n_iter: int = 30, logdet1: Tensor | None = None,
                          logdet2: Tensor | None = None) -> Tensor:
    """An upper bound on the Bhattacharyya distance between two Gaussian mixtures.

    The Bhattacharyya coefficient ``BC = int sqrt(f g)`` of ``f = sum_i pi_i f_i`` and
    ``g = sum_j om_j g_j`` is bounded below, for any couplings phi, psi with row sums pi and column
    sums om, by ``sum_ij sqrt(phi_ij psi_ij) BC(f_i, g_j)`` (Cauchy-Schwarz on the split
    ``f = sum_ij phi_ij f_i``, ``g = sum_ij psi_ij g_j``). The bound kept is the larger of

    - the variational bound (in the manner of Hershey and Olsen, 2008): the couplings maximised
      by ``n_iter`` exact block updates ``phi_ij ~ pi_i psi_ij BC_ij^2`` (rows), ``psi_ij ~ om_j phi_ij BC_ij^2``
      (columns), from the product coupling ``pi_i om_j``; the objective is concave, so the
      updates climb to its maximum;
    - the matched-component bound ``sum_m sqrt(pi_m om_m) BC(f_m, g_m)`` (component m against
      component m), exact when the two mixtures are the same, so a state against itself is 0.

    Args:
        w1 ``[..., M1]``, mu1 ``[..., M1, D]``, cov1 ``[..., M1, D, D]``; w2, mu2, cov2 likewise
        (broadcast over the leading dims; the matched bound needs ``M1 = M2``); logdet1
        ``[..., M1]``, logdet2 ``[..., M2]``: the components' log-determinants when known.

    Returns:
        ``[...]`` the distance ``-log(bound on BC)`` >= 0 (a zero-weight component is ignored).
    """
    lead = torch.broadcast_shapes(w1.shape[:-1], w2.shape[:-1], mu1.shape[:-2], mu2.shape[:-2],
                                  cov1.shape[:-3], cov2.shape[:-3])
    M1, M2, D = mu1.shape[-2], mu2.shape[-2], mu1.shape[-1]
    ld1 = None if logdet1 is None else logdet1.expand(*lead, M1)
    ld2 = None if logdet2 is None else logdet2.expand(*lead, M2)
    DB = component_bhattacharyya(mu1.expand(*lead, M1, D), cov1.expand(*lead, M1, D, D),
                                 mu2.expand(*lead, M2, D), cov2.expand(*lead, M2, D, D), ld1, ld2)
    return coupling_bound(w1.expand(*lead, M1), w2.expand(*lead, M2), DB, n_iter)


def state_occupancy(startprob: Tensor, transmat: Tensor, n_frames: int) -> Tensor:
    """Expected share of ``n_frames`` frames spent in each state: ``mean_t P(s_t = i)``,
    ``startprob [K, N]``, ``transmat [K, N, N]`` -> ``[K, N]`` (rows sum to 1)."""
    p = startprob
    acc = p.clone()
    for _ in range(1, n_frames):
        p = (p[:, None, :] @ transmat)[:, 0]
        acc = acc + p
    return acc / n_frames


def state_distributions(startprob: Tensor, transmat: Tensor, n_frames: int) -> Tensor:
    """``P(s_t = i)`` of one HMM for ``t < n_frames``: ``startprob [N]``, ``transmat [N, N]`` -> ``[T, N]``."""
    p = startprob
    out = [p]
    for _ in range(1, n_frames):
        p = p @ transmat
        out.append(p)
    return torch.stack(out)


def median_state_path(startprob: Tensor, transmat: Tensor, n_frames: int | None = None) -> Tensor:
    """The deterministic state path of one HMM that follows its state distribution ``P(s_t)``.

    Over the chain's own horizon H (the frames of its expected durations, as
    :func:`torchmimesis.generation.expected_state_path` counts them), frame t is in the median state of
    ``P(s_t)`` when the chain is left-to-right (its states are ordered: the smallest i with
    ``P(s_t <= i) >= 1/2``), else in the most probable state. Unlike a path of expected durations
    along the most likely successors, it passes through every state the chain is likely to be in
    at each frame, with the timing of the whole distribution: states a jump skips only in some
    sequences, and the durations a jump shortens, count as much as they weigh. With ``n_frames``
    the path is resampled to that length (frame j takes the state at ``floor((j + 1/2) H / n_frames)``).

    Args:
        startprob: ``[N]``; transmat: ``[N, N]``; n_frames: None (H frames) or >= 1.

    Returns:
        ``states [T]`` long.
    """
    if n_frames is not None:
        check_int(n_frames, "n_frames", low=1)
    H = int(expected_state_path(startprob, transmat, None).shape[0])
    P = state_distributions(startprob.double(), transmat.double(), H)      # [H, N]
    if bool((torch.tril(transmat, -1) > 0).any()):
        states = P.argmax(-1)
    else:
        states = (P.cumsum(-1) < 0.5).sum(-1).clamp_max(P.shape[-1] - 1)
    if n_frames is None:
        return states
    j = torch.arange(n_frames, dtype=torch.float64, device=states.device)
    return states[((j + 0.5) * H / n_frames).floor().long().clamp_max(H - 1)]


def bhattacharyya_matrix(startprob: Tensor, transmat: Tensor, weights: Tensor, means: Tensor,
                         covars: Tensor, n_frames: int = 60, n_iter: int = 30) -> Tensor:
    """Closed-form distances between K left-to-right HMMs of equal N: state i of a against state
    i of b (:func:`mixture_bhattacharyya`), weighted by the two symbols' mean expected occupancy
    of state i over ``n_frames`` frames (:func:`state_occupancy`).

    Returns:
        ``[K, K]`` in nats per frame, symmetric, 0 on the diagonal.
    """
    K = means.shape[0]
    a, b = torch.triu_indices(K, K, 1, device=means.device)  # each pair once: the bound at its maximum is symmetric
    ld = _logdet(covars)                                                    # [K, N, M]: once per symbol
    DB = component_bhattacharyya(means[a], covars[a], means[b], covars[b], ld[a], ld[b])  # [P, N, M, M]
    d = coupling_bound(weights[a], weights[b], DB, n_iter)                 # [P, N]
    occ = state_occupancy(startprob, transmat, n_frames)                   # [K, N]
    D = torch.zeros(K, K, dtype=means.dtype, device=means.device)
    D[a, b] = (0.5 * (occ[a] + occ[b]) * d).sum(-1)
    return D + D.T


# ----------------------------------------------------------------------------- the map

def _tolerance(eigenvalues: Tensor) -> float:
    return 1e-9 * max(float(eigenvalues.abs().max()), 1e-300)


def classical_mds(squared: Tensor, dim: int | None = None) -> tuple[Tensor, Tensor, Tensor]:
    """Classical multidimensional scaling of squared dissimilarities ``[K, K]``.

    ``B = -J squared J / 2`` (``J = I - 1 1^T / K``, double centring), its eigenvalues in
    decreasing order, coordinates ``V_d sqrt(lambda_d)``. ``dim=None``: the number of positive
    eigenvalues (above ``1e-9`` of the largest in magnitude), at least 1 and at most K - 1. Each
    axis' sign makes its largest-magnitude coordinate positive. A zero eigenvalue (identical
    symbols) gives an axis of zeros.

    Returns:
        ``(coordinates [K, dim], eigenvalues [K], b [K])`` with ``b = diag(B)``, what
        :func:`locate_points` needs.
    """
    K = squared.shape[0]
    sq = 0.5 * (squared + squared.T)
    J = torch.eye(K, dtype=sq.dtype, device=sq.device) - 1.0 / K
    B = -0.5 * J @ sq @ J
    B = 0.5 * (B + B.T)
    lam, V = torch.linalg.eigh(B)
    lam, V = lam.flip(0), V.flip(1)
    tol = _tolerance(lam)
    if dim is None:
        dim = min(max(int((lam > tol).sum()), 1), K - 1)
    lam_d = lam[:dim].clamp_min(0.0)
    lam_d = torch.where(lam_d > tol, lam_d, torch.zeros_like(lam_d))
    Y = V[:, :dim] * lam_d.sqrt()
    idx = Y.abs().argmax(0)
    sign = torch.sign(Y[idx, torch.arange(dim, device=Y.device)])
    Y = Y * torch.where(sign == 0, torch.ones_like(sign), sign)
    return Y, lam, torch.diagonal(B).clone()


def mds_stress(dissimilarities: Tensor, coordinates: Tensor) -> float:
    """Kruskal's normalised stress ``sqrt(sum_{i<j} (delta_ij - |y_i - y_j|)^2 / sum_{i<j} delta_ij^2)``
    of ``coordinates [K, d]`` against ``dissimilarities [K, K]`` (0 when every delta is 0)."""
    K = coordinates.shape[0]
    iu = torch.triu_indices(K, K, 1, device=coordinates.device)
    e = torch.cdist(coordinates, coordinates)[iu[0], iu[1]]
    d = dissimilarities[iu[0], iu[1]]
    den = float((d ** 2).sum())
    return 0.0 if den == 0.0 else math.sqrt(float(((d - e) ** 2).sum()) / den)


def locate_points(loglik: Tensor, coordinates: Tensor, eigenvalues: Tensor, b: Tensor) -> Tensor:
    """Out-of-sample placement of observations in a classical-MDS map (Gower, 1968).

    An observation O's squared distance to symbol k is ``d_k^2 = c - loglik_k`` with
    ``loglik_k = log p(O | k) / T`` and ``c`` its unknown own per-frame log-likelihood (the
    divergence rate of O's model to symbol k). The point is the least-squares solution of the
    linearised equations ``|y - y_k|^2 = d_k^2``, i.e. ``-2 y_k^T y + r = d_k^2 - b_k`` over
    ``(y, r)`` with ``r`` free: ``r`` takes up ``|y|^2`` and ``c`` together, so ``c`` never has to be
    known. With centred coordinates (``Y^T 1 = 0``, ``Y^T Y = diag(lambda)``) the solution is
    ``y = Lambda^-1 Y^T (b + loglik) / 2``; a symbol's own divergences place it at its own point.
    Axes of zero eigenvalue get 0.

    Args:
        loglik: ``[B, K]`` per-frame log-likelihoods.
        coordinates: ``[K, d]``; eigenvalues: ``[d]`` (the map's, >= 0); b: ``[K]`` = diag(B).

    Returns:
        ``[B, d]``.
    """
    lam = eigenvalues
    inv = torch.where(lam > _tolerance(lam), 1.0 / lam.clamp_min(1e-300), torch.zeros_like(lam))
    ell = loglik - loglik.mean(-1, keepdim=True)  # the constant drops out (Y^T 1 = 0)
    return 0.5 * ((ell + b) @ coordinates) * inv


# ----------------------------------------------------------------------------- synthesis

def moment_match(weights: Tensor, means: Tensor, covars: Tensor) -> tuple[Tensor, Tensor]:
    """One Gaussian with the mean and covariance of a mixture: ``weights [..., M]``,
    ``means [..., M, D]``, ``covars [..., M, D, D]`` -> ``(mean [..., D], cov [..., D, D])``."""
    mu = (weights[..., None] * means).sum(-2)
    dev = means - mu[..., None, :]
    cov = (weights[..., None, None] * (covars + dev[..., :, None] * dev[..., None, :])).sum(-3)
    return mu, 0.5 * (cov + cov.transpose(-1, -2))


def spd_function(S: Tensor, fn) -> Tensor:
    """``V fn(lambda) V^T`` of symmetric ``S [..., D, D]`` (matrix log, exp, square root, ...)."""
    lam, V = torch.linalg.eigh(0.5 * (S + S.transpose(-1, -2)))
    out = (V * fn(lam)[..., None, :]) @ V.transpose(-1, -2)
    return 0.5 * (out + out.transpose(-1, -2))


def blend_symbols(c: Tensor, startprob: Tensor, transmat: Tensor, weights: Tensor, means: Tensor,
                  covars: Tensor, n_mix: list[int]) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """One HMM interpolated (or extrapolated) state by state from K HMMs of equal N.

    With weights ``c [K]`` summing to 1 (negative ones extrapolate), over the symbols whose
    weight is not zero:

    - ``startprob``, ``transmat``: ``sum_k c_k A_k``, negative entries set to 0 and rows
      renormalised (rows stay stochastic; transitions no parent allows stay impossible);
    - state i's output, a moment-matched mixture: each parent's state-i mixture has mean
      ``m_k`` and covariance ``S_k`` (:func:`moment_match`); the blend's are ``m = sum_k c_k m_k``
      and ``S = exp(sum_k c_k log S_k)`` (the log-Euclidean mean: positive definite for any real
      weights, extrapolation included); each parent's components are moved by the affine map
      ``x -> m + S^1/2 S_k^-1/2 (x - m_k)`` that takes ``(m_k, S_k)`` to ``(m, S)``, and the
      blend is their union, parent k's weighted by ``|c_k| / sum_j |c_j|``. Every moved
      parent mixture has moments ``(m, S)``, so the union has them too; one parent with weight 1
      is returned unchanged.

    Args:
        c: ``[K]``; the HMMs as in this module; n_mix: the real number of components of each
            symbol (the first ``n_mix[k]`` of its padded M).

    Returns:
        ``(startprob [N], transmat [N, N], weights [N, M'], means [N, M', D], covars [N, M', D, D])``
        with ``M' = sum of n_mix over the symbols with a non-zero weight``.
    """
    active = [k for k in range(c.shape[0]) if float(c[k]) != 0.0]
    if len(active) == 1:
        k = active[0]
        m = n_mix[k]
        return (startprob[k].clone(), transmat[k].clone(), weights[k, :, :m].clone(),
                means[k, :, :m].clone(), covars[k, :, :m].clone())
    cc = c.to(means.dtype)
    pi = (cc[:, None] * startprob).sum(0).clamp_min(0.0)
    pi = pi / pi.sum()
    A = (cc[:, None, None] * transmat).sum(0).clamp_min(0.0)
    A = A / A.sum(-1, keepdim=True)
    mk, Sk = [], []
    for k in active:
        m = n_mix[k]
        mu_k, S_k = moment_match(weights[k, :, :m], means[k, :, :m], covars[k, :, :m])
        mk.append(mu_k)
        Sk.append(S_k)
    mk, Sk = torch.stack(mk), torch.stack(Sk)                               # [A, N, D], [A, N, D, D]
    ca = cc[active]
    m = (ca[:, None, None] * mk).sum(0)                                     # [N, D]
    logS = spd_function(Sk, torch.log)
    S = spd_function((ca[:, None, None, None] * logS).sum(0), torch.exp)   # [N, D, D]
    S_half = spd_function(S, torch.sqrt)
    Sk_ihalf = spd_function(Sk, torch.rsqrt)
    share = ca.abs() / ca.abs().sum()
    W, MU, COV = [], [], []
    for j, k in enumerate(active):
        nm = n_mix[k]
        T_k = S_half @ Sk_ihalf[j]                                          # [N, D, D]
        dev = means[k, :, :nm] - mk[j][:, None, :]                          # [N, m, D]
        MU.append(m[:, None, :] + (T_k[:, None] @ dev[..., None])[..., 0])
        C = T_k[:, None] @ covars[k, :, :nm] @ T_k[:, None].transpose(-1, -2)
        COV.append(0.5 * (C + C.transpose(-1, -2)))
        W.append(share[j] * weights[k, :, :nm])
    W = torch.cat(W, 1)
    return pi, A, W / W.sum(-1, keepdim=True), torch.cat(MU, 1), torch.cat(COV, 1)


def barycentric_weights(point: Tensor, coordinates: Tensor, n_nearest: int) -> tuple[Tensor, Tensor]:
    """Weights over the ``n_nearest`` symbol points nearest ``point [d]`` that reproduce it.

    The minimum-norm least-squares solution of ``sum_k c_k y_k = point``, ``sum_k c_k = 1``
    (affine coordinates; exact when the nearest points are affinely independent and span the
    point; negative weights outside their hull).

    Returns:
        ``(index [n], c [n])``: the symbols (nearest first) and their weights.
    """
    dist = torch.linalg.norm(coordinates - point, dim=-1)
    idx = torch.argsort(dist)[:n_nearest]
    Y = coordinates[idx]                                                    # [n, d]
    A = torch.cat([Y.T, torch.ones(1, len(idx), dtype=Y.dtype, device=Y.device)])  # [d + 1, n]
    rhs = torch.cat([point, torch.ones(1, dtype=Y.dtype, device=Y.device)])
    c = torch.linalg.pinv(A) @ rhs
    return idx, c
