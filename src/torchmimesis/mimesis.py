"""Mimesis from one camera: recognize a demonstrator's motion from 2D markers and imitate it in 3D.

:class:`Mimesis` is a thin orchestrator over the stages of the pipeline (paper sections V-VI):

1. the symbols, learned in joint space, are converted once to the demonstrator's Cartesian
   marker space {D} (:mod:`torchmimesis.convert`: Jacobian, Monte Carlo or unscented);
2. pose: one ``T_CD`` per sequence from the static markers, plus the mirrored hypothesis of the
   planar ambiguity where it is plausible (:mod:`torchmimesis.sequence_pose`);
3. view model: the symbols converted for each view, with their scorer and visibility model,
   cached by view (:mod:`torchmimesis.view`);
4. recognition: the masked forward algorithm over every symbol (:mod:`torchmimesis.inference`);
   a mirrored pose is first screened by a bag-of-frames score and, if it passes, the pose whose
   best symbol explains the observation better is kept (the screen first compares bounds: the
   mirror scored without its visibility model, above its score, and for Strategy II the kept
   pose's best states alone, below its score, so a mirror they rule out costs neither);
5. decoding: the Viterbi path under the recognized symbol and the generated joint angles
   (:mod:`torchmimesis.decode`).

Strategies (``strategy=``): ``"I"`` (image space, the paper's Strategy I), ``"II"`` (camera
spherical coordinates of eq 8, the paper's Strategy II) and ``"ray"`` (the well-conditioned
``(x/z, y/z)`` form of the rays).
"""
from __future__ import annotations

import dataclasses
import math
import time
from typing import Sequence

import torch
from torch import Tensor

from .body_pose import poses_or_whole_body
from .chunking import rows_per_chunk, scoring_bytes_per_frame, scoring_fixed_bytes
from .checks import check_bool_tensor, check_choice, check_float_tensor, check_int, check_number
from .decode import MAX_SMOOTHING, Decoder, state_means
from .inference import log_likelihood
from .observations import check_batch, check_camera, check_humanoid, check_observation, check_poses
from .sequence_pose import mirror_hypotheses, sequence_poses
from .view import (RESOLUTION_RANGE, STRATEGIES, ViewCache, ViewModel, _resolution, check_strategy,
                   observation_features)

__all__ = ["Mimesis", "MimesisConfig", "Imitation", "STRATEGIES", "MAX_SAMPLES", "MAX_NOISE_PX", "MAX_SMOOTHING",
           "RESOLUTION_RANGE"]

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


_FIELDS = frozenset(f.name for f in dataclasses.fields(MimesisConfig))


@dataclasses.dataclass
class Imitation:
    """The result of :meth:`Mimesis.imitate` for one sequence.

    Attributes:
        label: name of the recognized proto-symbol.
        index: its index in ``symbols.names``.
        scores: ``[K]`` log-likelihood of the observation under every symbol.
        states: ``[T]`` Viterbi state path under the recognized symbol.
        joint_angles: ``[T, J]`` generated joint angles: the conditional mean given the observed
            markers (per mixture component, responsibility-weighted), optionally smoothed.
        joint_angles_paper: ``[T, J]`` the paper's output: each path state's joint-space
            mixture mean.
        T_CD: ``[4, 4]`` the demonstrator pose estimated from the static markers.
        diagnostics: dict (strategy, frames used by the pose, reprojection RMS, cache hit,
            what became of the mirrored pose, timings).
        body: the demonstrator's estimated body (``body_fit``, or a known height:
            :func:`torchmimesis.body_fit.estimate_bodies`): ``humanoid``, ``segments``,
            ``ratios``, ``fitted``, ``scale``, ``height_m``, ``from``, ...; one camera cannot tell
            scale from distance, so ``scale`` is None and ``humanoid`` and ``T_CD`` are in units
            of the body divided by its unknown scale unless a height is known. None without
            either (the model body, and ``T_CD`` in its units).
    """

    label: str
    index: int
    scores: Tensor
    states: Tensor
    joint_angles: Tensor
    joint_angles_paper: Tensor
    T_CD: Tensor
    diagnostics: dict = dataclasses.field(default_factory=dict)
    body: dict | None = None


