"""The options of :class:`~torchmimesis.mimesis.Mimesis`: one frozen record, every option checked
on construction (so a bad one raises there, never later), and the limits of its numbers."""
from __future__ import annotations

import dataclasses

from .checks import check_choice, check_int, check_number
from .decode import MAX_SMOOTHING
from .view import _resolution, check_strategy

__all__ = ["MimesisConfig", "MAX_NOISE_PX", "MAX_SAMPLES", "FIELDS"]

#: The largest ``noise_px`` and ``min_noise_px`` (pixels; a std far beyond any image's size).
MAX_NOISE_PX = 1e4

#: The largest ``n_particles`` and ``visibility_samples`` (samples per Gaussian; beyond this the
#: conversion's memory, not its accuracy, is what grows).
MAX_SAMPLES = 1_000_000


@dataclasses.dataclass(frozen=True)
class MimesisConfig:
    """The options of :class:`Mimesis` (frozen; every option is checked on construction, so a bad
    one raises there, never later: ``TypeError`` for the wrong kind of value (a bool where a
    number is expected, a float seed, a string flag), ``ValueError`` for a value out of range;
    the message names the option and what it takes).

    Attributes:
        strategy: default strategy: "I", "II" or "ray".
        noise_px: pixel noise std of the observations (0 to ``MAX_NOISE_PX``; 0 for noiseless
            observations); scoring assumes at least ``min_noise_px`` so every emission is a proper
            density (in spherical and ray space it is converted to radians by the focal length).
        conversion: the joint-to-Cartesian conversion: "jacobian" (eq 9-11), "monte_carlo"
            (eq 12-14) or "unscented". After "monte_carlo" / "unscented" each view projects the
            cached particles / sigma points (no forward kinematics per view).
        n_particles: particles per Gaussian of a Monte Carlo conversion (1 to ``MAX_SAMPLES``).
        smoothing: std (frames, 0 to ``MAX_SMOOTHING``) of the temporal smoothing of the conditioned
            generation (0: off).
        pose_method: "planar" (the static markers' pixels averaged over the sequence, a
            homography and Gauss-Newton; ``estimate_pose`` where fewer than four static markers
            were seen), "refined" or "paper" (``estimate_pose``'s methods).
        missing: "marginal" (exact marginal of the observed dims) or "paper" (missing residuals
            set to zero, the paper's rule).
        cache_size: number of views (and visibility models) kept (an int >= 1).
        cache_resolution: ``(metres, degrees)``: the view key rounds the estimated pose to this
            (each in ``RESOLUTION_RANGE``, degrees at most 360).
        min_noise_px: the smallest pixel noise std assumed when scoring (> 0, at most
            ``MAX_NOISE_PX``).
        pose_hypotheses: also try the mirrored solution of the planar pose ambiguity where it
            reprojects the static markers about as well, and keep the pose under which the best
            symbol explains the observation better.
        mirror_screen_stride: a mirrored pose is scored in full only when, on every
            ``mirror_screen_stride``-th frame, the sum of each frame's best log emission over all
            symbols and states (in the strategy's space; ray space for "II", whose longitude cut
            makes a wrong pose's per-frame scores unreliable) is at least the kept pose's
            (0: no screen).
        visibility_evidence: also score which markers are hidden (the visibility model of each
            view); turn it off for data whose gaps come from tracking failures rather than
            self-occlusion.
        visibility_samples: joint-space samples per Gaussian for the visibility model.
        visibility_resolution: ``(metres, degrees)``: a view within this distance of a modelled
            view reuses its visibility model.
        seed: seed of the Monte Carlo conversions (views: ``seed + 1``; visibility samples:
            ``seed + 2``).
        progress: tqdm bar on the joint-to-Cartesian conversion.
        body_fit: estimate each demonstrator's segment lengths with the pose, imitate through the
            fitted body and refine the joint angles through it (:mod:`torchmimesis.body_fit`;
            ``Imitation.body``); needs joint-space symbols.
    """

    strategy: str = "I"
    noise_px: float = 1.0
    conversion: str = "jacobian"
    n_particles: int = 2000
    smoothing: float = 0.0
    pose_method: str = "planar"
    missing: str = "marginal"
    cache_size: int = 64
    cache_resolution: tuple = (5e-4, 0.02)
    min_noise_px: float = 0.5
    pose_hypotheses: bool = True
    mirror_screen_stride: int = 4
    visibility_evidence: bool = True
    visibility_samples: int = 16
    visibility_resolution: tuple = (0.03, 3.0)
    seed: int = 0
    progress: bool = False
    body_fit: bool = False

    def __post_init__(self):
        check_strategy(self.strategy)
        check_choice(self.conversion, "conversion", ("jacobian", "monte_carlo", "unscented"))
        check_choice(self.pose_method, "pose_method", ("planar", "refined", "paper"))
        check_choice(self.missing, "missing", ("marginal", "paper"))
        check_number(self.noise_px, "noise_px", low=0.0, high=MAX_NOISE_PX)
        check_number(self.smoothing, "smoothing", low=0.0, high=MAX_SMOOTHING)
        check_number(self.min_noise_px, "min_noise_px", low=0.0, high=MAX_NOISE_PX, low_open=True)
        for name, low, high in (("n_particles", 1, MAX_SAMPLES), ("cache_size", 1, None),
                                ("visibility_samples", 1, MAX_SAMPLES), ("mirror_screen_stride", 0, None),
                                ("seed", 0, 2 ** 63 - 1)):
            check_int(getattr(self, name), name, low=low, high=high)
        for name in ("cache_resolution", "visibility_resolution"):
            object.__setattr__(self, name, _resolution(getattr(self, name), name))
        for name in ("pose_hypotheses", "visibility_evidence", "progress", "body_fit"):
            if not isinstance(getattr(self, name), bool):
                raise TypeError(f"{name} must be True or False, got {getattr(self, name)!r}")

    @property
    def scoring_noise_px(self) -> float:
        """The pixel noise std the scorer assumes: ``max(noise_px, min_noise_px)``."""
        return max(float(self.noise_px), float(self.min_noise_px))


#: The option names of :class:`MimesisConfig` (the keyword arguments ``Mimesis`` takes).
FIELDS = frozenset(f.name for f in dataclasses.fields(MimesisConfig))
