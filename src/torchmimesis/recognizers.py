"""Recognizers for deployment: ``nn.Module``s with tensor-only ``forward``s, exportable with
``torch.export`` (dynamic batch size and sequence length) and TorchScript.

* :class:`JointRecognizer`: the masked forward algorithm over every symbol, ``forward(x [B, T, D],
  mask [B, T, D], lengths [B]) -> scores [B, K]``.
* :class:`ViewRecognizer`: the symbols converted once for a fixed view (as
  :class:`~torchmimesis.mimesis.Mimesis` does), with the view's visibility evidence:
  ``forward(uv [B, T, K_m, 2], visible [B, T, K_m], lengths [B]) -> scores [B, K]``.
* :class:`CameraRecognizer`: the view is an input, ``forward(uv, visible, lengths, T_CD [B, 4, 4])
  -> scores [B, K]``; the unscented sigma points of the {D}-space symbols are baked in and the
  rigid transform, the distorted projection and the moments run inside the graph.
* :class:`StreamingRecognizer` (joint space), :class:`StreamingViewRecognizer` and
  :class:`StreamingCameraRecognizer`: one frame per call, ``forward(frame..., state) -> (scores
  [B, K], state)`` with ``state = (alpha_hat [B, K, N], log_norm [B, K] float64, t [B] long)``
  (:meth:`init_state`: zeros); the scores after frame t equal the whole-sequence scores of the
  frames ``0..t``; the forward variables are max-normalized every frame, so a stream of any
  length stays finite.
* :class:`ViewDecoder`: recognition, the Viterbi path of the recognized symbol and the
  generated joint angles (the conditioned generation of :mod:`torchmimesis.decode`) for a fixed
  view: ``forward(uv, visible, lengths) -> (index [B], states [B, T], joints [B, T, J])``.

Inputs are checked by :mod:`torchmimesis.export` before a module is saved; an exported graph
checks its inputs' ranks and fixed sizes itself (the sidecar lists them).
"""
from __future__ import annotations

import json
from typing import Optional, Tuple

import torch
from torch import Tensor, nn

from .export_kernels import (LOG_ZERO, HMMForward, MaskedGaussians, MixtureEmissions, features, fold_mixture,
                             mixture_blocks, partial_schur, partial_embedded, partial_grouped,
                             pixels_to_features, project, quad_weights)
from .inference import band_offsets

__all__ = ["symbols_fingerprint", "JointRecognizer", "ViewRecognizer", "CameraRecognizer", "StreamingRecognizer",
           "StreamingViewRecognizer", "StreamingCameraRecognizer", "ViewDecoder"]

State = Tuple[Tensor, Tensor, Tensor]


def _require(cond: bool, msg: str) -> None:
    """An input check that works eagerly, in TorchScript, and in a ``torch.export`` graph (where
    it becomes a runtime assertion of the graph)."""
    if torch.jit.is_scripting():
        if not cond:
            raise ValueError(msg)
    else:
        _check_traced(cond, msg)


@torch.jit.unused
def _check_traced(cond: bool, msg: str) -> None:
    torch._check(cond, lambda: msg)


def _check_frames(x: Tensor, mask: Tensor, lengths: Tensor, D: int) -> None:
    _require(x.dim() == 3 and x.shape[2] == D, "x must have shape [B, T, D] with D = " + str(D))
    _require(mask.dim() == 3 and mask.shape[0] == x.shape[0] and mask.shape[1] == x.shape[1]
             and mask.shape[2] == D, "mask must have the shape of x [B, T, D]")
    _require(lengths.dim() == 1 and lengths.shape[0] == x.shape[0], "lengths must have shape [B]")


def _hmm(symbols, dtype) -> HMMForward:
    log_pi = torch.log(symbols.startprob.to(dtype))
    log_A = torch.log(symbols.transmat.to(dtype))
    return HMMForward(log_pi, log_A, band_offsets(log_A))


def _check_symbols(symbols, what: str) -> None:
    from .symbols import ProtoSymbols
    if not isinstance(symbols, ProtoSymbols):
        raise TypeError(f"symbols must be a ProtoSymbols, got {type(symbols).__name__}")
    if symbols.means.dtype not in (torch.float32, torch.float64):
        raise TypeError(f"symbols must be float32 or float64, got {symbols.means.dtype}")
    for name in ("means", "covars", "startprob", "transmat", "weights"):
        if not bool(torch.isfinite(getattr(symbols, name)).all()):
            raise ValueError(f"symbols: {name} contains NaN or inf; cannot build the {what}")


def symbols_fingerprint(symbols) -> str:
    """SHA-256 of a symbol set's names, space and parameter tensors (as float64): the sidecar of
    an exported recognizer names the symbols it was built from with it."""
    import hashlib
    h = hashlib.sha256()
    h.update(json.dumps([list(symbols.names), symbols.space]).encode())
    for name in ("startprob", "transmat", "weights", "means", "covars", "noise_covar"):
        t = getattr(symbols, name, None)
        if t is not None:
            h.update(name.encode())
            h.update(t.detach().to("cpu", torch.float64).contiguous().numpy().tobytes())
    return h.hexdigest()


