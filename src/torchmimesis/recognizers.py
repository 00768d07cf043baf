"""Recognizers for deployment: ``nn.Module``s with tensor-only ``forward``s, exportable with
``torch.export`` (dynamic batch size and sequence length) and TorchScript.

* :class:`JointRecognizer`: the masked forward algorithm over every symbol, ``forward(x [B, T, D],
  mask [B, T, D], lengths [B]) -> scores [B, K]``.
* :class:`ViewRecognizer`: the symbols converted once for a fixed view (as
  :class:`~torchmimesis.mimesis.Mimesis` does), with the view's visibility evidence:
  ``forward(uv [B, T, K_m, 2], visible [B, T, K_m], lengths [B]) -> scores [B, K]``.
* :class:`CameraRecognizer`: the view is an input, ``forward(uv, visible, lengths, T_CD [B, 4, 4])
  -> scores [B, K]``; the unscented sigma points of the {D}-space symbols are baked in and the
  rigid transform, the distorted projection and the moments run inside the graph (defined in
  :mod:`torchmimesis.camera_recognizers` with its streaming form, re-exported here).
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

from typing import Optional, Tuple

import torch
from torch import Tensor

from .camera_recognizers import CameraRecognizer, StreamingCameraRecognizer
from .export_fused import FusedScores, NoFusedScores, fused_applies
from .export_kernels import HMMForward, MaskedGaussians, pixels_to_features
from .inference import band_offsets
from .recognizer_base import State, _camera_buffers, _check_symbols, _dtype, _hmm, _Scoring, symbols_fingerprint

__all__ = ["symbols_fingerprint", "JointRecognizer", "ViewRecognizer", "CameraRecognizer", "StreamingRecognizer",
           "StreamingViewRecognizer", "StreamingCameraRecognizer", "ViewDecoder"]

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

    ``forward(x [B, T, D], mask [B, T, D] bool, lengths [B] long) -> scores [B, K]``. With a
    banded transition matrix (left-to-right models) the scores come from
    :class:`~torchmimesis.export_fused.FusedScores` (the library's fused scorer: no emission
    tensor, the states no model can occupy yet skipped), else from the emissions of every frame
    and the forward recursion.
    """

    def __init__(self, symbols, dtype: Optional[torch.dtype] = None):
        _check_symbols(symbols, "JointRecognizer")
        dt = _dtype(dtype, symbols)
        super().__init__(_joint_gaussians(symbols, dt), torch.log(symbols.weights), _hmm(symbols, dt), None, dt)
        _describe(self, symbols)
        self.fused_scoring = fused_applies(self.emit, self.hmm)
        # the dense case keeps a stand-in of the same signature (TorchScript compiles both branches)
        self.fused = FusedScores(self.emit, self.hmm) if self.fused_scoring else NoFusedScores()

    def forward(self, x: Tensor, mask: Tensor, lengths: Tensor) -> Tensor:
        if self.fused_scoring:
            return self.fused(x, mask, lengths)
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


