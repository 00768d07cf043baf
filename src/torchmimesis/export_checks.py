"""Argument checks of the public kernels of :mod:`torchmimesis.export_kernels`, eager only.

Each kernel calls its check first when it runs eagerly (neither scripted nor traced by
``torch.export``, whose graphs check their own inputs): ranks, sizes and dtypes, and NaN or inf
where a value is never allowed, each a TypeError or ValueError naming the kernel and the
argument. The checks read shapes and, for NaN, make one pass over the tensor (cheap beside the
kernel's own work). TorchScript never compiles them (``torch.jit.unused``).
"""
from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor

from .checks import check_float_tensor, check_int, check_number

__all__ = ["kernel_check"]


def _float(fn: str, x, name: str, shape: str, ndim: Optional[int] = None, min_ndim: int = 0,
           finite: bool = True) -> Tensor:
    check_float_tensor(x, f"{fn}: {name}", shape=shape)
    if (ndim is not None and x.dim() != ndim) or x.dim() < min_ndim:
        raise ValueError(f"{fn}: {name} must have shape {shape}, got {list(x.shape)}")
    if finite and x.numel() and not bool(torch.isfinite(x).all()):
        raise ValueError(f"{fn}: {name} contains NaN or inf")
    return x


def _bool(fn: str, x, name: str, shape: tuple, what: str) -> Tensor:
    if not isinstance(x, Tensor) or x.dtype != torch.bool:
        raise TypeError(f"{fn}: {name} must be a bool tensor, got "
                        f"{getattr(x, 'dtype', type(x).__name__)}")
    if tuple(x.shape) != tuple(shape):
        raise ValueError(f"{fn}: {name} must have shape {what} {list(shape)}, got {list(x.shape)}")
    return x


def _triu(fn: str, iu0, iu1, D: int) -> None:
    for nm, t in (("iu0", iu0), ("iu1", iu1)):
        if not isinstance(t, Tensor) or t.dtype != torch.long or t.dim() != 1:
            raise TypeError(f"{fn}: {nm} must be a 1-D int64 tensor (torch.triu_indices(D, D)[i]), got "
                            f"{getattr(t, 'dtype', type(t).__name__)}")
    if iu0.shape != iu1.shape or iu0.numel() != D * (D + 1) // 2:
        raise ValueError(f"{fn}: iu0, iu1 must be the {D * (D + 1) // 2} upper-triangle indices of D = {D}, got "
                         f"{iu0.numel()} and {iu1.numel()}")
    if iu0.numel() and (int(iu0.max()) >= D or int(iu1.max()) >= D or int(torch.minimum(iu0, iu1).min()) < 0):
        raise ValueError(f"{fn}: iu0, iu1 must lie in [0, {D})")


def _gaussians(fn: str, mu, P, logdet, lead: int) -> None:
    """``mu [*, G, D]``, ``P [*, G, D, D]``, ``logdet [*, G]`` with ``lead`` leading dims (-1: any)."""
    pre = "..., " if lead < 0 else "".join(f"{c}, " for c in "BR"[:lead])
    _float(fn, mu, "mu", f"[{pre}G, D]", ndim=None if lead < 0 else lead + 2, min_ndim=2)
    G, D = mu.shape[-2], mu.shape[-1]
    _float(fn, P, "P", f"[{pre}G, D, D]", ndim=mu.dim() + 1)
    if tuple(P.shape[-3:]) != (G, D, D):
        raise ValueError(f"{fn}: P must have shape [{pre}G, D, D] with G = {G}, D = {D}, got {list(P.shape)}")
    _float(fn, logdet, "logdet", f"[{pre}G]", ndim=mu.dim() - 1)
    if logdet.shape[-1] != G:
        raise ValueError(f"{fn}: logdet must have shape [{pre}G] with G = {G}, got {list(logdet.shape)}")


def _rows(fn: str, x, m, D: Optional[int] = None, finite: bool = True) -> None:
    _float(fn, x, "x", "[R, D]", ndim=2, finite=finite)
    if D is not None and x.shape[1] != D:
        raise ValueError(f"{fn}: x must have shape [R, D] with D = {D} (the Gaussians'), got {list(x.shape)}")
    _bool(fn, m, "m", tuple(x.shape), "of x")


