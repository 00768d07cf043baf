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

Its parts: the options (:mod:`torchmimesis.mimesis_config`), the pose candidates, their scoring
and the mirror screen (:mod:`torchmimesis.pose_candidates`), the result and its diagnostics
(:mod:`torchmimesis.imitation`).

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
from .checks import check_bool_tensor, check_float_tensor, check_int
from .chunking import rows_per_chunk, scoring_bytes_per_frame, scoring_fixed_bytes
from .decode import MAX_SMOOTHING, state_means
from .imitation import Imitation, _imitations
from .mimesis_config import FIELDS, MAX_NOISE_PX, MAX_SAMPLES, MimesisConfig
from .observations import check_batch, check_camera, check_humanoid, check_observation, check_poses
from .pose_candidates import (_bag_lower_bound, _candidates, _forward_all, _score_candidates, bag_of_frames,
                              emissions)
from .sequence_pose import sequence_poses
from .view import RESOLUTION_RANGE, STRATEGIES, ViewCache, ViewModel, check_strategy, observation_features

__all__ = ["Mimesis", "MimesisConfig", "Imitation", "STRATEGIES", "MAX_SAMPLES", "MAX_NOISE_PX", "MAX_SMOOTHING",
           "RESOLUTION_RANGE"]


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
        unknown = sorted(set(options) - FIELDS)
        if unknown:
            raise TypeError(f"Mimesis: unknown option(s) {unknown}: no such option exists; the options are "
                            f"{sorted(FIELDS)}")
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
        if config is not None and name in FIELDS:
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
        _, _, _, log_b = emissions(view, x.unsqueeze(0), mask.unsqueeze(0), L)
        return bag_of_frames(log_b[0])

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

    def _bag_lower_bound(self, x: Tensor, mask: Tensor, T_CD: Tensor, space: str, log_b: Tensor) -> float | None:
        """A lower bound of :meth:`bag_score` ``(x, mask [T, D], T_CD, space)`` from the states best
        on some frame of ``log_b [T, K, N]`` (:func:`~torchmimesis.pose_candidates._bag_lower_bound`)."""
        return _bag_lower_bound(self.views, x, mask, T_CD, space, log_b)

    def _forward_all(self, scored: list) -> float:
        """One forward pass over every scored view's candidates
        (:func:`~torchmimesis.pose_candidates._forward_all`); the seconds per candidate."""
        return _forward_all(scored, self.log_pi, self.log_A)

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
        cand = _candidates(poses, seqs, self.config.pose_hypotheses and (T_CD is None or T_CD_estimated),
                          self.humanoid, self.camera, self.config.noise_px)
        feats = [self.observation_features(u.to(self.device), v.to(self.device), strategy) for u, v in seqs]
        scored = _score_candidates(self, cand, seqs, feats, strategy)
        return _imitations(self, scored, cand, diags, strategy, t_pose)
