"""Forward kinematics of the demonstrator: joint angles -> marker positions in {D}.

`Humanoid` reads a tree URDF (the bundled 20-DOF, 16-marker humanoid by default) once, with
pytorch-kinematics' URDF parser (the one its `Chain` is built by), validates it as a tree, and
compiles from it:

* a positions-only, frame-major FK in plain torch (`_FastTree`): joint frames are composed level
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
`Humanoid.from_urdf`, the `Humanoid` constructor): it must be UTF-8 and may not contain a
DOCTYPE or an ENTITY declaration, so no XML entity (external or internal) is ever expanded.
"""
from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass, field
from importlib import resources
from typing import Sequence

import torch

__all__ = ["Humanoid"]

MARKER_NAMES = (
    "waist", "chest", "l_shoulder", "r_shoulder", "l_hip", "r_hip",
    "l_elbow", "r_elbow", "l_wrist", "r_wrist",
    "l_knee", "r_knee", "l_ankle", "r_ankle", "l_toe", "r_toe",
)
STATIC_MARKER_NAMES = MARKER_NAMES[:6]
_MOVABLE = ("revolute", "continuous", "prismatic")
_CPU_CHUNK = 4096          # configurations per fast-FK pass on CPU (cache-sized)
_CUDA_CHUNK = 1 << 20      # on CUDA: bounds memory only
_JAC_CHUNK = 2048          # configurations per autograd-Jacobian pass


# ----------------------------------------------------------------------------- URDF reading
@dataclass(frozen=True)
class _Joint:
    """One URDF joint as pytorch-kinematics' parser read it (numbers as parsed, float64)."""
    name: str
    type: str                 # revolute, continuous, prismatic or fixed
    parent: str
    child: str
    xyz: tuple
    rpy: tuple
    axis: tuple               # unit vector
    lower: float              # -inf / +inf where unlimited (continuous, no <limit>)
    upper: float


@dataclass
class _Model:
    """A validated kinematic tree: what every part of `Humanoid` is compiled from."""
    data: bytes                                         # the URDF, UTF-8, checked (no DTD)
    links: list                                         # link names, document order
    joints: list                                        # [_Joint], document order
    root: str
    parent_joint: dict = field(default_factory=dict)    # link -> _Joint (absent for the root)


def _urdf_bytes(data, argname: str) -> bytes:
    """URDF text or bytes -> UTF-8 bytes, refusing anything that could expand an XML entity.

    Every way a URDF enters (`Humanoid.default`, `Humanoid.from_urdf`, the `Humanoid`
    constructor) goes through here before any XML parser sees it."""
    if isinstance(data, str):
        text = data
    elif isinstance(data, (bytes, bytearray)):
        try:
            text = bytes(data).decode("utf-8")
        except UnicodeDecodeError as exc:
            raise ValueError(f"{argname}: URDF must be UTF-8 text ({exc})") from None
    else:
        raise TypeError(f"{argname}: expected URDF text (str or bytes), got {type(data).__name__}")
    upper = text.upper()
    for token in ("<!DOCTYPE", "<!ENTITY"):
        if token in upper:
            raise ValueError(
                f"{argname}: URDF contains a {token[2:]} declaration; DTDs and XML entities are "
                "refused so that loading never reads other files")
    return text.encode("utf-8")


def _where(path) -> str:
    """A parser error path such as /robot[@name='r']/joint[@name='j']/origin[@xyz] -> "joint 'j'
    origin xyz" (the part below <robot>)."""
    parts = str(path).strip("/").split("/")[1:]
    parts = [re.sub(r"\[@name='([^']*)'\]", r" '\1'", q) for q in parts]
    parts = [re.sub(r"\[@([^\]]*)\]", r" \1", q) for q in parts]
    parts = [re.sub(r"\[(\d+)\]", r" #\1", q) for q in parts]
    return " ".join(parts) or "<robot>"


def _vector(v, default, what):
    if v is None:
        return default
    v = tuple(float(x) for x in v)
    if len(v) != 3 or not all(math.isfinite(x) for x in v):
        raise ValueError(f"{what} must be 3 finite numbers, got {list(v)}")
    return v


