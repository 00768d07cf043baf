"""Gaussian-mixture HMMs with full covariances: scoring and decoding, and one HMM.

The pure functions here work on *stacked* parameters of K HMMs of one shape
(``startprob [K, N]``, ``transmat [K, N, N]``, ``weights [K, N, M]``, ``means [K, N, M, D]``,
``covars [K, N, M, D, D]``, the scoring covariances) and a batch ``x [B, T, D]`` with
``mask [B, T, D]`` (True = observed) and ``lengths [B]``:

- :func:`check_observations` validates ``(x, mask, lengths)``;
- :func:`score` is the masked forward algorithm (scoring only) -> ``[B, K]``;
- :func:`decode` the Viterbi path of each sequence under its own symbol -> ``[B, T]``.

Emissions come from :mod:`torchmimesis.gaussian`, recursions from :mod:`torchmimesis.inference`,
generation from :mod:`torchmimesis.generation`, training from :mod:`torchmimesis.em_fit` and
:mod:`torchmimesis.em`. :class:`GaussianMixtureHMM` is one HMM (``nn.Module``,
parameters as buffers with hmmlearn's names without the trailing underscore) over the same
functions as the stacked :class:`torchmimesis.symbols.ProtoSymbols`.
"""
from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from .checks import (check_bool_tensor, check_float_dtype, check_int, check_lengths,
                     check_tensor)
from .em import allowed_transitions, check_topology
from .em_fit import fit_hmm
from .gaussian import gmm_log_prob
from .fused_scoring import ScoringModel, cached_scoring_model
from .generation import check_method, expected_trajectory, generate_along_path, sample_hmm
from .inference import log_likelihood, viterbi
from .validate import as_param_tensor, check_covars, check_data_scale, check_stochastic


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
        """Baum-Welch on a list of ``[T_i, D]`` sequences (one padded batch), from the k-means
        initialization or (``init=False``) from the current parameters, optionally over the
        ranks of a process group; the arguments and the errors are those of
        :func:`torchmimesis.em_fit.fit_hmm`.

        Returns:
            self, holding the best iterate of EM (never worse than any evaluated one), with
            ``.fit_history`` (total log-likelihood of the parameters after 0, 1, ... M-steps),
            ``.converged`` (True only when the tolerance was met without a decrease) and
            ``.fit_info`` (``converged``, ``stop_reason``, ``best_iteration``,
            ``best_log_likelihood``, ``n_iterations``; see :func:`torchmimesis.em.fit_em`).
        """
        params, hist, info = fit_hmm(sequences, self._stacked(), self.topology, self.max_jump,
                                     n_iter=n_iter, tol=tol, seed=seed, progress=progress,
                                     reg_covar=reg_covar, init=init, update=update,
                                     process_group=process_group)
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
        model = lambda: cached_scoring_model(  # noqa: E731
            self, (self.startprob, self.transmat, self.weights, self.means, self.covars),
            lambda: ScoringModel(*self._stacked()))
        return score(x, mask, lengths, *self._stacked(), missing=missing, model=model)[:, 0]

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
        return expected_trajectory(self.startprob, self.transmat, self.weights, self.means,
                                   n_frames)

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
        check_method(method)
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
