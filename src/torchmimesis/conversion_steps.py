"""What every conversion step shares: the spaces, the default measurement noises, the checks of
its arguments, the noise covariance and the converted symbol set it emits.

A conversion replaces only the output Gaussians of a set (``symbols.with_emissions``): A, pi and
the mixture weights c never change. Every converted set keeps the joint-space Gaussians
(``joint_means``, ``joint_covars``) and ``cross_covars = Cov(theta, x)`` where the source has
them, and an explicit measurement-noise covariance ``noise_covar`` that the scorer adds.

Shapes: ``G = K * N * M`` Gaussians, ``J`` joints, ``D`` dims of the space.
"""
from __future__ import annotations

import math

import torch
from torch import Tensor

from .checks import check_float_tensor, check_int, check_number
from .rigid import check_rigid

__all__ = ["SPACES", "DEFAULT_NOISE_M", "DEFAULT_NOISE_PX", "DEFAULT_NOISE_RAD"]

#: The spaces a symbol set can be in, in the order of the conversions: joint angles, marker
#: positions in {D} ("cartesian") and in {C} ("camera"), pixels, per-marker spherical
#: coordinates (eq 8) and ray slopes.
SPACES = ("joint", "cartesian", "camera", "image", "spherical", "ray")
DEFAULT_NOISE_M = 0.01     # 1 cm marker noise in {D} / {C}
DEFAULT_NOISE_PX = 2.0     # 2 px in the image
DEFAULT_NOISE_RAD = 0.01   # 10 mrad on angles / ray slopes (about 2 px of Camera.default, f = 180 px)


def _check_sampling(n_samples, chunk_size, generator, progress, max_dropped=None) -> None:
    """The Monte Carlo options every conversion shares."""
    check_int(n_samples, "n_samples", low=1)
    check_int(chunk_size, "chunk_size", low=1)
    if generator is not None and not isinstance(generator, torch.Generator):
        raise TypeError(f"generator must be a torch.Generator or None, got {type(generator).__name__}")
    if not isinstance(progress, bool):
        raise TypeError(f"progress must be True or False, got {progress!r}")
    if max_dropped is not None:
        check_number(max_dropped, "max_dropped", low=0.0, high=1.0)


def _check_symbols(symbols, allowed: tuple, op: str, hint: str) -> None:
    space = getattr(symbols, "space", None)
    if space is None or not hasattr(symbols, "with_emissions"):
        raise TypeError(f"{op} expects a ProtoSymbols, got {type(symbols).__name__}")
    if space not in allowed:
        raise ValueError(f"{op} needs symbols in space {' or '.join(repr(a) for a in allowed)}, but "
                         f"these are in space {space!r}; {hint}")


def _view_transform(means: Tensor, T_CD) -> Tensor:
    """``T_CD [4, 4]`` checked as a rigid transform in the dtype and device of {D} symbols whose
    ``means [..., 3K]`` are marker positions (a ValueError when D is not a multiple of 3)."""
    check_float_tensor(T_CD, "T_CD", ndim=2, shape="[4, 4]")
    # a view's T_CD may come from a float32 pose or a file: 1e-5 (float64) / 1e-3 tolerance
    T = check_rigid(T_CD, "T_CD", dtype=means.dtype, device=means.device, batched=False,
                    atol=1e-5 if means.dtype == torch.float64 else 1e-3)
    if means.shape[-1] % 3:
        raise ValueError(f"cartesian symbols must have 3K dimensions, got D = {means.shape[-1]}")
    return T


def _noise(noise, D: int, dtype, device, name: str) -> Tensor:
    """float std | Tensor [D] stds | Tensor [D, D] covariance -> [D, D] covariance."""
    if isinstance(noise, Tensor):
        check_float_tensor(noise, name, finite=True)
        noise = noise.to(dtype=dtype, device=device)
        if noise.shape == (D,):
            if (noise < 0).any():
                raise ValueError(f"{name} standard deviations must be >= 0")
            return torch.diag(noise ** 2)
        if noise.shape == (D, D):
            if not torch.allclose(noise, noise.mT) or torch.linalg.eigvalsh(noise).min() < -1e-12:
                raise ValueError(f"{name} as a [D, D] matrix must be a symmetric PSD covariance")
            return noise.clone()
        raise ValueError(f"{name} must be a float std, a [{D}] tensor of stds or a [{D}, {D}] "
                         f"covariance, got shape {tuple(noise.shape)}")
    noise = check_number(noise, name, low=0.0)
    return torch.eye(D, dtype=dtype, device=device) * noise ** 2


def _joint_params(symbols):
    """(joint_means [G, J], joint_covars [G, J, J], cross [G, J, D]) of a set, each ``None`` when
    the set has none (joint space: no cross; a set trained directly in marker space: nothing)."""
    lead = tuple(symbols.means.shape[:-1])
    G = math.prod(lead)
    if symbols.space == "joint":
        J = symbols.means.shape[-1]
        return (symbols.means.reshape(G, J), symbols.covars.reshape(G, J, J), None), lead
    jm, jc, cr = symbols.joint_means, symbols.joint_covars, symbols.cross_covars
    if jm is None or jc is None or cr is None:
        return (None, None, None), lead
    J = jm.shape[-1]
    return (jm.reshape(G, J), jc.reshape(G, J, J), cr.reshape(G, J, cr.shape[-1])), lead


def _meta(symbols, step: dict) -> dict:
    meta = dict(getattr(symbols, "meta", None) or {})
    meta["conversions"] = list(meta.get("conversions", [])) + [step]
    return meta


def _emit(symbols, lead, mu, Sigma, cross, jm, jc, space, noise_covar, step):
    D = mu.shape[-1]
    if jm is None or cross is None:          # a set without joint-space moments stays without
        joint = dict(joint_means=None, joint_covars=None, cross_covars=None)
    else:
        J = jm.shape[-1]
        joint = dict(joint_means=jm.reshape(*lead, J), joint_covars=jc.reshape(*lead, J, J),
                     cross_covars=cross.reshape(*lead, J, D))
    return symbols.with_emissions(
        means=mu.reshape(*lead, D), covars=Sigma.reshape(*lead, D, D), space=space,
        noise_covar=noise_covar, meta=_meta(symbols, step), **joint)


def _noise_repr(noise):
    if isinstance(noise, Tensor):
        return f"tensor{tuple(noise.shape)}"
    return float(noise)
