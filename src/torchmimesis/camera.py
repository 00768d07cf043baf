"""Pinhole camera with the paper's one-parameter division-model distortion (eq 2-8).

Frames and units: camera frame {C} with x right, y down, z forward along the optical axis, in
metres; image pixels (u, v) with u to the right and v down. Pixel *centres* have integer
coordinates: (0, 0) is the centre of the top-left pixel and the image covers
u in [-0.5, W - 0.5), v in [-0.5, H - 0.5).

Projection (eq 2-4). A point p = (x, y, z) hits the projection plane at distance `focal` in
(dx, dy) = focal * (x, y) / z (metres on the plane, the ideal pinhole image). The division model
distorts the plane radius r = |(dx, dy)| into rd with r = rd / (1 + kappa rd^2) (eq 6); the paper's
eq 3-4 is its closed-form inverse,

    (u - cu) * su = 2 dx / (1 + sqrt(1 - 4 kappa r^2)),   likewise for v,

so backprojection (eq 5-7) is exact: (dx, dy) = (ut, vt) / (1 + kappa (ut^2 + vt^2)) with
(ut, vt) = (su (u - cu), sv (v - cv)). kappa < 0 is barrel distortion (wide angle); kappa > 0 is
pincushion. Domains:

* kappa > 0: projection needs 1 - 4 kappa r^2 >= 0 (the plane disc r <= 1 / (2 sqrt(kappa)));
  every pixel backprojects.
* kappa < 0: every point in front of the camera projects (into the disc rd < 1 / sqrt(-kappa));
  a pixel backprojects only inside that disc (1 + kappa rd^2 > 0).

Points at or behind the plane z = 0 never project. By default the functions raise ValueError on
points (or pixels) outside their domain; with ``check=False`` they return NaN there instead (and
keep finite gradients elsewhere), so batched callers can mask those entries with `in_view`.

Everything is differentiable (in the points and in the camera parameters) and runs on any device;
the camera's tensors must share the input's dtype and device (`Camera.to`).
"""
from __future__ import annotations

import math

import numpy as np
import torch

from .checks import check_float_dtype, check_int

__all__ = ["Camera", "cartesian_to_spherical", "spherical_to_cartesian",
           "project_points", "backproject_pixels"]


def _check_last(x, n, name):
    """x: a real floating-point tensor [..., n] (complex, integer and bool refused)."""
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")
    if not x.is_floating_point():
        raise TypeError(f"{name}: expected a real floating-point tensor, got dtype {x.dtype}")
    if x.ndim < 1 or x.shape[-1] != n:
        raise ValueError(f"{name}: expected shape [..., {n}], got {list(x.shape)}")


def project_points(p, focal, pixel_size, center, kappa, check=True):
    """Project camera-frame points to distorted pixels (paper eq 2-4), as a pure function.

    Args:
        p: [..., 3] points in {C} (metres).
        focal: scalar tensor, focal length alpha (metres).
        pixel_size: [2] (su, sv) metres per pixel.
        center: [2] (cu, cv) principal point in pixels.
        kappa: scalar tensor, division-model distortion (1/m^2 on the projection plane).
        check: raise ValueError on points outside the domain (else NaN there).

    Returns:
        [..., 2] pixels (u, v).
    """
    _check_last(p, 3, "p")
    z = p[..., 2]
    front = z > 0
    zs = torch.where(front, z, torch.ones_like(z))
    dxy = focal * p[..., :2] / zs[..., None]                       # eq 2, metres on the plane
    r2 = (dxy * dxy).sum(-1)
    disc = 1 - 4 * kappa * r2
    ok = front & (disc >= 0)
    if check and not bool(ok.all()):
        nb, nd = int((~front).sum()), int((front & (disc < 0)).sum())
        msg = []
        if nb:
            msg.append(f"{nb} point(s) at or behind the camera (z <= 0)")
        if nd:
            msg.append(f"{nd} point(s) outside the projectable disc r <= 1/(2 sqrt(kappa)) = "
                       f"{float(0.5 / math.sqrt(float(kappa))):.4g} m on the projection plane "
                       f"(kappa = {float(kappa):.4g} > 0)")
        raise ValueError("p: cannot project " + " and ".join(msg)
                         + "; need z > 0 (and 1 - 4 kappa r^2 >= 0); use in_view() to mask them")
    q = torch.sqrt(torch.where(ok, disc, torch.ones_like(disc)))
    uv = 2 * dxy / ((1 + q)[..., None] * pixel_size) + center      # eq 3-4
    if not check:
        uv = torch.where(ok[..., None], uv, torch.full_like(uv, float("nan")))
    return uv


