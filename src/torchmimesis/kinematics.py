"""Forward kinematics of the demonstrator: joint angles -> marker positions in {D}.

`Humanoid` reads a tree URDF (the bundled 20-DOF, 16-marker humanoid by default) once, with
pytorch-kinematics' URDF parser (the one its `Chain` is built by), validates it as a tree, and
compiles from it:

* a positions-only, frame-major FK in plain torch (`urdf._FastTree`): joint frames are composed level
  by level over the tree (all joints at the same depth in one batched GEMM), each kept in a basis
  whose z is the joint axis so that the joint's own rotation only mixes two columns with cos/sin.
  It is the default path of `Humanoid.marker_positions` and of `Humanoid.marker_jacobian`
  (forward-mode autograd through it with ``torch.func``; it also works under vmap/jacrev, which
  pytorch-kinematics 0.10 does not); `marker_jacobian(method="analytic")` gives the joint-axis
  Jacobian from the same pass without autograd. Its constants are the parsed float64 numbers;
* the joint limits, the static-marker check, the default drawing bones and the head point.

The pytorch-kinematics `Chain` of the same checked bytes (`Humanoid.chain`, built on first use;
`forward_kinematics_tensor`, frame-major ``[F, B, 4, 4]``) is the reference implementation
(``method="pytorch_kinematics"``), and the tests keep the fast path equal to it. The Chain itself
is not compiled from: it stores the URDF constants in float32 and orders the joints depth-first,
while theta's columns follow the URDF's document order (the .beh column order here).

Frame {D}: the URDF root link; for the bundled humanoid its origin is the waist marker, x forward,
y to the demonstrator's left, z up; metres and radians.

URDF text is checked before anything parses it, on every way in (`Humanoid.default`,
`Humanoid.from_urdf`, the `Humanoid` constructor, `Humanoid.to`): it must be UTF-8, at most
`MAX_URDF_BYTES` bytes with at most `MAX_URDF_LINKS` links and `MAX_URDF_JOINTS` joints, and may
not contain a DOCTYPE or an ENTITY declaration, so no XML entity (external or internal) is ever
expanded and no DTD is read. Both parsers that read it (pytorch-kinematics' URDF parser for the
tree, and its `build_chain_from_urdf` for `Humanoid.chain`) only ever see the checked bytes.
"""
from __future__ import annotations

import math
import os
from importlib import resources
from typing import Sequence

import torch

from .checks import check_float_dtype
from .urdf import (_CPU_CHUNK, _CUDA_CHUNK, _MOVABLE, MAX_URDF_BYTES, MAX_URDF_JOINTS, MAX_URDF_LINKS, _FastTree,
                   _Model, _read_urdf, _rpy_matrix)

__all__ = ["Humanoid", "MAX_URDF_BYTES", "MAX_URDF_LINKS", "MAX_URDF_JOINTS"]

MARKER_NAMES = (
    "waist", "chest", "l_shoulder", "r_shoulder", "l_hip", "r_hip",
    "l_elbow", "r_elbow", "l_wrist", "r_wrist",
    "l_knee", "r_knee", "l_ankle", "r_ankle", "l_toe", "r_toe",
)
STATIC_MARKER_NAMES = MARKER_NAMES[:6]
_JAC_CHUNK = 2048          # configurations per autograd-Jacobian pass


