"""A tree URDF, read once and compiled into a fast forward-kinematics tree.

:func:`_read_urdf` refuses DOCTYPE/ENTITY declarations (:func:`_urdf_bytes`, so no XML entity is
ever expanded), reads the bytes with pytorch-kinematics' URDF parser (the one its ``Chain`` is
built by) and checks the result as a tree (one root, no duplicate or missing links, no cycles,
finite numbers, known joint types, nonzero axes, lower <= upper), keeping the float64 numbers.

:class:`_FastTree` is the positions-only, frame-major FK compiled from that reading: joint frames
are composed level by level over the tree (all joints at the same depth in one batched GEMM), each
kept in a basis whose z is the joint axis so that the joint's own rotation only mixes two columns
with cos/sin. :class:`~torchmimesis.kinematics.Humanoid` is its user.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field

import torch

_MOVABLE = ("revolute", "continuous", "prismatic")

#: The largest URDF accepted, in bytes of UTF-8 text (the bundled humanoid is about 10 kB; a
#: robot description without inline meshes is well under 1 MB). Checked before any parser runs.
MAX_URDF_BYTES = 4 * 1024 * 1024
#: The most ``<link>`` elements a URDF may declare (the bundled humanoid has 38).
MAX_URDF_LINKS = 1000
#: The most ``<joint>`` elements a URDF may declare (the bundled humanoid has 37).
MAX_URDF_JOINTS = 1000
_CPU_CHUNK = 4096          # configurations per fast-FK pass on CPU (cache-sized)
_CUDA_CHUNK = 1 << 20      # on CUDA: bounds memory only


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
    """URDF text or bytes -> UTF-8 bytes, refusing anything that could expand an XML entity and
    anything larger than the limits.

    Every way a URDF enters (`Humanoid.default`, `Humanoid.from_urdf`, the `Humanoid`
    constructor, `Humanoid.to`) goes through here before any XML parser sees it: the text must be
    UTF-8, at most `MAX_URDF_BYTES` bytes, without a DOCTYPE or ENTITY declaration (so no entity,
    internal or external, is ever defined or expanded, and no DTD is fetched), and with at most
    `MAX_URDF_LINKS` ``<link`` and `MAX_URDF_JOINTS` ``<joint`` tags."""
    if isinstance(data, str):
        if len(data) > MAX_URDF_BYTES:        # a str has at least one byte per character
            raise ValueError(f"{argname}: URDF is {len(data)} characters, more than the limit of "
                             f"{MAX_URDF_BYTES} bytes (MAX_URDF_BYTES)")
        text = data
    elif isinstance(data, (bytes, bytearray)):
        if len(data) > MAX_URDF_BYTES:
            raise ValueError(f"{argname}: URDF is {len(data)} bytes, more than the limit of "
                             f"{MAX_URDF_BYTES} bytes (MAX_URDF_BYTES)")
        try:
            text = bytes(data).decode("utf-8")
        except UnicodeDecodeError as exc:
            raise ValueError(f"{argname}: URDF must be UTF-8 text ({exc})") from None
    else:
        raise TypeError(f"{argname}: expected URDF text (str or bytes), got {type(data).__name__}")
    out = text.encode("utf-8")
    if len(out) > MAX_URDF_BYTES:
        raise ValueError(f"{argname}: URDF is {len(out)} bytes, more than the limit of {MAX_URDF_BYTES} bytes "
                         "(MAX_URDF_BYTES)")
    upper = text.upper()
    for token in ("<!DOCTYPE", "<!ENTITY"):
        if token in upper:
            raise ValueError(
                f"{argname}: URDF contains a {token[2:]} declaration; DTDs and XML entities are "
                "refused so that loading never reads other files or expands entities")
    for tag, limit, const in (("<link", MAX_URDF_LINKS, "MAX_URDF_LINKS"), ("<joint", MAX_URDF_JOINTS, "MAX_URDF_JOINTS")):
        n = len(re.findall(re.escape(tag) + r"[\s/>]", text))
        if n > limit:
            raise ValueError(f"{argname}: URDF has {n} {tag}> elements, more than the limit of {limit} ({const})")
    return out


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
