"""The view model: proto-symbols converted for one camera view, with their scorer and visibility model.

For a view ``T_CD`` (the demonstrator pose estimated from the static markers) the symbols in the
demonstrator's Cartesian space {D} are moved into the camera frame {C} (eq 23-25) and converted
to the strategy's observation space (paper sections IV, V-B):

* ``"I"`` (Strategy I): 32-D pixels through the distorted projection;
* ``"II"`` (Strategy II): camera spherical coordinates ``(rho, theta, phi)`` of eq 8, rho never
  observed (marginalized out once, so the scorer sees ``(theta, phi)`` per marker, with the
  longitudes' residuals wrapped into ``[-pi, pi)``);
* ``"ray"``: the undistorted normalized image coordinates ``(x/z, y/z)`` of each marker, the
  well-conditioned alternative to eq 8 (its longitude is ill-conditioned near the optical axis).

:class:`ViewModel` holds one view: the converted Gaussians (plus the measurement noise) in a
:class:`~torchmimesis.gaussian_scorer.GaussianScorer` (precision factors computed once, a small
Cholesky per distinct visibility mask, cached), the cross-covariances and joint-space moments the
decoder conditions on, and the view's visibility model. Its :meth:`ViewModel.forward` maps an
observation ``(x [B, T, D], mask [B, T, D], lengths [B])`` to the component and state log
emissions, tensors only.

Visibility evidence: self-occlusion is not missing at random. Each joint-space Gaussian's
samples are put through the occlusion test of :func:`~torchmimesis.occlusion.observe`
(:func:`~torchmimesis.occlusion.visibility`), giving each component a Bernoulli probability of
seeing each marker; the log-probability of the observed visible/hidden pattern is added to the
emissions (markers independent given the component). One model serves every view within
``visibility_resolution`` of the view it was computed for. The samples' marker positions are
computed once per symbol set; per view only the sight lines are tested, and only against the
capsules a cheap bound lets block (the booleans of the full test).

A new view costs one pass over the converted moments (:func:`~torchmimesis.view_conversion.view_emissions`:
the {D} moments, or the cached sigma points / particles of the moving markers, moved and mapped
in one step, the static markers' constant images put in once, with no intermediate camera-space
symbol set), one factorization of the view's covariances, and its visibility model; the
cartesian symbols, their particle cache and the visibility samples are shared by every view. A
view wanted only for a bound (the mirrored pose's screen) is built without its visibility model
(:meth:`ViewCache.get` with ``visibility=False``), which is added if the view is used in full;
:meth:`ViewCache.state_model` converts the Gaussians of some states alone.

:class:`ViewCache` owns every cache of the views of one recognizer: view models keyed by the
rounded pose (least recently used dropped beyond ``cache_size``), the visibility models and
their joint-space samples. :meth:`ViewCache.to` moves it to another device (the caches are
rebuilt there).
"""
from __future__ import annotations

import time

import torch
from torch import Tensor, nn

from .gaussian import cholesky_safe
from .gaussian_scorer import GaussianScorer
from .occlusion import body_capsules, visibility_log_probs
from .sight_culling import sight_culled_visibility
from .checks import (check_bool_tensor, check_choice, check_float_dtype, check_float_tensor, check_int,
                     check_lengths, check_number)
from .observations import check_pose_matrix
from .rigid import matrix_to_pose, pose_to_matrix

__all__ = ["STRATEGIES", "ViewModel", "ViewCache", "noise_for_strategy", "observation_features", "check_strategy",
           "check_view", "RESOLUTION_RANGE"]

#: The observation spaces: Strategy I (pixels), Strategy II (eq 8) and the ray form.
STRATEGIES = ("I", "II", "ray")

#: The accepted range of each entry of a view key's or a visibility model's resolution
#: ``(metres, degrees)`` (degrees also at most 360): a finer one would overflow the rounded key.
RESOLUTION_RANGE = (1e-9, 1e3)