# ----------------------------------------------------------------------------- Humanoid
def _bones(urdf: _Model, markers, positions0):
    """Default drawing segments: the root-body markers joined by a minimum spanning tree (at the
    zero pose); every other marker joined to a marker on its own body nearer that body's origin,
    else on the nearest ancestor body (the root last), the closest one at the zero pose."""
    names = list(markers)
    anchors = {}
    for ln in names:
        chain, cur = [], ln
        while cur in urdf.parent_joint:
            j = urdf.parent_joint[cur]
            if j.type in _MOVABLE:
                chain.append(j.name)
            cur = j.parent
        anchors[ln] = chain           # movable joints from the marker up to the root
    p = positions0
    root = [i for i, n in enumerate(names) if not anchors[n]]
    bones = []
    if root:                           # Prim's MST over the root-body markers
        inside = [root[0]]
        rest = root[1:]
        while rest:
            best = min(((a, b) for a in inside for b in rest), key=lambda ab: float((p[ab[0]] - p[ab[1]]).norm()))
            bones.append((names[best[0]], names[best[1]]))
            inside.append(best[1])
            rest.remove(best[1])
    for i, n in enumerate(names):
        ch = anchors[n]
        if not ch:
            continue
        cands = []                                       # (how many bodies up, distance, index)
        for k, m in enumerate(names):
            cm = anchors[m]
            if k == i:
                continue
            if not cm:                                   # on the root body
                rank = len(ch)
            elif cm[0] in ch[1:]:                        # on an ancestor body
                rank = ch.index(cm[0])
            elif cm == ch and _offset(urdf, m) < _offset(urdf, n):   # own body, nearer its origin
                rank = 0
            else:
                continue
            cands.append((rank, float((p[k] - p[i]).norm()), k))
        if cands:
            bones.append((names[min(cands)[2]], n))
    return bones


def _offset(urdf, ln):
    """Length of the fixed-joint offsets between link `ln` and its body's moving frame."""
    d, cur = 0.0, ln
    while cur in urdf.parent_joint and urdf.parent_joint[cur].type == "fixed":
        d += math.sqrt(sum(x * x for x in urdf.parent_joint[cur].xyz))
        cur = urdf.parent_joint[cur].parent
    return d


def _check_markers(urdf: _Model, markers, static_markers, head) -> tuple[list, list]:
    """``(markers, static_markers)`` as lists of link names of ``urdf``, checked: distinct known
    links, at least one marker, every static marker one of them and rigid with the root link, a
    known ``head`` link (TypeError / ValueError naming the argument)."""
    if isinstance(markers, str) or not all(isinstance(m, str) for m in markers):
        raise TypeError("markers: expected a sequence of link names (str)")
    if isinstance(static_markers, str) or not all(isinstance(m, str) for m in static_markers):
        raise TypeError("static_markers: expected a sequence of link names (str)")
    markers, static_markers = list(markers), list(static_markers)
    if not markers:
        raise ValueError("markers: expected at least one marker link name")
    for m in markers:
        if m not in urdf.links:
            raise ValueError(f"markers: unknown link {m!r}; the URDF declares {urdf.links}")
    if len(set(markers)) != len(markers):
        raise ValueError("markers: names must be distinct")
    for m in static_markers:
        if m not in markers:
            raise ValueError(f"static_markers: {m!r} is not one of markers")
        cur = m
        while cur in urdf.parent_joint:
            j = urdf.parent_joint[cur]
            if j.type in _MOVABLE:
                raise ValueError(f"static_markers: {m!r} moves with joint {j.name!r}; static markers "
                                 "must be rigidly attached to the root link")
            cur = j.parent
    if head is not None and head not in urdf.links:
        raise ValueError(f"head: unknown link {head!r}")
    return markers, static_markers


def _check_theta(h: "Humanoid", theta, argname="theta") -> None:
    """``theta [..., J]`` joint angles for the humanoid ``h``: a real floating tensor of its dtype
    and device, finite (TypeError / ValueError naming ``argname``)."""
    if not isinstance(theta, torch.Tensor):
        raise TypeError(f"{argname}: expected a torch.Tensor, got {type(theta).__name__}")
    if not theta.is_floating_point():
        raise TypeError(f"{argname}: expected a real floating-point tensor ({h.dtype}), got dtype "
                        f"{theta.dtype} (complex, integer and bool joint angles are refused)")
    if theta.dim() == 0 or theta.shape[-1] != h.n_joints:
        raise ValueError(f"{argname}: expected shape [..., {h.n_joints}] (one column per joint), "
                         f"got {list(theta.shape)}")
    if theta.dtype != h.dtype:
        raise TypeError(f"{argname}: dtype {theta.dtype} does not match the model's {h.dtype} "
                        "(use Humanoid.to(dtype=...) or theta.to(...))")
    if theta.device.type != h.device.type or (
            h.device.index is not None and theta.device.index != h.device.index):
        raise ValueError(f"{argname}: device {theta.device} does not match the model's {h.device}")
    if not bool(torch.isfinite(theta).all()):
        raise ValueError(f"{argname}: contains NaN or inf joint angles")


