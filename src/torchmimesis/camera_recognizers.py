"""Recognizers whose view is an input: :class:`CameraRecognizer` (``forward(uv, visible,
lengths, T_CD [B, 4, 4]) -> [B, K]``) and :class:`StreamingCameraRecognizer` (one frame per
call). The unscented sigma points of the {D}-space symbols are baked in; each call converts them
for its distinct views (rigid map, distorted projection, ray slopes or eq 8's angles, weighted
moments, the PSD projection of the unscented covariance, measurement noise, factorization) and
computes each view's visibility model from the baked-in joint-space samples' markers
(:mod:`torchmimesis.export_visibility`). Re-exported by :mod:`torchmimesis.recognizers`.

Strategy II's longitudes: each sigma point's longitude is unwrapped around the longitude of its
Gaussian's mean marker position, and the scored longitudes are measured from the circular mean
of the view's mean longitudes, as the library's conversion and scorer do, all computed in the
graph from the converted means; its residuals wrap, so it has no quadratic-feature form and every
row is scored by its residuals (as the view recognizer scores Strategy II).
"""
from __future__ import annotations

import math
from typing import Optional, Tuple

import torch
from torch import Tensor

from .export_kernels import (LOG_ZERO, HMMForward, MaskedGaussians, features, fold_mixture, mixture_blocks,
                             partial_embedded, partial_grouped, partial_schur, pixels_to_features, project,
                             quad_weights, residuals, wrap_angle)
from .export_visibility import sight_visibility, visibility_weights
from .inference import band_offsets
from .recognizer_base import State, _camera_buffers, _check_frames, _check_symbols, _dtype, _require, _Scoring, \
    symbols_fingerprint

__all__ = ["CameraRecognizer", "StreamingCameraRecognizer", "distinct_views"]


def distinct_views(T_CD: Tensor) -> Tuple[Tensor, Tensor]:
    """``T_CD [B, 4, 4]`` -> ``(first [U], slot [B])``: the first sequence of each distinct view
    (in order of first appearance) and each sequence's view among them. Graph-friendly (one
    ``[B, B]`` comparison and one ``nonzero``, ``U`` an unbacked size in an exported graph); a view
    with a NaN entry equals no other and is its own view."""
    B = T_CD.shape[0]
    Tf = T_CD.reshape(B, 16)
    eq = (Tf.unsqueeze(1) == Tf.unsqueeze(0)).all(-1)  # [B, B]
    ar = torch.arange(B, device=T_CD.device)
    first = torch.where(eq.diagonal(), eq.to(torch.long).argmax(1), ar)  # argmax: the first True
    is_first = first == ar
    uidx = is_first.nonzero().squeeze(1)
    slot = (torch.cumsum(is_first.to(torch.long), 0) - 1).index_select(0, first)
    return uidx, slot


def _visibility_samples(mim, humanoid) -> Tuple[Tensor, dict]:
    """The joint-space samples' marker positions ``[G S, n, 3]`` (float32) and the capsules of the
    library's visibility model, drawn as :meth:`~torchmimesis.view.ViewCache.compute_visibility_model`
    draws them (the same seed, so the same samples)."""
    from .gaussian import cholesky_safe
    from .occlusion import body_capsules
    h, cart, cfg = humanoid, mim.cartesian, mim.config
    jm = cart.joint_means.to(device=h.device, dtype=h.dtype)  # [K, N, M, J]
    L = cholesky_safe(cart.joint_covars.to(device=h.device, dtype=h.dtype))
    gen = torch.Generator(device=h.device).manual_seed(cfg.seed + 2)
    z = torch.randn(*jm.shape[:-1], cfg.visibility_samples, jm.shape[-1], generator=gen, dtype=h.dtype,
                    device=h.device)
    theta = jm.unsqueeze(-2) + torch.einsum("knmij,knmsj->knmsi", L, z)
    pts = h.marker_positions(theta.reshape(-1, theta.shape[-1])).to(torch.float32)
    return pts, body_capsules(h)


