"""{D} symbols converted for one view in one step: the moments of ``transform(T_CD)`` then the
projection, without building the camera-space and final symbol sets (what a view's scorer and
decoder read).

Shapes: ``K`` symbols, ``N`` states, ``M`` mixture components, ``J`` joints, ``D`` dims of the
observation space.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Optional

import torch
from torch import Tensor

from .checks import check_choice
from .conversion_steps import DEFAULT_NOISE_M, DEFAULT_NOISE_PX, DEFAULT_NOISE_RAD, _check_symbols, _view_transform
from .projection import _image_parts, _spherical_parts
from .propagate import DEFAULT_CHUNK, _check_method

__all__ = ["ViewEmissions", "view_emissions"]


@dataclass
class ViewEmissions:
    """The output distributions of {D} symbols converted for one view (:func:`view_emissions`),
    as tensors: what a view's scorer and decoder read, without building (and validating) the
    intermediate camera-space and final symbol sets. :meth:`to_symbols` builds the
    ``ProtoSymbols`` that ``transform(T_CD)`` then ``to_image`` / ``to_spherical`` return.

    Attributes:
        space: ``"image"``, ``"spherical"`` or ``"ray"``.
        means ``[K, N, M, D]``, covars ``[K, N, M, D, D]`` (noise-free), noise_covar ``[D, D]``,
        cross_covars ``[K, N, M, J, D]``, joint_means ``[K, N, M, J]``, joint_covars
        ``[K, N, M, J, J]`` (None where the {D} set has no joint moments), weights ``[K, N, M]``.
        source: the {D} symbols; steps: the two ``meta["conversions"]`` records.
        lazy_cross: where ``cross_covars`` was left out (``view_emissions(cross=False)``), what
            computes it (:meth:`cross_covariances`); None otherwise.
    """
    space: str
    means: Tensor
    covars: Tensor
    noise_covar: Tensor
    cross_covars: Optional[Tensor]
    joint_means: Optional[Tensor]
    joint_covars: Optional[Tensor]
    weights: Tensor
    source: object = field(repr=False)
    steps: list = field(default_factory=list, repr=False)
    lazy_cross: Optional[Callable[[], Tensor]] = field(default=None, repr=False)

    def cross_covariances(self) -> Optional[Tensor]:
        """``cross_covars`` ``[K, N, M, J, D]``, computed (once) where it was left out."""
        if self.cross_covars is None and self.lazy_cross is not None:
            self.cross_covars = self.lazy_cross()
            self.lazy_cross = None
        return self.cross_covars

    def scoring_covars(self) -> Tensor:
        """``covars + noise_covar`` ``[K, N, M, D, D]``."""
        return self.covars + self.noise_covar

    def to_symbols(self):
        """The ``ProtoSymbols`` in :attr:`space` (validated; meta records both steps)."""
        joint = dict(joint_means=self.joint_means, joint_covars=self.joint_covars,
                     cross_covars=self.cross_covariances())
        meta = dict(getattr(self.source, "meta", None) or {})
        meta["conversions"] = list(meta.get("conversions", [])) + list(self.steps)
        return self.source.with_emissions(means=self.means, covars=self.covars, space=self.space,
                                          noise_covar=self.noise_covar, meta=meta, **joint)


def view_emissions(cartesian_symbols, T_CD, camera, space: str = "image", method: Optional[str] = None, *,
                   noise=None, noise_rho_m=DEFAULT_NOISE_M, n_samples: int = 1000,
                   generator: Optional[torch.Generator] = None, chunk_size: int = DEFAULT_CHUNK,
                   max_dropped: float = 0.05, cross: bool = True) -> ViewEmissions:
    """{D} symbols converted for the view ``T_CD`` in one step: the moments of
    ``transform(T_CD)`` then ``to_image(camera)`` (``space="image"``) or
    ``to_spherical(space)`` (``"spherical"``, ``"ray"``), without the camera-space set.

    The same math as the two steps: the particle cache (if any) is moved and mapped; the
    linearization composes the rotation with the per-marker Jacobian of the map, block by block
    (``(P_k R) Sigma_D[k, l] (P_l R)^T``), never forming ``blockdiag(R) Sigma_D blockdiag(R)^T``.

    Args:
        cartesian_symbols: ``ProtoSymbols`` in space ``"cartesian"``.
        T_CD: ``[4, 4]`` rigid transform {D} -> {C}, the symbols' dtype and device.
        camera: the ``Camera`` (projection of ``"image"``).
        space: ``"image"``, ``"spherical"`` or ``"ray"``.
        method, n_samples, generator, chunk_size, max_dropped: as :func:`symbols_to_image`.
        noise: pixel noise for ``"image"`` (default ``DEFAULT_NOISE_PX``), angle / slope noise
            otherwise (default ``DEFAULT_NOISE_RAD``): a std, ``[D]`` stds or a ``[D, D]``
            covariance; noise_rho_m: the std of rho (metres) in the spherical form.
        cross: False: with the particle cache, ``Cov(theta, y)`` is left out and computed on
            first use (:meth:`ViewEmissions.cross_covariances`: the same conversion again, the
            same values bit for bit), for a view that is scored but perhaps never decoded;
            the means and covariances are the same either way.

    Returns:
        :class:`ViewEmissions`.
    """
    _check_symbols(cartesian_symbols, ("cartesian",), "view_emissions",
                   "view_emissions converts {D} marker-space symbols; convert joint-space symbols with "
                   "to_cartesian(humanoid) first")
    check_choice(space, "space", ("image", "spherical", "ray"))
    means = cartesian_symbols.means
    T = _view_transform(means, T_CD)
    if method is not None:
        _check_method(method)
    if not isinstance(cross, bool):
        raise TypeError(f"cross must be True or False, got {cross!r}")
    if space == "image":
        parts = _image_parts(cartesian_symbols, camera, method, DEFAULT_NOISE_PX if noise is None else noise,
                             n_samples, generator, chunk_size, False, max_dropped, T=T, cross=cross)
    else:
        parts = _spherical_parts(cartesian_symbols, space, method, DEFAULT_NOISE_RAD if noise is None else noise,
                                 noise_rho_m, n_samples, generator, chunk_size, False, max_dropped, T=T, cross=cross)
    lead, mu, Sigma, cr, jm, jc, sp, noise_covar, step = parts
    D = mu.shape[-1]
    later = None
    if jm is None or (cr is None and cross):
        jm_, jc_, cr_ = None, None, None
    else:
        J = jm.shape[-1]
        jm_, jc_, cr_ = jm.reshape(*lead, J), jc.reshape(*lead, J, J), None if cr is None else cr.reshape(*lead, J, D)
        if cr is None:
            def later():
                return view_emissions(cartesian_symbols, T_CD, camera, space, method, noise=noise, noise_rho_m=noise_rho_m,
                                      n_samples=n_samples, generator=generator, chunk_size=chunk_size,
                                      max_dropped=max_dropped).cross_covars
    steps = [{"to": "camera", "T_CD": T.tolist()}, step]
    return ViewEmissions(sp, mu.reshape(*lead, D), Sigma.reshape(*lead, D, D), noise_covar, cr_, jm_, jc_,
                         cartesian_symbols.weights.to(dtype=mu.dtype, device=mu.device), cartesian_symbols, steps,
                         lazy_cross=later)
