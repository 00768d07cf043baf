"""sight_culling: the visibility model's culled occlusion test.

References: occlusion.visibility (every marker-capsule pair through the exact test), the
exact test's per-pair decisions (occlusion._sight_and_marker_distances on every pair, the
brute-force reference for the bounds), transform_points and Camera.in_view on marker-major rows.
"""

import pytest
import torch
from scenes import F64

from torchmimesis import sight_culling
from torchmimesis.camera import Camera
from torchmimesis.kinematics import Humanoid
from torchmimesis.occlusion import (OCCLUSION_TOL, SIGHT_MARGIN, _sight_and_marker_distances, body_capsules,
                                    visibility)
from torchmimesis.rigid import transform_points
from torchmimesis.sight_culling import sight_culled_visibility
from torchmimesis.viewpoints import paper_views, random_views


@pytest.fixture(scope="module")
def scene():
    h, cam = Humanoid.default(), Camera.default()
    g = torch.Generator().manual_seed(0)
    p = h.marker_positions(0.6 * torch.randn(500, h.n_joints, generator=g, dtype=F64))
    near = random_views(4, h, cam, seed=3, distance=(0.4, 1.2), min_visible=4)   # the camera inside some bounds
    far = random_views(2, h, cam, seed=5, distance=(12.0, 25.0), min_visible=4)  # the round-off grown with distance
    views = torch.cat([paper_views(), random_views(6, h, cam, seed=11), near, far])
    return h, cam, p, body_capsules(h), views


def _of(caps, dtype):
    return {k: (v.to(dtype) if isinstance(v, torch.Tensor) and v.is_floating_point() else v) for k, v in caps.items()}


@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_the_same_booleans_as_every_pair_tested(scene, dtype):
    """Every boolean equals occlusion.visibility's (each pair through the exact test), in float32
    and float64, over paper, random, near and far views, in chunks that do not divide the set."""
    h, cam, p, caps, views = scene
    p, caps, camd = p.to(dtype), _of(caps, dtype), cam.to(dtype=dtype)
    n_hidden = 0
    for T in views.to(dtype):
        ref = visibility(p, T, camd, capsules=caps)
        assert torch.equal(sight_culled_visibility(p, T, camd, caps, chunk=96), ref)
        n_hidden += int((camd.in_view(transform_points(T, p)) & ~ref).sum())
    assert n_hidden > 300  # the views do hide markers