def _unscented_moments(y: Tensor, wm: Tensor, wc: Tensor, psd: bool, eps: float) -> Tuple[Tensor, Tensor]:
    """The weighted moments of the sigma points' images ``y [U, G, S, D]`` with the mean and
    covariance weights ``wm, wc [S]`` -> ``(mu [U, G, D], Sig [U, G, D, D])`` (the residuals taken
    from the first sigma point, the covariance symmetrized); with ``psd`` (a negative central
    weight, which can make the covariance indefinite) an indefinite covariance (an eigenvalue
    below ``-1e3 eps`` times the largest magnitude) is replaced by its PSD projection."""
    y0 = y[:, :, :1]
    ys = y - y0
    mus = torch.einsum("s,bgsd->bgd", wm, ys)
    mu = y0[:, :, 0] + mus
    yc = ys - mus.unsqueeze(2)
    Sig = (yc * wc[:, None]).transpose(-1, -2) @ yc
    Sig = 0.5 * (Sig + Sig.transpose(-1, -2))
    if psd:
        w, V = torch.linalg.eigh(Sig)
        tol = 1e3 * eps * w.abs().amax(-1)
        bad = w.amin(-1) < -tol
        rec = (V * w.clamp_min(0).unsqueeze(-2)) @ V.transpose(-1, -2)
        rec = 0.5 * (rec + rec.transpose(-1, -2))
        Sig = torch.where(bad[..., None, None], rec, Sig)
    return mu, Sig


def _noisy_precision(Sig: Tensor, noise_var: float) -> Tuple[Tensor, Tensor]:
    """Covariances ``Sig [..., D, D]`` plus the measurement noise ``noise_var I`` -> their
    precisions ``[..., D, D]`` (symmetrized) and log-determinants ``[...]``, by one Cholesky
    factorization each."""
    D = Sig.shape[-1]
    Sig = Sig + noise_var * torch.eye(D, dtype=Sig.dtype, device=Sig.device)
    L = torch.linalg.cholesky(0.5 * (Sig + Sig.transpose(-1, -2)))
    P = torch.cholesky_inverse(L)
    P = 0.5 * (P + P.transpose(-1, -2))
    logdet = 2.0 * torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1)
    return P, logdet


def _spherical_unwrapped(xc: Tensor, mc: Tensor) -> Tensor:
    """Eq 8 of the camera-frame marker positions ``xc [U, G, S, n, 3]`` -> ``[U, G, S, n, 3]``
    ``(rho, longitude, colatitude)``, each longitude unwrapped around the longitude of its
    Gaussian's mean marker position ``mc [U, G, n, 3]`` (within pi of it)."""
    lon0 = torch.atan2(mc[..., 1], mc[..., 0]).unsqueeze(2)  # [U, G, 1, n]
    px, py, pz = xc[..., 0], xc[..., 1], xc[..., 2]
    lon = torch.atan2(py, px)
    lon = lon0 + torch.remainder(lon - lon0 + math.pi, 2 * math.pi) - math.pi
    return torch.stack([torch.linalg.vector_norm(xc, dim=-1), lon, torch.atan2(torch.hypot(px, py), pz)], -1)


