"""The shared part of the deployment recognizers: input checks that hold eagerly, in
TorchScript and in a ``torch.export`` graph, the symbols' fingerprint, and :class:`_Scoring`
(the Gaussians, weights and visibility evidence of a :class:`MixtureEmissions` with the forward
recursion of a :class:`HMMForward`, whole sequences and one frame at a time). The recognizers
themselves are in :mod:`torchmimesis.recognizers` and :mod:`torchmimesis.camera_recognizers`.
"""
from __future__ import annotations

import json
from typing import Optional, Tuple

import torch
from torch import Tensor, nn

from .export_kernels import HMMForward, MaskedGaussians, MixtureEmissions
from .inference import band_offsets

__all__ = ["symbols_fingerprint"]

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


def _camera_buffers(module: nn.Module, camera, dtype) -> None:
    module.register_buffer("focal", camera.focal.to(dtype).reshape(()).clone())
    module.register_buffer("pixel_size", camera.pixel_size.to(dtype).reshape(2).clone())
    module.register_buffer("center", camera.center.to(dtype).reshape(2).clone())
    module.register_buffer("kappa", camera.kappa.to(dtype).reshape(()).clone())