def backproject_pixels(uv, focal, pixel_size, center, kappa, check=True):
    """Backproject distorted pixels to rays on the plane z = focal (paper eq 5-7), pure function.

    Args:
        uv: [..., 2] pixels.
        focal, pixel_size, center, kappa: as in `project_points`.
        check: raise ValueError on pixels outside the backprojectable disc (kappa < 0).

    Returns:
        [..., 3] rays (dx, dy, focal); any positive multiple is a point seen at uv.
    """
    _check_last(uv, 2, "uv")
    t = (uv - center) * pixel_size                                  # eq 5
    den = 1 + kappa * (t * t).sum(-1)                               # eq 6
    ok = den > 0
    if check and not bool(ok.all()):
        raise ValueError(
            f"uv: {int((~ok).sum())} pixel(s) lie outside the backprojectable disc of radius "
            f"1/sqrt(-kappa) = {float(1 / math.sqrt(-float(kappa))):.4g} m on the sensor "
            f"(kappa = {float(kappa):.4g}); their rays would not point in front of the camera")
    den = torch.where(ok, den, torch.ones_like(den))
    dxy = t / den[..., None]
    if not check:
        dxy = torch.where(ok[..., None], dxy, torch.full_like(dxy, float("nan")))
    f = torch.broadcast_to(focal, dxy.shape[:-1]).to(dxy.dtype)
    return torch.cat([dxy, f[..., None]], dim=-1)                   # eq 7 with k = 1


def cartesian_to_spherical(p: torch.Tensor, positive_longitude: bool = False) -> torch.Tensor:
    """Cartesian to spherical coordinates (paper eq 8, with atan2).

    rho = |p| >= 0; longitude theta = atan2(y, x) in (-pi, pi] (or [0, 2 pi) with
    ``positive_longitude=True``, the paper's range); colatitude phi = atan2(sqrt(x^2 + y^2), z) in
    [0, pi] (angle from the +z axis, the optical axis in {C}). On the z axis theta is 0 and its
    gradient is undefined (theta is ill-conditioned near the optical axis).

    Args:
        p: [..., 3] points.
        positive_longitude: wrap theta into [0, 2 pi).

    Returns:
        [..., 3] (rho, theta, phi).
    """
    _check_last(p, 3, "p")
    x, y, z = p.unbind(-1)
    rho = torch.linalg.vector_norm(p, dim=-1)
    theta = torch.atan2(y, x)
    if positive_longitude:
        theta = torch.remainder(theta, 2 * math.pi)
    phi = torch.atan2(torch.hypot(x, y), z)
    return torch.stack([rho, theta, phi], dim=-1)


def spherical_to_cartesian(s: torch.Tensor) -> torch.Tensor:
    """Inverse of `cartesian_to_spherical`: [..., 3] (rho, theta, phi) -> [..., 3] (x, y, z)."""
    _check_last(s, 3, "s")
    rho, theta, phi = s.unbind(-1)
    sp = torch.sin(phi)
    return torch.stack([rho * sp * torch.cos(theta), rho * sp * torch.sin(theta),
                        rho * torch.cos(phi)], dim=-1)