def _hidden_correction(out: Tensor, xc: Tensor, m: Tensor, slot: Tensor, Pmc: Tensor, P_u: Tensor,
                       log2pi: float) -> Tensor:
    """The exact marginal of partly observed frames from the joint density at the centre:
    ``log N_O(x_O) = log N(x_O, c_H) - log N(c_H | x_O)``, the conditional's precision the
    hidden block ``P_HH`` and its residual ``P_HH (c_H - m_H|O) = (P e)_H`` with ``e`` the frame
    (hidden dims at the centre ``c``) minus the mean. ``out [B, T, G]`` the joint log-densities
    of the centred frames ``xc [B, T, D]`` (0 where hidden), ``slot [B]`` each sequence's view,
    ``Pmc [U, G, D]`` the views' precisions times their centred means and ``P_u [U, G, D, D]``
    the views' precisions (float64), ``log2pi`` ``log(2 pi)`` -> ``out`` with its partly observed
    rows replaced.

    ``P e`` is one batched product per sequence in the scores' dtype (``O(G D^2)`` per frame;
    ``out`` carries that dtype's error already); the rows are then
    taken by their number ``h`` of hidden dims (a fixed loop over ``h = 2, 4, ..., D``: a marker
    hides both its coordinates), so each row factorizes only its own ``h x h`` hidden block
    per Gaussian, ``O(G h^3)``, with no loop over the data-dependent masks."""
    B, T, D = xc.shape
    G = P_u.shape[1]
    f64 = torch.float64
    mf = m.flatten(0, 1)
    n_hid = (~mf).sum(-1)  # [B T]
    flat = out.flatten(0, 1)
    Pt = P_u.to(xc.dtype).reshape(-1, G * D, D).transpose(1, 2).index_select(0, slot)  # [B, D, G D]
    Pe = torch.bmm(xc, Pt).view(B * T, G, D)
    slot_t = slot.repeat_interleave(T) if torch.jit.is_scripting() else \
        slot.unsqueeze(1).expand(B, T).reshape(-1)  # each row's view
    ga = torch.arange(G, device=xc.device).view(1, G, 1)
    hid_all = torch.argsort(mf.to(torch.int8), dim=1, stable=True)  # hidden dims first, in order
    for h in range(2, D + 1, 2):
        rows = (n_hid == h).nonzero().squeeze(1)
        u_of = slot_t.index_select(0, rows)
        hid = hid_all.index_select(0, rows)[:, :h]  # [R, h]
        hi = hid.unsqueeze(1)
        v = Pe[rows.view(-1, 1, 1), ga, hi].to(f64) - Pmc[u_of.view(-1, 1, 1), ga, hi]  # [R, G, h]
        Q = P_u[u_of.view(-1, 1, 1), :, hid.unsqueeze(2), hid.unsqueeze(1)].permute(0, 3, 1, 2)  # [R, G, h, h]
        # one identity block joins (the graph never factorizes an empty batch) and is dropped
        Q = torch.cat([Q, torch.eye(h, dtype=f64, device=xc.device).expand(1, G, h, h)], 0)
        v = torch.cat([v, torch.zeros(1, G, h, dtype=f64, device=xc.device)], 0)
        L = torch.linalg.cholesky(Q)
        y = torch.linalg.solve_triangular(L, v.unsqueeze(-1), upper=False).squeeze(-1)
        logdet_hh = 2.0 * torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1)
        corr = (0.5 * (y.square().sum(-1) - logdet_hh + h * log2pi))[:-1]
        val = flat.index_select(0, rows).to(f64) + corr
        if h == D:  # nothing observed: density 1
            val = torch.zeros_like(val)
        flat = flat.index_put((rows,), val.to(flat.dtype))
    return flat.view(B, T, G)


