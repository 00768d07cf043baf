"""p3p: the closed-form poses of three points on three rays.

References: the true pose of noise-free synthetic scenes (always among the solutions), OpenCV's
solveP3P (the same number of solutions, the same poses), and each solution's exact fit.
"""
import numpy as np
import pytest
import torch

from torchmimesis.p3p import p3p_poses
from torchmimesis.rigid import make_transform, nearest_rotation

F64 = torch.float64


def _scene(g):
    while True:
        P = torch.randn(3, 3, generator=g, dtype=F64) * 0.3
        R = nearest_rotation(torch.randn(3, 3, generator=g, dtype=F64))
        t = torch.tensor([0.0, 0.0, 4.0], dtype=F64) + 0.5 * torch.randn(3, generator=g, dtype=F64)
        X = P @ R.T + t
        if bool((X[:, 2] > 0.5).all()):
            return P, make_transform(R, t), X


def test_p3p_finds_the_true_pose_and_every_solution_fits_exactly():
    g = torch.Generator().manual_seed(0)
    for _ in range(200):
        P, T, X = _scene(g)
        Ts = p3p_poses(X, P)
        assert 1 <= Ts.shape[0] <= 4
        assert min(float((S - T).abs().max()) for S in Ts) < 1e-9
        for S in Ts:
            Y = P @ S[:3, :3].T + S[:3, 3]
            assert bool((Y[:, 2] > 0).all())
            torch.testing.assert_close(Y / Y.norm(dim=-1, keepdim=True), X / X.norm(dim=-1, keepdim=True),
                                       atol=1e-9, rtol=0)
            assert abs(float(torch.det(S[:3, :3])) - 1) < 1e-12


def test_p3p_matches_opencv():
    cv2 = pytest.importorskip("cv2")
    g = torch.Generator().manual_seed(1)
    for _ in range(100):
        P, _, X = _scene(g)
        Ts = p3p_poses(X, P)
        xy = (X[:, :2] / X[:, 2:]).numpy()
        n, rvecs, tvecs = cv2.solveP3P(P.numpy(), xy, np.eye(3), None, flags=cv2.SOLVEPNP_P3P)
        assert n == Ts.shape[0]
        for r, t in zip(rvecs, tvecs):
            C = make_transform(torch.from_numpy(cv2.Rodrigues(r)[0]), torch.from_numpy(t.ravel()))
            assert min(float((S - C).abs().max()) for S in Ts) < 1e-6


def test_p3p_bad_input():
    P = torch.tensor([[0.0, 0, 0], [0.3, 0, 0], [0, 0.3, 0]], dtype=F64)
    f = P + torch.tensor([0.0, 0, 4.0], dtype=F64)
    with pytest.raises(ValueError, match=r"rays.*\[3, 3\]"):
        p3p_poses(f[:2], P)
    with pytest.raises(ValueError, match=r"model.*\[3, 3\]|\[3, 3\]"):
        p3p_poses(f, P[:2])
    with pytest.raises(TypeError, match="rays"):
        p3p_poses(f.long(), P)
    with pytest.raises(ValueError, match="rays.*finite"):
        p3p_poses(torch.full((3, 3), float("nan"), dtype=F64), P)
    with pytest.raises(ValueError, match="front of the camera"):
        p3p_poses(-f, P)
    with pytest.raises(ValueError, match="newton_steps"):
        p3p_poses(f, P, newton_steps=-1)
    with pytest.raises(TypeError, match="newton_steps"):
        p3p_poses(f, P, newton_steps=1.5)
    with pytest.raises(ValueError, match="non-collinear"):
        p3p_poses(f, torch.tensor([[0.0, 0, 0], [0.1, 0, 0], [0.2, 0, 0]], dtype=F64))
