"""Helpers shared by the occlusion, pose, view and recognizer tests: a table-driven stand-in
humanoid with known marker layouts, upright views of it, observations of the small trained model's
test patterns, and a NumPy reference for masked Gaussian densities."""
import math

import torch

F64 = torch.float64
NAMES = ["waist", "chest", "l_shoulder", "r_shoulder", "l_hip", "r_hip", "l_elbow", "r_elbow",
         "l_wrist", "r_wrist", "l_knee", "r_knee", "l_ankle", "r_ankle", "l_toe", "r_toe"]
BONES = [("waist", "chest"), ("waist", "l_hip"), ("waist", "r_hip"), ("chest", "l_shoulder"),
         ("chest", "r_shoulder"), ("l_shoulder", "l_elbow"), ("l_elbow", "l_wrist"),
         ("r_shoulder", "r_elbow"), ("r_elbow", "r_wrist"), ("l_hip", "l_knee"), ("l_knee", "l_ankle"),
         ("l_ankle", "l_toe"), ("r_hip", "r_knee"), ("r_knee", "r_ankle"), ("r_ankle", "r_toe")]
# arms hanging at the sides; the contract's trunk layout
REST = {
    "waist": (0, 0, 0), "chest": (0, 0, 0.35), "l_shoulder": (0, 0.19, 0.48), "r_shoulder": (0, -0.19, 0.48),
    "l_hip": (0, 0.09, 0), "r_hip": (0, -0.09, 0), "l_elbow": (0, 0.21, 0.18), "r_elbow": (0, -0.21, 0.18),
    "l_wrist": (0, 0.22, -0.07), "r_wrist": (0, -0.22, -0.07), "l_knee": (0, 0.09, -0.41),
    "r_knee": (0, -0.09, -0.41), "l_ankle": (0, 0.09, -0.82), "r_ankle": (0, -0.09, -0.82),
    "l_toe": (0.15, 0.09, -0.87), "r_toe": (0.15, -0.09, -0.87),
}


class TableHumanoid:
    """A stand-in humanoid whose 'joint angles' select one of a few hand-built marker layouts:
    theta[..., 0] = index of the layout (the other 19 entries are ignored)."""

    n_joints = 20
    n_markers = 16
    dtype = F64
    device = torch.device("cpu")
    marker_names = NAMES
    static_marker_names = NAMES[:6]
    static_marker_indices = torch.arange(6)
    bones = BONES

    def __init__(self, layouts):
        self.layouts = torch.stack([torch.tensor([lay[n] for n in NAMES], dtype=F64) for lay in layouts])

    def marker_positions(self, theta):
        return self.layouts[theta[..., 0].round().long()]

    def static_marker_positions(self):
        return self.layouts[0, :6]

    def head_position(self):
        return torch.tensor([0.0, 0.0, 0.70], dtype=F64)


R0 = torch.tensor([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]], dtype=F64)  # facing the camera


def view(yaw_deg=0.0, t=(0.0, 0.2, 3.0)):
    """T_CD of an upright demonstrator turned by yaw (deg) about his vertical axis, waist at t in {C}."""
    a = math.radians(yaw_deg)
    Rz = torch.tensor([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]], dtype=F64)
    T = torch.eye(4, dtype=F64)
    T[:3, :3] = R0 @ Rz
    T[:3, 3] = torch.tensor(t, dtype=F64)
    return T


def theta_of(layout_index, T=1):
    th = torch.zeros(T, 20, dtype=F64)
    th[:, 0] = layout_index
    return th


def idx(name):
    return NAMES.index(name)


def paper_view(i):
    """T_CD of the paper's i-th view."""
    from torchmimesis.rigid import PAPER_VIEWS, pose_to_matrix

    return pose_to_matrix(torch.tensor(PAPER_VIEWS[i], dtype=F64))


def observed(setup, T_CD, noise_px=0.0, seed=0):
    """Every held-out pattern of ``setup`` observed from ``T_CD``: ``[(label, theta, uv, visible)]``."""
    from torchmimesis.occlusion import observe

    g = torch.Generator().manual_seed(seed)
    out = []
    for label, seqs in setup["test"].items():
        for th in seqs:
            uv, vis = observe(setup["humanoid"], th, T_CD, setup["camera"], noise_px=noise_px, generator=g)
            out.append((label, th, uv, vis))
    return out


def np_marginal_logpdf(x, mu, S, m):
    """Reference: log N(x_o; mu_o, S_oo) of the observed dims ``m`` (NumPy; 0 when none is observed)."""
    import numpy as np

    o = np.flatnonzero(m)
    if o.size == 0:
        return 0.0
    r = x[o] - mu[o]
    Soo = S[np.ix_(o, o)]
    _, logdet = np.linalg.slogdet(Soo)
    return -0.5 * (r @ np.linalg.solve(Soo, r) + logdet + o.size * np.log(2 * np.pi))