def _read_urdf(data, argname: str) -> _Model:
    """Check, parse (pytorch-kinematics' URDF parser, the one its `Chain` is built by) and
    validate a URDF as a kinematic tree.

    Raises:
        TypeError / ValueError naming `argname`: DOCTYPE/ENTITY, not UTF-8, not well-formed, an
        element or attribute the parser refuses, unsupported joint types, non-finite numbers,
        undeclared or duplicate links, two parents, cycles, several roots.
    """
    data = _urdf_bytes(data, argname)
    from lxml import etree
    from pytorch_kinematics.urdf_parser_py.urdf import URDF
    from pytorch_kinematics.urdf_parser_py.xml_reflection.core import ParseError
    try:
        robot = URDF.from_xml_string(data)
    except etree.XMLSyntaxError as exc:
        raise ValueError(f"{argname}: not well-formed XML ({exc})") from None
    except ParseError as exc:
        raise ValueError(f"{argname}: {_where(exc.path)}: {exc.e}") from None
    links = []
    for link in robot.links:
        if not link.name:
            raise ValueError(f"{argname}: a <link> has no name")
        if link.name in links:
            raise ValueError(f"{argname}: link {link.name!r} is declared twice")
        links.append(link.name)
    if not links:
        raise ValueError(f"{argname}: URDF declares no <link> (is the root element <robot>?)")
    joints, names, parent_joint = [], set(), {}
    for j in robot.joints:
        name, jtype = j.name, j.type
        if name in names:
            raise ValueError(f"{argname}: joint {name!r} is declared twice")
        names.add(name)
        if jtype not in _MOVABLE + ("fixed",):
            raise ValueError(f"{argname}: joint {name!r} has type {jtype!r}; supported: "
                             "revolute, continuous, prismatic, fixed")
        for role, ln in (("parent", j.parent), ("child", j.child)):
            if ln not in links:
                raise ValueError(f"{argname}: joint {name!r} names {role} link {ln!r}, which is not declared")
        if j.child in parent_joint:
            raise ValueError(f"{argname}: link {j.child!r} has two parent joints "
                             f"({parent_joint[j.child].name!r}, {name!r}); URDF must be a tree")
        o = j.origin
        xyz = _vector(None if o is None else o.xyz, (0.0, 0.0, 0.0), f"{argname}: joint {name!r} origin xyz")
        rpy = _vector(None if o is None else o.rpy, (0.0, 0.0, 0.0), f"{argname}: joint {name!r} origin rpy")
        axis = _vector(j.axis, (1.0, 0.0, 0.0), f"{argname}: joint {name!r} axis")   # URDF default: x
        norm = math.sqrt(sum(a * a for a in axis))
        if jtype != "fixed" and norm < 1e-12:
            raise ValueError(f"{argname}: joint {name!r} has a zero axis")
        axis = tuple(a / norm for a in axis) if norm > 0 else axis
        lower, upper = -math.inf, math.inf
        if jtype in ("revolute", "prismatic") and j.limit is not None:
            lower, upper = float(j.limit.lower), float(j.limit.upper)
            if not lower <= upper:
                raise ValueError(f"{argname}: joint {name!r} has lower limit {lower} > upper {upper}")
        joint = _Joint(name, jtype, j.parent, j.child, xyz, rpy, axis, lower, upper)
        joints.append(joint)
        parent_joint[j.child] = joint
    roots = [ln for ln in links if ln not in parent_joint]
    if len(roots) != 1:
        raise ValueError(f"{argname}: URDF must be one tree with exactly one root link, found roots {roots}")
    root = roots[0]
    for ln in links:          # every link must reach the root (no cycles, no detached pieces)
        seen, cur = set(), ln
        while cur != root:
            if cur in seen:
                raise ValueError(f"{argname}: joints form a cycle through link {cur!r}; URDF must be a tree")
            seen.add(cur)
            cur = parent_joint[cur].parent
    return _Model(data, links, joints, root, parent_joint)