def check_strategy(strategy: str) -> str:
    """``strategy`` is one of :data:`STRATEGIES` (ValueError naming them otherwise)."""
    return check_choice(strategy, "strategy", STRATEGIES)


def check_view(T_CD, name: str = "T_CD") -> Tensor:
    """``T_CD`` is one ``[4, 4]`` float32/float64 proper rigid transform (finite, orthonormal
    rotation with det +1, last row ``(0, 0, 0, 1)``); returned unchanged.

    Raises:
        TypeError: not a tensor, complex, integer or bool.
        ValueError: another shape, NaN or inf, not rigid (:func:`~torchmimesis.rigid.check_rigid`).
    """
    return check_pose_matrix(T_CD, name)


def noise_for_strategy(strategy: str, noise_px: float, camera) -> float:
    """Measurement noise std in the strategy's units: pixels for "I", radians (ray slopes, angles)
    for "II" and "ray" (``noise_px`` times the pixel size over the focal length: near the optical
    axis one pixel subtends that angle)."""
    check_strategy(strategy)
    noise_px = check_number(noise_px, "noise_px", low=0.0)
    if strategy == "I":
        return noise_px
    return noise_px * float(camera.pixel_size.reshape(-1)[0]) / float(camera.focal)


def observation_features(uv: Tensor, visible: Tensor, strategy: str, camera, dtype=torch.float64
                         ) -> tuple[Tensor, Tensor]:
    """2D marker observations in a strategy's space: ``(x [..., D], mask [..., D])``.

    Args:
        uv: ``[..., K, 2]`` pixels (anything where hidden); visible: bool ``[..., K]``.
        strategy: "I" (pixels, D = 2K), "II" (camera spherical ``(rho, theta, phi)`` of the
            backprojected rays, rho always masked, D = 3K) or "ray" (``(x/z, y/z)``, D = 2K).
        camera: the :class:`~torchmimesis.camera.Camera` that made the observation.

    Returns:
        Features and mask; hidden markers' entries are 0 and masked.
    """
    check_strategy(strategy)
    check_float_tensor(uv, "uv", shape="[..., K, 2]")
    if uv.dim() < 2 or uv.shape[-1] != 2:
        raise ValueError(f"uv must have shape [..., K, 2], got {list(uv.shape)}")
    check_bool_tensor(visible, "visible", shape=uv.shape[:-1], like="uv's [..., K]")
    check_float_dtype(dtype)
    uv0 = torch.where(visible.unsqueeze(-1), uv, torch.zeros_like(uv)).to(dtype)
    if strategy == "I":
        x = uv0
        m = visible.unsqueeze(-1).expand(*visible.shape, 2)
    else:
        # hidden markers are backprojected from the image centre, so no NaN appears
        c = camera.center.to(dtype=dtype, device=uv0.device)
        uv0 = torch.where(visible.unsqueeze(-1), uv0, c.expand_as(uv0))
        rays = camera.backproject(uv0)
        if strategy == "II":
            from .camera import cartesian_to_spherical

            x = cartesian_to_spherical(rays)
            m = visible.unsqueeze(-1).expand(*visible.shape, 3).clone()
            m[..., 0] = False
        else:
            x = rays[..., :2] / rays[..., 2:3]
            m = visible.unsqueeze(-1).expand(*visible.shape, 2)
    x = torch.where(m, x, torch.zeros_like(x))
    return x.reshape(*x.shape[:-2], -1), m.reshape(*m.shape[:-2], -1)


def _resolution(v, name: str) -> tuple[float, float]:
    """``(metres, degrees)``, each in :data:`RESOLUTION_RANGE` (degrees at most 360), as floats."""
    if isinstance(v, (str, bytes)) or not isinstance(v, (tuple, list)) or len(v) != 2:
        raise TypeError(f"{name} must be two numbers (metres, degrees), got {v!r}")
    lo, hi = RESOLUTION_RANGE
    return (check_number(v[0], f"{name}[0] (metres)", low=lo, high=hi),
            check_number(v[1], f"{name}[1] (degrees)", low=lo, high=min(hi, 360.0)))


