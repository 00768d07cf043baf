"""The proto-symbol space: the symbols as points of a map, observations located in it, new symbols from it.

Each proto-symbol (one HMM) becomes a point (Inamura, Tanie and Nakamura, 2003):

1. distances between the HMMs, in nats per frame: ``"kl"``, the symmetrised Monte Carlo divergence
   rate of Juang and Rabiner, ``(D(a||b) + D(b||a)) / 2`` with
   ``D(a||b) = E_{O ~ a}[log p(O | a) - log p(O | b)] / T``, every pair from one batched scoring
   pass of ``n_samples`` sequences per symbol, with its Monte Carlo standard error; or
   ``"bhattacharyya"``, the closed form between state i of a and state i of b (left-to-right
   symbols of equal N; mixtures by the larger of the variational and the matched-component
   bounds, see :func:`~torchmimesis.space_math.mixture_bhattacharyya`), weighted by the expected
   state occupancy. The Bhattacharyya distance of two Gaussians of one covariance is a quarter of
   their symmetrised KL, so the two maps differ in scale;
2. the map: classical multidimensional scaling with the divergences as *squared* distances (the
   symmetrised KL of two Gaussians of one covariance is half their squared Mahalanobis distance,
   a Euclidean one); on the bundled synthetic symbols every eigenvalue of the KL map is positive
   and its stress is 0 to rounding, while scaling the divergences themselves as distances gives
   negative eigenvalues and a stress of 0.16;
3. locating an observation from its per-symbol log-likelihoods (any scorer's: joint angles, or
   the camera scores of :meth:`torchmimesis.mimesis.Mimesis.imitate`): its squared distance to
   symbol k is ``c - log p(O | k) / T`` with ``c`` its unknown own per-frame log-likelihood, and
   Gower's out-of-sample formula places it without ``c``
   (:func:`~torchmimesis.space_math.locate_points`);
4. synthesis: weights over the symbols (summing to 1; negative ones extrapolate) give one HMM,
   interpolated state by state (:func:`~torchmimesis.space_math.blend_symbols`), and its expected
   motion along the median state of its state distribution
   (:func:`~torchmimesis.space_math.median_state_path`).

File format (:meth:`SymbolSpace.save`, :mod:`torchmimesis.space_file`): one safetensors file whose
``__metadata__`` holds ``format = "torchmimesis.SymbolSpace"``, the names, the options and the
fingerprint of the symbols it was built from; :meth:`SymbolSpace.load` refuses other symbols.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import torch
from torch import Tensor, nn

from . import space_file
from . import space_math as sm
from .checks import check_choice, check_finite, check_float_tensor, check_int, check_lengths, check_number
from .files import atomic_write
from .hmm import GaussianMixtureHMM, score
from .symbols import ProtoSymbols

__all__ = ["SymbolSpace", "DISTANCES", "stack_symbols", "symbols_fingerprint", "kl_distances", "check_weights",
           "draw_map"]

DISTANCES = ("kl", "bhattacharyya")
FORMAT, FORMAT_VERSION = space_file.FORMAT, space_file.FORMAT_VERSION


# ----------------------------------------------------------------------------- the symbols

def stack_symbols(symbols) -> tuple[ProtoSymbols, list[int], list[int]]:
    """``(ProtoSymbols, n_states [K], n_mix [K])`` from a :class:`ProtoSymbols` or a dict
    ``{name: GaussianMixtureHMM}`` of one dimension D (any N and M).

    HMMs of other shapes are padded to the largest N and M: a padded state cannot be entered
    (start and incoming probabilities 0) and a padded component has weight 0, so every score is
    the unpadded HMM's.
    """
    if isinstance(symbols, ProtoSymbols):
        K = symbols.n_symbols
        return symbols, [symbols.n_states] * K, [symbols.n_mix] * K
    if not isinstance(symbols, dict):
        raise TypeError(f"symbols must be a ProtoSymbols or a dict {{name: GaussianMixtureHMM}}, got "
                        f"{type(symbols).__name__}")
    if len(symbols) < 2:
        raise ValueError(f"symbols must hold at least two HMMs, got {len(symbols)}")
    hmms = list(symbols.values())
    for name, h in symbols.items():
        if not isinstance(h, GaussianMixtureHMM):
            raise TypeError(f"symbols[{name!r}] must be a GaussianMixtureHMM, got {type(h).__name__}")
    D = hmms[0].dim
    for name, h in symbols.items():
        if h.dim != D:
            raise ValueError(f"symbols[{name!r}] has dim {h.dim}, expected {D} (one output space)")
        if h.means.dtype != hmms[0].means.dtype or h.means.device != hmms[0].means.device:
            raise ValueError(f"symbols[{name!r}] has dtype/device {h.means.dtype}/{h.means.device}, expected "
                             f"{hmms[0].means.dtype}/{hmms[0].means.device}")
    N = max(h.n_states for h in hmms)
    M = max(h.n_mix for h in hmms)
    f = dict(dtype=hmms[0].means.dtype, device=hmms[0].means.device)
    K = len(hmms)
    pi = torch.zeros(K, N, **f)
    A = torch.eye(N, **f).repeat(K, 1, 1)
    w = torch.zeros(K, N, M, **f)
    w[..., 0] = 1.0
    mu = torch.zeros(K, N, M, D, **f)
    cov = torch.eye(D, **f).expand(K, N, M, D, D).clone()
    for k, h in enumerate(hmms):
        n, m = h.n_states, h.n_mix
        pi[k, :n] = h.startprob
        A[k, :n, :n] = h.transmat
        w[k, :n] = 0.0
        w[k, :n, :m] = h.weights
        mu[k, :n, :m] = h.means
        cov[k, :n, :m] = h.covars
    topo = {h.topology for h in hmms}
    meta = {"topology": topo.pop() if len(topo) == 1 else "mixed",
            "max_jump": max(h.max_jump for h in hmms)}
    stacked = ProtoSymbols(pi, A, w, mu, cov, list(symbols), meta=meta)
    return stacked, [h.n_states for h in hmms], [h.n_mix for h in hmms]


def symbols_fingerprint(symbols: ProtoSymbols, n_states=None, n_mix=None) -> str:
    """SHA-256 (first 16 hex digits) of the names, shapes and float64 parameters of the symbols."""
    h = hashlib.sha256()
    h.update(json.dumps([list(symbols.names), n_states, n_mix, symbols.space]).encode())
    for t in (symbols.startprob, symbols.transmat, symbols.weights, symbols.means, symbols.scoring_covars()):
        h.update(t.detach().to("cpu", torch.float64).contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


def _left_to_right(transmat: Tensor) -> bool:
    return not bool((torch.tril(transmat, -1) > 0).any())


# ----------------------------------------------------------------------------- the module

class SymbolSpace(nn.Module):
    """K proto-symbols as points of a map (classical MDS of the distances between their HMMs).

    Build it with :meth:`fit` (or :meth:`load`). Attributes: ``.names``, ``.distances [K, K]``
    (nats per frame), ``.standard_errors [K, K]`` (Monte Carlo, ``"kl"`` only, else None),
    ``.coordinates [K, dim]``, ``.eigenvalues [K]`` (of the double-centred matrix, decreasing;
    negative ones say how far the distances are from Euclidean), ``.stress`` (Kruskal's
    normalised stress of the map against ``sqrt(distances)``), ``.symbols`` (the
    :class:`ProtoSymbols`, padded when built from HMMs of different shapes), ``.distance``,
    ``.dim``.
    """

    def __init__(self, symbols: ProtoSymbols, distances: Tensor, coordinates: Tensor, eigenvalues: Tensor,
                 b: Tensor, standard_errors: Tensor | None = None, n_states: list | None = None,
                 n_mix: list | None = None, options: dict | None = None):
        super().__init__()
        self.symbols = symbols
        K = symbols.n_symbols
        self.n_states_per_symbol = list(n_states or [symbols.n_states] * K)
        self.n_mix_per_symbol = list(n_mix or [symbols.n_mix] * K)
        self.register_buffer("distances", distances)
        self.register_buffer("coordinates", coordinates)
        self.register_buffer("eigenvalues", eigenvalues)
        self.register_buffer("b", b)
        self.register_buffer("standard_errors", standard_errors)
        self.options = dict(options or {})
        self.distance = self.options.get("distance", "kl")
        self.stress = sm.mds_stress(distances.clamp_min(0).sqrt(), coordinates)

    # ------------------------------------------------------------------ construction
    @classmethod
    def fit(cls, symbols, dim: int | None = None, distance: str = "kl", n_samples: int = 64,
            n_frames: int = 60, seed: int = 0) -> "SymbolSpace":
        """Distances between the symbols, then their map.

        Args:
            symbols: a :class:`ProtoSymbols`, or a dict ``{name: GaussianMixtureHMM}`` of one D
                (``"kl"`` takes any N and M; ``"bhattacharyya"`` and synthesis need equal N).
            dim: axes of the map; None: the number of positive eigenvalues (at most K - 1).
            distance: ``"kl"`` (Monte Carlo) or ``"bhattacharyya"`` (closed form, left-to-right).
            n_samples: sequences sampled per symbol (``"kl"``).
            n_frames: frames per sampled sequence (``"kl"``), or the horizon of the expected state
                occupancy (``"bhattacharyya"``).
            seed: seed of the samples (each symbol's from ``seed`` and its name, so the distances do
                not depend on the symbols' order).

        Returns:
            SymbolSpace.
        """
        stacked, n_states, n_mix = stack_symbols(symbols)
        K = stacked.n_symbols
        if K < 2:
            raise ValueError(f"symbols must hold at least two symbols to make a map, got {K}")
        check_choice(distance, "distance", DISTANCES)
        if dim is not None:
            check_int(dim, "dim", low=1, high=K - 1)
        check_int(n_samples, "n_samples", low=2)
        check_int(n_frames, "n_frames", low=1)
        check_int(seed, "seed", low=0)
        se = None
        with torch.no_grad():
            if distance == "kl":
                D, se = kl_distances(stacked, n_samples, n_frames, seed)
            else:
                if len(set(n_states)) != 1:
                    raise ValueError(f"symbols: distance='bhattacharyya' compares state i with state i and "
                                     f"needs one number of states, got {dict(zip(stacked.names, n_states))}")
                if not _left_to_right(stacked.transmat):
                    raise ValueError("symbols: distance='bhattacharyya' needs left-to-right symbols (state i of "
                                     "one aligned with state i of the other); use distance='kl'")
                D = sm.bhattacharyya_matrix(stacked.startprob, stacked.transmat, stacked.weights, stacked.means,
                                            stacked.scoring_covars(), n_frames=n_frames)
            Y, lam, b = sm.classical_mds(D, dim)
        options = {"distance": distance, "n_samples": n_samples, "n_frames": n_frames, "seed": seed,
                   "dim": dim}
        return cls(stacked, D, Y, lam, b, se, n_states, n_mix, options)

    # ------------------------------------------------------------------ properties
    @property
    def names(self) -> list[str]:
        return list(self.symbols.names)

    @property
    def n_symbols(self) -> int:
        return self.coordinates.shape[0]

    @property
    def dim(self) -> int:
        return self.coordinates.shape[1]

    @property
    def fingerprint(self) -> str:
        return symbols_fingerprint(self.symbols, self.n_states_per_symbol, self.n_mix_per_symbol)

    def extra_repr(self) -> str:
        return (f"names={self.names}, distance={self.distance!r}, dim={self.dim}, "
                f"stress={self.stress:.3g}")

    # ------------------------------------------------------------------ locating
    def locate(self, scores: Tensor, lengths) -> Tensor:
        """Points of observations from their log-likelihoods under every symbol.

        Args:
            scores: ``[B, K]`` ``log p(O_b | symbol k)`` in this space's symbol order, from any
                scorer (``ProtoSymbols.log_likelihood`` on joint angles, ``Imitation.scores`` from
                the camera).
            lengths: ``[B]`` frames of each observation (a tensor or a list of ints).

        Returns:
            ``[B, dim]`` (:func:`~torchmimesis.space_math.locate_points`: the least-squares
            out-of-sample placement on the squared distances ``c - scores / lengths``).
        """
        check_float_tensor(scores, "scores", ndim=2, shape="[B, K]")
        B, K = scores.shape
        if K != self.n_symbols:
            raise ValueError(f"scores must have shape [B, K] with K = {self.n_symbols} (the space's symbols "
                             f"{self.names}), got {list(scores.shape)}")
        check_finite(scores, "scores")
        if scores.device != self.coordinates.device:
            raise ValueError(f"scores is on {scores.device} but the space is on {self.coordinates.device}")
        L = check_lengths(lengths, B, 2 ** 62, device=scores.device)
        ell = scores.to(self.coordinates.dtype) / L[:, None].to(self.coordinates.dtype)
        return sm.locate_points(ell, self.coordinates, self.eigenvalues[: self.dim].clamp_min(0.0), self.b)

    def locate_motion(self, x: Tensor, mask: Tensor | None = None, lengths=None) -> Tensor:
        """Points of sequences in the symbols' own space (joint angles for joint-space symbols).

        Args:
            x: ``[B, T, D]``; mask: ``[B, T, D]`` bool (True = observed) or None; lengths: ``[B]``
                or None (all T frames).

        Returns:
            ``[B, dim]``.
        """
        check_float_tensor(x, "x", ndim=3, shape="[B, T, D]")
        B, T, _ = x.shape
        L = check_lengths(lengths, B, T, device=x.device)
        with torch.no_grad():
            scores = self.symbols.log_likelihood(x, mask, L)
        return self.locate(scores, L)

    def nearest(self, points: Tensor) -> Tensor:
        """Index ``[B]`` of the symbol point nearest each of ``points [B, dim]``."""
        check_float_tensor(points, "points", ndim=2, shape="[B, dim]", finite=True)
        if points.shape[1] != self.dim:
            raise ValueError(f"points must have shape [B, {self.dim}], got {list(points.shape)}")
        return torch.cdist(points.to(self.coordinates), self.coordinates).argmin(-1)

    # ------------------------------------------------------------------ synthesis
    def weights_vector(self, weights) -> Tensor:
        """``[K]`` float64 weights from a dict ``{name: weight}`` (absent names: 0) or K numbers,
        checked: finite and summing to 1 (within 1e-6); see :func:`check_weights`."""
        return check_weights(weights, self.names)

    def synthesize(self, weights) -> GaussianMixtureHMM:
        """A new proto-symbol interpolated (or extrapolated) from the symbols with non-zero weight.

        Args:
            weights: ``{name: weight}`` (e.g. ``{"punch": 0.5, "throw": 0.5}``) or K numbers, summing
                to 1; negative weights extrapolate. The symbols with a non-zero weight must have one
                number of states.

        Returns:
            :class:`GaussianMixtureHMM` (see :func:`~torchmimesis.space_math.blend_symbols`: linear
            start and transition probabilities, kept stochastic; moment-matched mixtures with
            log-Euclidean covariances, positive definite for any weights).
        """
        c = self.weights_vector(weights)
        active = [k for k in range(self.n_symbols) if float(c[k]) != 0.0]
        ns = {self.names[k]: self.n_states_per_symbol[k] for k in active}
        if len(set(ns.values())) != 1:
            raise ValueError(f"weights: synthesis interpolates state i with state i and needs symbols of one "
                             f"number of states, got {ns}")
        n = next(iter(ns.values()))
        s = self.symbols
        with torch.no_grad():
            pi, A, w, mu, cov = sm.blend_symbols(c.to(s.means.device), s.startprob[:, :n], s.transmat[:, :n, :n],
                                                 s.weights[:, :n], s.means[:, :n], s.scoring_covars()[:, :n],
                                                 self.n_mix_per_symbol)
        meta = s.meta or {}
        topology = meta.get("topology") if meta.get("topology") in ("left-to-right", "ergodic") else None
        return GaussianMixtureHMM.from_params(pi, A, w, mu, cov, topology=topology,
                                              max_jump=int(meta.get("max_jump", 1)))

    def generate(self, weights, n_frames: int | None = None) -> Tensor:
        """The expected motion of the synthesized symbol: ``[n_frames, D]``, no sampling, no Viterbi.

        Frame t shows the mixture mean of the state the blend's chain is in at t by its state
        distribution (:func:`~torchmimesis.space_math.median_state_path`: the median state of
        ``P(s_t)`` for a left-to-right chain), so the motion keeps the timing of the blend as a
        whole. ``n_frames=None``: the durations its transitions imply."""
        if n_frames is not None:
            check_int(n_frames, "n_frames", low=1)
        h = self.synthesize(weights)
        with torch.no_grad():
            states = sm.median_state_path(h.startprob, h.transmat, n_frames).to(h.means.device)
            return (h.weights[..., None] * h.means).sum(-2)[states]

    def point_to_weights(self, point, n_nearest: int | None = None) -> dict:
        """Weights over the symbols nearest a point of the map that reproduce it.

        Args:
            point: ``[dim]`` (tensor or numbers).
            n_nearest: how many nearest symbols share the weights (default ``dim + 1``, at most K).

        Returns:
            ``{name: weight}`` summing to 1 (affine coordinates among those symbols, nearest first;
            negative outside their hull), ready for :meth:`synthesize`.
        """
        if not isinstance(point, Tensor):
            try:
                point = torch.tensor(point, dtype=self.coordinates.dtype)
            except (TypeError, ValueError):
                raise TypeError(f"point must be a [dim] tensor or {self.dim} numbers, got {point!r}") from None
        check_float_tensor(point, "point", ndim=1, shape=f"[dim] = [{self.dim}]", finite=True)
        if point.shape[0] != self.dim:
            raise ValueError(f"point must have shape [{self.dim}], got {list(point.shape)}")
        n = self.dim + 1 if n_nearest is None else check_int(n_nearest, "n_nearest", low=1)
        n = min(n, self.n_symbols)
        idx, c = sm.barycentric_weights(point.to(self.coordinates), self.coordinates, n)
        c = c / c.sum()
        return {self.names[int(i)]: float(v) for i, v in zip(idx, c)}

    # ------------------------------------------------------------------ pictures
    def plot(self, path, observations=None, title: str | None = None, dpi: int = 100) -> Path:
        """Draw the map (its first two axes) with each symbol's name.

        Args:
            path: PNG file (written atomically).
            observations: None, or ``(points [B, dim], labels [B])``: located sequences drawn as dots
                coloured by their true label (the colour of that symbol; grey for other labels).
            title: figure title (default: the distance, the stress and the located share).

        Returns:
            The path written.
        """
        return draw_map(self, path, observations=observations, title=title, dpi=dpi)

    def plot_generated(self, weights, humanoid, path, n_frames: int | None = None, frames: int = 8,
                       title: str | None = None) -> Path:
        """A strip of the expected motion of a synthesized symbol (joint-space symbols), drawn with
        :func:`torchmimesis.plots.render_pattern`."""
        from .plots import render_pattern

        if self.symbols.dim != humanoid.n_joints:
            raise ValueError(f"plot_generated needs joint-space symbols with {humanoid.n_joints} joints, these "
                             f"have dim {self.symbols.dim}")
        theta = self.generate(weights, n_frames)
        c = self.weights_vector(weights)
        if title is None:
            title = "synthesized: " + ", ".join(f"{self.names[k]} {float(c[k]):g}" for k in range(self.n_symbols)
                                                if float(c[k]) != 0.0)
        return render_pattern(theta, humanoid, path, title=title, n_frames=frames)

    # ------------------------------------------------------------------ save / load
    def save(self, path) -> Path:
        """Write one safetensors file atomically (the map; the symbols stay in their own file), in
        the canonical byte layout of :mod:`torchmimesis.symbol_file` (sorted tensors and metadata,
        a SHA-256 of the tensor bytes): the same space always gives the same bytes
        (:func:`torchmimesis.space_file.write`)."""
        t = {k: getattr(self, k) for k in space_file.TENSORS + ("standard_errors",)}
        return space_file.write(path, t, self.names, self.options, self.fingerprint)

    @classmethod
    def load(cls, path, symbols) -> "SymbolSpace":
        """Read a file written by :meth:`save` for ``symbols`` (the ones it was built from).

        Raises:
            ValueError: not a SymbolSpace file, corrupt, or built from other symbols (names or
                parameters differ: the fingerprints do not match); see
                :func:`torchmimesis.space_file.read`.
        """
        stacked, n_states, n_mix = stack_symbols(symbols)
        t, options = space_file.read(path, symbols_fingerprint(stacked, n_states, n_mix), stacked.names,
                                     stacked.means.dtype, stacked.means.device)
        try:
            return cls(stacked, t["distances"], t["coordinates"], t["eigenvalues"], t["b"],
                       t.get("standard_errors"), n_states, n_mix, options)
        except (KeyError, ValueError) as e:
            raise ValueError(f"{path}: corrupt file ({e})") from None


# ----------------------------------------------------------------------------- helpers

def check_weights(weights, names: list) -> Tensor:
    """``[K]`` float64 weights over the symbols ``names`` from a dict ``{name: weight}`` (absent
    names: 0), a ``[K]`` tensor or K numbers, checked: finite and summing to 1 (within 1e-6)."""
    K = len(names)
    if isinstance(weights, dict):
        unknown = [n for n in weights if n not in names]
        if unknown:
            raise ValueError(f"weights names unknown symbols {unknown}; known: {names}")
        vals = [0.0] * K
        for n, v in weights.items():
            vals[names.index(n)] = check_number(v, f"weights[{n!r}]")
        c = torch.tensor(vals, dtype=torch.float64)
    elif isinstance(weights, Tensor):
        check_float_tensor(weights, "weights", ndim=1, shape="[K]", finite=True)
        c = weights.detach().to("cpu", torch.float64)
    elif isinstance(weights, (list, tuple)):
        c = torch.tensor([check_number(v, f"weights[{i}]") for i, v in enumerate(weights)],
                         dtype=torch.float64)
    else:
        raise TypeError(f"weights must be a dict {{name: weight}}, a [K] tensor or a list of K numbers, "
                        f"got {type(weights).__name__}")
    if c.shape != (K,):
        raise ValueError(f"weights must hold K = {K} numbers (one per symbol {names}), got "
                         f"{list(c.shape)}")
    if abs(float(c.sum()) - 1.0) > 1e-6:
        raise ValueError(f"weights must sum to 1, got {float(c.sum()):.6g}")
    return c


def draw_map(space, path, observations=None, title: str | None = None, dpi: int = 100) -> Path:
    """The picture of :meth:`SymbolSpace.plot`."""
    from matplotlib.figure import Figure

    Y = space.coordinates.detach().to("cpu", torch.float64)
    xy = Y[:, :2] if space.dim >= 2 else torch.cat([Y, torch.zeros_like(Y)], 1)
    cmap = _colours(space.n_symbols)
    fig = Figure(figsize=(7.0, 6.0))
    ax = fig.add_subplot(1, 1, 1)
    share = None
    if observations is not None:
        pts, labels = _check_observations(observations, space.dim)
        P = pts.detach().to("cpu", torch.float64)
        P2 = P[:, :2] if space.dim >= 2 else torch.cat([P, torch.zeros_like(P)], 1)
        near = space.nearest(pts.to(space.coordinates)).tolist()
        ok = [lab == space.names[j] for lab, j in zip(labels, near)]
        share = sum(ok) / max(len(ok), 1)
        for i, lab in enumerate(labels):
            col = cmap[space.names.index(lab)] if lab in space.names else "0.6"
            ax.scatter([float(P2[i, 0])], [float(P2[i, 1])], s=14, color=col, alpha=0.7,
                       marker="o" if ok[i] else "x", zorder=2)
    for k, name in enumerate(space.names):
        ax.scatter([float(xy[k, 0])], [float(xy[k, 1])], s=140, color=cmap[k], edgecolors="k",
                   marker="*", zorder=3)
        ax.annotate(name, (float(xy[k, 0]), float(xy[k, 1])), textcoords="offset points", xytext=(6, 6),
                    fontsize=9, zorder=4)
    lam = space.eigenvalues.detach().to("cpu", torch.float64).clamp_min(0.0)
    pct = (100 * lam / lam.sum().clamp_min(1e-300)).tolist()
    ax.set_xlabel(f"axis 1 ({pct[0]:.0f} % of the eigenvalues)")
    ax.set_ylabel(f"axis 2 ({pct[1]:.0f} %)" if space.dim >= 2 else "")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    if title is None:
        unit = "sqrt(nats per frame)"
        title = f"proto-symbol space ({space.distance}, {space.dim} axes, stress {space.stress:.3f}; {unit})"
        if share is not None:
            title += f"\nlocated: {100 * share:.1f} % nearest their own symbol (x: nearest another)"
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    return atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=dpi, format="png"))


def kl_distances(symbols: ProtoSymbols, n_samples: int, n_frames: int, seed: int) -> tuple[Tensor, Tensor]:
    """``(D [K, K], se [K, K])``: the symmetrised Monte Carlo divergence rates of the symbols, all
    K x K pairs from one batched scoring pass of ``n_samples`` sequences of ``n_frames`` frames
    sampled from each symbol (:func:`~torchmimesis.space_math.kl_from_scores`)."""
    cov = symbols.scoring_covars()
    seeds = [sm.symbol_seed(seed, n) for n in symbols.names]
    x = sm.sample_symbols(symbols.startprob, symbols.transmat, symbols.weights, symbols.means, cov,
                          n_samples, n_frames, seeds)
    K, S, T, D = x.shape
    scores = score(x.reshape(K * S, T, D), None, None, symbols.startprob, symbols.transmat, symbols.weights,
                   symbols.means, cov)
    return sm.kl_from_scores(scores.reshape(K, S, K), T)


def _colours(K: int) -> list:
    from matplotlib import colormaps

    cmap = colormaps["tab10" if K <= 10 else "tab20"]
    return [cmap(k % cmap.N) for k in range(K)]


def _check_observations(observations, dim: int):
    if not (isinstance(observations, (tuple, list)) and len(observations) == 2):
        raise TypeError("observations must be (points [B, dim], labels [B])")
    pts, labels = observations
    check_float_tensor(pts, "observations points", ndim=2, shape="[B, dim]", finite=True)
    labels = [str(v) for v in labels]
    if pts.shape[1] != dim or len(labels) != pts.shape[0]:
        raise ValueError(f"observations must be points [B, {dim}] and B labels, got {list(pts.shape)} and "
                         f"{len(labels)} labels")
    return pts, labels

