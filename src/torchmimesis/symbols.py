"""ProtoSymbols: K Gaussian-mixture HMMs of one shape, stacked, scored and decoded together.

A proto-symbol (paper section II) is ``lambda = {A, pi, c, mu, Sigma}``. A, pi and c are shared
by a symbol in every space; conversions (``torchmimesis.convert``) only replace (mu, Sigma) and
keep the joint-space moments (``joint_means``, ``joint_covars``, ``cross_covars``) beside them,
so a state path found in image space indexes the joint-space Gaussians directly.

File format (:meth:`ProtoSymbols.save`, :mod:`torchmimesis.symbol_file`): one safetensors file
(tensors only, so loading never executes code) in a canonical byte layout, written atomically
(:func:`torchmimesis.files.atomic_write`).
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import torch
from torch import Tensor, nn

from .checks import check_choice
from . import symbol_file, symbol_scoring
from .conversion_steps import SPACES
from .em_fit import fit_symbols
from .fused_scoring import ScoringModel
from .gaussian import gmm_log_prob
from .generation import (check_method, emitted_moments, expected_trajectory,
                         generate_along_path, sample_hmm, sampling_moments)
from .hmm import GaussianMixtureHMM
from .validate import name_index, symbol_indices, validate_symbol_params

FORMAT, FORMAT_VERSION = symbol_file.FORMAT, symbol_file.FORMAT_VERSION
_OPTIONAL = symbol_file.OPTIONAL


def stack_hmms(hmms: Sequence[GaussianMixtureHMM], meta: dict | None = None) -> tuple[tuple, dict]:
    """The parameters of K HMMs of one shape (n_states, n_mix, dim), stacked: ``((startprob [K, N],
    transmat [K, N, N], weights [K, N, M], means [K, N, M, D], covars [K, N, M, D, D]), meta)``,
    ``meta`` with the first HMM's ``topology`` and ``max_jump`` where it has none.

    Raises:
        TypeError: an item that is not a GaussianMixtureHMM. ValueError: no HMM, or HMMs of
            different shapes (the message names the item).
    """
    hmms = list(hmms)
    if not hmms:
        raise ValueError("hmms is empty: expected at least one GaussianMixtureHMM")
    for i, h in enumerate(hmms):
        if not isinstance(h, GaussianMixtureHMM):
            raise TypeError(f"hmms[{i}] must be a GaussianMixtureHMM, got {type(h).__name__}")
    shape = (hmms[0].n_states, hmms[0].n_mix, hmms[0].dim)
    for i, h in enumerate(hmms):
        if (h.n_states, h.n_mix, h.dim) != shape:
            raise ValueError(f"hmms[{i}] has (n_states, n_mix, dim) = "
                             f"{(h.n_states, h.n_mix, h.dim)}, expected {shape}")
    meta = dict(meta or {})
    meta.setdefault("topology", hmms[0].topology)
    meta.setdefault("max_jump", hmms[0].max_jump)
    return tuple(torch.stack([getattr(h, a) for h in hmms])
                 for a in ("startprob", "transmat", "weights", "means", "covars")), meta


class ProtoSymbols(nn.Module):
    """K proto-symbols (HMMs with full-covariance Gaussian-mixture outputs), stacked.

    Args:
        startprob: ``[K, N]``.  transmat: ``[K, N, N]``.  weights: ``[K, N, M]``.
        means: ``[K, N, M, D]``.  covars: ``[K, N, M, D, D]``.
        names: K distinct symbol names.
        space: tag of the output space (``"joint"``, ``"cartesian"``, ``"camera"``, ``"image"``,
            ``"spherical"``, ``"ray"``).
        noise_covar: ``[D, D]`` measurement noise added to every covariance when scoring
            (None = zeros, e.g. joint space).
        joint_means ``[K, N, M, J]``, joint_covars ``[K, N, M, J, J]``, cross_covars
            ``[K, N, M, J, D]`` (= Cov(theta, x)): joint-space moments carried by converted sets.
        meta: JSON-serialisable dict (conversion history, marker names, ...).

    All parameters are buffers (``.to(device)`` moves them). Scoring, decoding and generation
    are the pure functions of :mod:`torchmimesis.hmm` and :mod:`torchmimesis.generation`; training
    is :mod:`torchmimesis.em_fit` over :mod:`torchmimesis.em`.

    Every parameter is validated here, by :meth:`load` and by ``load_state_dict``
    (:func:`~torchmimesis.validate.validate_symbol_params`: one float dtype and device, finite,
    stochastic ``startprob``, ``transmat`` rows and ``weights``, positive definite covariances, or
    with a ``noise_covar`` semi-definite ones whose sum with it is definite, as a converted set's
    are where markers depend on fewer joints than their coordinates).

    Raises:
        TypeError / ValueError: the first check that fails, naming the parameter.
    """

    def __init__(self, startprob: Tensor, transmat: Tensor, weights: Tensor, means: Tensor,
                 covars: Tensor, names: Sequence[str], space: str = "joint",
                 noise_covar: Tensor | None = None, joint_means: Tensor | None = None,
                 joint_covars: Tensor | None = None, cross_covars: Tensor | None = None,
                 meta: dict | None = None):
        super().__init__()
        check_choice(space, "space", SPACES)
        vals = validate_symbol_params(startprob, transmat, weights, means, covars, names,
                                      noise_covar, joint_means, joint_covars, cross_covars, meta)
        for name in ("startprob", "transmat", "weights", "means", "covars") + _OPTIONAL:
            self.register_buffer(name, vals[name])
        self.names = vals["names"]
        self.space = space
        self.meta = dict(meta) if meta else {}
        self.fit_history: list[float] = []
        self.fit_history_per_symbol: Tensor | None = None

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys,
                              unexpected_keys, error_msgs):
        get = lambda n: state_dict.get(prefix + n, getattr(self, n))  # noqa: E731
        validate_symbol_params(*(get(n) for n in ("startprob", "transmat", "weights", "means", "covars")),
                               self.names, *(get(n) for n in _OPTIONAL), None)
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing_keys,
                                      unexpected_keys, error_msgs)

    # ------------------------------------------------------------------ shapes
    @property
    def n_symbols(self) -> int:
        return self.means.shape[0]

    @property
    def n_states(self) -> int:
        return self.means.shape[1]

    @property
    def n_mix(self) -> int:
        return self.means.shape[2]

    @property
    def dim(self) -> int:
        return self.means.shape[3]

    def extra_repr(self) -> str:
        return (f"names={self.names}, space={self.space!r}, n_states={self.n_states}, "
                f"n_mix={self.n_mix}, dim={self.dim}")

    # ------------------------------------------------------------------ construction
    def with_emissions(self, means: Tensor, covars: Tensor, space: str,
                       noise_covar: Tensor | None = None, joint_means: Tensor | None = None,
                       joint_covars: Tensor | None = None, cross_covars: Tensor | None = None,
                       meta: dict | None = None) -> "ProtoSymbols":
        """Same A, pi, c; new output distributions (how conversions build their result)."""
        dt, dev = means.dtype, means.device
        return ProtoSymbols(self.startprob.to(dtype=dt, device=dev).clone(),
                            self.transmat.to(dtype=dt, device=dev).clone(),
                            self.weights.to(dtype=dt, device=dev).clone(), means, covars,
                            list(self.names), space=space, noise_covar=noise_covar,
                            joint_means=joint_means, joint_covars=joint_covars,
                            cross_covars=cross_covars,
                            meta=dict(self.meta) if meta is None else meta)

    @classmethod
    def from_hmms(cls, hmms: Sequence[GaussianMixtureHMM], names: Sequence[str],
                  space: str = "joint", meta: dict | None = None) -> "ProtoSymbols":
        """Stack K HMMs of one shape (n_states, n_mix, dim) into one ProtoSymbols
        (:func:`stack_hmms`)."""
        params, meta = stack_hmms(hmms, meta)
        return cls(*params, names, space=space, meta=meta)

    def index(self, name: str) -> int:
        """Index of a symbol name (ValueError listing the names when unknown)."""
        return name_index(self.names, name)

    def hmm(self, name: str | int) -> GaussianMixtureHMM:
        """One symbol as a :class:`GaussianMixtureHMM` (a copy). Its covariances are the
        scoring ones, ``covars + noise_covar``, so its log-likelihood equals this set's."""
        k = name if isinstance(name, int) else self.index(name)
        if not 0 <= k < self.n_symbols:
            raise ValueError(f"symbol index {k} outside 0..{self.n_symbols - 1}")
        return GaussianMixtureHMM.from_params(
            self.startprob[k], self.transmat[k], self.weights[k], self.means[k],
            self.scoring_covars()[k],
            topology=self.meta.get("topology"), max_jump=int(self.meta.get("max_jump", 1)))

    def scoring_covars(self) -> Tensor:
        """``covars + noise_covar`` ``[K, N, M, D, D]`` (the covariances used for scoring)."""
        if self.noise_covar is None:
            return self.covars
        return self.covars + self.noise_covar

    # ------------------------------------------------------------------ training
    @classmethod
    def fit(cls, dataset: dict, n_states: int = 20, n_mix: int = 3,
            topology: str = "left-to-right", max_jump: int = 1, n_iter: int = 20,
            tol: float = 1e-4, seed: int = 0, reg_covar: float = 1e-3, progress: bool = True,
            space: str = "joint", dtype=torch.float64, device=None, meta: dict | None = None,
            process_group=None, callback=None, resume: dict | None = None,
            max_memory=None) -> "ProtoSymbols":
        """Train one HMM per class of ``dataset`` (``{name: [T_i, D] sequences}``), all K
        together in one batched EM pass per iteration, optionally over the ranks of a process
        group; the arguments, the recorded ``meta`` and the errors are those of
        :func:`torchmimesis.em_fit.fit_symbols`.

        Returns:
            ProtoSymbols holding the best iterate of EM (never worse than any evaluated
            one), with ``.fit_history`` (total log-likelihood of the parameters after 0, 1,
            ... M-steps), ``.fit_history_per_symbol [len(fit_history), K]`` and ``meta``
            recording the options and EM's outcome (``converged``, ``stop_reason``,
            ``best_iteration``, ``best_log_likelihood``, ``n_iterations``, ``n_sequences``).
        """
        params, names, m, hist, hist_k = fit_symbols(
            dataset, n_states, n_mix, topology, max_jump, n_iter, tol, seed, reg_covar, progress,
            space, dtype, device, meta, process_group, callback, resume, max_memory)
        out = cls(*params, names=names, space=space, meta=m)
        out.fit_history = hist
        out.fit_history_per_symbol = hist_k
        return out

    # ------------------------------------------------------------------ scoring
    def log_emissions(self, x: Tensor, mask: Tensor | None = None, symbols: Tensor | None = None,
                      missing: str = "marginal") -> Tensor:
        """Log output densities ``[B, T, K, N]`` (or ``[B, T, K', N]`` for a subset ``symbols``)."""
        cov = self.scoring_covars()
        w, mu = self.weights, self.means
        if symbols is not None:
            w, mu, cov = w[symbols], mu[symbols], cov[symbols]
        return gmm_log_prob(x, w, mu, cov, mask=mask, missing=missing)

    def log_likelihood(self, x: Tensor, mask: Tensor | None = None, lengths: Tensor | None = None,
                       missing: str = "marginal", max_memory=None) -> Tensor:
        """``[B, K]`` log p(x | lambda_k): the masked forward algorithm of ``x [B, T, D]`` (``mask
        [B, T, D]`` True = observed, ``lengths [B]``) against every symbol, in chunks of sequences
        within ``max_memory``; the arguments and errors are those of
        :func:`torchmimesis.symbol_scoring.log_likelihood`."""
        return symbol_scoring.log_likelihood(self, x, mask, lengths, missing, max_memory)

    def _scoring_model(self) -> ScoringModel:
        """The kept parameter work of scoring (:func:`torchmimesis.symbol_scoring.scoring_model`)."""
        return symbol_scoring.scoring_model(self)

    def _chunk_rows(self, x, max_memory) -> int | None:
        """Sequences per chunk of ``x [B, T, D]`` (:func:`torchmimesis.symbol_scoring.chunk_rows`)."""
        return symbol_scoring.chunk_rows(self, x, max_memory)

    def recognize(self, x: Tensor, mask: Tensor | None = None, lengths: Tensor | None = None,
                  missing: str = "marginal", max_memory=None) -> tuple[Tensor, Tensor]:
        """``(index [B], scores [B, K])``: the most likely symbol (eq 26) and all log-likelihoods;
        the arguments as :meth:`log_likelihood`, a sequence with no observed value refused
        (:func:`torchmimesis.symbol_scoring.recognize`)."""
        return symbol_scoring.recognize(self, x, mask, lengths, missing, max_memory)

    def viterbi(self, x: Tensor, mask: Tensor | None = None, lengths: Tensor | None = None,
                symbol=None, missing: str = "marginal") -> Tensor:
        """``[B, T]`` most likely state path (long, -1 on padding) of each sequence under one
        symbol: ``symbol`` ``[B]`` indices, one index or name, a list of names, or None (the
        recognized one); see :func:`torchmimesis.symbol_scoring.viterbi`."""
        return symbol_scoring.viterbi(self, x, mask, lengths, symbol, missing)[0]

    # ------------------------------------------------------------------ generation
    def sample(self, symbol, n_frames: int, generator: torch.Generator | None = None,
               emit: str = "scored", means: Tensor | None = None, covars: Tensor | None = None
               ) -> tuple[Tensor, Tensor]:
        """Classical generation g(lambda) by sampling: ``(y [T, D'], states [T])``.

        States from pi and A, components from c, outputs from (mu, Sigma) of the ``emit`` space
        (``"scored"``, ``"joint"``, or explicit ``means [K, N, M, D']`` and ``covars``).
        Scored-space samples include ``noise_covar``. Every output is drawn with the
        covariance's own Cholesky factor (validated at construction; explicit ``covars``
        ``[K, N, M, D', D']`` are checked here): no jitter is ever added.

        Raises:
            ValueError / TypeError: an unknown symbol, ``n_frames`` not an integer >= 1,
                ``emit`` unknown, explicit ``covars`` missing, of the wrong shape or not
                symmetric positive definite.
        """
        k = symbol_indices(symbol, self.names, 1, self.means.device)[0]
        mu, cov = sampling_moments(self, emit, means, covars)
        return sample_hmm(self.startprob[k], self.transmat[k], self.weights[k], mu[k], cov[k],
                          n_frames, generator)

    def expected_trajectory(self, symbol, n_frames: int | None = None, emit: str = "scored",
                            means: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Deterministic classical generation g(lambda): the state durations that A implies
        (``1 / (1 - a_ii)``) and each state's mixture mean ``sum_m c_m mu_m``.

        Returns:
            ``(y [T, D'], states [T])``.
        """
        k = symbol_indices(symbol, self.names, 1, self.means.device)[0]
        mu, _, _ = emitted_moments(self, emit, means, None, None)
        return expected_trajectory(self.startprob[k], self.transmat[k], self.weights[k], mu[k],
                                   n_frames)

    def generate(self, x: Tensor, mask: Tensor | None = None, lengths: Tensor | None = None,
                 symbol=None, emit: str = "scored", method: str = "responsibility",
                 means: Tensor | None = None, cross_covars: Tensor | None = None,
                 missing: str = "marginal") -> tuple[Tensor, Tensor]:
        """Observation-conditioned generation g(lambda, x) (paper eq 31).

        The Viterbi path of the (masked) observation under ``symbol`` (None = recognized), then
        each frame's output from its state's distribution, in the ``emit`` space: the same
        A, pi, c with another (mu, Sigma) set (``emit="joint"`` uses ``joint_means`` of a
        converted set; or pass ``means [K, N, M, D']`` explicitly).

        Args:
            method: ``"mean"`` (the state's mixture mean, the paper), ``"responsibility"``
                (the means weighted by the components' posteriors given the frame's observed
                dims) or ``"conditional"`` (Gaussian conditioning on them with
                ``cross_covars`` = Cov(y, x)); see
                :func:`torchmimesis.generation.generate_along_path`.

        Returns:
            ``(y [B, T, D'], states [B, T])``; padded frames are NaN and -1.
        """
        check_method(method)
        path, sym, x, mask, lengths = symbol_scoring.viterbi(self, x, mask, lengths, symbol, missing)
        mu_y, _, cross = emitted_moments(self, emit, means, None, cross_covars)
        y = generate_along_path(x, mask, lengths, path, sym, self.weights, self.means,
                                self.scoring_covars(), mu_y, cross, method=method,
                                missing=missing)
        return y, path

    # ------------------------------------------------------------------ conversions
    def to_cartesian(self, humanoid, method: str = "jacobian", **kw) -> "ProtoSymbols":
        """Joint space -> {D} Cartesian marker space; see ``convert.symbols_to_cartesian``."""
        from .convert import symbols_to_cartesian
        return symbols_to_cartesian(self, humanoid, method=method, **kw)

    def transform(self, T_CD: Tensor, **kw) -> "ProtoSymbols":
        """{D} -> {C} rigid transform; see ``convert.symbols_transform``."""
        from .convert import symbols_transform
        return symbols_transform(self, T_CD, **kw)

    def to_image(self, camera, **kw) -> "ProtoSymbols":
        """{C} -> image pixels; see ``projection.symbols_to_image``."""
        from .projection import symbols_to_image
        return symbols_to_image(self, camera, **kw)

    def to_spherical(self, **kw) -> "ProtoSymbols":
        """{C} -> spherical; see ``projection.symbols_to_spherical``."""
        from .projection import symbols_to_spherical
        return symbols_to_spherical(self, **kw)

    # ------------------------------------------------------------------ save / load
    def save(self, path) -> Path:
        """Write one safetensors file atomically (nothing is left behind on failure), the same
        bytes for the same model (:func:`torchmimesis.symbol_file.save`).

        Returns:
            The destination as a :class:`~pathlib.Path`.
        """
        return symbol_file.save(self, path)

    @classmethod
    def load(cls, path, device=None, dtype=None) -> "ProtoSymbols":
        """Read a file written by :meth:`save` (never executes code); the parameters are
        validated as by the constructor.

        Args:
            path: the ``.safetensors`` file.
            device: where to put the tensors (default: CPU).
            dtype: ``torch.float32`` or ``torch.float64`` (default: the file's).

        Raises:
            TypeError / ValueError / OSError: see :func:`torchmimesis.symbol_file.load` (a
                message about the file starts with its path).
        """
        return symbol_file.load(cls, path, device=device, dtype=dtype)