class ViewModel(nn.Module):
    """Proto-symbols converted for one view, ready to score an observation and to be decoded.

    Args:
        symbols: ``ProtoSymbols`` in an observation space ("image", "spherical" or "ray"), with
            ``noise_covar`` and the joint moments (``joint_means``, ``cross_covars``).
        visibility: ``(log p_seen, log p_hidden)``, each ``[K, N, M, n_markers]`` (the view's
            visibility model), or None (no visibility evidence).
        missing: "marginal" (exact marginal of the observed dims) or "paper" (missing residuals
            set to zero, the paper's rule).

    Attributes (buffers, moved by ``.to()``): ``means [K, N, M, D]``, ``covars`` (noise
    included) ``[K, N, M, D, D]``, ``cross [K, N, M, J, D]``, ``joint_means [K, N, M, J]``,
    ``log_weights [K, N, M]``, ``circular`` (bool ``[D]``, the longitudes of Strategy II) and
    ``keep`` (the dims kept from the symbols' space: rho dropped in spherical space).
    """

    def __init__(self, symbols, visibility: tuple[Tensor, Tensor] | None = None, missing: str = "marginal"):
        super().__init__()
        check_choice(missing, "missing", ("marginal", "paper"))
        from .view_conversion import ViewEmissions

        if not isinstance(symbols, ViewEmissions) and not hasattr(symbols, "with_emissions"):
            raise TypeError(f"symbols must be ProtoSymbols (or the ViewEmissions of view_conversion.view_emissions), got "
                            f"{type(symbols).__name__}")
        if getattr(symbols, "space", None) not in ("image", "spherical", "ray"):
            raise ValueError(f"symbols must be ProtoSymbols in an observation space ('image', 'spherical' or 'ray'), got "
                             f"space {getattr(symbols, 'space', type(symbols).__name__)!r}")
        lazy = isinstance(symbols, ViewEmissions) and symbols.cross_covars is None and symbols.lazy_cross is not None
        for attr in ("joint_means",) + (() if lazy else ("cross_covars",)):
            if getattr(symbols, attr, None) is None:
                raise ValueError(f"symbols: the converted symbols lack {attr} (the decoder conditions on it)")
        if visibility is not None and (not isinstance(visibility, (tuple, list)) or len(visibility) != 2):
            raise TypeError("visibility must be (log p_seen, log p_hidden) or None")
        if isinstance(symbols, ViewEmissions):
            self._emissions = symbols       # the symbol set is built on first use of .symbols
        else:
            self.symbols = symbols
        self.space = symbols.space
        self.missing = missing
        dt = symbols.means.dtype
        means = symbols.means
        S = symbols.scoring_covars()
        cross = None if lazy else symbols.cross_covars.to(dt)
        D0 = means.shape[-1]
        keep = torch.arange(D0, device=means.device)
        circular = None
        if self.space == "spherical":
            # rho is never observed: marginalize it out once (the theta/phi sub-block, exact)
            keep = torch.tensor([d for d in range(D0) if d % 3 != 0], device=means.device)
            # (two index_selects: half the time of one advanced index of rows and columns)
            means = means.index_select(-1, keep)
            cross = None if cross is None else cross.index_select(-1, keep)
            S = S.index_select(-2, keep).index_select(-1, keep)
            circular = torch.zeros(keep.numel(), dtype=torch.bool, device=means.device)
            circular[0::2] = True  # (theta, phi) per marker: the longitudes wrap
        self.register_buffer("means", means)
        self.register_buffer("covars", S)
        self._buffers["cross"] = cross        # None: computed on first use (the property cross)
        self.register_buffer("joint_means", symbols.joint_means.to(dt))
        self.register_buffer("log_weights", torch.log(symbols.weights.to(dt)))
        self.register_buffer("keep", keep)
        self.register_buffer("circular", circular)
        if visibility is not None:
            self.register_buffer("log_seen", visibility[0].to(dt))
            self.register_buffer("log_hidden", visibility[1].to(dt))
        else:
            self.log_seen = self.log_hidden = None
        self.scorer = GaussianScorer(means, S, circular=circular)

    @property
    def cross(self) -> Tensor:
        """``Cov(theta, y)`` ``[K, N, M, J, D]`` (a buffer), computed on first use where the
        conversion left it out (a view built for a bound, perhaps never decoded)."""
        cross = self._buffers.get("cross")
        if cross is None:
            cross = self._emissions.cross_covariances().to(device=self.means.device, dtype=self.means.dtype)
            if self.space == "spherical":
                cross = cross.index_select(-1, self.keep)
            self._buffers["cross"] = cross
        return cross

    @property
    def symbols(self):
        """The converted ``ProtoSymbols`` of this view (space :attr:`space`)."""
        sym = self._modules.get("symbols")
        if sym is None:
            sym = self._emissions.to_symbols().to(device=self.means.device, dtype=self.means.dtype)
            self._modules["symbols"] = sym
        return sym

    @property
    def has_visibility(self) -> bool:
        return self.log_seen is not None

    def attach_visibility(self, visibility: tuple[Tensor, Tensor]) -> None:
        """Add the view's visibility model ``(log p_seen, log p_hidden)``, each ``[K, N, M,
        n_markers]``, to a model built without one (:meth:`ViewCache.get` with
        ``visibility=False``)."""
        if not isinstance(visibility, (tuple, list)) or len(visibility) != 2:
            raise TypeError("visibility must be (log p_seen, log p_hidden)")
        lead = tuple(self.log_weights.shape)
        for name, v in zip(("log p_seen", "log p_hidden"), visibility):
            check_float_tensor(v, f"visibility {name}", shape="[K, N, M, n_markers]")
            if tuple(v.shape[:-1]) != lead or v.dim() != 4:
                raise ValueError(f"visibility {name} must have shape {list(lead) + ['n_markers']}, got {list(v.shape)}")
        dt = self.means.dtype
        for name in ("log_seen", "log_hidden"):
            self.__dict__.pop(name, None)    # the plain None of a model built without one
        self.register_buffer("log_seen", visibility[0].to(device=self.means.device, dtype=dt))
        self.register_buffer("log_hidden", visibility[1].to(device=self.means.device, dtype=dt))

    def select(self, x: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
        """The scored dims of features in the symbols' space ``[..., D0] -> [..., D]``."""
        check_float_tensor(x, "x", shape="[..., D]")
        check_bool_tensor(mask, "mask", shape=x.shape, like="x")
        D0 = self.keep.numel() * 3 // 2 if self.space == "spherical" else self.keep.numel()   # rho dropped
        if x.dim() < 1 or x.shape[-1] != D0:
            raise ValueError(f"x must have shape [..., {D0}] (the features of the {self.space!r} space), got "
                             f"{list(x.shape)}")
        if self.space == "spherical":
            return x[..., self.keep], mask[..., self.keep]
        return x, mask

    def visibility_log_prob(self, mask: Tensor) -> Tensor | None:
        """``log P(visible pattern | component)``: ``mask [B, T, D] -> [B, T, K, N, M]`` (None
        without a visibility model). A marker's visibility is its first coordinate's mask bit."""
        check_bool_tensor(mask, "mask")
        if self.log_seen is None:
            return None
        lp, lq = self.log_seen, self.log_hidden
        if mask.dim() < 1 or mask.shape[-1] != 2 * lp.shape[-1]:
            raise ValueError(f"mask must have shape [..., {2 * lp.shape[-1]}] (two dims per marker), got "
                             f"{list(mask.shape)}")
        K, N, M, n = lp.shape
        vis = mask[..., 0::2].to(lp.dtype)  # [B, T, n]: each marker's first coordinate
        term = vis @ (lp - lq).reshape(-1, n).transpose(0, 1) + lq.sum(-1).reshape(-1)  # [B, T, K*N*M]
        return term.reshape(*vis.shape[:-1], K, N, M)

    def forward(self, x: Tensor, mask: Tensor, lengths: Tensor) -> tuple[Tensor, Tensor]:
        """Log emissions of observations already reduced to the scored dims (:meth:`select`).

        Args:
            x: ``[B, T, D]`` features; mask: bool ``[B, T, D]``; lengths: ``[B]`` valid frames.

        Returns:
            ``(comp [B, T, K, N, M], log_b [B, T, K, N])``: each component's log density (the
            visibility evidence included) and each state's mixture log density; 0 on padding.
        """
        check_float_tensor(x, "x", ndim=3, shape=f"[B, T, {self.means.shape[-1]}]")
        if x.shape[-1] != self.means.shape[-1]:
            raise ValueError(f"x must have shape [B, T, {self.means.shape[-1]}] (the scored dims, after select), got "
                             f"{list(x.shape)}")
        check_bool_tensor(mask, "mask", shape=x.shape, like="x")
        lengths = check_lengths(lengths, x.shape[0], x.shape[1], device=x.device)
        comp = self.scorer.component_log_prob(x, mask, missing=self.missing)
        vterm = self.visibility_log_prob(mask)
        if vterm is not None:
            comp = comp + vterm
        pad = torch.arange(x.shape[1], device=x.device).unsqueeze(0) >= lengths.unsqueeze(1)  # [B, T]
        comp = comp.masked_fill(pad[..., None, None, None], 0.0)
        log_b = torch.logsumexp(comp + self.log_weights, dim=-1)
        return comp, log_b


class ViewCache:
    """Every view model of one recognizer, keyed by view, with the visibility models they share.

    Args:
        cartesian: ``ProtoSymbols`` in {D} marker space (with the joint moments and, after a
            Monte Carlo or unscented conversion, the cached particles / sigma points, so a new
            view never runs forward kinematics).
        humanoid, camera: the demonstrator model and the camera.
        noise_px: measurement noise std (pixels) assumed when scoring (> 0).
        conversion: the method that made ``cartesian``: after "jacobian" a view linearizes the
            projection at the means; after "monte_carlo" / "unscented" the cached particles or
            sigma points are projected.
        n_particles: particles per Gaussian where a Monte Carlo view has no particle cache.
        missing, cache_size, cache_resolution, visibility_evidence, visibility_samples,
        visibility_resolution, seed: as :class:`~torchmimesis.mimesis.MimesisConfig`.

    ``model_class`` is the :class:`ViewModel` class built per view (a subclass can change how a
    view scores, e.g. in a study). Statistics: ``hits`` and ``misses`` of :meth:`get`,
    ``seconds_converting`` (the view models built, their visibility models included) and
    ``seconds_visibility`` (the visibility models alone).
    """

    model_class = ViewModel

    def __init__(self, cartesian, humanoid, camera, *, noise_px: float, conversion: str = "jacobian",
                 n_particles: int = 2000, missing: str = "marginal", cache_size: int = 64,
                 cache_resolution: tuple[float, float] = (5e-4, 0.02),
                 visibility_evidence: bool = True, visibility_samples: int = 16,
                 visibility_resolution: tuple[float, float] = (0.03, 3.0), seed: int = 0):
        self.cartesian = cartesian
        self.humanoid = humanoid
        self.camera = camera
        self.noise_px = check_number(noise_px, "noise_px", low=0.0, low_open=True)
        self.missing = check_choice(missing, "missing", ("marginal", "paper"))
        self.cache_size = check_int(cache_size, "cache_size", low=1)
        self.cache_resolution = _resolution(cache_resolution, "cache_resolution")
        if not isinstance(visibility_evidence, bool):
            raise TypeError(f"visibility_evidence must be True or False, got {visibility_evidence!r}")
        self.visibility_evidence = visibility_evidence
        self.visibility_samples = check_int(visibility_samples, "visibility_samples", low=1)
        self.visibility_resolution = _resolution(visibility_resolution, "visibility_resolution")
        self.seed = check_int(seed, "seed", low=0)
        self.dtype = cartesian.means.dtype
        self.device = cartesian.means.device
        check_choice(conversion, "conversion", ("jacobian", "monte_carlo", "unscented"))
        self.method = "jacobian" if conversion == "jacobian" else None  # None: the particle cache
        self.n_particles = check_int(n_particles, "n_particles", low=1)
        self.clear()

    def clear(self) -> None:
        """Drop every cached view and visibility model (and the statistics)."""
        self._views: dict = {}
        self._vis: list = []
        self._vis_points = None
        self._capsules = None
        self.hits = 0
        self.misses = 0
        self.seconds_converting = 0.0
        self.seconds_visibility = 0.0

    def drop_views(self) -> None:
        """Drop the cached view models only (the visibility models and statistics stay): the next
        call of each view converts it again."""
        self._views.clear()

    def to(self, device=None) -> "ViewCache":
        """This cache for symbols, humanoid and camera on ``device``; the caches are dropped
        (they are rebuilt there on use)."""
        self.cartesian = self.cartesian.to(device)
        self.humanoid = self.humanoid.to(device=device)
        self.camera = self.camera.to(device=device)
        self.device = self.cartesian.means.device
        self.clear()
        return self

    # ------------------------------------------------------------------------- keys
    def key(self, T_CD: Tensor) -> tuple:
        """The key of a view: the pose (x, y, z, alpha, beta, gamma) rounded to ``cache_resolution``."""
        check_view(T_CD)
        pose = matrix_to_pose(T_CD.detach().to(torch.float64).cpu(), check=False)
        qm, qd = self.cache_resolution
        q = torch.cat([torch.round(pose[:3] / qm), torch.round(pose[3:] / qd)])
        return tuple(int(v) for v in q.tolist())

    def key_matrix(self, key: tuple) -> Tensor:
        """The view ``[4, 4]`` a key stands for (the rounded pose)."""
        if not isinstance(key, tuple) or len(key) != 6 or not all(isinstance(k, int) and not isinstance(k, bool)
                                                                 for k in key):
            raise TypeError(f"key must be a tuple of 6 ints (a key from ViewCache.key), got {key!r}")
        qm, qd = self.cache_resolution
        k = torch.tensor(key, dtype=torch.float64)
        pose = torch.cat([k[:3] * qm, k[3:] * qd])
        return pose_to_matrix(pose).to(dtype=self.dtype, device=self.device)

    # ------------------------------------------------------------------------ views
    def get(self, T_CD: Tensor, strategy: str, visibility: bool = True) -> tuple[ViewModel, tuple, bool]:
        """The view model of ``T_CD`` for ``strategy``: ``(model, key, cache hit)``.

        ``visibility=False`` allows a model without its visibility model where it has to be built
        (an upper bound of every emission, the visibility log-probabilities being negative); a
        later call with ``visibility=True`` adds it to the cached model."""
        check_strategy(strategy)
        if not isinstance(visibility, bool):
            raise TypeError(f"visibility must be True or False, got {visibility!r}")
        key = self.key(T_CD)
        ck = (strategy,) + key
        if ck in self._views:
            self.hits += 1
            self._views[ck] = model = self._views.pop(ck)  # least recently used last
            if visibility and self.visibility_evidence and not model.has_visibility:
                t_start = time.perf_counter()
                model.attach_visibility(self.visibility_model(self.key_matrix(key)))
                self.seconds_converting += time.perf_counter() - t_start
            return model, key, True
        self.misses += 1
        t_start = time.perf_counter()
        model = self._build(self.key_matrix(key), strategy, visibility)
        self._views[ck] = model
        while len(self._views) > self.cache_size:
            self._views.pop(next(iter(self._views)))
        self.seconds_converting += time.perf_counter() - t_start
        return model, key, False

    def _build(self, T_view: Tensor, strategy: str, visibility: bool = True) -> ViewModel:
        from .view_conversion import view_emissions

        noise = noise_for_strategy(strategy, self.noise_px, self.camera)
        gen = torch.Generator(device=self.device).manual_seed(self.seed + 1)
        space = {"I": "image", "II": "spherical"}.get(strategy, "ray")
        # a model built for a bound (visibility=False: the mirror screen's) leaves Cov(theta, y)
        # to its first use: the screen reads the means and covariances only
        out = view_emissions(self.cartesian, T_view, self.camera, space, method=self.method, noise=noise,
                             n_samples=self.n_particles, generator=gen, cross=visibility)
        vis = self.visibility_model(T_view) if self.visibility_evidence and visibility else None
        return self.model_class(out, vis, missing=self.missing)

    def state_model(self, T_CD: Tensor, strategy: str, states) -> ViewModel | None:
        """The view model of ``T_CD`` for ``strategy`` restricted to some states: their Gaussians
        converted alone (leading shape ``[1, S, M]``, the states in the order given) with their
        visibility model, each state's emissions those of the full view model (:meth:`get`) to
        round-off. A bag-of-frames score over these states is a lower bound of the full one.

        Args:
            T_CD: ``[4, 4]`` view; strategy: "I" or "ray" ("II" gives None).
            states: flat state indices ``k * N + n`` (a non-empty list of ints or a LongTensor).

        Returns:
            The :class:`ViewModel`, or None where the symbols carry no particle cache (a
            linearized conversion, or particles the view puts outside the camera's domain).
        """
        from .cached_moments import _cached_view_moments
        from .conversion_cache import get_cache
        from .marker_maps import _ray_planes, _rigid_points, markers_to_ray
        from .projection import _image_planes
        from .view_conversion import ViewEmissions

        check_strategy(strategy)
        K, N, M = self.cartesian.weights.shape
        st = torch.as_tensor(states, device=self.device)
        if st.dim() != 1 or st.numel() == 0 or st.is_floating_point() or st.dtype == torch.bool:
            raise TypeError(f"states must be a non-empty list of flat state indices (ints), got {states!r}")
        if bool(((st < 0) | (st >= K * N)).any()):
            raise ValueError(f"states must be flat state indices in [0, {K * N}), got {st.tolist()}")
        cache = get_cache(self.cartesian)
        if strategy == "II" or cache is None or self.method is not None:
            return None
        st = st.long()
        rows = (st[:, None] * M + torch.arange(M, device=self.device)).flatten()
        T = self.key_matrix(self.key(T_CD))
        cart = self.cartesian
        D = cart.means.shape[-1]
        mu_C = _rigid_points(T, cart.means.reshape(-1, D).index_select(0, rows))
        if strategy == "ray":
            def factory(mu):
                return markers_to_ray
        else:
            def proj(x):
                return self.camera.project(x.unflatten(-1, (x.shape[-1] // 3, 3)), check=False).flatten(-2)

            def factory(mu):
                return proj
        res = _cached_view_moments(cache, T if cache.T is None else T @ cache.T, factory, mu_C, 2, needs_front=True,
                                   group=rows.numel(), psd=cache.wc is not None and float(cache.wc[0]) < 0, rows=rows,
                                   planes=_ray_planes if strategy == "ray" else _image_planes(self.camera))
        if res is None:
            return None
        mu, S, cr = res
        d, J, n_s = mu.shape[-1], cr.shape[1], st.numel()
        noise = noise_for_strategy(strategy, self.noise_px, self.camera)
        lead = (1, n_s, M)
        ve = ViewEmissions(
            "ray" if strategy == "ray" else "image", mu.reshape(*lead, d), S.reshape(*lead, d, d),
            torch.eye(d, dtype=mu.dtype, device=mu.device) * noise ** 2, cr.reshape(*lead, J, d),
            cart.joint_means.reshape(-1, J).index_select(0, rows).reshape(*lead, J),
            cart.joint_covars.reshape(-1, J, J).index_select(0, rows).reshape(*lead, J, J),
            cart.weights.reshape(-1).index_select(0, rows).reshape(lead).to(mu.dtype), cart, [])
        vis = None
        if self.visibility_evidence:
            lp, lq = self.visibility_model(T)
            nm = lp.shape[-1]
            vis = (lp.reshape(-1, nm).index_select(0, rows).reshape(*lead, nm),
                   lq.reshape(-1, nm).index_select(0, rows).reshape(*lead, nm))
        return self.model_class(ve, vis, missing=self.missing)

    # ------------------------------------------------------------------- visibility
    def visibility_model(self, T_CD: Tensor) -> tuple[Tensor, Tensor]:
        """Per-marker visibility log-probabilities of every Gaussian for the view ``T_CD``:
        ``(log p_seen, log p_hidden)``, each ``[K, N, M, n_markers]``.

        Computed (the test of :func:`~torchmimesis.occlusion.visibility` on the Gaussians'
        joint-space samples, in float32, skipping the marker-capsule pairs that cannot block) at
        most once per neighbourhood of views and shared by the strategies: a model is reused for
        a view whose position and angles all lie within ``visibility_resolution`` (metres,
        degrees) of the view it was computed for (seen-probabilities change slowly with the
        view).
        """
        check_view(T_CD)
        pose = matrix_to_pose(T_CD.detach().to(torch.float64).cpu(), check=False)
        tm, td = self.visibility_resolution
        for j, (p0, model) in enumerate(self._vis):
            d_ang = torch.remainder(pose[3:] - p0[3:] + 180.0, 360.0) - 180.0
            if bool((pose[:3] - p0[:3]).abs().max() <= tm) and bool(d_ang.abs().max() <= td):
                self._vis.append(self._vis.pop(j))  # least recently used first
                return model
        t_start = time.perf_counter()
        model = self.compute_visibility_model(T_CD)
        self.seconds_visibility += time.perf_counter() - t_start
        self._vis.append((pose, model))
        while len(self._vis) > self.cache_size:
            self._vis.pop(0)
        return model

    def compute_visibility_model(self, T_view: Tensor) -> tuple[Tensor, Tensor]:
        """The visibility model of exactly ``T_view`` (no reuse): see :meth:`visibility_model`."""
        check_view(T_view, "T_view")
        h = self.humanoid
        vdt = torch.float32
        cart = self.cartesian
        if self._vis_points is None:  # the joint-space samples' markers in {D}, drawn once
            jm = cart.joint_means.to(device=h.device, dtype=h.dtype)  # [K, N, M, J]
            L = cholesky_safe(cart.joint_covars.to(device=h.device, dtype=h.dtype))
            S = self.visibility_samples
            gen = torch.Generator(device=h.device).manual_seed(self.seed + 2)
            z = torch.randn(*jm.shape[:-1], S, jm.shape[-1], generator=gen, dtype=h.dtype, device=h.device)
            theta = jm.unsqueeze(-2) + torch.einsum("knmij,knmsj->knmsi", L, z)  # [K, N, M, S, J]
            self._vis_points = h.marker_positions(theta.reshape(-1, theta.shape[-1])).to(vdt)  # [K*N*M*S, n, 3]
            self._capsules = {k: (v.to(vdt) if isinstance(v, Tensor) and v.is_floating_point() else v)
                              for k, v in body_capsules(h).items()}
        K, N, M = cart.joint_means.shape[:3]
        cam = self.camera if self.camera.dtype == vdt else self.camera.to(dtype=vdt)
        vis = sight_culled_visibility(self._vis_points, T_view.to(device=h.device, dtype=vdt), cam, self._capsules)
        lp, lq = visibility_log_probs(vis.reshape(K, N, M, self.visibility_samples, -1))
        return lp.to(device=self.device, dtype=self.dtype), lq.to(device=self.device, dtype=self.dtype)