@dataclasses.dataclass
class _Scored:
    """The candidates of one view scored together: what the decoder reuses for the winners."""

    key: tuple
    members: list
    view: ViewModel
    hit: bool
    t_conv: float
    x: Tensor
    mask: Tensor
    lengths: Tensor
    comp: Tensor
    log_b: Tensor
    loglik: Tensor | None = None
    t_score: float = 0.0


# ------------------------------------------------------------------------------ checks

def _check_symbols(symbols, h) -> None:
    from .symbols import ProtoSymbols

    if not isinstance(symbols, ProtoSymbols):
        raise TypeError(f"symbols must be ProtoSymbols, got {type(symbols).__name__}")
    if len(symbols.names) == 0:
        raise ValueError("symbols: no proto-symbol (K = 0); recognition needs at least one")
    meta = getattr(symbols, "meta", None) or {}
    if symbols.space == "joint":
        if symbols.dim != h.n_joints:
            raise ValueError(f"symbols: joint-space symbols have {symbols.dim} dims but the humanoid has "
                             f"{h.n_joints} joints (symbols from a different humanoid?)")
    elif symbols.space == "cartesian":
        if symbols.dim != 3 * h.n_markers:
            raise ValueError(f"symbols: cartesian symbols have {symbols.dim} dims, expected 3 x {h.n_markers} "
                             f"markers (symbols from a different humanoid?)")
    else:
        raise ValueError(f"symbols: expected space 'joint' or 'cartesian', got {symbols.space!r}")
    names = meta.get("marker_names")
    if names is not None and list(names) != list(h.marker_names):
        raise ValueError(f"symbols: converted for markers {list(names)} but the humanoid's markers are "
                         f"{list(h.marker_names)} (symbols from a different humanoid)")
    jn = meta.get("joint_names")
    if jn is not None and len(jn) != h.n_joints:
        raise ValueError(f"symbols: {len(jn)} joints in symbols.meta but the humanoid has {h.n_joints}")

