"""Generation from Gaussian-mixture HMMs: the classical g(lambda) and the observation-conditioned
g(lambda, x) (paper eq 31).

Pure functions on the parameters of one HMM (``startprob [N]``, ``transmat [N, N]``,
``weights [N, M]``, ``means [N, M, D]``, ``covars [N, M, D, D]``) or on *stacked* ones of K HMMs:

- :func:`sample_hmm` samples one sequence; :func:`expected_state_path` and
  :func:`expected_trajectory` are the deterministic generation from the durations A implies;
- :func:`generate_along_path` the observation-conditioned output along a state path, by one of
  the :data:`GENERATION_METHODS` (:func:`check_method`).

:func:`emitted_moments` and :func:`sampling_moments` pick the (mu, Sigma) set of a
:class:`~torchmimesis.symbols.ProtoSymbols` that its generation emits in: the scored space, the
joint space of a converted set, or explicit means. The HMMs' ``sample``, ``expected_trajectory``
and ``generate`` methods call these functions.
"""
from __future__ import annotations

import math

import torch
from torch import Tensor

from .checks import check_int
from .gaussian import gmm_component_log_prob
from .validate import check_covars

GENERATION_METHODS = ("mean", "responsibility", "conditional")


def check_method(method) -> str:
    """``method`` is one of :data:`GENERATION_METHODS` (ValueError naming it otherwise)."""
    if method not in GENERATION_METHODS:
        raise ValueError(f"method must be 'mean', 'responsibility' or 'conditional', got "
                         f"{method!r}")
    return method


def generate_along_path(x: Tensor, mask: Tensor | None, lengths: Tensor | None, path: Tensor,
                        symbol: Tensor, weights: Tensor, means: Tensor, covars: Tensor,
                        out_means: Tensor, cross_covars: Tensor | None,
                        method: str = "responsibility", missing: str = "marginal") -> Tensor:
    """Observation-conditioned output along a state path (paper eq 31).

    Args:
        x ``[B, T, D]``, mask ``[B, T, D]`` or None, lengths ``[B]`` or None.
        path: ``[B, T]`` states (-1 on padding), symbol ``[B]`` long.
        weights ``[K, N, M]``, means ``[K, N, M, D]``, covars ``[K, N, M, D, D]``: the scored
            space (scoring covariances).
        out_means: ``[K, N, M, D']`` the emitted space's means; cross_covars ``[K, N, M, D', D]``
            (= Cov(y, x)), needed by ``method="conditional"``.
        method: ``"mean"``: the state's mixture mean ``sum_m c_m mu'_m`` (the paper);
            ``"responsibility"``: ``sum_m r_m mu'_m`` with r the component posteriors given the
            observed dims of the frame (r = c when nothing is observed); ``"conditional"``:
            ``sum_m r_m E[y | x_obs, m]`` by Gaussian conditioning,
            ``mu'_m + C_m S_m^-1 (x_obs - mu_m)`` with ``C = cross_covars`` and ``S`` the
            observed block of the scoring covariance.

    Returns:
        ``y [B, T, D']``; NaN on padded frames.
    """
    check_method(method)
    mu_y = out_means.to(device=x.device, dtype=x.dtype)
    B, T, D = x.shape
    M = weights.shape[-1]
    s = path.clamp_min(0)                                                  # [B, T]
    kk = symbol[:, None].expand(B, T)
    c = weights[kk, s]                                                     # [B, T, M]
    if method == "mean":
        r = c
    else:
        uniq, pos = torch.unique(symbol, return_inverse=True)
        lc = gmm_component_log_prob(x, means[uniq], covars[uniq], mask=mask,
                                    missing=missing)                       # [B, T, K', N, M]
        lc = lc[torch.arange(B, device=x.device), :, pos]                  # [B, T, N, M]
        lc = lc.gather(2, s[:, :, None, None].expand(B, T, 1, M))[:, :, 0]
        r = torch.softmax(lc + torch.log(c), dim=-1)
    comp = mu_y[kk, s]                                                     # [B, T, M, D']
    if method == "conditional":
        if cross_covars is None:
            raise ValueError("method='conditional' needs cross_covars (Cov(y, x)) for the "
                             "emitted space")
        C = cross_covars.to(x.dtype)[kk, s]                                # [B, T, M, D', D]
        Sg = covars[kk, s]                                                 # [B, T, M, D, D]
        mx = means[kk, s]                                                  # [B, T, M, D]
        m = torch.ones_like(x) if mask is None else mask.to(x.dtype)
        mm = m[:, :, None, :, None] * m[:, :, None, None, :]
        eye = torch.eye(D, dtype=x.dtype, device=x.device)
        # observed block of S, identity on missing dims: the solve gives 0 there
        S_obs = Sg * mm + eye * (1 - mm)
        resid = (x[:, :, None] - mx) * m[:, :, None]
        z = torch.linalg.solve(S_obs, resid[..., None])[..., 0]            # [B, T, M, D]
        comp = comp + (C @ z[..., None])[..., 0]
    y = (r[..., None] * comp).sum(-2)
    if lengths is not None:
        y = torch.where((path < 0)[..., None], torch.full_like(y, float("nan")), y)
    return y