def test_the_bounds_keep_every_pair_the_exact_test_blocks(scene):
    """Brute force: the exact test's decision on every (marker, capsule) pair in float32 (the
    sight segment within radius - tol of the axis, not attached, the marker in view); each
    blocked pair is among the bounds' candidates, which are a small part of all pairs."""
    h, cam, p, caps, views = scene
    p, caps, cam32 = p.float(), _of(caps, torch.float32), cam.to(dtype=torch.float32)
    n_blocked = n_cand = n_all = 0
    for T in views.float():
        pc = transform_points(T, p)                                           # [P, n, 3]
        extra = transform_points(T, caps["extra_D"]).unsqueeze(0).expand(pc.shape[0], -1, 3)
        pts = torch.cat([pc, extra], 1)
        end = pc * (1.0 - SIGHT_MARGIN / pc.norm(dim=-1, keepdim=True).clamp_min(1e-12)).clamp_min(0.0)
        d, _ = _sight_and_marker_distances(end, pc, pts[:, caps["a"]], pts[:, caps["b"]])   # [P, n, C]
        blocked = (d < caps["radius"] - OCCLUSION_TOL) & ~caps["attached"] & cam32.in_view(pc).unsqueeze(-1)
        # the candidates of the culled test, as (configuration, marker, capsule)
        P, n, C = blocked.shape
        planes, rows = sight_culling._camera_planes(T, p)
        vis = sight_culling._in_view(planes, cam32)
        en = planes * (1.0 - SIGHT_MARGIN / rows.norm(dim=-1).clamp_min(1e-12).t()).clamp_min(0.0)
        ptsS = torch.cat([planes, transform_points(T, caps["extra_D"]).t().unsqueeze(2).expand(3, -1, P)], 1)
        qa, qb = ptsS[:, caps["a"]], ptsS[:, caps["b"]]
        d2 = qb - qa
        dot = sight_culling._dot
        kt, ct = sight_culling._candidates(en, dot(en, en), vis, qa, d2, dot(d2, d2), dot(qa, qa), caps["radius"],
                                           caps["attached"], 1.0, 128)
        cand = torch.zeros(P, n, C, dtype=torch.bool)
        cand[kt % P, kt // P, ct // P] = True
        assert not bool((blocked & ~cand).any())
        n_blocked += int(blocked.sum())
        n_cand += int(cand.sum())
        n_all += blocked.numel()
    assert n_blocked > 1000 and n_cand < 0.1 * n_all


@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_planes_have_the_bits_of_the_marker_major_forms(dtype):
    """The rigid map of the coordinate planes and the pixel test on them give the bits of
    transform_points and Camera.in_view: points in front of, beside and behind the camera, past
    the projectable disc of a pincushion camera (kappa > 0), at the image border and NaN."""
    g = torch.Generator().manual_seed(2)
    d = Camera.default()
    for kappa in (-1.8e5, 0.0, 3e5):
        cam = Camera(float(d.focal), d.pixel_size.tolist(), d.center.tolist(), kappa, d.image_size, dtype=dtype)
        p = torch.randn(300, 16, 3, generator=g, dtype=F64) * torch.tensor([1.0, 1.0, 2.0], dtype=F64)
        p[:50, :, 2] = p[:50, :, 2].abs() + 0.5
        p[60, 3] = float("nan")
        p = p.to(dtype)
        T = random_views(1, Humanoid.default(), Camera.default(), seed=int(kappa) % 7)[0].to(dtype)
        planes, rows = sight_culling._camera_planes(T, p)
        ref = transform_points(T, p)
        torch.testing.assert_close(rows, ref, rtol=0, atol=0, equal_nan=True)            # bit for bit
        torch.testing.assert_close(planes, ref.permute(2, 1, 0), rtol=0, atol=0, equal_nan=True)
        edge = cam.backproject(torch.tensor([[-0.5, 10.0], [cam.image_size[0] - 0.5, 20.0]], dtype=dtype))
        pts = torch.cat([ref.reshape(-1, 3), edge, edge * 2.0])
        assert torch.equal(sight_culling._in_view(pts.t(), cam), cam.in_view(pts))


def test_the_fallbacks_give_the_same_booleans(scene, monkeypatch):
    """The marker-major rigid map and the products read from one batched matmul of every pair
    (used where the checks find the planes' product or the float64 multiply-adds forming other
    bits) give the same booleans."""
    h, cam, p, caps, views = scene
    p, caps, cam32 = p.float(), _of(caps, torch.float32), cam.to(dtype=torch.float32)
    got = [sight_culled_visibility(p, T, cam32, caps) for T in views.float()]
    monkeypatch.setitem(sight_culling._PLANES_MATCH, (torch.float32, str(p.device)), False)
    monkeypatch.setitem(sight_culling._FMA_MATCH, (torch.float32, str(p.device)), False)
    ref = [sight_culled_visibility(p, T, cam32, caps) for T in views.float()]
    assert all(torch.equal(a, b) for a, b in zip(got, ref))


def test_no_configurations_and_a_camera_of_another_dtype(scene):
    h, cam, p, caps, views = scene
    assert sight_culled_visibility(p[:0], views[0], cam, caps).shape == (0, 16)
    with pytest.raises(TypeError, match="camera"):
        sight_culled_visibility(p.float(), views[0].float(), cam, _of(caps, torch.float32))


@pytest.mark.parametrize("shape", [(16, 14, 96), (3, 5, 7), (0, 8)])
def test_flat_nonzero_by_words_equals_nonzero(shape):
    g = torch.Generator().manual_seed(sum(shape))
    for density in (0.0, 0.03, 0.5, 1.0):
        mask = torch.rand(shape, generator=g) < density
        assert torch.equal(sight_culling._flat_nonzero(mask), mask.reshape(-1).nonzero().squeeze(1))


def test_pairs_the_same_in_every_configuration_are_tested_once(scene):
    """The static markers (one point in every configuration) against the capsules whose ends are
    static (trunk, head) are found bit for bit, and a marker moved by 1 mm in one configuration
    leaves them; the booleans equal visibility's, with static markers the trunk hides in every
    configuration."""
    h, cam, p, caps, views = scene
    p, caps, cam32 = p.float(), _of(caps, torch.float32), cam.to(dtype=torch.float32)
    n = p.shape[1]
    static = (p == p[:1]).all(2).all(0)                                       # [n]
    assert 0 < int(static.sum()) < n
    ends = torch.cat([static, torch.ones(caps["extra_D"].shape[0], dtype=torch.bool)])
    expect = static[:, None] & (ends[caps["a"]] & ends[caps["b"]])[None, :] & ~caps["attached"]
    assert bool(expect.any())
    moved = p.clone()
    k = int(static.nonzero()[0])
    moved[7, k, 0] += 1e-3
    n_hidden_static = 0
    for T in views.float():
        for q, want in ((p, expect), (moved, expect & (torch.arange(n) != k)[:, None])):
            planes, rows = sight_culling._camera_planes(T, q)
            end = planes * (1.0 - SIGHT_MARGIN / rows.norm(dim=-1).clamp_min(1e-12).t()).clamp_min(0.0)
            assert torch.equal(sight_culling._constant_pairs(planes, end, caps), want)
            got = sight_culled_visibility(q, T, cam32, caps)
            assert torch.equal(got, visibility(q, T, cam32, capsules=caps))
        seen = cam32.in_view(transform_points(T, p))
        n_hidden_static += int((seen & ~got)[:, static].all(0).sum())
    assert n_hidden_static > 0
