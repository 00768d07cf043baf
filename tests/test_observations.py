"""observations: the checks every camera-pipeline entry applies to what it takes in.

Each class of bad input is tried on the check itself; the entry points that use the checks
(Mimesis, sequence_pose, occlusion, view) test the same classes through their own arguments.
"""
import pytest
import torch
from scenes import F64, paper_view

from torchmimesis.camera import Camera
from torchmimesis.kinematics import Humanoid
from torchmimesis.observations import (check_batch, check_camera, check_humanoid, check_observation,
                                       check_pose_matrix, check_poses, check_sequence)


def _seq(T=3):
    uv = torch.full((T, 16, 2), 300.0, dtype=F64)
    vis = torch.ones(T, 16, dtype=torch.bool)
    return uv, vis


@pytest.mark.parametrize("kind,err,msg", [
    ("complex", TypeError, "uv must be real"), ("int", TypeError, "uv must be a float32 or float64"),
    ("float16", TypeError, "uv must be a float32 or float64"), ("list", TypeError, "uv must be a torch.Tensor"),
    ("ndim", ValueError, r"uv must have shape \[T, 16, 2\]"), ("K", ValueError, r"uv must have shape \[T, 16, 2\]"),
    ("visible_int", TypeError, "visible must be a bool"), ("visible_shape", ValueError, "visible must have shape"),
    ("no_frames", ValueError, "at least one frame"), ("nan_visible", ValueError, "uv must be finite"),
    ("inf_visible", ValueError, "uv must be finite"),
])
def test_check_sequence_refuses_every_class(kind, err, msg):
    uv, vis = _seq()
    if kind == "complex":
        uv = uv.to(torch.complex128)
    elif kind == "int":
        uv = uv.long()
    elif kind == "float16":
        uv = uv.half()
    elif kind == "list":
        uv = uv.tolist()
    elif kind == "ndim":
        uv = uv[0]
    elif kind == "K":
        uv, vis = uv[:, :15], vis[:, :15]
    elif kind == "visible_int":
        vis = vis.long()
    elif kind == "visible_shape":
        vis = vis[:2]
    elif kind == "no_frames":
        uv, vis = uv[:0], vis[:0]
    else:
        uv[1, 3, 0] = float("nan") if kind == "nan_visible" else float("inf")
    with pytest.raises(err, match=msg):
        check_sequence(uv, vis, 16)


def test_nan_is_allowed_where_hidden_and_names_follow_the_sequence():
    uv, vis = _seq()
    uv[1, 3] = float("nan")
    vis[1, 3] = False
    check_sequence(uv, vis, 16)
    vis[1, 3] = True
    with pytest.raises(ValueError, match=r"uv\[2\] must be finite"):
        check_sequence(uv, vis, 16, "uv[2]")
    with pytest.raises(TypeError, match=r"visible\[2\] must be a bool"):
        check_sequence(uv, vis.long(), 16, "uv[2]")


def test_check_observation_needs_something_visible_inside_the_image():
    h, cam = Humanoid.default(), Camera.default()
    uv, vis = _seq()
    check_observation(uv, vis, h, cam, 1.0)
    with pytest.raises(ValueError, match="every marker is hidden"):
        check_observation(uv, torch.zeros_like(vis), h, cam, 1.0)
    with pytest.raises(ValueError, match="camera does not match"):
        check_observation(uv * 10, vis, h, cam, 1.0)


def test_check_batch_lists_padded_and_lengths():
    uv, vis = _seq(4)
    seen = []

    def check(u, v, name):
        seen.append((name, u.shape[0]))

    assert len(check_batch([uv, uv[:2]], [vis, vis[:2]], None, check)) == 2
    assert seen == [("uv[0]", 4), ("uv[1]", 2)]
    seen.clear()
    check_batch(torch.stack([uv, uv]), torch.stack([vis, vis]), [4, 3], check)
    assert seen == [("uv[0]", 4), ("uv[1]", 3)]
    for args, err, msg in [
        (([], [], None), ValueError, "non-empty lists"), (([uv], [vis, vis], None), ValueError, "same length"),
        (([uv], [vis], [4]), ValueError, "lengths is only for a padded"), (("uv", "vis", None), TypeError, "lists"),
        ((uv[None][:0], vis[None][:0], None), ValueError, "B = 0"),
        ((uv[None], vis[None], [2.0]), TypeError, "lengths must hold integers"),
        ((uv[None], vis[None], [5]), ValueError, "lengths must be <= T = 4"),
        ((uv[None].to(torch.complex128), vis[None], None), TypeError, "uv must be real"),
        ((uv[None], vis[None].long(), None), TypeError, "visible must be a bool"),
    ]:
        with pytest.raises(err, match=msg):
            check_batch(*args, check)


def test_check_poses_and_pose_matrix():
    T = paper_view(0)
    assert len(check_poses([T, T.float()], 2, F64, "cpu")) == 2
    assert check_poses(T[None], 1, F64, "cpu")[0].dtype == F64
    bad = T.clone()
    bad[3] = torch.tensor([1.0, 2.0, 3.0, 4.0], dtype=F64)
    for args, err, msg in [
        (([T], 2), ValueError, "the batch size is 2"), ((T, 1), ValueError, r"T_CD must be a \[B, 4, 4\]"),
        ((3, 1), TypeError, "T_CD must be a"), (([bad], 1), ValueError, "T_CD: not a rigid transform"),
        (([T, bad], 2), ValueError, r"T_CD\[1\]: not a rigid transform"),
        (([T.to(torch.complex128)], 1), TypeError, "T_CD must be real"), (([T.long()], 1), TypeError, "T_CD"),
    ]:
        with pytest.raises(err, match=msg):
            check_poses(*args, F64, "cpu")
    with pytest.raises(ValueError, match="T0: not a rigid transform"):
        check_pose_matrix(bad, "T0")


def test_check_humanoid_and_camera():
    check_humanoid(Humanoid.default())
    check_camera(Camera.default())
    with pytest.raises(TypeError, match="humanoid must be a Humanoid"):
        check_humanoid("h")
    with pytest.raises(TypeError, match="camera must be a torchmimesis Camera"):
        check_camera(object())