def sample_hmm(startprob: Tensor, transmat: Tensor, weights: Tensor, means: Tensor, covars: Tensor,
               n_frames: int, generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
    """Sample one sequence from one HMM (``startprob [N]``, ..., ``covars [N, M, D, D]``).

    Returns:
        ``x [T, D]`` and ``states [T]`` (long). Random numbers are drawn on the CPU from
        ``generator`` (same generator state -> same sample on every device). Each output is
        ``mu + L z`` with ``L`` the covariance's own Cholesky factor: no jitter is ever added.

    Raises:
        TypeError / ValueError: ``n_frames`` not an integer >= 1; a covariance on the sampled
            path that is not positive definite.
    """
    n_frames = check_int(n_frames, "n_frames", low=1)
    if generator is not None and not isinstance(generator, torch.Generator):
        raise TypeError(f"generator must be a torch.Generator or None, got {type(generator).__name__}")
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
    L, info = torch.linalg.cholesky_ex(covars[states, comps])
    if bool((info != 0).any()):
        raise ValueError("covars must be positive definite to sample from (Cholesky fails for a "
                         "component on the sampled path)")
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
    if n_frames is not None:
        check_int(n_frames, "n_frames", low=1)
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


def expected_trajectory(startprob: Tensor, transmat: Tensor, weights: Tensor, means: Tensor,
                        n_frames: int | None = None) -> tuple[Tensor, Tensor]:
    """Deterministic classical generation g(lambda) of one HMM: the states of
    :func:`expected_state_path` and each state's mixture mean ``sum_m c_m mu_m``
    (``weights [N, M]``, ``means [N, M, D']``).

    Returns:
        ``(y [T, D'], states [T])``.
    """
    states = expected_state_path(startprob, transmat, n_frames)
    y = (weights[..., None] * means).sum(-2)[states]
    return y, states


def emitted_moments(symbols, emit: str, means: Tensor | None, covars: Tensor | None,
                    cross_covars: Tensor | None):
    """(means', covars', cross') of the space ``symbols`` emit in; cross' = Cov(y, x_scored).

    ``emit``: ``"scored"`` (or ``"same"``, or the symbols' space), ``"joint"`` (the
    ``joint_means`` of a converted set), ignored when ``means [K, N, M, D']`` are given.

    Raises:
        ValueError: ``means`` of another [K, N, M], ``emit="joint"`` on symbols that carry no
            joint-space moments, or an unknown ``emit``.
    """
    if means is not None:
        if means.dim() != 4 or tuple(means.shape[:3]) != tuple(symbols.means.shape[:3]):
            raise ValueError(f"means must have shape [K, N, M, D'] with [K, N, M] = "
                             f"{list(symbols.means.shape[:3])}, got {list(means.shape)}")
        return means, covars, cross_covars
    if emit in ("scored", "same", symbols.space):
        return symbols.means, symbols.covars, symbols.covars
    if emit == "joint":
        if symbols.joint_means is None:
            raise ValueError("emit='joint' needs joint_means: these symbols (space "
                             f"{symbols.space!r}) carry no joint-space moments")
        return symbols.joint_means, symbols.joint_covars, symbols.cross_covars
    raise ValueError(f"emit must be 'scored', {symbols.space!r} or 'joint' (or pass means=...), "
                     f"got {emit!r}")


def sampling_moments(symbols, emit: str, means: Tensor | None, covars: Tensor | None
                     ) -> tuple[Tensor, Tensor]:
    """``(means [K, N, M, D'], covars [K, N, M, D', D'])`` that ``symbols`` sample from: the
    scoring covariances (``noise_covar`` included) in the scored space, the emitted space's
    covariances otherwise, explicit ``covars`` checked symmetric positive definite.

    Raises:
        ValueError: as :func:`emitted_moments`; explicit ``covars`` missing, of the wrong shape
            or not symmetric positive definite.
    """
    mu, cov, _ = emitted_moments(symbols, emit, means, covars, None)
    if cov is None:
        raise ValueError("sampling needs covars for the given means")
    if means is None and mu is symbols.means:
        cov = symbols.scoring_covars()
    elif means is not None:
        if not isinstance(cov, Tensor) or tuple(cov.shape) != tuple(mu.shape) + (mu.shape[-1],):
            raise ValueError(f"covars must have shape {list(mu.shape) + [mu.shape[-1]]} "
                             f"(means' shape + [D']), got "
                             f"{list(getattr(cov, 'shape', [])) or type(cov).__name__}")
        check_covars(cov, "covars")
    return mu, cov