def _analytic_jacobian(ft: _FastTree, th: torch.Tensor, n_joints: int, n_markers: int) -> torch.Tensor:
    """Unchecked joint-axis Jacobian through the fast FK ``ft``: th [B, J] -> [B, 3K, J].

    Column j of marker m is w_j x (p_m - o_j) (revolute) or w_j (prismatic) when joint j is an
    ancestor of m, zero otherwise; w_j, o_j are the joint's world axis and origin."""
    B, J, K = th.shape[0], n_joints, n_markers
    chunk = _CPU_CHUNK if th.device.type == "cpu" else _CUDA_CHUNK
    outs = []
    for i in range(0, max(B, 1), chunk):
        q = th[i:i + chunk].transpose(0, 1)
        b = q.shape[1]
        p, w, o = ft.marker_positions_fm(q, frames=True)           # [K,3,b], [J,3,b], [J,3,b]
        wj = w[ft.pair_joint]
        col = torch.linalg.cross(wj, p[ft.pair_marker] - o[ft.pair_joint], dim=1)   # [P, 3, b]
        if ft.pair_prismatic is not None:
            col = torch.where(ft.pair_prismatic, wj, col)
        Jm = torch.zeros(K * J, 3, b, dtype=th.dtype, device=th.device)
        Jm = Jm.index_put((ft.pair_marker * J + ft.pair_joint,), col)
        outs.append(Jm.reshape(K, J, 3, b).permute(3, 0, 2, 1).reshape(b, 3 * K, J))
    return outs[0] if len(outs) == 1 else torch.cat(outs, 0)


def _fixed_origin(urdf: _Model, link: str) -> torch.Tensor:
    """``[3]`` float64 origin of ``link`` in the root frame, through fixed joints only
    (ValueError naming ``head`` when a movable joint is on the way)."""
    t = torch.zeros(3, dtype=torch.float64)
    cur = link
    while cur in urdf.parent_joint:
        j = urdf.parent_joint[cur]
        if j.type in _MOVABLE:
            raise ValueError(f"head: link {link!r} moves with joint {j.name!r}")
        Rj = torch.tensor(_rpy_matrix(j.rpy), dtype=torch.float64)
        t = torch.tensor(j.xyz, dtype=torch.float64) + Rj @ t
        cur = j.parent
    return t


