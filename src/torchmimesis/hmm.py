"""Gaussian-mixture HMMs with full covariances: scoring, decoding and generation, and one HMM.

The pure functions here work on *stacked* parameters of K HMMs of one shape
(``startprob [K, N]``, ``transmat [K, N, N]``, ``weights [K, N, M]``, ``means [K, N, M, D]``,
``covars [K, N, M, D, D]``, the scoring covariances) and a batch ``x [B, T, D]`` with
``mask [B, T, D]`` (True = observed) and ``lengths [B]``:

- :func:`check_observations` validates ``(x, mask, lengths)``;
- :func:`score` is the masked forward algorithm (scoring only) -> ``[B, K]``;
- :func:`decode` the Viterbi path of each sequence under its own symbol -> ``[B, T]``;
- :func:`generate_along_path` the observation-conditioned output along a state path;
- :func:`sample_hmm` / :func:`expected_state_path` the classical generation of one HMM.

Emissions come from :mod:`torchmimesis.gaussian`, recursions from :mod:`torchmimesis.inference`,
training from :mod:`torchmimesis.em`. :class:`GaussianMixtureHMM` is one HMM (``nn.Module``,
parameters as buffers with hmmlearn's names without the trailing underscore) over the same
functions as the stacked :class:`torchmimesis.symbols.ProtoSymbols`.
"""
from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from .checks import (check_bool_tensor, check_float_dtype, check_int, check_lengths,
                     check_tensor)
from .distributed import prepare_fit, rank_and_size, resolve_group
from .em import allowed_transitions, check_topology, fit_em, min_frames
from .em_init import init_params
from .gaussian import gmm_component_log_prob, gmm_log_prob
from .fused_scoring import ScoringModel
from .inference import log_likelihood, viterbi
from .validate import (as_param_tensor, check_covars, check_sequences, check_data_scale, check_n_iter,
                       check_reg_covar, check_seed, check_stochastic, check_tol, check_update)

GENERATION_METHODS = ("mean", "responsibility", "conditional")


# ----------------------------------------------------------------------------- scoring (pure)

def check_observations(x: Tensor, mask: Tensor | None, lengths, dim: int, params: Tensor,
                       owner: str = "the symbols") -> tuple[Tensor, Tensor | None, Tensor | None]:
    """Validate a batch against models of dimension ``dim`` whose parameters are like ``params``.

    Args:
        x: ``[B, T, D]`` real floating point on ``params``' device (NaN/inf allowed only where
            ``mask`` is False or beyond ``lengths``); cast to ``params``' dtype.
        mask: ``[B, T, D]`` bool (True = observed) or None.
        lengths: ``[B]`` integers in ``[1, T]`` (a tensor or a list of ints) or None.
        owner: how error messages name the models (e.g. ``"the symbols (space 'image')"``).

    Returns:
        ``(x, mask, lengths)``: ``x`` in ``params``' dtype with non-finite unobserved entries set
        to 0, ``mask`` None when everything is observed, ``lengths`` long or None.

    Raises:
        TypeError: ``x`` not a real floating tensor (complex, integer, bool), a non-bool mask,
            float or bool lengths.
        ValueError: wrong shape, device or D; NaN or inf where observed; observed values so
            large that their squares overflow ``params``' dtype; lengths out of ``[1, T]``.
    """
    check_tensor(x, "x", ndim=3, shape="[B, T, D]")
    if not x.is_floating_point():
        raise TypeError(f"x must be a floating-point tensor [B, T, D], got dtype {x.dtype}")
    B, T, D = x.shape
    if D != dim:
        raise ValueError(f"x has D = {D} but {owner} have D = {dim}")
    if x.device != params.device:
        raise ValueError(f"x is on {x.device} but {owner} are on {params.device}")
    if T < 1 or B < 1:
        raise ValueError(f"x must have B >= 1 and T >= 1, got {list(x.shape)}")
    if lengths is not None:
        lengths = check_lengths(lengths, B, T, x.device)
        valid = torch.arange(T, device=x.device)[None, :] < lengths[:, None]
    else:
        valid = None
    if mask is not None:
        check_bool_tensor(mask, "mask", shape=(B, T, D), like="x")
        if mask.device != x.device:
            raise ValueError(f"mask is on {mask.device} but x is on {x.device}")
        bad = ~torch.isfinite(x) & mask
    else:
        bad = ~torch.isfinite(x)
    if valid is not None:
        bad = bad & valid[..., None]
    if bool(bad.any()):
        b, t, d = (int(i) for i in bad.nonzero()[0])
        where = "where mask says observed" if mask is not None else "(pass a mask to mark " \
                                                                     "missing dimensions)"
        raise ValueError(f"x contains NaN or inf {where}, first at [{b}, {t}, {d}]")
    if mask is not None or valid is not None:
        keep = torch.isfinite(x)
        if not bool(keep.all()):
            x = torch.where(keep, x, torch.zeros_like(x))
    if mask is not None and bool(mask.all()):
        mask = None
    x = x.to(params.dtype)
    seen = mask
    if valid is not None:
        seen = valid[..., None] if seen is None else seen & valid[..., None]
    check_data_scale(x, "x", params.dtype, where=seen)
    return x, mask, lengths