def _dtype(dtype, symbols) -> torch.dtype:
    from .checks import check_float_dtype
    return symbols.means.dtype if dtype is None else check_float_dtype(dtype, "dtype")


class _Scoring(nn.Module):
    """Shared part: the Gaussians (a :class:`MaskedGaussians`), mixture weights, the optional
    visibility model (all three in a :class:`MixtureEmissions`) and the forward recursion."""

    def __init__(self, gauss: MaskedGaussians, log_w: Tensor, hmm: HMMForward,
                 vis: Optional[Tuple[Tensor, Tensor]], dtype: torch.dtype, mixture: bool = True):
        super().__init__()
        self.gauss = gauss
        K, N, M = log_w.shape
        self.K, self.N, self.M = K, N, M
        self.register_buffer("log_w", log_w.to(dtype).clone())
        if mixture:  # the camera forms build their Gaussians per call instead
            self.emit = MixtureEmissions(gauss, log_w, vis, dtype)
        self.hmm = hmm

    def components(self, x: Tensor, mask: Tensor) -> Tensor:
        """``x, mask [R, D] -> [R, K, N, M]`` component log-densities (visibility included)."""
        comp = self.gauss(x, mask)
        e = self.emit
        if e.has_visibility:
            comp = comp + mask[:, 0::2].to(e.vis_w.dtype) @ e.vis_w + e.vis_c
        return comp.reshape(x.shape[0], self.K, self.N, self.M)

    def log_emissions(self, x: Tensor, mask: Tensor) -> Tensor:
        """``x, mask [R, D] -> [R, K, N]`` state log-emissions (weights and visibility included)."""
        return self.emit(x, mask).view(x.shape[0], self.K, self.N)

    def emissions(self, x: Tensor, mask: Tensor, lengths: Tensor) -> Tuple[Tensor, Tensor]:
        """``x, mask [B, T, D]`` -> ``(comp [B, T, K, N, M], log_b [B, T, K, N])``, 0 on padding."""
        _check_frames(x, mask, lengths, self.gauss.D)
        B, T, D = x.shape
        comp = self.components(x.reshape(B * T, D), mask.reshape(B * T, D)).reshape(B, T, self.K, self.N, self.M)
        pad = torch.arange(T, device=x.device).unsqueeze(0) >= lengths.unsqueeze(1)
        comp = comp.masked_fill(pad[:, :, None, None, None], 0.0)
        log_b = torch.logsumexp(comp + self.log_w, dim=-1)
        return comp, log_b

    def scores(self, x: Tensor, mask: Tensor, lengths: Tensor) -> Tensor:
        """``x, mask [B, T, D]``, ``lengths [B]`` -> ``[B, K]``: the frames scored time-major
        (``[T B, K N]`` rows, one frame of every sequence after another), so the recursion reads
        each frame's emissions as one contiguous block; padding frames are scored as zeros
        (never read)."""
        _check_frames(x, mask, lengths, self.gauss.D)
        B, T, D = x.shape
        pad = (torch.arange(T, device=x.device).unsqueeze(1) >= lengths.unsqueeze(0)).unsqueeze(-1)  # [T, B, 1]
        m = mask.transpose(0, 1)
        xt = torch.where(m & ~pad, x.transpose(0, 1), torch.zeros((), dtype=x.dtype, device=x.device))
        mt = m | pad
        if torch.jit.is_scripting():
            return self.hmm.forward_tb(self.emit(xt, mt).view(T, B, self.K, self.N), lengths)
        if torch.compiler.is_compiling():
            return self.emit.scan_scores(self.hmm, xt, mt, lengths)
        return self.hmm.forward_tb(self.emit(xt, mt).view(T, B, self.K, self.N), lengths)

    def zero_state(self, B: int) -> State:
        """The state before the first frame: ``(alpha_hat [B, K, N], log_norm [B, K] float64,
        t [B] long)``, all zeros."""
        d = self.log_w.device
        return (torch.zeros(B, self.K, self.N, dtype=self.log_w.dtype, device=d),
                torch.zeros(B, self.K, dtype=torch.float64, device=d),
                torch.zeros(B, dtype=torch.long, device=d))

    def stream(self, x_t: Tensor, mask_t: Tensor, state: State) -> Tuple[Tensor, State]:
        a, c, t = state
        _require(x_t.dim() == 2 and x_t.shape[1] == self.gauss.D, "x_t must have shape [B, D] with D = "
                 + str(self.gauss.D))
        _require(mask_t.dim() == 2 and mask_t.shape[0] == x_t.shape[0] and mask_t.shape[1] == x_t.shape[1],
                 "mask_t must have the shape of x_t [B, D]")
        _require(a.shape[0] == x_t.shape[0] and c.shape[0] == x_t.shape[0] and t.shape[0] == x_t.shape[0],
                 "state must be (alpha_hat [B, K, N], log_norm [B, K], t [B]) for the frame's B")
        return self.advance(self.log_emissions(x_t, mask_t), state)

    def advance(self, lb: Tensor, state: State) -> Tuple[Tensor, State]:
        """One frame's state log-emissions ``lb [B, K, N]`` into the carried state."""
        a, c, t = state
        h = self.hmm
        first = (t == 0).view(-1, 1, 1)
        a2 = (h.stream_step(a, first) + lb).clamp(min=h.lo)
        m = a2.amax(-1, keepdim=True)
        a2 = a2 - m
        m = m.squeeze(-1).to(torch.float64)
        c2 = torch.where(first.squeeze(-1), m, c + m)
        return h.finish(a2, c2).to(self.log_w.dtype), (a2, c2, t + 1)