class Humanoid:
    """A kinematic tree with named point markers; the demonstrator model of the paper (Fig. 2).

    Build it with `Humanoid.default()` (the bundled 20-DOF, 16-marker humanoid) or
    `Humanoid.from_urdf(path, markers, static_markers)`. Joints are the URDF's movable joints in
    document order (for the bundled humanoid: the column order of the .beh files); markers are
    link origins. Positions are in the root link's frame ({D} for the humanoid).

    Args:
        urdf_text: the URDF (str, or UTF-8 bytes); refused when it holds a DOCTYPE or ENTITY or
            is larger than `MAX_URDF_BYTES` / `MAX_URDF_LINKS` / `MAX_URDF_JOINTS`.
        markers, static_markers, bones, head, dtype, device: as in `from_urdf`.

    Attributes:
        joint_names (list[str]): [J] movable joints in theta's column order.
        marker_names (list[str]): [K] marker links in output order.
        static_marker_names (list[str]): [S] markers rigid with the root link.
        static_marker_indices (LongTensor): [S] their indices in `marker_names`.
        n_joints, n_markers (int); dtype (torch.dtype); device (torch.device).
    """

    def __init__(self, urdf_text: str | bytes, markers: Sequence[str], static_markers: Sequence[str], *,
                 bones=None, head: str | None = None, dtype=torch.float64, device="cpu",
                 _argname: str = "urdf"):
        check_float_dtype(dtype)  # float16 / bfloat16 lose what the FK and the Jacobians need
        try:
            device = torch.empty(0, device=device).device
        except (RuntimeError, TypeError) as exc:
            raise ValueError(f"device: cannot use {device!r} ({exc})") from None
        urdf = _read_urdf(urdf_text, _argname)
        self._urdf = urdf
        markers, static_markers = _check_markers(urdf, markers, static_markers, head)
        self._head = head
        self.joint_names = [j.name for j in urdf.joints if j.type in _MOVABLE]
        if not self.joint_names:
            raise ValueError(f"{_argname}: URDF has no movable joint")
        self.marker_names = markers
        self.static_marker_names = static_markers
        self.n_joints = len(self.joint_names)
        self.n_markers = len(markers)
        self.dtype = dtype
        self.device = device
        self.static_marker_indices = torch.tensor([markers.index(m) for m in static_markers],
                                                  dtype=torch.long, device=device)
        jobj = {j.name: j for j in urdf.joints}
        self._lower = torch.tensor([jobj[n].lower for n in self.joint_names], dtype=dtype, device=device)
        self._upper = torch.tensor([jobj[n].upper for n in self.joint_names], dtype=dtype, device=device)
        self._fast = _FastTree(urdf, self.joint_names, markers, dtype, device)
        self._pk = None                 # pytorch-kinematics chain, built on first use
        self._bones_arg = bones
        if bones is None:
            p0 = self._fast.marker_positions_fm(torch.zeros(self.n_joints, 1, dtype=torch.float64, device=device)
                                                .to(dtype))[:, :, 0].double().cpu()   # [K, 3]
            bones = _bones(urdf, markers, p0)
        else:
            bones = [tuple(b) for b in bones]
            for b in bones:
                if len(b) != 2 or any(x not in markers for x in b):
                    raise ValueError(f"bones: each bone must be a pair of marker names, got {b!r}")
        self.bones = bones

    # ---------------------------------------------------------------- construction
    @classmethod
    def default(cls, dtype=torch.float64, device="cpu") -> "Humanoid":
        """The bundled humanoid: 20 revolute joints (.beh column order), 16 markers, about 1.70 m."""
        data = resources.files("torchmimesis").joinpath("assets", "humanoid.urdf").read_bytes()
        bones = [("waist", "chest"), ("waist", "l_hip"), ("waist", "r_hip"),
                 ("chest", "l_shoulder"), ("chest", "r_shoulder"),
                 ("l_shoulder", "l_elbow"), ("l_elbow", "l_wrist"),
                 ("r_shoulder", "r_elbow"), ("r_elbow", "r_wrist"),
                 ("l_hip", "l_knee"), ("l_knee", "l_ankle"), ("l_ankle", "l_toe"),
                 ("r_hip", "r_knee"), ("r_knee", "r_ankle"), ("r_ankle", "r_toe")]
        return cls(data, MARKER_NAMES, STATIC_MARKER_NAMES, bones=bones, head="head",
                   dtype=dtype, device=device, _argname="humanoid.urdf")

    @classmethod
    def from_urdf(cls, path, markers: Sequence[str], static_markers: Sequence[str] = (), *,
                  bones=None, head: str | None = None, dtype=torch.float64, device="cpu") -> "Humanoid":
        """Load any tree URDF.

        Args:
            path: URDF file (str or os.PathLike).
            markers: [K] link names whose origins are the markers, in output order.
            static_markers: [S] subset of `markers` rigidly attached to the root link.
            bones: optional list of (marker_a, marker_b) drawing segments (derived when None).
            head: optional link name returned by `head_position()`.
            dtype, device: of every tensor the model makes and accepts.

        Raises:
            TypeError / ValueError naming the argument: unreadable path, DOCTYPE/ENTITY in the
            file, not a tree, unknown link names, static markers that move.
        """
        if not isinstance(path, (str, os.PathLike)):
            raise TypeError(f"path: expected a str or os.PathLike, got {type(path).__name__}")
        try:
            with open(path, "rb") as fh:
                data = fh.read(MAX_URDF_BYTES + 1)     # never more than the limit (and one byte) in memory
        except OSError as exc:
            raise ValueError(f"path: cannot read URDF {os.fspath(path)!r} ({exc})") from None
        return cls(data, markers, static_markers, bones=bones, head=head, dtype=dtype, device=device,
                   _argname="path")

    def to(self, device=None, dtype=None) -> "Humanoid":
        """A copy on another device and/or dtype (self is unchanged)."""
        return Humanoid(self._urdf.data, self.marker_names, self.static_marker_names, bones=self.bones,
                        head=self._head, dtype=self.dtype if dtype is None else dtype,
                        device=self.device if device is None else device)

    def scaled(self, factor: float) -> "Humanoid":
        """A similar body: every joint origin offset times ``factor`` (> 0), so every marker
        distance, at every pose, is ``factor`` times this body's; joints, limits, markers, bones
        and head link are kept (the same joint angles mean the same motion).

        Raises:
            ValueError: ``factor`` not a positive finite number.
        """
        from .body import scaled_urdf

        return Humanoid(scaled_urdf(self._urdf.data, factor), self.marker_names, self.static_marker_names,
                        bones=self.bones, head=self._head, dtype=self.dtype, device=self.device)

    def with_segment_lengths(self, **lengths: float) -> "Humanoid":
        """A body with other proportions: the named segments (``upper_arm``, ``forearm``,
        ``thigh``, ``shank``, ``trunk_width``, ``trunk_height``; both sides together) set to the
        given lengths in metres, the others kept (`torchmimesis.body.segment_lengths` reads them).

        Raises:
            ValueError: an unknown segment name, a length that is not a positive finite number.
        """
        from .body import segment_urdf

        return Humanoid(segment_urdf(self, lengths), self.marker_names, self.static_marker_names,
                        bones=self.bones, head=self._head, dtype=self.dtype, device=self.device)

    def __repr__(self):
        return (f"Humanoid(n_joints={self.n_joints}, n_markers={self.n_markers}, dtype={self.dtype}, "
                f"device={self.device})")

    # ---------------------------------------------------------------- properties
    @property
    def joint_limits(self):
        """(lower [J], upper [J]) in radians (metres for prismatic joints); +-inf where unlimited."""
        return self._lower.clone(), self._upper.clone()

    @property
    def chain(self):
        """The pytorch-kinematics `Chain` of the same URDF (built on first use)."""
        if self._pk is None:
            import pytorch_kinematics as pk
            chain = pk.build_chain_from_urdf(self._urdf.data)
            chain = chain.to(dtype=self.dtype, device=self.device)
            names = chain.get_joint_parameter_names()
            perm = torch.tensor([self.joint_names.index(n) for n in names], device=self.device)
            frames = chain.get_frame_indices(*self.marker_names).to(self.device)
            self._pk = (chain, perm, frames)
        return self._pk[0]

    # ---------------------------------------------------------------- kinematics
    def _positions_fast(self, theta):
        """Unchecked fast FK: theta [..., J] -> [..., K, 3].

        On CPU the batch is cut into chunks of `_CPU_CHUNK` configurations, which keeps each
        level's working set in cache (about 3x faster than one pass at 10^5 configurations here).
        """
        lead = theta.shape[:-1]
        th = theta.reshape(-1, self.n_joints)
        B = th.shape[0]
        chunk = _CPU_CHUNK if th.device.type == "cpu" else _CUDA_CHUNK
        if B <= chunk:
            p = self._fast.marker_positions_fm(th.transpose(0, 1)).permute(2, 0, 1)   # [B, K, 3]
            return p.reshape(*lead, self.n_markers, 3).contiguous()
        if not (torch.is_grad_enabled() and th.requires_grad):
            # no graph to keep: write each chunk straight into the output (one copy, no cat)
            out = torch.empty(B, self.n_markers, 3, dtype=th.dtype, device=th.device)
            for i in range(0, B, chunk):
                out[i:i + chunk] = self._fast.marker_positions_fm(th[i:i + chunk].transpose(0, 1)).permute(2, 0, 1)
            return out.reshape(*lead, self.n_markers, 3)
        outs = [self._fast.marker_positions_fm(th[i:i + chunk].transpose(0, 1)).permute(2, 0, 1)
                for i in range(0, B, chunk)]                            # [J, b] in, [K, 3, b] out
        return torch.cat(outs, 0).reshape(*lead, self.n_markers, 3)

    def _positions_pk(self, theta):
        """Unchecked pytorch-kinematics FK: theta [..., J] -> [..., K, 3]."""
        chain = self.chain
        _, perm, frames = self._pk
        lead = theta.shape[:-1]
        th = theta.reshape(-1, self.n_joints)[:, perm]
        T = chain.forward_kinematics_tensor(th)                        # [F, B, 4, 4]
        p = T[frames, :, :3, 3]                                        # [K, B, 3]
        return p.permute(1, 0, 2).reshape(*lead, self.n_markers, 3)

    def marker_positions(self, theta: torch.Tensor, method: str = "fast") -> torch.Tensor:
        """Marker positions in the root frame ({D}).

        Args:
            theta: [..., J] joint angles (radians), the model's dtype and device.
            method: "fast" (the plain-torch frame-major FK, default) or "pytorch_kinematics".

        Returns:
            [..., K, 3] marker positions in metres; differentiable.
        """
        _check_theta(self, theta)
        if method == "fast":
            return self._positions_fast(theta)
        if method == "pytorch_kinematics":
            return self._positions_pk(theta)
        raise ValueError(f"method: expected 'fast' or 'pytorch_kinematics', got {method!r}")

    def marker_jacobian(self, theta: torch.Tensor, method: str = "fast") -> torch.Tensor:
        """Jacobian of the 3K marker coordinates (marker-major x, y, z) with respect to theta.

        Args:
            theta: [..., J] joint angles, the model's dtype and device.
            method: "fast": forward-mode autograd (`torch.func.jacfwd` under `vmap`) through the
                plain-torch FK (default; the first call in a process pays about 2 s of functorch
                start-up); "analytic": the joint-axis columns w_j x (p_m - o_j) from the fast FK's
                frames, no autograd (about 10-20x faster, same values to 1e-15); "pytorch_kinematics":
                reverse mode, `torch.autograd.functional.jacobian` through `forward_kinematics_tensor`.

        Returns:
            [..., 3K, J].
        """
        _check_theta(self, theta)
        lead = theta.shape[:-1]
        th = theta.reshape(-1, self.n_joints)
        K3 = 3 * self.n_markers
        if method == "fast":
            def f(q):                                                  # [J] -> [3K]
                return self._positions_fast(q[None])[0].reshape(K3)
            jf = torch.func.vmap(torch.func.jacfwd(f))
            # chunks bound the memory of the J-fold batched dual tensors
            J = (jf(th) if th.shape[0] <= _JAC_CHUNK else
                 torch.cat([jf(th[i:i + _JAC_CHUNK]) for i in range(0, th.shape[0], _JAC_CHUNK)]))   # [B, 3K, J]
        elif method == "analytic":
            J = _analytic_jacobian(self._fast, th, self.n_joints, self.n_markers)
        elif method == "pytorch_kinematics":
            def g(q):                                                  # [B, J] -> [3K, B]; samples independent
                return self._positions_pk(q).reshape(-1, K3).transpose(0, 1)
            # d g[r, b] / d q[b', j] is zero unless b == b'; sum over b keeps the diagonal blocks
            Jfull = torch.autograd.functional.jacobian(lambda q: g(q).sum(1), th)   # [3K, B, J]
            J = Jfull.permute(1, 0, 2)
        else:
            raise ValueError(f"method: expected 'fast', 'analytic' or 'pytorch_kinematics', got {method!r}")
        return J.reshape(*lead, K3, self.n_joints)

    def static_marker_positions(self) -> torch.Tensor:
        """[S, 3] static markers in {D} (independent of theta; computed once, a copy is returned)."""
        cached = getattr(self, "_static_positions", None)
        if cached is None:
            zero = torch.zeros(self.n_joints, dtype=self.dtype, device=self.device)
            cached = self._positions_fast(zero)[self.static_marker_indices]
            self._static_positions = cached
        return cached.clone()

    def head_position(self):
        """[3] the head point in {D} (a point above the chest for drawing and occlusion), or None
        when the model has no head link."""
        if self._head is None:
            return None
        return _fixed_origin(self._urdf, self._head).to(dtype=self.dtype, device=self.device)