def _rpy_matrix(rpy):
    """URDF fixed-axis roll-pitch-yaw: R = Rz(yaw) Ry(pitch) Rx(roll), as nested lists."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return [[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr]]


# ----------------------------------------------------------------------------- fast FK
class _FastTree:
    """Positions-only FK over a URDF tree, frame-major, in plain torch.

    Every movable joint j has a parent movable joint p (or the root), a constant transform
    (A_j, t0_j) from p's moving frame to j's frame at zero angle (fixed joints in between folded
    in) and a unit axis k_j; the URDF gives R_j = R_p A_j Rot(k_j, q_j), o_j = o_p + R_p t0_j.
    Each frame is kept in a basis whose z is the joint axis: G_j = R_j P_j with P_j e_z = k_j, so
    G_j = G_p D_j Rz(q_j) with the constant D_j = P_p^T A_j P_j: one skinny GEMM ([n, 3, 3] x
    [n, 3, 3B]) per tree level, after which Rz mixes two columns with cos/sin.
    Positions: o_j = o_p + G_p u_j with u_j = P_p^T t0_j, and a marker fixed at offset t_m in j's
    frame is o_j + G_j (P_j^T t_m). Joints at the same depth (the four limbs here) share one batched
    product per level, so the 6-deep humanoid costs 6 steps whatever its number of joints. Tensors
    are stored [n, 3 (column), 3 (row), B] so that the batch is innermost and contiguous; within a
    level, joints are ordered by subtree height so a level's parents are a prefix of the level
    before (a view, no gather) for chains. Prismatic joints: G_j = G_p D_j, o_j += q_j G_j e_z.
    """

    def __init__(self, urdf: _Model, joint_names, marker_links, dtype, device):
        f64 = dict(dtype=torch.float64)
        jidx = {n: i for i, n in enumerate(joint_names)}
        jobj = {j.name: j for j in urdf.joints}

        def anchor(link):
            """(i, R, t): the nearest movable joint i whose child frame is `link`'s frame or an
            ancestor of it through fixed joints only (-1 = root), and the constant transform from
            that frame to `link`'s frame, as float64 tensors."""
            R, t, cur = torch.eye(3, **f64), torch.zeros(3, **f64), link
            while True:
                j = urdf.parent_joint.get(cur)
                if j is None:
                    return -1, R, t
                if j.type in _MOVABLE:
                    return jidx[j.name], R, t
                Rj = torch.tensor(_rpy_matrix(j.rpy), **f64)
                t = torch.tensor(j.xyz, **f64) + Rj @ t
                R = Rj @ R
                cur = j.parent

        n = len(joint_names)
        parent, prismatic = [0] * n, [False] * n
        A = torch.zeros(n, 3, 3, **f64)
        t0 = torch.zeros(n, 3, **f64)
        P = torch.zeros(n, 3, 3, **f64)
        for name, i in jidx.items():
            j = jobj[name]
            pidx, R, t = anchor(j.parent)
            A[i] = R @ torch.tensor(_rpy_matrix(j.rpy), **f64)
            t0[i] = t + R @ torch.tensor(j.xyz, **f64)
            P[i] = _z_to(torch.tensor(j.axis, **f64))
            parent[i] = pidx
            prismatic[i] = j.type == "prismatic"
        eye = torch.eye(3, **f64)
        Pp = [eye if parent[i] < 0 else P[parent[i]] for i in range(n)]
        DT = torch.stack([(Pp[i].T @ A[i] @ P[i]).T for i in range(n)])
        u = torch.stack([Pp[i].T @ t0[i] for i in range(n)])
        depth, height = [], [1] * n
        for i in range(n):
            d, p = 0, parent[i]
            while p >= 0:
                d, p = d + 1, parent[p]
            depth.append(d)
        for i in sorted(range(n), key=lambda i: -depth[i]):        # deepest first
            if parent[i] >= 0:
                height[parent[i]] = max(height[parent[i]], height[i] + 1)
        marker_body, marker_off = [], []
        for ln in marker_links:
            pidx, _, t = anchor(ln)
            marker_body.append(pidx)
            marker_off.append(t if pidx < 0 else P[pidx].T @ t)
        self.n_joints, self.n_markers = n, len(marker_links)
        fk = dict(dtype=dtype, device=device)
        self.levels, order, pieces = [], [], {}
        prev = None
        for d in range(max(depth) + 1):
            pos = {} if prev is None else {j: k for k, j in enumerate(prev)}
            js = sorted((i for i in range(n) if depth[i] == d),
                        key=lambda i: (-height[i], pos.get(parent[i], -1), i))
            pp = [pos[parent[i]] for i in js] if d else []
            prefix = pp == list(range(len(js)))
            mk = [m for m in range(self.n_markers) if marker_body[m] in js]
            pr = [prismatic[i] for i in js]
            for r, m in enumerate(mk):
                pieces[m] = (d, r)
            self.levels.append({
                "start": len(order), "n": len(js),
                "parent": None if d == 0 else (len(js) if prefix else torch.tensor(pp, device=device)),
                "DT": DT[js].to(**fk),
                "u": None if bool((u[js] == 0).all()) else u[js][:, None, :].to(**fk),     # [n, 1, 3]
                "u0": u[js].to(**fk),
                "prismatic": torch.tensor(pr, device=device)[:, None, None] if any(pr) else None,
                "m_pos": torch.tensor([js.index(marker_body[m]) for m in mk], dtype=torch.long, device=device),
                "m_off": None if not mk or all(bool((marker_off[m] == 0).all()) for m in mk)
                         else torch.stack([marker_off[m] for m in mk])[:, None, :].to(**fk),   # [k, 1, 3]
                "has_markers": bool(mk),
            })
            order += js
            prev = js
        self.joint_order = torch.tensor(order, device=device)
        rank = [0] * n
        for r, i in enumerate(order):
            rank[i] = r
        self.joint_rank = torch.tensor(rank, device=device)
        # (marker, ancestor joint) pairs of the analytic Jacobian
        pairs = []
        for m, b in enumerate(marker_body):
            while b >= 0:
                pairs.append((m, b))
                b = parent[b]
        self.pair_marker = torch.tensor([m for m, _ in pairs], dtype=torch.long, device=device)
        self.pair_joint = torch.tensor([j for _, j in pairs], dtype=torch.long, device=device)
        self.pair_prismatic = (torch.tensor([prismatic[j] for _, j in pairs], device=device)[:, None, None]
                               if any(prismatic) else None)
        self.root_markers = [m for m in range(self.n_markers) if marker_body[m] == -1]
        self.root_pos = (torch.stack([marker_off[m] for m in self.root_markers]).to(**fk)[..., None]
                         if self.root_markers else None)                          # [r, 3, 1]
        for r, m in enumerate(self.root_markers):
            pieces[m] = (-1, r)
        self.pieces = [pieces[m] for m in range(self.n_markers)]

    def marker_positions_fm(self, q, frames: bool = False):
        """q [J, B] (frame-major, the model's joint order) -> marker positions [K, 3, B]; with
        frames=True also each joint's world axis and origin, ([J, 3, B], [J, 3, B]) in the
        model's joint order."""
        B = q.shape[1]
        q = q[self.joint_order]
        level_out, axes, origins = [], [], []
        G_prev = o_prev = None
        for lvl in self.levels:
            n = lvl["n"]
            qj = q[lvl["start"]:lvl["start"] + n][:, None, :]              # [n, 1, B]
            c, s = torch.cos(qj), torch.sin(qj)
            if lvl["prismatic"] is not None:
                c = torch.where(lvl["prismatic"], torch.ones((), dtype=q.dtype, device=q.device), c)
                s = torch.where(lvl["prismatic"], torch.zeros((), dtype=q.dtype, device=q.device), s)
            if G_prev is None:                                              # G_root = I
                X = lvl["DT"][..., None].expand(n, 3, 3, B)
                o = lvl["u0"][..., None].expand(n, 3, B)
            else:
                par = lvl["parent"]
                if isinstance(par, int):
                    Gp, o = G_prev[:par], o_prev[:par]
                else:
                    Gp, o = G_prev[par], o_prev[par]
                Gf = Gp.reshape(n, 3, 3 * B)
                X = torch.matmul(lvl["DT"], Gf).reshape(n, 3, 3, B)      # G_p D_j
                if lvl["u"] is not None:
                    o = o + torch.matmul(lvl["u"], Gf).reshape(n, 3, B)  # o_p + G_p u_j
            x0, x1, x2 = X[:, 0], X[:, 1], X[:, 2]                         # columns, [n, 3, B]
            G = torch.stack((c * x0 + s * x1, c * x1 - s * x0, x2), dim=1)   # G_p D_j Rz(q_j)
            if lvl["prismatic"] is not None:
                o = o + torch.where(lvl["prismatic"], qj * x2, torch.zeros((), dtype=q.dtype, device=q.device))
            if lvl["has_markers"]:
                om = o[lvl["m_pos"]]
                if lvl["m_off"] is not None:
                    k = om.shape[0]
                    om = om + torch.matmul(lvl["m_off"], G[lvl["m_pos"]].reshape(k, 3, 3 * B)).reshape(k, 3, B)
                level_out.append(om)
            else:
                level_out.append(None)
            if frames:
                axes.append(G[:, 2])
                origins.append(o)
            G_prev, o_prev = G, o
        root = self.root_pos.expand(-1, 3, B) if self.root_pos is not None else None
        parts = [root[r] if d < 0 else level_out[d][r] for d, r in self.pieces]
        p = torch.stack(parts, 0)                                           # [K, 3, B]
        if not frames:
            return p
        return p, torch.cat(axes, 0)[self.joint_rank], torch.cat(origins, 0)[self.joint_rank]