def _joint_gaussians(symbols, dtype) -> MaskedGaussians:
    from .gaussian import cholesky_safe
    D = symbols.dim
    S = symbols.scoring_covars().to(torch.float64).reshape(-1, D, D)
    L = cholesky_safe(S)
    P = torch.cholesky_inverse(L)
    logdet = 2.0 * torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1)
    return MaskedGaussians(symbols.means.to(torch.float64).reshape(-1, D), P, logdet, dtype=dtype)


def _describe(module, symbols) -> None:
    """What a joint-space recognizer records of its symbols (written to the sidecar)."""
    module.names = list(symbols.names)
    module.space = symbols.space
    module.fingerprint = symbols_fingerprint(symbols)


class JointRecognizer(_Scoring):
    """The masked forward algorithm over all symbols of a set, in its own space.

    Args:
        symbols: :class:`~torchmimesis.symbols.ProtoSymbols` (any space; the scores equal
            ``symbols.log_likelihood(x, mask, lengths)``).
        dtype: of the scores and inputs (default: the symbols').

    ``forward(x [B, T, D], mask [B, T, D] bool, lengths [B] long) -> scores [B, K]``.
    """

    def __init__(self, symbols, dtype: Optional[torch.dtype] = None):
        _check_symbols(symbols, "JointRecognizer")
        dt = _dtype(dtype, symbols)
        super().__init__(_joint_gaussians(symbols, dt), torch.log(symbols.weights), _hmm(symbols, dt), None, dt)
        _describe(self, symbols)

    def forward(self, x: Tensor, mask: Tensor, lengths: Tensor) -> Tensor:
        return self.scores(x, mask, lengths)


class StreamingRecognizer(_Scoring):
    """:class:`JointRecognizer` one frame at a time: ``forward(x_t [B, D], mask_t [B, D], state)
    -> (scores [B, K], state)``; ``init_state(B)`` gives the starting state (zeros)."""

    def __init__(self, symbols, dtype: Optional[torch.dtype] = None):
        _check_symbols(symbols, "StreamingRecognizer")
        dt = _dtype(dtype, symbols)
        super().__init__(_joint_gaussians(symbols, dt), torch.log(symbols.weights), _hmm(symbols, dt), None, dt)
        _describe(self, symbols)

    @torch.jit.export
    def init_state(self, B: int) -> State:
        return self.zero_state(B)

    def forward(self, x_t: Tensor, mask_t: Tensor, state: State) -> Tuple[Tensor, State]:
        return self.stream(x_t, mask_t, state)


# ----------------------------------------------------------------------------- fixed view
def _camera_buffers(module: nn.Module, camera, dtype) -> None:
    module.register_buffer("focal", camera.focal.to(dtype).reshape(()).clone())
    module.register_buffer("pixel_size", camera.pixel_size.to(dtype).reshape(2).clone())
    module.register_buffer("center", camera.center.to(dtype).reshape(2).clone())
    module.register_buffer("kappa", camera.kappa.to(dtype).reshape(()).clone())


def view_model_for(symbols, humanoid, camera, T_CD: Tensor, strategy: str, **options):
    """The library's view model of ``T_CD [4, 4]`` (as :meth:`Mimesis.view` builds it) and the
    :class:`~torchmimesis.mimesis.Mimesis` that made it; ``options`` are ``MimesisConfig`` fields."""
    from .mimesis import Mimesis
    mim = Mimesis(symbols, humanoid, camera, **options)
    T = torch.as_tensor(T_CD, dtype=mim.dtype, device=mim.device)
    view, key, _ = mim.view(T, strategy)
    return view, mim, mim.views.key_matrix(key)