def unobserved(mask: Tensor | None, lengths: Tensor | None, B: int, T: int) -> Tensor | None:
    """Bool ``[B]``: sequences with no observed value inside their lengths (every frame wholly
    masked), or None when there is none. Their log-likelihood is exactly 0 (log p of nothing)."""
    if mask is None:
        return None
    seen = mask.any(-1)                                                    # [B, T]
    if lengths is not None:
        seen = seen & (torch.arange(T, device=mask.device)[None, :] < lengths[:, None])
    none = ~seen.any(-1)
    return none if bool(none.any()) else None


def _finite_log_b(log_b: Tensor, x: Tensor, covars: Tensor) -> Tensor:
    """``log_b`` unchanged, or a ValueError naming the cause when a density overflowed (NaN or
    +inf: observations far beyond the scale that the covariances can square)."""
    total = log_b.detach().sum()  # one pass: NaN or +inf anywhere shows up here
    if bool(torch.isnan(total) | (total == math.inf)) and \
            bool(torch.isnan(log_b).any() | (log_b == math.inf).any()):
        ev = torch.linalg.eigvalsh(covars.double())
        raise ValueError(f"the Gaussian log-densities of x overflow: x reaches "
                         f"{float(x.abs().max()):.3g} while the covariances' smallest eigenvalue "
                         f"is {float(ev[..., 0].min()):.3g}; rescale x (or the model)")
    return log_b


def score(x: Tensor, mask: Tensor | None, lengths: Tensor | None, startprob: Tensor,
          transmat: Tensor, weights: Tensor, means: Tensor, covars: Tensor,
          missing: str = "marginal", model=None) -> Tensor:
    """Masked forward algorithm of every sequence against every HMM (scoring only).

    Args:
        x, mask, lengths: as returned by :func:`check_observations` (``[B, T, D]``, ``[B, T, D]``
            or None, ``[B]`` or None).
        startprob ``[K, N]``, transmat ``[K, N, N]``, weights ``[K, N, M]``,
        means ``[K, N, M, D]``, covars ``[K, N, M, D, D]`` (the scoring covariances).
        missing: ``"marginal"`` or ``"paper"`` (see :mod:`torchmimesis.gaussian`).
        model: None, or a callable returning the
            :class:`~torchmimesis.fused_scoring.ScoringModel` of these parameters (a cached
            one); complete data with a banded ``transmat`` and no gradient is scored by it
            (:mod:`torchmimesis.fused_scoring`: the same result without the emission tensor).

    Returns:
        ``[B, K]`` log p(x | lambda_k); exactly 0 for a sequence with no observed value (a
        wholly masked frame contributes 0, see :mod:`torchmimesis.gaussian`).
    """
    grad = torch.is_grad_enabled() and any(
        t.requires_grad for t in (x, startprob, transmat, weights, means, covars))
    if mask is None and not grad and x.dtype == means.dtype:
        sm = model() if model is not None else ScoringModel(startprob, transmat, weights, means,
                                                            covars)
        if sm.usable:
            ll = sm.log_likelihood(x, lengths)
            if ll is not None:
                return ll
    log_b = _finite_log_b(gmm_log_prob(x, weights, means, covars, mask=mask, missing=missing),
                          x, covars)
    ll = log_likelihood(log_b, torch.log(startprob), torch.log(transmat), lengths)
    none = unobserved(mask, lengths, x.shape[0], x.shape[1])
    if none is not None:          # exactly 0 rather than the rounding of a sum of ones
        ll = torch.where(none[:, None], torch.zeros((), dtype=ll.dtype, device=ll.device), ll)
    return ll