class Mimesis:
    """Recognize and imitate a demonstrator's motion from one camera's 2D marker observations.

    Args:
        symbols: :class:`~torchmimesis.symbols.ProtoSymbols` in joint space (or already in
            "cartesian" space, with ``meta["marker_names"]`` and the joint moments).
        humanoid: the :class:`~torchmimesis.kinematics.Humanoid` the symbols belong to.
        camera: the :class:`~torchmimesis.camera.Camera` that made the observations.
        config: a :class:`MimesisConfig`; or give its fields as keyword arguments
            (``Mimesis(symbols, h, cam, noise_px=1.0, conversion="unscented")``).

    The options are read as attributes (``mim.noise_px``); ``mim.views`` is the
    :class:`~torchmimesis.view.ViewCache` of the converted views. ``view_model_class`` is the
    :class:`~torchmimesis.view.ViewModel` class built per view (a subclass may change it).
    """

    view_model_class = ViewModel

    def __init__(self, symbols, humanoid, camera, config: MimesisConfig | None = None, **options):
        unknown = sorted(set(options) - _FIELDS)
        if unknown:
            raise TypeError(f"Mimesis: unknown option(s) {unknown}: no such option exists; the options are "
                            f"{sorted(_FIELDS)}")
        if config is None:
            config = MimesisConfig(**options)
        elif not isinstance(config, MimesisConfig):
            raise TypeError(f"config must be a MimesisConfig, got {type(config).__name__}")
        elif options:
            config = dataclasses.replace(config, **options)
        check_camera(camera)
        check_humanoid(humanoid)
        self.config = config
        self.humanoid = humanoid
        self.camera = camera
        _check_symbols(symbols, humanoid)
        self.names = list(symbols.names)
        if symbols.space == "joint":
            self.joint_symbols = symbols
            self.cartesian = self._to_cartesian(symbols)
        else:
            if config.body_fit:
                raise ValueError("body_fit: needs joint-space symbols (they are converted through each fitted "
                                 "body), got cartesian ones")
            self.joint_symbols = None
            self.cartesian = symbols
        for attr in ("joint_means", "joint_covars", "cross_covars"):
            if getattr(self.cartesian, attr, None) is None:
                raise ValueError(f"symbols: the cartesian symbols lack {attr} (needed for generation)")
        self.dtype = self.cartesian.means.dtype
        self.device = self.cartesian.means.device
        w = self.cartesian.weights.to(self.dtype)
        self.joint_state_means = state_means(self.cartesian.joint_means, w)  # [K, N, J], the paper's output
        self.log_pi = torch.log(self.cartesian.startprob.to(self.dtype))
        self.log_A = torch.log(self.cartesian.transmat.to(self.dtype))
        c = config
        self.views = ViewCache(self.cartesian, humanoid, camera, noise_px=c.scoring_noise_px, conversion=c.conversion,
                               n_particles=c.n_particles, missing=c.missing, cache_size=c.cache_size,
                               cache_resolution=c.cache_resolution, visibility_evidence=c.visibility_evidence,
                               visibility_samples=c.visibility_samples,
                               visibility_resolution=c.visibility_resolution, seed=c.seed)
        self.views.model_class = self.view_model_class

    def __getattr__(self, name):
        config = self.__dict__.get("config")
        if config is not None and name in _FIELDS:
            return getattr(config, name)
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    def to(self, device=None) -> "Mimesis":
        """Move the recognizer (its Cartesian symbols, in place as ``nn.Module.to`` does, and copies of
        the humanoid and camera) to ``device``; cached views are dropped and rebuilt there on use.
        The joint-space symbols it was built from are left where they are. Returns self."""
        v = self.views.to(device)
        self.cartesian, self.humanoid, self.camera, self.device = v.cartesian, v.humanoid, v.camera, v.device
        self.log_pi, self.log_A = self.log_pi.to(device), self.log_A.to(device)
        self.joint_state_means = self.joint_state_means.to(device)
        return self

    @property
    def seconds_converting(self) -> float:
        """Wall time (s) of every view conversion so far (cache misses)."""
        return self.views.seconds_converting

    # ------------------------------------------------------------------------ stages
    def _to_cartesian(self, symbols):
        from . import convert

        c = self.config
        gen = torch.Generator(device=symbols.means.device).manual_seed(c.seed)
        cart = convert.symbols_to_cartesian(symbols, self.humanoid, method=c.conversion, n_samples=c.n_particles,
                                            generator=gen, progress=c.progress)
        if "marker_names" not in cart.meta:
            cart.meta = {**cart.meta, "marker_names": list(self.humanoid.marker_names)}
        return cart

    def _check_obs(self, uv: Tensor, visible: Tensor, name="uv") -> None:
        check_observation(uv, visible, self.humanoid, self.camera, self.config.noise_px, name)

    def view(self, T_CD: Tensor, strategy: str | None = None) -> tuple[ViewModel, tuple, bool]:
        """The view model of ``T_CD [4, 4]`` for ``strategy`` (cached): ``(model, key, cache hit)``.
        ``model.symbols`` are the symbols converted to the strategy's space."""
        return self.views.get(T_CD, self.config.strategy if strategy is None else strategy)

    def visibility_model(self, T_CD: Tensor) -> tuple[Tensor, Tensor]:
        """``(log p_seen, log p_hidden)``, each ``[K, N, M, n_markers]``, for the view ``T_CD``
        (:meth:`ViewCache.visibility_model <torchmimesis.view.ViewCache.visibility_model>`)."""
        return self.views.visibility_model(T_CD)

    def observation_features(self, uv: Tensor, visible: Tensor, strategy: str) -> tuple[Tensor, Tensor]:
        """``uv [..., K, 2]`` / ``visible [..., K]`` in the strategy's space: ``(x [..., D], mask [..., D])``
        (:func:`torchmimesis.view.observation_features`)."""
        return observation_features(uv, visible, check_strategy(strategy), self.camera, self.dtype)

    def estimate_poses(self, uv: list, visible: list) -> tuple[list, list]:
        """One pose per sequence: ``(list of T_CD [4, 4], list of diagnostics dicts)``. From the
        static markers (:func:`torchmimesis.sequence_pose.sequence_poses`); where they do not give
        one (a view that hides or flattens the trunk), from the whole body under the imitation
        (:func:`torchmimesis.body_pose.poses_or_whole_body`; diagnostics ``pose_method``)."""
        def static(u, v):
            return sequence_poses(u, v, self.humanoid, self.camera, self.config.pose_method, self.dtype, self.device)

        def imitate(u, v, T):
            return self.imitate_batch([u], [v], T_CD=[T], T_CD_estimated=True)[0].joint_angles

        return poses_or_whole_body(uv, visible, static, imitate, self.joint_state_means.mean((0, 1)), self.humanoid,
                                   self.camera, noise_px=self.config.noise_px)

    def _emissions(self, view: ViewModel, x: Tensor, mask: Tensor, lengths: Tensor):
        x, mask = view.select(x, mask)
        comp, log_b = view(x, mask, lengths)
        return x, mask, comp, log_b

    def bag_score(self, x: Tensor, mask: Tensor, T_CD: Tensor, space: str, visibility: bool = True) -> float:
        """``sum_t max_{k, n} log b_{k,n}(x_t)`` of features ``x`` / ``mask [T, D]`` in ``space``
        under the view ``T_CD`` (the mirror screen's score, nats). ``visibility=False`` leaves
        out the visibility evidence where the view has no visibility model yet (it is built
        then without one): every visibility log-probability is negative, so that score is an
        upper bound of the full one."""
        check_float_tensor(x, "x", ndim=2, shape="[T, D]")
        check_bool_tensor(mask, "mask", shape=x.shape, like="x")
        if x.shape[0] == 0:
            raise ValueError("x must have at least one frame (T >= 1)")
        if not isinstance(visibility, bool):
            raise TypeError(f"visibility must be True or False, got {visibility!r}")
        view, _, _ = self.views.get(T_CD, check_strategy(space), visibility)
        L = torch.tensor([x.shape[0]], dtype=torch.long, device=self.device)
        _, _, _, log_b = self._emissions(view, x.unsqueeze(0), mask.unsqueeze(0), L)
        return float(log_b[0].flatten(1).max(-1).values.sum())

    def mirror_screen_scores(self, uv: Tensor, visible: Tensor, T_CD: Tensor, T_mirror: Tensor,
                             strategy: str | None = None, stride: int | None = None) -> tuple[float, float]:
        """Bag-of-frames scores of two candidate poses of one sequence (the mirrored-pose screen).

        On the frames ``0, stride, 2 stride, ...`` of ``uv [T, K, 2]`` / ``visible [T, K]``, the sum
        of each frame's best log emission ``max_{k, n} log b_{k,n}(x_t)`` (all symbols and states,
        visibility evidence included) under the symbols converted for ``T_CD`` and for
        ``T_mirror`` (``[4, 4]`` each), in the strategy's space (ray space for "II").

        Returns:
            ``(score of T_CD, score of T_mirror)`` (floats, nats).
        """
        strategy = check_strategy(self.config.strategy if strategy is None else strategy)
        stride = self.config.mirror_screen_stride if stride is None else stride
        check_int(stride, "stride", low=1)
        self._check_obs(uv, visible)
        space = "ray" if strategy == "II" else strategy
        x, m = self.observation_features(uv[::stride].to(self.device), visible[::stride].to(self.device), space)
        return self.bag_score(x, m, T_CD, space), self.bag_score(x, m, T_mirror, space)

    def _score(self, cands: list, members: Sequence[int], feats: list, strategy: str, out: list, where: dict) -> None:
        """Emissions of the candidates ``members`` (``(sequence, T_CD)`` pairs), those that share a
        view in one batch, appended to ``out`` as :class:`_Scored` (``where``: candidate -> (entry,
        row)). The forward pass runs later, once for every view."""
        by_view: dict = {}
        for c in members:
            by_view.setdefault(self.views.key(cands[c][1]), []).append(c)
        for key, group in by_view.items():
            t1 = time.perf_counter()
            view, _, hit = self.view(cands[group[0]][1], strategy)
            t_conv = time.perf_counter() - t1
            t2 = time.perf_counter()
            fm = [feats[cands[c][0]] for c in group]
            Lm = torch.tensor([f[0].shape[0] for f in fm], dtype=torch.long, device=self.device)
            x = torch.zeros(len(group), int(Lm.max()), fm[0][0].shape[-1], dtype=self.dtype, device=self.device)
            m = torch.zeros(x.shape, dtype=torch.bool, device=self.device)
            for j, (xf, mf) in enumerate(fm):
                x[j, : xf.shape[0]] = xf
                m[j, : mf.shape[0]] = mf
            x, m, comp, log_b = self._emissions(view, x, m, Lm)
            for j, c in enumerate(group):
                where[c] = (len(out), j)
            out.append(_Scored(key, group, view, hit, t_conv, x, m, Lm, comp, log_b,
                               t_score=time.perf_counter() - t2))

    def _screen(self, cands: list, mirrors: list, seqs: list, feats: list, poses: list, strategy: str,
                scored: list, where: dict) -> tuple[list, set]:
        """The mirrors that pass the bag-of-frames screen, and the sequences whose mirror did not."""
        st = self.config.mirror_screen_stride
        if st == 0 or not mirrors:
            return mirrors, set()
        space = "ray" if strategy == "II" else strategy
        keep, screened_out = [], set()
        for c in mirrors:
            i, T1 = cands[c]
            if space == strategy:  # the kept pose's every st-th frame, from its full scoring
                e, j = where[i]
                s0 = float(scored[e].log_b[j, : int(scored[e].lengths[j]): st].flatten(1).max(-1).values.sum())
                xs, ms = feats[i][0][::st], feats[i][1][::st]
            else:
                u, v = seqs[i]
                xs, ms = self.observation_features(u[::st].to(self.device), v[::st].to(self.device), space)
                s0 = None
            # first the score without the mirror's visibility model, an upper bound (by more than
            # the round-off of the visibility term): below the kept pose's, the mirror is out
            # without building that model
            bound = self.bag_score(xs, ms, T1, space, visibility=False)
            if s0 is None:
                # the kept pose in the screen's space: first a lower bound from the states that
                # explain its frames best in the strategy's own scoring, converted alone
                e, j = where[i]
                lb = self._bag_lower_bound(xs, ms, poses[i], space, scored[e].log_b[j, : int(scored[e].lengths[j]): st])
                if lb is not None and bound + 1e-6 * (1.0 + abs(lb)) < lb - 1e-6 * (1.0 + abs(lb)):
                    screened_out.add(i)
                    continue
                s0 = self.bag_score(xs, ms, poses[i], space)
            if bound + 1e-6 * (1.0 + abs(s0)) < s0 or self.bag_score(xs, ms, T1, space) < s0:
                screened_out.add(i)
            else:
                keep.append(c)
        return keep, screened_out

    def _bag_lower_bound(self, x: Tensor, mask: Tensor, T_CD: Tensor, space: str, log_b: Tensor) -> float | None:
        """A lower bound of :meth:`bag_score` ``(x, mask [T, D], T_CD, space)``: each frame's best
        state among the states that are best on some frame of ``log_b [T, K, N]`` (the same
        frames scored in another space), those states' Gaussians converted alone (None where
        they cannot be: :meth:`~torchmimesis.view.ViewCache.state_model`)."""
        states = torch.unique(log_b.flatten(1).argmax(-1))
        view = self.views.state_model(T_CD, space, states)
        if view is None:
            return None
        L = torch.tensor([x.shape[0]], dtype=torch.long, device=self.device)
        _, _, _, lb = self._emissions(view, x.unsqueeze(0), mask.unsqueeze(0), L)
        return float(lb[0].flatten(1).max(-1).values.sum())

    def _forward_all(self, scored: list) -> float:
        """One forward pass (log-likelihoods only) over every scored view's candidates; returns
        the seconds per candidate."""
        t2 = time.perf_counter()
        pending = [e for e in scored if e.loglik is None]
        if pending:
            Tm = max(e.log_b.shape[1] for e in pending)
            lb_all = torch.cat([torch.nn.functional.pad(e.log_b, (0, 0, 0, 0, 0, Tm - e.log_b.shape[1]))
                                for e in pending])
            ll_all = log_likelihood(lb_all, self.log_pi, self.log_A, torch.cat([e.lengths for e in pending]))
            start = 0
            for e in pending:
                e.loglik = ll_all[start:start + e.log_b.shape[0]]
                start += e.log_b.shape[0]
        return (time.perf_counter() - t2) / max(sum(len(e.members) for e in scored), 1)

    # ---------------------------------------------------------------------------- imitate
    def imitate(self, uv: Tensor, visible: Tensor, strategy: str | None = None, camera_height: float | None = None,
                height: float | None = None) -> Imitation:
        """Recognize one observed sequence and generate its imitation.

        Args:
            uv: ``[T, K, 2]`` marker pixels, float32 or float64, T >= 1: finite wherever visible
                is True, anything (NaN included) where it is False.
            visible: bool ``[T, K]``, True = observed; at least one True.
            strategy: "I", "II" or "ray" (default: the configuration's).
            camera_height, height: the camera's height above the floor and the demonstrator's
                height (m), when known: ``Imitation.body`` then has his scale (one camera cannot
                tell it from his distance) and ``T_CD`` is in metres.

        Returns:
            :class:`Imitation`.

        Raises:
            TypeError: uv not a real floating tensor (complex, integer, bool), visible not bool.
            ValueError: wrong shapes, zero frames, nothing visible, NaN/inf where visible, pixels
                outside the camera's image, a pose that cannot be estimated (the message says how
                many static markers were visible and how many are needed).
        """
        return self.imitate_batch([uv], [visible], strategy=strategy, camera_height=camera_height, height=height)[0]

    def _chunk_rows(self, seqs, max_memory) -> int:
        """Sequences per chunk of :meth:`imitate_batch` within ``max_memory``: the scoring memory of
        each sequence's frames in the observation space, for it and a mirrored-pose candidate."""
        s = self.cartesian
        shape = (s.n_symbols, s.n_states, s.n_mix, 2 * len(self.humanoid.marker_names))
        itemsize = s.means.element_size()
        longest = max(u.shape[0] for u, _ in seqs)
        return rows_per_chunk(2 * scoring_bytes_per_frame(*shape, itemsize) * longest, max_memory,
                              fixed_bytes=scoring_fixed_bytes(*shape, itemsize, s.means.device))

    def imitate_batch(self, uv, visible, lengths: Tensor | None = None, strategy: str | None = None,
                      T_CD: Sequence[Tensor] | Tensor | None = None, T_CD_estimated: bool = False,
                      max_memory=None, camera_height=None, height=None) -> list[Imitation]:
        """Recognize and imitate many sequences; sequences that share a view are scored together.

        Args:
            uv: non-empty list of ``[T_i, K, 2]`` or a padded ``[B, T, K, 2]`` tensor (B >= 1), as
                for :meth:`imitate`.
            visible: list of ``[T_i, K]`` or ``[B, T, K]``.
            lengths: ``[B]`` valid frames of a padded batch, integers in ``[1, T]`` (a LongTensor or a
                list of ints; default: all); not given with lists.
            strategy: "I", "II" or "ray" (default: the configuration's).
            T_CD: optional poses, a ``[B, 4, 4]`` tensor or a list of B ``[4, 4]`` rigid transforms
                (skips the pose estimation): known ones, or estimates from :meth:`estimate_poses`
                with ``T_CD_estimated=True`` (then the mirrored-pose hypotheses still apply).
            max_memory: working-memory budget (bytes or a string such as ``"512MB"``; default
                512 MiB, see :mod:`torchmimesis.chunking`): a larger batch is imitated in chunks
                of sequences, each with the results it has in one batch.
            camera_height, height: as :meth:`imitate`: one number for every sequence or a list of
                B (numbers or None).

        Returns:
            list of B :class:`Imitation`.

        Raises:
            TypeError / ValueError: as :meth:`imitate`, for each sequence (named ``uv[i]``); an
            empty batch; float, bool or out-of-range lengths; not one ``T_CD`` per sequence
            (the message gives the batch size); a ``T_CD`` that is not a finite proper rigid
            transform; a ``camera_height`` or ``height`` that is not a positive finite number,
            not one per sequence, or makes the demonstrator less than half or more than twice
            the model body.
        """
        if not isinstance(T_CD_estimated, bool):
            raise TypeError(f"T_CD_estimated must be True or False, got {T_CD_estimated!r}")
        strategy = check_strategy(self.config.strategy if strategy is None else strategy)
        seqs = check_batch(uv, visible, lengths, self._check_obs)
        B = len(seqs)
        given = None if T_CD is None else check_poses(T_CD, B, self.dtype, self.device)
        if self.config.body_fit or camera_height is not None or height is not None:
            from .body_fit import imitate_through_bodies

            return imitate_through_bodies(self, seqs, strategy, given, T_CD_estimated, max_memory, camera_height,
                                          height)
        rows = self._chunk_rows(seqs, max_memory)
        if rows < B:
            out: list = []
            for i in range(0, B, rows):
                part = seqs[i:i + rows]
                out += self.imitate_batch([u for u, _ in part], [v for _, v in part], strategy=strategy,
                                          T_CD=None if given is None else given[i:i + rows],
                                          T_CD_estimated=T_CD_estimated, max_memory=math.inf)
            return out
        t0 = time.perf_counter()
        if T_CD is not None:
            poses = given
            diags = [{"pose": "given"} for _ in seqs]
        else:
            poses, diags = self.estimate_poses([u for u, _ in seqs], [v for _, v in seqs])
        t_pose = time.perf_counter() - t0
        # candidates: each sequence's estimate, plus the mirrored pose where it is plausible; every
        # candidate is only scored, the Viterbi path and the generation run for the winners alone
        cands = [(i, poses[i]) for i in range(B)]
        static_rms: dict = {}
        if self.config.pose_hypotheses and (T_CD is None or T_CD_estimated):
            hyps, rms = mirror_hypotheses(poses, [u for u, _ in seqs], [v for _, v in seqs], self.humanoid,
                                          self.camera, noise_px=self.config.noise_px)
            cands += hyps
            static_rms = dict(enumerate(rms))
        feats = [self.observation_features(u.to(self.device), v.to(self.device), strategy) for u, v in seqs]
        scored: list = []
        where: dict = {}
        self._score(cands, range(B), feats, strategy, scored, where)  # the mirror screen reads these
        plausible = {cands[c][0] for c in range(B, len(cands))}
        mirrors, screened_out = self._screen(cands, list(range(B, len(cands))), seqs, feats, poses, strategy,
                                             scored, where)
        self._score(cands, mirrors, feats, strategy, scored, where)
        t_fw = self._forward_all(scored)
        best = {}
        for e in scored:
            e.t_score += t_fw * len(e.members)
            for c, ll in zip(e.members, e.loglik.max(-1).values.tolist()):
                best[c] = ll
        chosen = list(range(B))  # the candidate kept for each sequence
        for c in mirrors:
            i = cands[c][0]
            if best[c] > best[chosen[i]]:
                chosen[i] = c
        chosen_set = set(chosen)
        results: list = [None] * B
        for e in scored:
            rows = [j for j, c in enumerate(e.members) if c in chosen_set]
            if not rows:
                continue
            t2 = time.perf_counter()
            sel = torch.tensor(rows, dtype=torch.long, device=self.device)
            decoder = Decoder(e.view, self.log_pi, self.log_A, self.joint_state_means, self.config.smoothing)
            loglik = e.loglik[sel]
            index, states, th_c, th_p = decoder(e.x[sel], e.mask[sel], e.lengths[sel], e.comp[sel], e.log_b[sel],
                                                loglik)
            t_run = e.t_score + time.perf_counter() - t2
            for j, r_ in enumerate(rows):
                c = e.members[r_]
                i, Tp = cands[c]
                L = int(e.lengths[r_])
                d = dict(diags[i])
                d.update({"strategy": strategy, "view_key": e.key, "cache_hit": e.hit, "space": e.view.space,
                          "seconds_pose": t_pose / B, "seconds_conversion": e.t_conv,
                          "seconds_recognition_generation": t_run / len(e.members),
                          "log_likelihood": float(loglik[j, index[j]])})
                if i in static_rms:
                    d["pose_rms_px"] = static_rms[i]
                if i in plausible:
                    d["pose_mirror_tried"] = True
                if i in screened_out:
                    d["pose_mirror_screened_out"] = True
                if c >= B:
                    d["pose_mirror_chosen"] = True
                results[i] = Imitation(label=self.names[int(index[j])], index=int(index[j]), scores=loglik[j],
                                       states=states[j, :L], joint_angles=th_c[j, :L],
                                       joint_angles_paper=th_p[j, :L], T_CD=Tp, diagnostics=d)
        return results