class _ViewScoring(_Scoring):
    def _init_view(self, symbols, humanoid, camera, T_CD, strategy, dtype, options):
        from .view import check_strategy
        check_strategy(strategy)
        _check_symbols(symbols, type(self).__name__)
        view, mim, T_view = view_model_for(symbols, humanoid, camera, T_CD, strategy, **options)
        dt = _dtype(dtype, symbols)
        sc = view.scorer
        gauss = MaskedGaussians(sc.mu, sc.P, sc.logdet, sc.circular, sc.ref, dtype=dt)
        vis = (view.log_seen, view.log_hidden) if view.has_visibility else None
        hmm = HMMForward(mim.log_pi.to(dt), mim.log_A.to(dt), band_offsets(mim.log_A.to(dt)))
        _Scoring.__init__(self, gauss, view.log_weights, hmm, vis, dt)
        _camera_buffers(self, camera, dt)
        self.strategy = strategy
        self.n_markers = humanoid.n_markers
        self.names = list(mim.names)
        self.marker_names = list(humanoid.marker_names)
        self.register_buffer("T_CD", T_view.to(dt).clone())  # the view the symbols were converted for
        self.fingerprint = symbols_fingerprint(symbols)
        self.space = view.space
        return view, mim

    def features(self, uv: Tensor, visible: Tensor) -> Tuple[Tensor, Tensor]:
        return pixels_to_features(uv, visible, self.strategy, self.focal, self.pixel_size, self.center, self.kappa)


class ViewRecognizer(_ViewScoring):
    """The symbols converted for one fixed view, scoring 2D marker observations.

    Args:
        symbols: joint-space (or {D} "cartesian") ProtoSymbols, as for :class:`Mimesis`.
        humanoid, camera: the demonstrator model and the camera.
        T_CD: ``[4, 4]`` the view (rounded to the view cache's resolution, as Mimesis does).
        strategy: "I", "II" or "ray".
        dtype: of the scores (default: the symbols').
        options: :class:`~torchmimesis.mimesis.MimesisConfig` fields (``noise_px``,
            ``conversion``, ``visibility_evidence``, ...).

    ``forward(uv [B, T, K_m, 2], visible [B, T, K_m] bool, lengths [B]) -> scores [B, K]``,
    equal to the forward pass of :meth:`Mimesis.imitate_batch` for that view.
    """

    def __init__(self, symbols, humanoid, camera, T_CD, strategy: str = "I",
                 dtype: Optional[torch.dtype] = None, **options):
        self._init_view(symbols, humanoid, camera, T_CD, strategy, dtype, options)

    def forward(self, uv: Tensor, visible: Tensor, lengths: Tensor) -> Tensor:
        x, m = self.features(uv, visible)
        return self.scores(x, m, lengths)


class StreamingViewRecognizer(_ViewScoring):
    """:class:`ViewRecognizer` one frame at a time: ``forward(uv_t [B, K_m, 2], visible_t [B, K_m],
    state) -> (scores [B, K], state)``."""

    def __init__(self, symbols, humanoid, camera, T_CD, strategy: str = "I",
                 dtype: Optional[torch.dtype] = None, **options):
        self._init_view(symbols, humanoid, camera, T_CD, strategy, dtype, options)

    @torch.jit.export
    def init_state(self, B: int) -> State:
        return self.zero_state(B)

    def forward(self, uv_t: Tensor, visible_t: Tensor, state: State) -> Tuple[Tensor, State]:
        x, m = self.features(uv_t, visible_t)
        return self.stream(x, m, state)


