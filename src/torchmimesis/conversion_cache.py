"""The in-memory cache of a converted symbol set: what does not depend on the view, kept once.

``symbols_to_cartesian`` with ``method="monte_carlo"`` or ``"unscented"`` keeps the joint
particles (sigma points) and their {D} marker positions on the returned set; ``transform``
records the rigid map; a view then only moves and maps the cached particles, so a new view
never runs forward kinematics again. The cache is never saved and is dropped as soon as the
set's means change (:func:`get_cache`).

Shapes: ``G`` Gaussians, ``S`` particles per Gaussian, ``J`` joints.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Optional

from torch import Tensor

from .marker_maps import _rigid_points

__all__ = ["ConversionCache", "get_cache"]


@dataclass
class ConversionCache:
    """What a converted set keeps in memory (never saved): the joint particles / sigma points and
    their {D} marker positions, and the rigid map applied since ({D} -> {C}).

    Attributes:
        method: ``"monte_carlo"`` or ``"unscented"``.
        theta: ``[G, S, J]`` particles or sigma points.
        x_D: ``[G, S, 48]`` their marker positions in {D}.
        wm, wc: ``[S]`` weights (``None`` = uniform 1/S).
        theta_mean: ``[G, J]`` what the cross-covariance is centred on.
        T: ``[4, 4]`` rigid map applied to ``x_D`` (``None`` = identity, i.e. still in {D}).
        owner: ``(means, version)``: the means tensor of the set it belongs to and that tensor's
            in-place version counter (see :func:`get_cache`).
    """
    method: str
    theta: Tensor
    x_D: Tensor
    wm: Optional[Tensor]
    wc: Optional[Tensor]
    theta_mean: Tensor
    T: Optional[Tensor] = None
    owner: tuple = field(default=(), compare=False, repr=False)
    split: Optional[tuple] = field(default=None, compare=False, repr=False)

    def points(self, chunk: slice) -> Tensor:
        x = self.x_D[chunk]
        return x if self.T is None else _rigid_points(self.T, x)


#: Where a converted set keeps its cache: an attribute set with ``object.__setattr__``, so that
#: it is neither a buffer nor a submodule (never saved, never moved by ``.to()``).
_CACHE_ATTR = "_conversion_cache"


def _version(t: Tensor):
    try:
        return t._version
    except RuntimeError:           # inference tensors keep no version counter
        return None


def _owner_key(t: Tensor) -> tuple:
    return (t, _version(t))


def get_cache(symbols) -> Optional[ConversionCache]:
    """The in-memory particle cache of a converted set, or ``None``.

    The cache is valid only for the very means tensor it was made with, unmodified: the key is
    that tensor object itself (held by the cache, so its memory can never be reused by another
    tensor) and its in-place version counter. ``symbols.to(device/dtype)`` replaces the means
    buffer by a new tensor and ``means.copy_(...)`` bumps the version, so after either the cache
    is dropped and ``None`` is returned (the conversions then propagate the moments instead).
    ``.to()`` to the same device and dtype keeps the tensor and the cache.

    Args:
        symbols: a converted ``ProtoSymbols`` (any object with ``means``).
    """
    if not hasattr(symbols, "means"):
        raise TypeError(f"symbols must be ProtoSymbols (with means), got {type(symbols).__name__}")
    cache = getattr(symbols, _CACHE_ATTR, None)
    if cache is None:
        return None
    means = getattr(symbols, "means", None)
    owner, version = cache.owner if len(cache.owner) == 2 else (None, None)
    if owner is not means or version != _version(means):
        object.__setattr__(symbols, _CACHE_ATTR, None)        # stale: drop it (frees the particles)
        return None
    return cache


def _set_cache(symbols, cache: Optional[ConversionCache]) -> None:
    if cache is not None:
        cache = replace(cache, owner=_owner_key(symbols.means))
    object.__setattr__(symbols, _CACHE_ATTR, cache)