class Camera:
    """Calibrated camera: focal length, pixel size, principal point, distortion kappa, image size.

    Args:
        focal: focal length alpha in metres (distance from the optical centre to the plane).
        pixel_size: (su, sv) metres per pixel, or one float for square pixels.
        center: (cu, cv) principal point in pixels.
        kappa: division-model distortion in 1/m^2 on the projection plane (< 0: barrel).
        image_size: (width, height) in pixels.
        dtype, device: of the parameter tensors (inputs must match them).

    Tensors: `.focal` [], `.pixel_size` [2], `.center` [2], `.kappa` [] (set `requires_grad` on
    them to differentiate with respect to the calibration).
    """

    def __init__(self, focal, pixel_size, center, kappa, image_size, dtype=torch.float64,
                 device="cpu"):
        dtype = dtype if dtype is not None else torch.float64
        check_float_dtype(dtype)
        try:
            device = torch.empty(0, device=device).device
        except (RuntimeError, TypeError) as exc:
            raise ValueError(f"device: cannot use {device!r} ({exc})") from None

        def tens(v, n, name):
            if isinstance(v, torch.Tensor):
                kind = "b" if v.dtype == torch.bool else "c" if v.is_complex() else "f"
            else:
                try:
                    kind = np.asarray(v).dtype.kind
                except (TypeError, ValueError):
                    kind = "O"
                if isinstance(v, (list, tuple)) and any(isinstance(e, (bool, np.bool_)) for e in v):
                    kind = "b"      # NumPy would read (5e-6, True) as two floats
            if kind not in "fiu":    # bool, complex, strings and objects are refused
                raise TypeError(f"{name}: expected {'2 real numbers' if n == 2 else 'a real number'}, got {v!r}")
            t = torch.as_tensor(v, dtype=dtype, device=device)
            if n == 2 and t.ndim == 0:
                t = t.expand(2).clone()
            if t.shape != ((2,) if n == 2 else ()):
                raise ValueError(f"{name}: expected {'2 values' if n == 2 else 'a scalar'}, "
                                 f"got shape {list(t.shape)}")
            if not bool(torch.isfinite(t).all()):
                raise ValueError(f"{name}: expected finite values, got {t.tolist()}")
            return t

        self.focal = tens(focal, 1, "focal")
        self.pixel_size = tens(pixel_size, 2, "pixel_size")
        self.center = tens(center, 2, "center")
        self.kappa = tens(kappa, 1, "kappa")
        if float(self.focal) <= 0:
            raise ValueError(f"focal: expected a positive focal length (m), got {float(self.focal)}")
        if bool((self.pixel_size <= 0).any()):
            raise ValueError(f"pixel_size: expected positive sizes (m), got {self.pixel_size.tolist()}")
        if isinstance(image_size, (str, bytes)) or not isinstance(image_size, (tuple, list)) or len(image_size) != 2:
            raise TypeError(f"image_size: expected (width, height) integers, got {image_size!r}")
        w, h = (check_int(s, f"image_size ({nm})", low=1) for s, nm in zip(image_size, ("width", "height")))
        self.image_size = (w, h)

    # ------------------------------------------------------------------ construction
    @classmethod
    def default(cls, dtype=torch.float64, device="cpu") -> "Camera":
        """The bundled 640x480 wide-angle camera (strong barrel distortion).

        focal 0.9 mm, square 5 um pixels (focal = 180 px), principal point (319.5, 239.5) at the
        image centre, kappa = -1.8e5 1/m^2 (-4.5e-6 per px^2). Half fields of view: about 61 deg
        vertically, 73 deg horizontally, 83 deg to the corners; backprojection is valid out to
        471 px from the centre, beyond the corners (400 px). A 1.7 m demonstrator (Humanoid.default)
        at each of the paper's three views (`PAPER_VIEWS` in `rigid.py`) is in the image: all 16
        markers at the zero pose, nearly all of them at random joint configurations.
        """
        return cls(focal=0.9e-3, pixel_size=(5e-6, 5e-6), center=(319.5, 239.5), kappa=-1.8e5,
                   image_size=(640, 480), dtype=dtype, device=device)

    def to(self, device=None, dtype=None) -> "Camera":
        """A copy with parameter tensors on `device` / in `dtype` (None keeps the current one)."""
        dtype = check_float_dtype(dtype if dtype is not None else self.dtype)
        device = device if device is not None else self.device
        try:
            device = torch.empty(0, device=device).device
        except (RuntimeError, TypeError) as exc:
            raise ValueError(f"device: cannot use {device!r} ({exc})") from None
        cam = Camera.__new__(Camera)
        cam.focal = self.focal.to(device=device, dtype=dtype)
        cam.pixel_size = self.pixel_size.to(device=device, dtype=dtype)
        cam.center = self.center.to(device=device, dtype=dtype)
        cam.kappa = self.kappa.to(device=device, dtype=dtype)
        cam.image_size = self.image_size
        return cam

    @property
    def dtype(self):
        return self.focal.dtype

    @property
    def device(self):
        return self.focal.device

    def __repr__(self):
        return (f"Camera(focal={float(self.focal):.6g}, pixel_size={self.pixel_size.tolist()}, "
                f"center={self.center.tolist()}, kappa={float(self.kappa):.6g}, "
                f"image_size={self.image_size}, dtype={self.dtype}, device={self.device})")

    def _check(self, x, n, name):
        _check_last(x, n, name)
        if x.device != self.device:
            raise ValueError(f"{name}: is on {x.device} but the camera is on {self.device}; "
                             f"use camera.to(device=...)")
        if x.dtype != self.dtype:
            raise TypeError(f"{name}: has dtype {x.dtype} but the camera has {self.dtype}; "
                            f"use camera.to(dtype=...)")

    # ------------------------------------------------------------------ geometry
    def project(self, p: torch.Tensor, check: bool = True) -> torch.Tensor:
        """Distorted pixel of each point (eq 2-4).

        Args:
            p: [..., 3] points in {C} (metres).
            check: raise ValueError for points behind the camera or (kappa > 0) outside the
                projectable disc; with False those entries are NaN.

        Returns:
            [..., 2] pixels (u, v).
        """
        self._check(p, 3, "p")
        if check and not bool(torch.isfinite(p).all()):
            raise ValueError("p: expected finite coordinates, found NaN or inf")
        return project_points(p, self.focal, self.pixel_size, self.center, self.kappa, check)

    def backproject(self, uv: torch.Tensor, check: bool = True) -> torch.Tensor:
        """Ray of each pixel (eq 5-7), scaled so that z = focal.

        Args:
            uv: [..., 2] pixels.
            check: raise ValueError for pixels outside the backprojectable disc (kappa < 0);
                with False those rays are NaN.

        Returns:
            [..., 3] rays (dx, dy, focal) in {C}; `project(k * ray) == uv` for every k > 0.
        """
        self._check(uv, 2, "uv")
        if check and not bool(torch.isfinite(uv).all()):
            raise ValueError("uv: expected finite pixels, found NaN or inf")
        return backproject_pixels(uv, self.focal, self.pixel_size, self.center, self.kappa, check)

    def in_view(self, p: torch.Tensor) -> torch.Tensor:
        """True where a point is in front of the camera (z > 0), projectable, and its pixel lies
        inside the image (u in [-0.5, W - 0.5), v in [-0.5, H - 0.5)). NaN points are False.

        Args:
            p: [..., 3] points in {C}.

        Returns:
            bool [...].
        """
        self._check(p, 3, "p")
        with torch.no_grad():
            uv = project_points(p, self.focal, self.pixel_size, self.center, self.kappa, check=False)
            w, h = self.image_size
            u, v = uv[..., 0], uv[..., 1]
            return (u >= -0.5) & (u < w - 0.5) & (v >= -0.5) & (v < h - 0.5)   # NaN -> False

    def pixel_in_image(self, uv: torch.Tensor) -> torch.Tensor:
        """bool [...]: pixel [..., 2] lies inside the image (NaN -> False)."""
        self._check(uv, 2, "uv")
        w, h = self.image_size
        u, v = uv[..., 0], uv[..., 1]
        return (u >= -0.5) & (u < w - 0.5) & (v >= -0.5) & (v < h - 0.5)

    def undistort_pixels(self, uv: torch.Tensor, check: bool = True) -> torch.Tensor:
        """Distorted pixels [..., 2] -> ideal pinhole pixels [..., 2] of `intrinsic_matrix`.

        The ideal pixel is (dx / su + cu, dy / sv + cv): what a distortion-free camera with the same
        focal length, pixel size and principal point would see (input for OpenCV's solvePnP with
        zero distortion coefficients).
        """
        ray = self.backproject(uv, check=check)
        return ray[..., :2] / self.pixel_size + self.center

    def distort_pixels(self, uv_ideal: torch.Tensor, check: bool = True) -> torch.Tensor:
        """Inverse of `undistort_pixels`: ideal pinhole pixels [..., 2] -> distorted pixels (with
        ``check``, NaN / inf pixels and pixels outside the projectable disc raise ValueError)."""
        self._check(uv_ideal, 2, "uv_ideal")
        if check and not bool(torch.isfinite(uv_ideal).all()):
            raise ValueError(f"uv_ideal: {int((~torch.isfinite(uv_ideal)).sum())} NaN or inf value(s); need finite "
                             "pixels (or check=False for NaN where they cannot be distorted)")
        d = (uv_ideal - self.center) * self.pixel_size
        p = torch.cat([d, torch.broadcast_to(self.focal, d.shape[:-1])[..., None]], -1)
        return project_points(p, self.focal, self.pixel_size, self.center, self.kappa, check)

    def intrinsic_matrix(self) -> torch.Tensor:
        """[3, 3] K of the ideal pinhole camera: [[f/su, 0, cu], [0, f/sv, cv], [0, 0, 1]]."""
        K = torch.zeros(3, 3, dtype=self.dtype, device=self.device)
        K[0, 0] = self.focal / self.pixel_size[0]
        K[1, 1] = self.focal / self.pixel_size[1]
        K[0, 2], K[1, 2] = self.center[0], self.center[1]
        K[2, 2] = 1
        return K

    def project_jacobian(self, p: torch.Tensor) -> torch.Tensor:
        """Analytic Jacobian d(u, v)/d(x, y, z) of `project`, [..., 3] -> [..., 2, 3].

        NaN where the point does not project.
        """
        self._check(p, 3, "p")
        x, y, z = p.unbind(-1)
        front = z > 0
        z = torch.where(front, z, torch.ones_like(z))
        f = self.focal
        a, b = x / z, y / z
        dx, dy = f * a, f * b
        r2 = dx * dx + dy * dy
        disc = 1 - 4 * self.kappa * r2
        ok = front & (disc > 0)
        q = torch.sqrt(torch.where(ok, disc, torch.ones_like(disc)))
        g = 2 / (1 + q)
        c = 8 * self.kappa / (q * (1 + q) ** 2)           # d g / d dx = c dx  (d g / d r2 = c / 2)
        # d(uv)/d(dxdy) = diag(1/s) [g I + c d d^T]
        A00, A01, A11 = g + c * dx * dx, c * dx * dy, g + c * dy * dy
        su, sv = self.pixel_size[0], self.pixel_size[1]
        fz = f / z
        # d(dx, dy)/dp = f/z [[1, 0, -a], [0, 1, -b]]
        r0 = torch.stack([A00 * fz, A01 * fz, -(A00 * a + A01 * b) * fz], -1) / su
        r1 = torch.stack([A01 * fz, A11 * fz, -(A01 * a + A11 * b) * fz], -1) / sv
        J = torch.stack([r0, r1], -2)
        return torch.where(ok[..., None, None], J, torch.full_like(J, float("nan")))

    def backproject_limit_px(self) -> float:
        """Radius in pixels (isotropic pixel size assumed: the smaller one) of the backprojectable
        disc: inf for kappa >= 0."""
        k = float(self.kappa)
        if k >= 0:
            return math.inf
        return 1 / math.sqrt(-k) / float(self.pixel_size.max())