def _z_to(k):
    """A rotation matrix P with P e_z = k (k a unit 3-vector), float64."""
    z = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    v = torch.linalg.cross(z, k)
    cth = float(z @ k)
    if float(v.norm()) < 1e-12:
        return torch.eye(3, dtype=torch.float64) if cth > 0 else torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64))
    V = torch.tensor([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]], dtype=torch.float64)
    return torch.eye(3, dtype=torch.float64) + V + V @ V / (1.0 + cth)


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


class Humanoid:
    """A kinematic tree with named point markers; the demonstrator model of the paper (Fig. 2).

    Build it with `Humanoid.default()` (the bundled 20-DOF, 16-marker humanoid) or
    `Humanoid.from_urdf(path, markers, static_markers)`. Joints are the URDF's movable joints in
    document order (for the bundled humanoid: the column order of the .beh files); markers are
    link origins. Positions are in the root link's frame ({D} for the humanoid).

    Args:
        urdf_text: the URDF (str, or UTF-8 bytes); refused when it holds a DOCTYPE or ENTITY.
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
        if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
            raise TypeError(f"dtype: expected a floating torch.dtype, got {dtype!r}")
        try:
            device = torch.empty(0, device=device).device
        except (RuntimeError, TypeError) as exc:
            raise ValueError(f"device: cannot use {device!r} ({exc})") from None
        urdf = _read_urdf(urdf_text, _argname)
        self._urdf = urdf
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
                                                .to(dtype))[:, 0].double().cpu()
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
        data = resources.files("torchmimesis").joinpath("data", "humanoid.urdf").read_bytes()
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
                data = fh.read()
        except OSError as exc:
            raise ValueError(f"path: cannot read URDF {os.fspath(path)!r} ({exc})") from None
        return cls(data, markers, static_markers, bones=bones, head=head, dtype=dtype, device=device,
                   _argname="path")

    def to(self, device=None, dtype=None) -> "Humanoid":
        """A copy on another device and/or dtype (self is unchanged)."""
        return Humanoid(self._urdf.data, self.marker_names, self.static_marker_names, bones=self.bones,
                        head=self._head, dtype=self.dtype if dtype is None else dtype,
                        device=self.device if device is None else device)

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

    # ---------------------------------------------------------------- checks
    def _check_theta(self, theta, argname="theta"):
        if not isinstance(theta, torch.Tensor):
            raise TypeError(f"{argname}: expected a torch.Tensor, got {type(theta).__name__}")
        if theta.dim() == 0 or theta.shape[-1] != self.n_joints:
            raise ValueError(f"{argname}: expected shape [..., {self.n_joints}] (one column per joint), "
                             f"got {list(theta.shape)}")
        if theta.dtype != self.dtype:
            raise TypeError(f"{argname}: dtype {theta.dtype} does not match the model's {self.dtype} "
                            "(use Humanoid.to(dtype=...) or theta.to(...))")
        if theta.device.type != self.device.type or (
                self.device.index is not None and theta.device.index != self.device.index):
            raise ValueError(f"{argname}: device {theta.device} does not match the model's {self.device}")
        if not bool(torch.isfinite(theta).all()):
            raise ValueError(f"{argname}: contains NaN or inf joint angles")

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

    def _jacobian_analytic(self, th):
        """Unchecked joint-axis Jacobian through the fast FK: th [B, J] -> [B, 3K, J].

        Column j of marker m is w_j x (p_m - o_j) (revolute) or w_j (prismatic) when joint j is an
        ancestor of m, zero otherwise; w_j, o_j are the joint's world axis and origin."""
        B, J, K = th.shape[0], self.n_joints, self.n_markers
        chunk = _CPU_CHUNK if th.device.type == "cpu" else _CUDA_CHUNK
        outs = []
        ft = self._fast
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
        self._check_theta(theta)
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
        self._check_theta(theta)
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
            J = self._jacobian_analytic(th)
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
        R = torch.eye(3, dtype=torch.float64)
        t = torch.zeros(3, dtype=torch.float64)
        cur = self._head
        while cur in self._urdf.parent_joint:
            j = self._urdf.parent_joint[cur]
            if j.type in _MOVABLE:
                raise ValueError(f"head: link {self._head!r} moves with joint {j.name!r}")
            Rj = torch.tensor(_rpy_matrix(j.rpy), dtype=torch.float64)
            t = torch.tensor(j.xyz, dtype=torch.float64) + Rj @ t
            cur = j.parent
        return t.to(dtype=self.dtype, device=self.device)