# ----------------------------------------------------------------------------- view as an input
class _CameraScoring(_Scoring):
    """The {D}-space unscented sigma points of every Gaussian baked in; each call converts them for
    the given views (rigid map, distorted projection or ray slopes, weighted moments, the PSD
    projection of the unscented covariance, measurement noise, factorization)."""

    def _init_camera(self, symbols, humanoid, camera, strategy, dtype, options):
        from .convert import get_cache
        from .mimesis import Mimesis
        from .view import noise_for_strategy
        if strategy not in ("I", "ray"):
            raise ValueError(f"strategy must be 'I' or 'ray' for a camera recognizer (Strategy II's "
                             f"longitude windows depend on the view), got {strategy!r}")
        _check_symbols(symbols, type(self).__name__)
        for bad in ("conversion", "visibility_evidence"):
            if bad in options:
                raise ValueError(f"{bad} is fixed for a camera recognizer (unscented conversion, no "
                                 f"visibility evidence)")
        mim = Mimesis(symbols, humanoid, camera, conversion="unscented", visibility_evidence=False, **options)
        cache = get_cache(mim.cartesian)
        if cache is None or cache.method != "unscented":
            raise ValueError("symbols: a camera recognizer needs joint-space symbols (it converts them "
                             "with the unscented transform and keeps the sigma points)")
        dt = _dtype(dtype, symbols)
        K, N, M = mim.cartesian.weights.shape
        G, S, Dx = cache.x_D.shape
        n = Dx // 3
        Dv = 2 * n
        hmm = HMMForward(mim.log_pi.to(dt), mim.log_A.to(dt), band_offsets(mim.log_A.to(dt)))
        placeholder = MaskedGaussians(torch.zeros(1, Dv, dtype=torch.float64), torch.eye(Dv, dtype=torch.float64)[None],
                                      torch.zeros(1, dtype=torch.float64), dtype=dt)
        _Scoring.__init__(self, placeholder, torch.log(mim.cartesian.weights), hmm, None, dt, mixture=False)
        f64 = dict(dtype=torch.float64, device=cache.x_D.device)
        self.register_buffer("x_D", cache.x_D.to(**f64).reshape(G, S, n, 3).clone())  # [G, S, n, 3]
        wm = cache.wm.to(**f64).clone()
        wc = cache.wc.to(**f64).clone()
        self.register_buffer("wm", wm)
        self.register_buffer("wc", wc)
        self.psd = bool(float(wc[0]) < 0)
        std = noise_for_strategy(strategy, mim.config.scoring_noise_px, camera)
        self.noise_var = float(std) ** 2
        _camera_buffers(self, camera, torch.float64)
        self.strategy = strategy
        self.n_markers = n
        self.names = list(mim.names)
        self.marker_names = list(humanoid.marker_names)
        self.eps = float(torch.finfo(torch.float64).eps)
        self.cut = 80.0 if dt == torch.float32 else 700.0
        self.register_buffer("log_w64", torch.log(mim.cartesian.weights.to(torch.float64)).clamp(min=LOG_ZERO))
        iu = torch.triu_indices(Dv, Dv)
        self.register_buffer("iu0", iu[0].clone())
        self.register_buffer("iu1", iu[1].clone())
        self.fingerprint = symbols_fingerprint(symbols)
        self.space = "image" if strategy == "I" else "ray"
        return mim

    @torch.jit.unused
    def check_views(self, T_CD: Tensor) -> None:
        """Raise ValueError when a view ``T_CD [B, 4, 4]`` puts a sigma point's marker on or behind
        the camera plane (the graph itself would give NaN scores there)."""
        T = T_CD.to(torch.float64)
        z = torch.einsum("bj,gsnj->bgsn", T[:, 2, :3], self.x_D) + T[:, 2, 3][:, None, None, None]
        if not bool((z > 0).all()):
            raise ValueError(f"T_CD: {int((z <= 0).sum())} marker position(s) of the symbols' sigma points lie "
                             f"on or behind the camera plane (z <= 0); the view must put the demonstrator in "
                             f"front of the camera")

    def view_gaussians(self, T_CD: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
        """``T_CD [B, 4, 4]`` -> ``(mu [B, G, D], P [B, G, D, D], logdet [B, G])`` in the strategy's
        space (float64), noise included."""
        T = T_CD.to(torch.float64)
        R, t = T[:, :3, :3], T[:, :3, 3]
        xc = torch.einsum("bij,gsnj->bgsni", R, self.x_D) + t[:, None, None, None, :]  # [B, G, S, n, 3]
        if self.strategy == "I":
            y = project(xc, self.focal, self.pixel_size, self.center, self.kappa)
        else:
            y = xc[..., :2] / xc[..., 2:3]
        y = y.flatten(-2)  # [B, G, S, D]
        y0 = y[:, :, :1]
        ys = y - y0
        mus = torch.einsum("s,bgsd->bgd", self.wm, ys)
        mu = y0[:, :, 0] + mus
        yc = ys - mus.unsqueeze(2)
        Sig = (yc * self.wc[:, None]).transpose(-1, -2) @ yc
        Sig = 0.5 * (Sig + Sig.transpose(-1, -2))
        if self.psd:  # a negative central weight can make the covariance indefinite
            w, V = torch.linalg.eigh(Sig)
            tol = 1e3 * self.eps * w.abs().amax(-1)
            bad = w.amin(-1) < -tol
            rec = (V * w.clamp_min(0).unsqueeze(-2)) @ V.transpose(-1, -2)
            rec = 0.5 * (rec + rec.transpose(-1, -2))
            Sig = torch.where(bad[..., None, None], rec, Sig)
        D = Sig.shape[-1]
        Sig = Sig + self.noise_var * torch.eye(D, dtype=Sig.dtype, device=Sig.device)
        L = torch.linalg.cholesky(0.5 * (Sig + Sig.transpose(-1, -2)))
        P = torch.cholesky_inverse(L)
        P = 0.5 * (P + P.transpose(-1, -2))
        logdet = 2.0 * torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1)
        return mu, P, logdet

    def _partial_per_view(self, xp: Tensor, mp: Tensor, b_of: Tensor, mu: Tensor, P: Tensor,
                          logdet: Tensor) -> Tensor:
        """Partly observed rows, grouped by sequence (its view) and then by mask."""
        out = torch.zeros(xp.shape[0], mu.shape[1], dtype=torch.float64, device=xp.device)
        for b in range(mu.shape[0]):
            sel = (b_of == b).nonzero().squeeze(1)
            if sel.numel() > 0:
                out[sel] = partial_grouped(xp[sel], mp[sel], mu[b:b + 1], P[b:b + 1], logdet[b:b + 1], None,
                                           self.gauss.log2pi)
        return out

    def view_components(self, x: Tensor, m: Tensor, T_CD: Tensor) -> Tensor:
        """``x, m [B, T, D]`` under the views ``T_CD [B, 4, 4]`` -> ``[B, T, K, N, M]``."""
        B, T, D = x.shape
        mu, P, logdet = self.view_gaussians(T_CD)
        g = self.gauss
        Wq, centre = quad_weights(mu, P, logdet, g.iu0, g.iu1, g.log2pi)
        dt = self.log_w.dtype
        xz = torch.where(m, x, torch.zeros_like(x))
        out = torch.bmm(features(xz.to(dt) - centre.to(dt).unsqueeze(1), g.iu0, g.iu1), Wq.to(dt))  # [B, T, G]
        out = out.flatten(0, 1)
        mf = m.flatten(0, 1)
        rows = (~mf).any(-1).nonzero().squeeze(1)
        b_of = torch.div(rows, T, rounding_mode="floor")
        mp = mf.index_select(0, rows)
        xp = torch.where(mp, x.flatten(0, 1).index_select(0, rows), torch.zeros_like(mp, dtype=x.dtype)).to(torch.float64)
        if torch.jit.is_scripting():
            part = self._partial_per_view(xp, mp, b_of, mu, P, logdet)
        elif torch.compiler.is_compiling():  # no loops in a torch.export graph: per-row factors
            part = partial_embedded(xp, mp, mu.index_select(0, b_of), P.index_select(0, b_of),
                                    logdet.index_select(0, b_of), None, g.log2pi, True)
        else:
            part = self._partial_per_view(xp, mp, b_of, mu, P, logdet)
        out = out.index_put((rows,), part.to(out.dtype))
        return out.reshape(B, T, self.K, self.N, self.M)

    def scores_by_view(self, x: Tensor, m: Tensor, lengths: Tensor, T_CD: Tensor) -> Tensor:
        """Eagerly and in TorchScript: ``x, m [B, T, D]``, ``lengths [B]``, ``T_CD [B, 4, 4]`` ->
        ``[B, K]``, the symbols converted once per distinct view, then each view's sequences
        scored as a :class:`ViewRecognizer` scores them (frames time-major in cache-sized
        blocks of one product, the weights folded in; partly observed frames by mask group,
        :func:`partial_schur`)."""
        B, T, D = x.shape
        K, N, M = self.K, self.N, self.M
        dt = self.log_w.dtype
        g = self.gauss
        uniq, inv = torch.unique(T_CD.reshape(B, 16).to(torch.float64), dim=0, return_inverse=True)
        mu, P, logdet = self.view_gaussians(uniq.view(-1, 4, 4))
        pad = (torch.arange(T, device=x.device).unsqueeze(1) >= lengths.unsqueeze(0)).unsqueeze(-1)  # [T, B, 1]
        mt = m.transpose(0, 1)
        xt = torch.where(mt & ~pad, x.transpose(0, 1), torch.zeros((), dtype=x.dtype, device=x.device))
        mt = mt | pad
        lb = torch.zeros(T, B, K * N, dtype=dt, device=x.device)
        for u in range(uniq.shape[0]):
            seqs = (inv == u).nonzero().squeeze(1)
            xu = xt.index_select(1, seqs).reshape(-1, D)
            mu_ = mt.index_select(1, seqs).reshape(-1, D)
            Wq, centre = quad_weights(mu[u], P[u], logdet[u], self.iu0, self.iu1, g.log2pi)
            W = fold_mixture(Wq, self.log_w64).to(dt)
            out = mixture_blocks(xu.to(dt) - centre.to(dt), None, W, self.iu0, self.iu1, M, self.cut)
            rows = (~mu_).any(-1).nonzero().squeeze(1)
            mp = mu_.index_select(0, rows)
            xp = torch.where(mp, xu.index_select(0, rows), torch.zeros((), dtype=xu.dtype, device=x.device))
            part = partial_schur(xp.to(torch.float64), mp, mu[u], P[u], logdet[u], self.log_w64, None, None,
                                 g.log2pi, dt, self.cut)
            lb.index_copy_(1, seqs, out.index_put((rows,), part).view(T, -1, K * N))
        return self.hmm.forward_tb(lb.view(T, B, K, N), lengths)

    def features(self, uv: Tensor, visible: Tensor) -> Tuple[Tensor, Tensor]:
        return pixels_to_features(uv, visible, self.strategy, self.focal, self.pixel_size, self.center, self.kappa)