class _CameraScoring(_Scoring):
    """The {D}-space unscented sigma points of every Gaussian baked in; each call converts them for
    the given views (rigid map, the strategy's map, weighted moments, the PSD projection of the
    unscented covariance, measurement noise, factorization) and, with visibility evidence, tests
    the baked-in visibility samples against the view."""

    def _init_camera(self, symbols, humanoid, camera, strategy, dtype, options):
        from .conversion_cache import get_cache
        from .mimesis import Mimesis
        from .occlusion import OCCLUSION_TOL, SIGHT_MARGIN
        from .view import check_strategy, noise_for_strategy
        check_strategy(strategy)
        _check_symbols(symbols, type(self).__name__)
        options = dict(options)
        conv = options.pop("conversion", "unscented")
        if conv != "unscented":
            raise ValueError(f"conversion must be 'unscented' for a camera recognizer (its graph maps the "
                             f"unscented sigma points), got {conv!r}")
        if options.get("missing", "marginal") != "marginal":
            raise ValueError(f"missing must be 'marginal' for a camera recognizer, got {options['missing']!r}")
        mim = Mimesis(symbols, humanoid, camera, conversion="unscented", **options)
        cache = get_cache(mim.cartesian)
        if cache is None or cache.method != "unscented":
            raise ValueError("symbols: a camera recognizer needs joint-space symbols (it converts them "
                             "with the unscented transform and keeps the sigma points)")
        dt = _dtype(dtype, symbols)
        K, N, M = mim.cartesian.weights.shape
        G, S, Dx = cache.x_D.shape
        n = Dx // 3
        Dv = 2 * n
        hmm = HMMForward(mim.log_pi.to(dt), mim.log_A.to(dt), band_offsets(mim.log_A.to(dt)))
        placeholder = MaskedGaussians(torch.zeros(1, Dv, dtype=torch.float64), torch.eye(Dv, dtype=torch.float64)[None],
                                      torch.zeros(1, dtype=torch.float64), dtype=dt)
        _Scoring.__init__(self, placeholder, torch.log(mim.cartesian.weights), hmm, None, dt, mixture=False)
        f64 = dict(dtype=torch.float64, device=cache.x_D.device)
        # the sigma points' markers: the static ones (on the trunk, {D}'s own frame) sit at one point
        # in every sigma point of every Gaussian, so only the moving ones are kept per point
        from .cached_moments import marker_split
        moving, static = marker_split(cache.x_D)
        x4 = cache.x_D.to(**f64).reshape(G, S, n, 3)
        self.register_buffer("x_moving", x4.index_select(2, moving).contiguous())  # [G, S, n_moving, 3]
        self.register_buffer("x_static", x4[0, 0].index_select(0, static).contiguous())  # [n_static, 3]
        self.register_buffer("marker_order", torch.argsort(torch.cat([moving, static])))  # -> the markers' order
        wm = cache.wm.to(**f64).clone()
        wc = cache.wc.to(**f64).clone()
        self.register_buffer("wm", wm)
        self.register_buffer("wc", wc)
        self.psd = bool(float(wc[0]) < 0)
        self.circular = strategy == "II"
        if self.circular:  # the Gaussians' mean marker positions: each sigma point's longitude unwraps around them
            self.register_buffer("mean_D", mim.cartesian.means.to(**f64).reshape(G, n, 3).clone())
        else:
            self.register_buffer("mean_D", torch.zeros(1, 1, 3, **f64))
        circ = torch.zeros(Dv, dtype=torch.bool)
        if self.circular:
            circ[0::2] = True
        self.register_buffer("circ", circ)
        std = noise_for_strategy(strategy, mim.config.scoring_noise_px, camera)
        self.noise_var = float(std) ** 2
        _camera_buffers(self, camera, torch.float64)
        self.strategy = strategy
        self.n_markers = n
        self.names = list(mim.names)
        self.marker_names = list(humanoid.marker_names)
        self.eps = float(torch.finfo(torch.float64).eps)
        self.cut = 80.0 if dt == torch.float32 else 700.0
        self.register_buffer("log_w64", torch.log(mim.cartesian.weights.to(torch.float64)).clamp(min=LOG_ZERO))
        iu = torch.triu_indices(Dv, Dv)
        self.register_buffer("iu0", iu[0].clone())
        self.register_buffer("iu1", iu[1].clone())
        self.fingerprint = symbols_fingerprint(symbols)
        self.space = {"I": "image", "II": "spherical"}.get(strategy, "ray")
        self.visibility = bool(mim.config.visibility_evidence)
        self.vis_dtype = mim.cartesian.means.dtype  # the library's view model keeps its log-probabilities in it
        self.margin, self.tol = float(SIGHT_MARGIN), float(OCCLUSION_TOL)
        f32 = torch.float32
        if self.visibility:
            pts, caps = _visibility_samples(mim, humanoid)
            scale = float(caps.get("scale", 1.0))  # the margins are sized like the body, as in the library's test
            self.margin, self.tol = float(SIGHT_MARGIN) * scale, float(OCCLUSION_TOL) * scale
            same = (pts == pts[:1]).all(-1).all(0)  # the static markers: one point in every sample
            mov, sta = (~same).nonzero().squeeze(1), same.nonzero().squeeze(1)
            self.register_buffer("vis_points", pts.index_select(1, mov).contiguous())  # [G S, n_moving, 3] float32
            self.register_buffer("vis_static", pts[0].index_select(0, sta).contiguous())  # [n_static, 3]
            self.register_buffer("vis_order", torch.argsort(torch.cat([mov, sta])))
            self.register_buffer("cap_a", caps["a"].clone())
            self.register_buffer("cap_b", caps["b"].clone())
            self.register_buffer("cap_radius", caps["radius"].to(f32).clone())
            self.register_buffer("cap_free", (~caps["attached"]).clone())
            self.register_buffer("cap_extra", caps["extra_D"].to(f32).clone())
        else:
            for name in ("vis_points", "vis_static", "vis_order", "cap_a", "cap_b", "cap_radius", "cap_free",
                         "cap_extra"):
                self.register_buffer(name, torch.zeros(1, dtype=f32 if name in ("vis_points", "vis_static", "cap_radius",
                                                                                "cap_extra") else torch.long))
        self.register_buffer("vfocal", self.focal.to(f32).clone())
        self.register_buffer("vpixel_size", self.pixel_size.to(f32).clone())
        self.register_buffer("vcenter", self.center.to(f32).clone())
        self.register_buffer("vkappa", self.kappa.to(f32).clone())
        w_, h_ = camera.image_size
        self.register_buffer("image_wh", torch.tensor([float(w_), float(h_)], dtype=f32))
        self.options = dict(mim_options(mim), strategy=strategy)
        return mim

    @torch.jit.unused
    def check_views(self, T_CD: Tensor) -> None:
        """Raise ValueError when a view ``T_CD [B, 4, 4]`` puts a sigma point's marker on or behind
        the camera plane in Strategy I or the ray form (the graph itself would give NaN scores
        there), or holds NaN or inf."""
        T = T_CD.to(torch.float64)
        if not bool(torch.isfinite(T).all()):
            raise ValueError("T_CD contains NaN or inf")
        if self.circular:
            return
        z = torch.einsum("bj,gsnj->bgsn", T[:, 2, :3], self.x_moving) + T[:, 2, 3][:, None, None, None]
        zs = torch.einsum("bj,nj->bn", T[:, 2, :3], self.x_static) + T[:, 2, 3][:, None]
        z = torch.cat([z.flatten(1), zs], 1)
        if not bool((z > 0).all()):
            raise ValueError(f"T_CD: {int((z <= 0).sum())} marker position(s) of the symbols' sigma points lie "
                             f"on or behind the camera plane (z <= 0); the view must put the demonstrator in "
                             f"front of the camera")

    def view_gaussians(self, T_CD: Tensor) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
        """``T_CD [U, 4, 4]`` -> ``(mu [U, G, D], P [U, G, D, D], logdet [U, G], ref [U, D])`` in the
        strategy's space (float64), noise included; Strategy II's longitudes measured from ``ref``
        (the circular mean of the view's mean longitudes; 0 elsewhere)."""
        T = T_CD.to(torch.float64)
        R, t = T[:, :3, :3], T[:, :3, 3]
        xm = torch.einsum("bij,gsnj->bgsni", R, self.x_moving) + t[:, None, None, None, :]
        xs = torch.einsum("bij,nj->bni", R, self.x_static) + t[:, None, :]
        U, G, S = xm.shape[0], xm.shape[1], xm.shape[2]
        xc = torch.cat([xm, xs[:, None, None].expand(U, G, S, xs.shape[1], 3)], 3).index_select(3, self.marker_order)
        if self.strategy == "I":
            y = project(xc, self.focal, self.pixel_size, self.center, self.kappa)
        elif self.strategy == "ray":
            y = xc[..., :2] / xc[..., 2:3]
        else:  # eq 8, each longitude unwrapped around its Gaussian's mean marker position's
            mc = torch.einsum("bij,gnj->bgni", R, self.mean_D) + t[:, None, None, :]  # [U, G, n, 3]
            y = _spherical_unwrapped(xc, mc)
        mu, Sig = _unscented_moments(y.flatten(-2), self.wm, self.wc, self.psd, self.eps)  # y: [U, G, S, d n]
        if self.circular:  # rho is never observed: its marginal drops its rows and columns
            keep = torch.arange(Sig.shape[-1], device=Sig.device)
            keep = keep[keep % 3 != 0]
            mu = mu.index_select(-1, keep)
            Sig = Sig.index_select(-2, keep).index_select(-1, keep)
        D = Sig.shape[-1]
        P, logdet = _noisy_precision(Sig, self.noise_var)
        ref = torch.zeros(mu.shape[0], D, dtype=mu.dtype, device=mu.device)
        if self.circular:
            c = torch.atan2(torch.sin(mu).mean(1), torch.cos(mu).mean(1))  # [U, D]
            ref = torch.where(self.circ, c, ref)
            mu = torch.where(self.circ, wrap_angle(mu - ref.unsqueeze(1)), mu)
        return mu, P, logdet, ref

    def views_visibility(self, T_CD: Tensor) -> Tuple[Tensor, Tensor]:
        """``T_CD [U, 4, 4]`` -> the views' visibility evidence ``(vis_w [U, n, G], vis_c [U, G])``
        float64 (a frame's is ``seen [n] @ vis_w + vis_c``): the samples tested in a fixed number
        of chunks (a few thousand configurations each), all views at once."""
        mov = self.vis_points
        P = mov.shape[0]
        step = -(-P // max(1, -(-P // 2048)))  # chunks of at most 2048, a fixed count
        parts = []
        for s0 in range(0, P, step):
            p = mov[s0:s0 + step]
            p = torch.cat([p, self.vis_static.unsqueeze(0).expand(p.shape[0], self.vis_static.shape[0], 3)], 1)
            parts.append(sight_visibility(p.index_select(1, self.vis_order), T_CD, self.vfocal, self.vpixel_size, self.vcenter,
                                          self.vkappa, self.image_wh, self.cap_a, self.cap_b, self.cap_radius,
                                          self.cap_free, self.cap_extra, self.margin, self.tol))
        return visibility_weights(torch.cat(parts, 1), self.K * self.N * self.M, 0.5, self.vis_dtype)

    def _prep(self, x: Tensor, m: Tensor, ref: Tensor) -> Tensor:
        """Frames ``x, m [..., D]`` zeroed where hidden, float64, Strategy II's longitudes measured
        from ``ref`` (broadcast against x)."""
        xf = torch.where(m, x, torch.zeros_like(x)).to(torch.float64)
        if self.circular:
            xf = torch.where(self.circ, wrap_angle(xf - ref), xf)
        return xf

    def _circular_rows(self, xf: Tensor, m: Tensor, mu: Tensor, P: Tensor, logdet: Tensor) -> Tensor:
        """Strategy II, one view: prepared rows ``xf, m [r, D]`` -> component log-densities ``[r, G]``
        (float64): every row by its wrapped residuals, the partly observed ones by the exact marginal."""
        r = residuals(xf, torch.ones_like(m), mu.unsqueeze(0), self.circ)
        q = (torch.einsum("rgd,gde->rge", r, P) * r).sum(-1)
        out = -0.5 * (q + logdet + mu.shape[-1] * self.gauss.log2pi)
        rows = (~m).any(-1).nonzero().squeeze(1)
        mp = m.index_select(0, rows)
        part = partial_grouped(xf.index_select(0, rows), mp, mu.unsqueeze(0), P.unsqueeze(0), logdet.unsqueeze(0),
                               self.circ, self.gauss.log2pi)
        return out.index_put((rows,), part)

    def _mix(self, comp: Tensor, m: Tensor, vw: Optional[Tensor], vc: Optional[Tensor]) -> Tensor:
        """Component log-densities ``comp [r, G]`` float64 of rows with ``m [r, D]`` -> ``[r, K N]``
        (the visibility evidence and the weights added, the mixture's logsumexp)."""
        if vw is not None and vc is not None:
            comp = comp + m[:, 0::2].to(torch.float64) @ vw + vc
        z = (comp + self.log_w64.reshape(-1)).view(comp.shape[0], self.K * self.N, self.M)
        mx = z.amax(-1, keepdim=True)
        return (torch.log(torch.exp((z - mx).clamp(min=-self.cut)).sum(-1)) + mx.squeeze(-1)).to(self.log_w.dtype)

    def view_components(self, x: Tensor, m: Tensor, T_CD: Tensor) -> Tensor:
        """``x, m [B, T, D]`` under the views ``T_CD [B, 4, 4]`` -> ``[B, T, K, N, M]`` (the
        visibility evidence included): each distinct view converted once, its Gaussians gathered
        per sequence, with no loop over views or masks (the ``torch.export`` form, and the
        streaming one). Strategies I and ray: every frame by one product of its features (hidden
        dims at the centre), a partly observed one then corrected by :func:`_hidden_correction`;
        Strategy II: by wrapped residuals, partly observed frames by one factorization each."""
        B, T, D = x.shape
        uidx, slot = distinct_views(T_CD)
        Tu = T_CD.index_select(0, uidx)
        mu_u, P_u, ld_u, ref_u = self.view_gaussians(Tu)
        g = self.gauss
        dt = self.log_w.dtype
        if self.circular:
            mu, logdet, ref = mu_u.index_select(0, slot), ld_u.index_select(0, slot), ref_u.index_select(0, slot)
            P = P_u.index_select(0, slot)
            xf = self._prep(x, m, ref.unsqueeze(1))  # [B, T, D]
            r = wrap_angle(xf.unsqueeze(2) - mu.unsqueeze(1))
            r = torch.where(self.circ, r, xf.unsqueeze(2) - mu.unsqueeze(1))  # [B, T, G, D]
            q = (torch.einsum("btgd,bgde->btge", r, P) * r).sum(-1)
            out = -0.5 * (q + logdet.unsqueeze(1) + D * g.log2pi)  # [B, T, G] float64
            out = out.flatten(0, 1)
            mf = m.flatten(0, 1)
            rows = (~mf).any(-1).nonzero().squeeze(1)
            b_of = torch.div(rows, T, rounding_mode="floor")
            mp = mf.index_select(0, rows)
            xp = self._prep(x.flatten(0, 1).index_select(0, rows), mp, ref.index_select(0, b_of))
            part = partial_embedded(xp, mp, mu.index_select(0, b_of), P.index_select(0, b_of),
                                    logdet.index_select(0, b_of), self.circ, g.log2pi, True)
            out = out.index_put((rows,), part.to(out.dtype)).view(B, T, -1)
        else:  # the weights per distinct view, gathered per sequence
            Wq_u, centre_u = quad_weights(mu_u, P_u, ld_u, self.iu0, self.iu1, g.log2pi)
            centre = centre_u.index_select(0, slot)
            xc = torch.where(m, x.to(torch.float64) - centre.unsqueeze(1), torch.zeros((), dtype=torch.float64,
                                                                                   device=x.device)).to(dt)
            out = torch.bmm(features(xc, self.iu0, self.iu1), Wq_u.to(dt).index_select(0, slot))  # [B, T, G]
            Pmc_u = (P_u @ (mu_u - centre_u.unsqueeze(1)).unsqueeze(-1)).squeeze(-1)  # [U, G, D]
            out = _hidden_correction(out, xc, m, slot, Pmc_u, P_u, g.log2pi)
        if self.visibility:
            vw, vc = self.views_visibility(Tu)
            out = out.to(torch.float64) + torch.bmm(m[:, :, 0::2].to(torch.float64), vw.index_select(0, slot)) \
                + vc.index_select(0, slot).unsqueeze(1)
        return out.to(dt).reshape(B, T, self.K, self.N, self.M)

    def scores_by_view(self, x: Tensor, m: Tensor, lengths: Tensor, T_CD: Tensor) -> Tensor:
        """Eagerly and in TorchScript: ``x, m [B, T, D]``, ``lengths [B]``, ``T_CD [B, 4, 4]`` ->
        ``[B, K]``, the symbols converted once per distinct view, then each view's sequences
        scored as a :class:`ViewRecognizer` scores them (frames time-major in cache-sized
        blocks of one product, the weights and the visibility evidence folded in; partly observed
        frames by mask group, :func:`partial_schur`; Strategy II by its wrapped residuals)."""
        B, T, D = x.shape
        K, N, M = self.K, self.N, self.M
        dt = self.log_w.dtype
        g = self.gauss
        uidx, slot = distinct_views(T_CD)
        Tu = T_CD.index_select(0, uidx)
        mu, P, logdet, ref = self.view_gaussians(Tu)
        pad = (torch.arange(T, device=x.device).unsqueeze(1) >= lengths.unsqueeze(0)).unsqueeze(-1)  # [T, B, 1]
        mt = m.transpose(0, 1)
        xt = torch.where(mt & ~pad, x.transpose(0, 1), torch.zeros((), dtype=x.dtype, device=x.device))
        mt = mt | pad
        lb = torch.zeros(T, B, K * N, dtype=dt, device=x.device)
        for u in range(uidx.shape[0]):
            seqs = (slot == u).nonzero().squeeze(1)
            xu = xt.index_select(1, seqs).reshape(-1, D)
            mu_ = mt.index_select(1, seqs).reshape(-1, D)
            vw: Optional[Tensor] = None
            vc: Optional[Tensor] = None
            if self.visibility:
                vw_u, vc_u = self.views_visibility(Tu[u:u + 1])
                vw, vc = vw_u[0], vc_u[0]
            if self.circular:
                comp = self._circular_rows(self._prep(xu, mu_, ref[u]), mu_, mu[u], P[u], logdet[u])
                out = self._mix(comp, mu_, vw, vc)
            else:
                Wq, centre = quad_weights(mu[u], P[u], logdet[u], self.iu0, self.iu1, g.log2pi)
                W = fold_mixture(Wq, self.log_w64, vw, vc).to(dt)
                vis_rows: Optional[Tensor] = None
                if self.visibility:
                    vis_rows = mu_[:, 0::2].to(dt)
                out = mixture_blocks(xu.to(dt) - centre.to(dt), vis_rows, W, self.iu0, self.iu1, M, self.cut)
                rows = (~mu_).any(-1).nonzero().squeeze(1)
                mp = mu_.index_select(0, rows)
                xp = torch.where(mp, xu.index_select(0, rows), torch.zeros((), dtype=xu.dtype, device=x.device))
                part = partial_schur(xp.to(torch.float64), mp, mu[u], P[u], logdet[u], self.log_w64, vw, vc,
                                     g.log2pi, dt, self.cut)
                out = out.index_put((rows,), part)
            lb.index_copy_(1, seqs, out.view(T, -1, K * N))
        return self.hmm.forward_tb(lb.view(T, B, K, N), lengths)

    def features(self, uv: Tensor, visible: Tensor) -> Tuple[Tensor, Tensor]:
        return pixels_to_features(uv, visible, self.strategy, self.focal, self.pixel_size, self.center, self.kappa)


def mim_options(mim) -> dict:
    """The options of a :class:`~torchmimesis.mimesis.Mimesis` that a camera recognizer's scores
    depend on (recorded in its sidecar)."""
    c = mim.config
    return {"noise_px": float(c.noise_px), "scoring_noise_px": float(c.scoring_noise_px),
            "min_noise_px": float(c.min_noise_px), "conversion": c.conversion,
            "visibility_evidence": bool(c.visibility_evidence), "visibility_samples": int(c.visibility_samples),
            "seed": int(c.seed), "missing": c.missing}


class CameraRecognizer(_CameraScoring):
    """One file for every view: the symbols' {D}-space sigma points are converted inside the graph.

    Args:
        symbols: joint-space ProtoSymbols (converted to {D} once, unscented, sigma points kept).
        humanoid, camera: the demonstrator model and the camera.
        strategy: "I" (pixels), "II" (eq 8's angles) or "ray".
        dtype: of the scores (the conversion runs in float64, the visibility test in float32).
        options: :class:`~torchmimesis.mimesis.MimesisConfig` fields (``noise_px``,
            ``visibility_evidence``, ``visibility_samples``, ``seed``, ...); the conversion is
            unscented (``conversion="unscented"`` may be given), ``missing`` is "marginal".

    ``forward(uv [B, T, K_m, 2], visible [B, T, K_m], lengths [B], T_CD [B, 4, 4]) -> [B, K]``,
    equal to :class:`ViewRecognizer` with ``conversion="unscented"`` (and the same options) at
    each sequence's view, visibility evidence included. Each distinct view of a batch is
    converted once.
    """

    def __init__(self, symbols, humanoid, camera, strategy: str = "I", dtype: Optional[torch.dtype] = None,
                 **options):
        self._init_camera(symbols, humanoid, camera, strategy, dtype, options)

    def forward(self, uv: Tensor, visible: Tensor, lengths: Tensor, T_CD: Tensor) -> Tensor:
        x, m = self.features(uv, visible)
        _check_frames(x, m, lengths, 2 * self.n_markers)
        _require(T_CD.dim() == 3 and T_CD.shape[0] == x.shape[0] and T_CD.shape[1] == 4 and T_CD.shape[2] == 4,
                 "T_CD must have shape [B, 4, 4]")
        if torch.jit.is_scripting():
            return self.scores_by_view(x, m, lengths, T_CD)
        if torch.compiler.is_compiling():
            comp = self.view_components(x, m, T_CD)
            pad = torch.arange(x.shape[1], device=x.device).unsqueeze(0) >= lengths.unsqueeze(1)
            comp = comp.masked_fill(pad[:, :, None, None, None], 0.0)
            log_b = torch.logsumexp(comp + self.log_w, dim=-1)
            return self.hmm(log_b, lengths)
        return self.scores_by_view(x, m, lengths, T_CD)


class StreamingCameraRecognizer(_CameraScoring):
    """:class:`CameraRecognizer` one frame at a time: ``forward(uv_t [B, K_m, 2], visible_t [B, K_m],
    T_CD [B, 4, 4], state) -> (scores [B, K], state)`` (the view is converted, and with visibility
    evidence tested against the visibility samples, every call: about a third of a second per
    distinct view for the bundled symbols; ``visibility_evidence=False`` for a fast stream)."""

    def __init__(self, symbols, humanoid, camera, strategy: str = "I", dtype: Optional[torch.dtype] = None,
                 **options):
        self._init_camera(symbols, humanoid, camera, strategy, dtype, options)

    @torch.jit.export
    def init_state(self, B: int) -> State:
        return self.zero_state(B)

    def forward(self, uv_t: Tensor, visible_t: Tensor, T_CD: Tensor, state: State) -> Tuple[Tensor, State]:
        x, m = self.features(uv_t, visible_t)
        _require(T_CD.dim() == 3 and T_CD.shape[0] == x.shape[0], "T_CD must have shape [B, 4, 4]")
        comp = self.view_components(x.unsqueeze(1), m.unsqueeze(1), T_CD)[:, 0]
        return self.advance(torch.logsumexp(comp + self.log_w, dim=-1), state)