def _circular(fn: str, circular, D: int) -> None:
    if circular is not None:
        _bool(fn, circular, "circular", (D,), "[D] =")


@torch.jit.unused
def kernel_check(fn: str, **a) -> None:
    """Check the arguments ``a`` of the kernel ``fn`` (a no-op while ``torch.export`` traces)."""
    if torch.compiler.is_compiling():
        return
    if fn == "wrap_angle":
        _float(fn, a["a"], "a", "[...]", finite=False)
    elif fn == "quad_weights":
        _gaussians(fn, a["mu"], a["P"], a["logdet"], -1)
        _triu(fn, a["iu0"], a["iu1"], a["mu"].shape[-1])
    elif fn == "features":
        _float(fn, a["xc"], "xc", "[..., R, D]", min_ndim=1)
        _triu(fn, a["iu0"], a["iu1"], a["xc"].shape[-1])
    elif fn == "residuals":
        _rows(fn, a["x"], a["m"], finite=False)
        _float(fn, a["mu"], "mu", "[R or 1, G, D]", ndim=3)
        if a["mu"].shape[-1] != a["x"].shape[1] or a["mu"].shape[0] not in (1, a["x"].shape[0]):
            raise ValueError(f"{fn}: mu must have shape [R or 1, G, D] with R = {a['x'].shape[0]}, D = "
                             f"{a['x'].shape[1]}, got {list(a['mu'].shape)}")
        _circular(fn, a["circular"], a["x"].shape[1])
    elif fn in ("partial_embedded", "partial_grouped", "partial_rows"):
        mu = a["mu"]
        _gaussians(fn, mu, a["P"], a["logdet"], 1)
        _rows(fn, a["x"], a["m"], mu.shape[-1])
        if fn != "partial_embedded" or not a.get("per_row", False):
            if mu.shape[0] != 1:
                raise ValueError(f"{fn}: mu, P, logdet must hold one set of Gaussians ([1, G, D]), got {list(mu.shape)}")
        elif mu.shape[0] != a["x"].shape[0]:
            raise ValueError(f"{fn}: per_row needs one set of Gaussians per row ([R, G, D] with R = "
                             f"{a['x'].shape[0]}), got {list(mu.shape)}")
        _circular(fn, a["circular"], mu.shape[-1])
        check_number(a["log2pi"], f"{fn}: log2pi")
    elif fn == "partial_schur":
        mu, log_w = a["mu"], a["log_w"]
        _gaussians(fn, mu, a["P"], a["logdet"], 0)
        G, D = mu.shape
        if a["x"].dtype != torch.float64:
            raise TypeError(f"{fn}: x must be float64 (0 where hidden), got {a['x'].dtype}")
        _rows(fn, a["x"], a["m"], D)
        _float(fn, log_w, "log_w", "[K, N, M]", ndim=3, finite=False)
        if log_w.numel() != G or bool(torch.isnan(log_w).any()):
            raise ValueError(f"{fn}: log_w must be [K, N, M] log weights of the G = {G} Gaussians without NaN, "
                             f"got shape {list(log_w.shape)}")
        _vis(fn, a["vis_w"], a["vis_c"], G)
        check_number(a["cut"], f"{fn}: cut", low=0.0, low_open=True)
    elif fn == "fold_mixture":
        Wq, log_w = a["Wq"], a["log_w"]
        _float(fn, Wq, "Wq", "[F, G]", ndim=2)
        _float(fn, log_w, "log_w", "[K, N, M]", ndim=3, finite=False)
        if log_w.numel() != Wq.shape[1] or bool(torch.isnan(log_w).any()):
            raise ValueError(f"{fn}: log_w must be [K, N, M] log weights of Wq's G = {Wq.shape[1]} columns without "
                             f"NaN, got shape {list(log_w.shape)}")
        _vis(fn, a["vis_w"], a["vis_c"], Wq.shape[1])
    elif fn in ("mixture_block", "mixture_blocks"):
        xc, W, M = a["xc"], a["W"], a["M"]
        _float(fn, xc, "xc", "[r, D]", ndim=2)
        _float(fn, W, "W", "[F (+ n), M K N]", ndim=2, finite=False)
        if W.dtype != xc.dtype:
            raise TypeError(f"{fn}: W must have xc's dtype {xc.dtype}, got {W.dtype}")
        check_int(M, f"{fn}: M", low=1)
        D = xc.shape[1]
        F = D * (D + 1) // 2 + D + 1
        extra = a["extra"]
        n = 0
        if extra is not None:
            _float(fn, extra, "extra", "[r, n]", ndim=2)
            if extra.shape[0] != xc.shape[0]:
                raise ValueError(f"{fn}: extra must have xc's {xc.shape[0]} rows, got {list(extra.shape)}")
            n = extra.shape[1]
        if W.shape[0] != F + n or W.shape[1] % M:
            raise ValueError(f"{fn}: W must have shape [F (+ n), M K N] = [{F + n}, a multiple of M = {M}] for "
                             f"D = {D}, got {list(W.shape)}")
        _triu(fn, a["iu0"], a["iu1"], D)
        check_number(a["cut"], f"{fn}: cut", low=0.0, low_open=True)
        out = a.get("out")
        if out is not None and (not isinstance(out, Tensor) or tuple(out.shape) != (xc.shape[0], W.shape[1] // M)):
            raise ValueError(f"{fn}: out must be a [r, K N] = [{xc.shape[0]}, {W.shape[1] // M}] tensor")
    elif fn in ("MaskedGaussians", "MixtureEmissions.forward", "MaskedGaussians.forward"):
        if fn == "MaskedGaussians":
            _gaussians(fn, a["mu"], a["P"], a["logdet"], 0)
            _circular(fn, a["circular"], a["mu"].shape[-1])
            if a["ref"] is not None:
                _float(fn, a["ref"], "ref", "[D]", ndim=1)
        else:
            x, mask, D = a["x"], a["mask"], a["D"]
            _float(fn, x, "x", "[R, D] or [T, B, D]", finite=False, min_ndim=2)
            if x.dim() > 3 or x.shape[-1] != D:
                raise ValueError(f"{fn}: x must have shape [R, D] or [T, B, D] with D = {D}, got {list(x.shape)}")
            _bool(fn, mask, "mask", tuple(x.shape), "of x")
            if not bool(torch.isfinite(torch.where(mask, x, torch.zeros_like(x))).all()):
                raise ValueError(f"{fn}: x contains NaN or inf where mask is True (only hidden entries may)")
    elif fn == "MixtureEmissions":
        G = a["gauss"].mu.shape[1]
        _float(fn, a["log_w"], "log_w", "[K, N, M]", ndim=3, finite=False)
        if a["log_w"].numel() != G or bool(torch.isnan(a["log_w"]).any()):
            raise ValueError(f"{fn}: log_w must be [K, N, M] log weights of the G = {G} Gaussians without NaN, got "
                             f"shape {list(a['log_w'].shape)}")
        vis = a["vis"]
        if vis is not None:
            if not isinstance(vis, (tuple, list)) or len(vis) != 2:
                raise TypeError(f"{fn}: vis must be (log_seen, log_hidden) or None")
            for nm, t in zip(("log_seen", "log_hidden"), vis):
                _float(fn, t, f"vis {nm}", "[K, N, M, n]", ndim=4)
                if tuple(t.shape[:3]) != tuple(a["log_w"].shape):
                    raise ValueError(f"{fn}: vis {nm} must have shape [K, N, M, n] with [K, N, M] = "
                                     f"{list(a['log_w'].shape)}, got {list(t.shape)}")
    else:
        raise ValueError(f"kernel_check: unknown kernel {fn!r}")


def _vis(fn: str, vis_w, vis_c, G: int) -> None:
    if (vis_w is None) != (vis_c is None):
        raise ValueError(f"{fn}: vis_w and vis_c must both be given or both be None")
    if vis_w is not None:
        _float(fn, vis_w, "vis_w", "[n, G]", ndim=2)
        _float(fn, vis_c, "vis_c", "[G]", ndim=1)
        if vis_w.shape[1] != G or vis_c.shape[0] != G:
            raise ValueError(f"{fn}: vis_w [n, G] and vis_c [G] must have G = {G}, got {list(vis_w.shape)} and "
                             f"{list(vis_c.shape)}")