class CameraRecognizer(_CameraScoring):
    """One file for every view: the symbols' {D}-space sigma points are converted inside the graph.

    Args:
        symbols: joint-space ProtoSymbols (converted to {D} once, unscented, sigma points kept).
        humanoid, camera: the demonstrator model and the camera.
        strategy: "I" (pixels) or "ray".
        dtype: of the scores (the conversion runs in float64).
        options: :class:`~torchmimesis.mimesis.MimesisConfig` fields (``noise_px``, ...); the
            conversion is unscented and there is no visibility evidence.

    ``forward(uv [B, T, K_m, 2], visible [B, T, K_m], lengths [B], T_CD [B, 4, 4]) -> [B, K]``,
    equal to :class:`ViewRecognizer` with ``conversion="unscented", visibility_evidence=False``
    at each sequence's view.
    """

    def __init__(self, symbols, humanoid, camera, strategy: str = "I", dtype: Optional[torch.dtype] = None,
                 **options):
        self._init_camera(symbols, humanoid, camera, strategy, dtype, options)

    def forward(self, uv: Tensor, visible: Tensor, lengths: Tensor, T_CD: Tensor) -> Tensor:
        x, m = self.features(uv, visible)
        _check_frames(x, m, lengths, 2 * self.n_markers)
        _require(T_CD.dim() == 3 and T_CD.shape[0] == x.shape[0] and T_CD.shape[1] == 4 and T_CD.shape[2] == 4,
                 "T_CD must have shape [B, 4, 4]")
        if torch.jit.is_scripting():
            return self.scores_by_view(x, m, lengths, T_CD)
        if torch.compiler.is_compiling():
            comp = self.view_components(x, m, T_CD)
            pad = torch.arange(x.shape[1], device=x.device).unsqueeze(0) >= lengths.unsqueeze(1)
            comp = comp.masked_fill(pad[:, :, None, None, None], 0.0)
            log_b = torch.logsumexp(comp + self.log_w, dim=-1)
            return self.hmm(log_b, lengths)
        return self.scores_by_view(x, m, lengths, T_CD)


