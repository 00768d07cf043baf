"""Recognizers whose view is an input: :class:`CameraRecognizer` (``forward(uv, visible,
lengths, T_CD [B, 4, 4]) -> [B, K]``) and :class:`StreamingCameraRecognizer` (one frame per
call). The unscented sigma points of the {D}-space symbols are baked in; each call converts them
for its views (rigid map, distorted projection or ray slopes, weighted moments, the PSD
projection of the unscented covariance, measurement noise, factorization). Re-exported by
:mod:`torchmimesis.recognizers`.
"""
from __future__ import annotations

from typing import Optional, Tuple

import torch
from torch import Tensor

from .export_kernels import (LOG_ZERO, HMMForward, MaskedGaussians, features, fold_mixture, mixture_blocks,
                             partial_embedded, partial_grouped, partial_schur, pixels_to_features, project,
                             quad_weights)
from .inference import band_offsets
from .recognizer_base import State, _camera_buffers, _check_frames, _check_symbols, _dtype, _require, _Scoring, \
    symbols_fingerprint

__all__ = ["CameraRecognizer", "StreamingCameraRecognizer"]


class _CameraScoring(_Scoring):
    """The {D}-space unscented sigma points of every Gaussian baked in; each call converts them for
    the given views (rigid map, distorted projection or ray slopes, weighted moments, the PSD
    projection of the unscented covariance, measurement noise, factorization)."""

    def _init_camera(self, symbols, humanoid, camera, strategy, dtype, options):
        from .conversion_cache import get_cache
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