def decode(x: Tensor, mask: Tensor | None, lengths: Tensor | None, symbol: Tensor,
           startprob: Tensor, transmat: Tensor, weights: Tensor, means: Tensor, covars: Tensor,
           missing: str = "marginal") -> Tensor:
    """Viterbi path of each sequence under its own HMM ``symbol [B]`` (long indices into K).

    Args: as :func:`score`, plus ``symbol [B]``.

    Returns:
        ``[B, T]`` long state indices, -1 on padding.
    """
    B = x.shape[0]
    uniq, pos = torch.unique(symbol, return_inverse=True)
    log_b = _finite_log_b(gmm_log_prob(x, weights[uniq], means[uniq], covars[uniq], mask=mask,
                                       missing=missing), x, covars)
    path, _ = viterbi(log_b, torch.log(startprob[uniq]), torch.log(transmat[uniq]), lengths)
    return path[torch.arange(B, device=x.device), pos]                     # [B, T]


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
    if method not in GENERATION_METHODS:
        raise ValueError(f"method must be 'mean', 'responsibility' or 'conditional', got "
                         f"{method!r}")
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


# ----------------------------------------------------------------------------- generation (pure)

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


# ----------------------------------------------------------------------------- module

class GaussianMixtureHMM(nn.Module):
    """One HMM with full-covariance Gaussian-mixture outputs (the K = 1 case of the stacked functions).

    Parameters are buffers, read and set with hmmlearn's names without the trailing underscore:
    ``.startprob [N]``, ``.transmat [N, N]``, ``.weights [N, M]``, ``.means [N, M, D]``,
    ``.covars [N, M, D, D]``. They are validated wherever they enter (:meth:`set_params`,
    :meth:`from_params`, ``load_state_dict``): finite, stochastic ``startprob``, ``transmat``
    rows and ``weights``, symmetric positive definite ``covars``.

    Args:
        n_states: N.  n_mix: M.  dim: D (integers >= 1).
        topology: ``"left-to-right"`` (transitions ``i -> i..i+max_jump``) or ``"ergodic"``.
        max_jump: largest forward jump of the left-to-right topology.
        dtype: float32 or float64.  device: of the parameters.

    After :meth:`fit`: ``.fit_history`` (log-likelihood of the parameters after each M-step),
    ``.converged`` and ``.fit_info`` (see :meth:`fit`).

    Example:
        >>> hmm = GaussianMixtureHMM(5, 2, 3).fit([torch.randn(40, 3, dtype=torch.float64)],
        ...                                      progress=False)
        >>> hmm.log_likelihood(torch.randn(2, 30, 3, dtype=torch.float64)).shape
        torch.Size([2])
    """

    def __init__(self, n_states: int, n_mix: int, dim: int, topology: str = "left-to-right",
                 max_jump: int = 1, dtype=torch.float64, device="cpu"):
        super().__init__()
        check_topology(topology, max_jump, n_states)
        check_int(n_mix, "n_mix", low=1)
        check_int(dim, "dim", low=1)
        check_float_dtype(dtype)
        n_states, n_mix, dim, max_jump = int(n_states), int(n_mix), int(dim), int(max_jump)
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
        self.fit_info: dict = {}

    # -- construction
    @classmethod
    def from_params(cls, startprob: Tensor, transmat: Tensor, weights: Tensor, means: Tensor,
                    covars: Tensor, topology: str | None = None, max_jump: int = 1
                    ) -> "GaussianMixtureHMM":
        """Build from parameter tensors (hmmlearn shapes ``[N]``, ``[N, N]``, ``[N, M]``,
        ``[N, M, D]``, ``[N, M, D, D]``; float32/float64 like ``means``, checked as in
        :meth:`set_params`). The topology tag is inferred from the zeros of ``transmat`` when
        not given (it only matters for re-fitting's initialization).

        Raises:
            TypeError: a parameter that is not a tensor (arrays go through :meth:`set_params`
                of a constructed model), or not real.
            ValueError: see :meth:`set_params`.
        """
        for name, v in (("startprob", startprob), ("transmat", transmat), ("weights", weights),
                        ("means", means), ("covars", covars)):
            if not isinstance(v, Tensor):
                raise TypeError(f"{name} must be a torch.Tensor, got {type(v).__name__} (for "
                                f"arrays: GaussianMixtureHMM(N, M, D).set_params(...))")
        if means.is_complex() or not means.is_floating_point():
            raise TypeError(f"means must be a float32 or float64 tensor [N, M, D], got dtype "
                            f"{means.dtype}")
        if means.dim() != 3:
            raise ValueError(f"means must have shape [N, M, D], got {list(means.shape)}")
        N, M, D = means.shape
        f = dict(dtype=check_float_dtype(means.dtype, "means' dtype"), device=means.device)
        if topology is None:
            tm = as_param_tensor(transmat, "transmat", (N, N), means.dtype, "cpu")
            topology = "ergodic" if bool((torch.tril(tm, -1) > 0).any()) else "left-to-right"
            if topology == "left-to-right" and N > 1:
                d = torch.arange(N)[None, :] - torch.arange(N)[:, None]
                nz = (tm > 0) & (d > 0)
                max_jump = max(1, int(d[nz].max()) if nz.any() else 1)
        hmm = cls(N, M, D, topology=topology, max_jump=max_jump, **f)
        hmm.set_params(startprob, transmat, weights, means, covars)
        return hmm

    def _checked(self, startprob, transmat, weights, means, covars) -> dict:
        f = dict(dtype=self.means.dtype, device=self.means.device)
        N, M, D = self.n_states, self.n_mix, self.dim
        vals = {}
        for name, v, shape in (("startprob", startprob, (N,)), ("transmat", transmat, (N, N)),
                               ("weights", weights, (N, M)), ("means", means, (N, M, D)),
                               ("covars", covars, (N, M, D, D))):
            vals[name] = as_param_tensor(v, name, shape, **f)
        check_stochastic(vals["startprob"], "startprob")
        check_stochastic(vals["transmat"], "transmat")
        check_stochastic(vals["weights"], "weights")
        check_covars(vals["covars"], "covars")
        return vals

    def set_params(self, startprob, transmat, weights, means, covars) -> "GaussianMixtureHMM":
        """Set all parameters from tensors or arrays of hmmlearn's shapes, checked: finite,
        real, stochastic ``startprob [N]``, rows of ``transmat [N, N]`` and ``weights [N, M]``,
        symmetric positive definite ``covars [N, M, D, D]`` (Cholesky succeeds).

        Raises:
            TypeError: complex or bool values.  ValueError: the first check that fails.
        """
        for k, v in self._checked(startprob, transmat, weights, means, covars).items():
            setattr(self, k, v.clone())
        return self

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys,
                              unexpected_keys, error_msgs):
        names = ("startprob", "transmat", "weights", "means", "covars")
        if all(prefix + n in state_dict for n in names):
            self._checked(*(state_dict[prefix + n] for n in names))
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing_keys,
                                      unexpected_keys, error_msgs)

    def _stacked(self):
        return (self.startprob[None], self.transmat[None], self.weights[None], self.means[None],
                self.covars[None])

    # -- training
    def fit(self, sequences, n_iter: int = 20, tol: float = 1e-4, seed: int = 0,
            progress: bool = True, reg_covar: float = 1e-3, init: bool = True,
            update: str = "stmcw", process_group=None) -> "GaussianMixtureHMM":
        """Baum-Welch on a list of ``[T_i, D]`` sequences (one padded batch).

        Args:
            sequences: list of ``[T_i, D]`` float32/float64 tensors, or one ``[T, D]`` tensor
                (one sequence), or one ``[S, T, D]`` tensor (S sequences of equal length).
            n_iter: most M-steps (integer >= 0).  tol: relative convergence tolerance.
            seed: seeds the k-means initialization (same seed -> same model).
            progress: tqdm bar.  reg_covar: > 0, added to every covariance diagonal.
            init: False starts from the current parameters (hmmlearn's ``init_params=""``).
            update: which parameters EM re-estimates (hmmlearn's ``params``: letters of
                ``"stmcw"``).
            process_group: ``None`` (under an initialised ``torch.distributed`` with several
                ranks: train on the union of every rank's ``sequences``), ``False`` (this
                process's sequences only) or a ``ProcessGroup``; as in
                :meth:`torchmimesis.symbols.ProtoSymbols.fit` (the starting parameters are rank
                0's, broadcast, also with ``init=False``).

        Returns:
            self, holding the best iterate of EM (never worse than any evaluated one), with
            ``.fit_history`` (total log-likelihood of the parameters after 0, 1, ... M-steps),
            ``.converged`` (True only when the tolerance was met without a decrease) and
            ``.fit_info`` (``converged``, ``stop_reason``, ``best_iteration``,
            ``best_log_likelihood``, ``n_iterations``; see :func:`torchmimesis.em.fit_em`).

        Raises:
            TypeError / ValueError: bad sequences (see :func:`torchmimesis.em.check_sequences`:
                complex, integer, float16, NaN, values whose squares overflow), ``n_iter``,
                ``tol``, ``reg_covar`` <= 0, ``update``, ``seed``, or sequences too short for a
                left-to-right model.
        """
        group = resolve_group(process_group)
        try:
            n_iter, tol = check_n_iter(n_iter), check_tol(tol)
            reg_covar = check_reg_covar(reg_covar)
            check_update(update)
            seed = check_seed(seed)
            seqs = check_sequences(sequences, "sequences", self.dim, dtype=self.means.dtype)
            need = min_frames(self.n_states, self.topology, self.max_jump)
            shortest = min(s.shape[0] for s in seqs)
            if init and shortest < need:
                raise ValueError(
                    f"n_states={self.n_states} needs sequences of at least {need} frames with a "
                    f"left-to-right topology and max_jump={self.max_jump} (it cannot skip "
                    f"states), but the shortest sequence has {shortest}: use fewer states, a "
                    f"larger max_jump or topology='ergodic'")
            error = None
        except (TypeError, ValueError) as e:
            if group is None:
                raise
            seqs, error = [], e
        f = dict(dtype=self.means.dtype, device=self.means.device)
        syms = [0] * len(seqs)
        start = lambda s, k: (init_params(s, k, 1, self.n_states, self.n_mix,  # noqa: E731
                                          self.topology, self.max_jump, seed=seed,
                                          reg_covar=reg_covar, **f) if init else self._stacked())
        reduce = None
        if group is None:
            params = start(seqs, syms)
        else:
            options = {"n_states": self.n_states, "n_mix": self.n_mix, "topology": self.topology,
                       "max_jump": self.max_jump, "n_iter": n_iter, "tol": tol, "seed": seed,
                       "reg_covar": reg_covar, "init": init, "update": update}
            params, reduce, _, _ = prepare_fit(group, error, ["hmm"], seqs, syms,
                                               {"hmm": len(seqs)}, options, self.n_states,
                                               self.n_mix, f["dtype"], f["device"], start,
                                               what="GaussianMixtureHMM.fit")
            progress = progress and rank_and_size(group)[0] == 0
        params, hist, _, info = fit_em(seqs, syms, params, n_iter=n_iter, tol=tol,
                                       reg_covar=reg_covar, progress=progress, update=update,
                                       reduce=reduce)
        for name, v in zip(("startprob", "transmat", "weights", "means", "covars"), params):
            setattr(self, name, v[0].clone())
        self.fit_history = hist
        self.converged = info["converged"]
        self.fit_info = info
        return self

    # -- inference
    def _check(self, x, mask, lengths):
        return check_observations(x, mask, lengths, self.dim, self.means, owner="the model")

    def log_likelihood(self, x: Tensor, mask: Tensor | None = None,
                       lengths: Tensor | None = None, missing: str = "marginal") -> Tensor:
        """``log p(x)`` per sequence, ``x [B, T, D]`` (mask ``[B, T, D]`` True = observed;
        missing dims marginalized; padded frames beyond ``lengths [B]`` ignored) -> ``[B]``.

        A wholly masked frame contributes 0 and a sequence with no observed value scores
        exactly 0. ``lengths`` may be a tensor or a list of ints (floats and bools are refused);
        see :func:`check_observations` for the errors."""
        x, mask, lengths = self._check(x, mask, lengths)
        return score(x, mask, lengths, *self._stacked(), missing=missing)[:, 0]

    def score(self, x, mask=None, lengths=None) -> Tensor:
        """Alias of :meth:`log_likelihood`."""
        return self.log_likelihood(x, mask, lengths)

    def viterbi(self, x: Tensor, mask: Tensor | None = None, lengths: Tensor | None = None,
                missing: str = "marginal") -> Tensor:
        """Most likely state path ``[B, T]`` (long, -1 on padding)."""
        x, mask, lengths = self._check(x, mask, lengths)
        sym = torch.zeros(x.shape[0], dtype=torch.long, device=x.device)
        return decode(x, mask, lengths, sym, *self._stacked(), missing=missing)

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
                 cross_covars: Tensor | None = None, missing: str = "marginal"
                 ) -> tuple[Tensor, Tensor]:
        """Observation-conditioned generation g(lambda, x): the Viterbi path of the (masked)
        observation, then each frame's output (see :func:`generate_along_path`), in this
        space or in another one given by ``means [N, M, D']`` (and ``cross_covars
        [N, M, D', D]`` = Cov(y, x) for ``method="conditional"``).

        Returns:
            ``(y [B, T, D'], states [B, T])``; padded frames are NaN and -1.
        """
        if method not in GENERATION_METHODS:
            raise ValueError(f"method must be 'mean', 'responsibility' or 'conditional', got "
                             f"{method!r}")
        if means is not None and (means.dim() != 3 or tuple(means.shape[:2]) != tuple(self.means.shape[:2])):
            raise ValueError(f"means must have shape [N, M, D'] with [N, M] = "
                             f"{list(self.means.shape[:2])}, got {list(means.shape)}")
        x, mask, lengths = self._check(x, mask, lengths)
        sym = torch.zeros(x.shape[0], dtype=torch.long, device=x.device)
        params = self._stacked()
        path = decode(x, mask, lengths, sym, *params, missing=missing)
        if means is None:
            out, cross = params[3], params[4]
        else:
            out, cross = means[None], None if cross_covars is None else cross_covars[None]
        y = generate_along_path(x, mask, lengths, path, sym, params[2], params[3], params[4],
                                out, cross, method=method, missing=missing)
        return y, path

    def extra_repr(self) -> str:
        return (f"n_states={self.n_states}, n_mix={self.n_mix}, dim={self.dim}, "
                f"topology={self.topology!r}, max_jump={self.max_jump}")