class StreamingCameraRecognizer(_CameraScoring):
    """:class:`CameraRecognizer` one frame at a time: ``forward(uv_t [B, K_m, 2], visible_t [B, K_m],
    T_CD [B, 4, 4], state) -> (scores [B, K], state)`` (the view is converted every call)."""

    def __init__(self, symbols, humanoid, camera, strategy: str = "I", dtype: Optional[torch.dtype] = None,
                 **options):
        self._init_camera(symbols, humanoid, camera, strategy, dtype, options)

    @torch.jit.export
    def init_state(self, B: int) -> State:
        return self.zero_state(B)

    def forward(self, uv_t: Tensor, visible_t: Tensor, T_CD: Tensor, state: State) -> Tuple[Tensor, State]:
        x, m = self.features(uv_t, visible_t)
        _require(T_CD.dim() == 3 and T_CD.shape[0] == x.shape[0], "T_CD must have shape [B, 4, 4]")
        comp = self.view_components(x.unsqueeze(1), m.unsqueeze(1), T_CD)[:, 0]
        return self.advance(torch.logsumexp(comp + self.log_w, dim=-1), state)


# ----------------------------------------------------------------------------- decoder
class ViewDecoder(_ViewScoring):
    """Recognition, the Viterbi path and the generated joint angles for one fixed view: the
    decoder of :class:`~torchmimesis.mimesis.Mimesis` (:mod:`torchmimesis.decode`) as one graph.

    Args: as :class:`ViewRecognizer`.

    ``forward(uv [B, T, K_m, 2], visible [B, T, K_m], lengths [B]) -> (index [B], states [B, T],
    joints [B, T, J])``: the recognized symbol, its Viterbi state path (-1 on padding) and the
    joint angles conditioned on the observed markers (responsibility-weighted per mixture
    component, unsmoothed; NaN-free, the path state's values on padding are not defined).
    """

    def __init__(self, symbols, humanoid, camera, T_CD, strategy: str = "I",
                 dtype: Optional[torch.dtype] = None, **options):
        view, mim = self._init_view(symbols, humanoid, camera, T_CD, strategy, dtype, options)
        dt = self.log_w.dtype
        self.register_buffer("means", view.means.to(dt).clone())  # [K, N, M, D]
        self.register_buffer("covars", view.covars.to(dt).clone())  # [K, N, M, D, D]
        self.register_buffer("cross", view.cross.to(dt).clone())  # [K, N, M, J, D]
        self.register_buffer("joint_means", view.joint_means.to(dt).clone())  # [K, N, M, J]
        circ = view.circular
        self.decode_circular = circ is not None
        self.register_buffer("circ", circ.clone() if circ is not None else torch.zeros(view.means.shape[-1], dtype=torch.bool))

    def _viterbi(self, lb: Tensor, index: Tensor, lengths: Tensor) -> Tensor:
        """``lb [B, T, N]`` (the recognized symbol's log emissions) -> states ``[B, T]``."""
        B, T, N = lb.shape
        log_pi = self.hmm.log_pi.index_select(0, index)  # [B, N]
        log_A = self.hmm.log_A.index_select(0, index)  # [B, N, N]
        last = lengths - 1
        delta = log_pi + lb[:, 0]
        final = torch.where((last == 0).unsqueeze(1), delta, torch.zeros_like(delta))
        psis = []
        for t in range(1, T):
            best, arg = (delta.unsqueeze(-1) + log_A).max(dim=1)
            psis.append(arg)
            delta = best + lb[:, t]
            final = torch.where((last == t).unsqueeze(1), delta, final)
        state = final.argmax(-1)
        path = [state]
        for t in range(T - 2, -1, -1):
            prev = psis[t].gather(1, state.unsqueeze(1)).squeeze(1)
            state = torch.where(t < last, prev, state)
            path.append(state)
        path.reverse()
        states = torch.stack(path, 1)
        valid = torch.arange(T, device=lb.device).unsqueeze(0) < lengths.unsqueeze(1)
        return torch.where(valid, states, torch.full_like(states, -1))

    @torch.jit.unused
    def _viterbi_scan(self, lb: Tensor, index: Tensor, lengths: Tensor) -> Tensor:
        from torch._higher_order_ops.scan import scan

        B, T, N = lb.shape
        log_pi = self.hmm.log_pi.index_select(0, index)
        log_A = self.hmm.log_A.index_select(0, index)
        last = (lengths - 1).unsqueeze(1)
        delta0 = (log_pi + lb[:, 0]).contiguous()
        final0 = torch.where(last == 0, delta0, torch.zeros_like(delta0))
        pad = torch.zeros_like(lb[:, :1])
        xs = torch.cat([lb, pad, pad], 1)[:, 1:].transpose(0, 1).contiguous()  # [T + 1, B, N]
        ts = torch.arange(1, xs.shape[0] + 1, device=lb.device)

        def fwd(carry, inp):
            delta, final = carry
            lb_t, t = inp
            best, arg = (delta.unsqueeze(-1) + log_A).max(dim=1)
            delta = (best + lb_t).contiguous()
            final = torch.where(last == t, delta, final).contiguous()
            return (delta, final), arg.contiguous()

        (_, final), psis = scan(fwd, (delta0, final0), (xs, ts))  # psis [T + 1, B, N]: psis[t - 1] for step t
        state0 = final.argmax(-1)
        back_ts = torch.arange(0, xs.shape[0], device=lb.device)  # t = 0 .. T

        def bwd(state, inp):
            psi, t = inp  # psi maps the state at t + 1 to its predecessor at t
            prev = psi.gather(1, state.unsqueeze(1)).squeeze(1)
            new = torch.where(t < last.squeeze(1), prev, state)
            return new.contiguous(), new.clone()

        _, states = scan(bwd, state0.contiguous(), (psis, back_ts), reverse=True)  # [T + 1, B]: state at t
        states = states[:T].transpose(0, 1)
        valid = torch.arange(T, device=lb.device).unsqueeze(0) < lengths.unsqueeze(1)
        return torch.where(valid, states, torch.full_like(states, -1))

    def forward(self, uv: Tensor, visible: Tensor, lengths: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
        x, m = self.features(uv, visible)
        comp, log_b = self.emissions(x, m, lengths)
        index = self.hmm(log_b, lengths).argmax(-1)
        B, T = x.shape[0], x.shape[1]
        lb = log_b.gather(2, index.view(B, 1, 1, 1).expand(B, T, 1, self.N)).squeeze(2)  # [B, T, N]
        if torch.jit.is_scripting():
            states = self._viterbi(lb, index, lengths)
        else:
            states = self._viterbi_scan(lb, index, lengths) if torch.compiler.is_compiling() \
                else self._viterbi(lb, index, lengths)
        s = states.clamp_min(0)
        kk = index.view(B, 1).expand(B, T)
        mx = self.means[kk, s]  # [B, T, M, D]
        Sx = self.covars[kk, s]  # [B, T, M, D, D]
        cc = self.cross[kk, s]  # [B, T, M, J, D]
        jm = self.joint_means[kk, s]  # [B, T, M, J]
        xb = x.to(mx.dtype).unsqueeze(2).expand(mx.shape)
        if self.decode_circular:  # longitudes on the branch nearest each component's mean
            d = xb - mx
            xb = torch.where(self.circ, mx + (torch.remainder(d + 3.141592653589793, 6.283185307179586)
                                              - 3.141592653589793), xb)
        mb = m.unsqueeze(2).expand(mx.shape)
        mf = mb.to(mx.dtype)
        r = torch.where(mb, xb - mx, torch.zeros_like(xb))
        S = Sx * mf.unsqueeze(-1) * mf.unsqueeze(-2) + torch.diag_embed(1.0 - mf)
        y = torch.cholesky_solve(r.unsqueeze(-1), torch.linalg.cholesky(S)).squeeze(-1)
        cond = jm + ((cc * mf.unsqueeze(-2)) * y.unsqueeze(-2)).sum(-1)  # [B, T, M, J]
        bi = torch.arange(B, device=x.device).view(B, 1).expand(B, T)
        ti = torch.arange(T, device=x.device).view(1, T).expand(B, T)
        comp_path = comp[bi, ti, kk, s]  # [B, T, M]
        resp = torch.softmax(comp_path + self.log_w[kk, s], dim=-1)
        joints = (resp.unsqueeze(-1) * cond).sum(-2)
        return index, states, joints
