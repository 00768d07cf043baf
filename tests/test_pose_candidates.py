"""pose_candidates: the bag-of-frames score against a brute-force loop, a view's emissions against
the view model called directly, the candidates a batch gets, and bad inputs."""
import numpy as np
import pytest
import torch
from scenes import observed, paper_view

from torchmimesis.pose_candidates import Candidates, _candidates, bag_of_frames, emissions


def test_bag_of_frames_is_each_frames_best_state_summed():
    g = torch.Generator().manual_seed(0)
    log_b = -torch.rand(7, 3, 5, generator=g, dtype=torch.float64) * 50.0
    log_b[2, 1, 4] = float("-inf")                           # an impossible state, never the best
    ref = sum(max(float(log_b[t, k, n]) for k in range(3) for n in range(5)) for t in range(7))
    assert bag_of_frames(log_b) == pytest.approx(ref, rel=1e-14)
    one = torch.tensor([[[-1.5]]], dtype=torch.float32)
    assert bag_of_frames(one) == -1.5


def test_bag_of_frames_bad_input():
    with pytest.raises(TypeError, match="log_b must be"):
        bag_of_frames(np.zeros((2, 3, 4)))
    with pytest.raises(TypeError, match="log_b must be"):
        bag_of_frames(torch.zeros(2, 3, 4, dtype=torch.long))
    with pytest.raises(ValueError, match=r"log_b must have .*\[T, K, N\]"):
        bag_of_frames(torch.zeros(2, 3))
    with pytest.raises(ValueError, match="log_b must have at least one frame"):
        bag_of_frames(torch.zeros(0, 3, 4))


def test_emissions_equal_the_view_model_called_on_its_scored_dims(small_setup):
    mim = small_setup["mim"]
    T = paper_view(1)
    _, _, uv, vis = observed(small_setup, T)[0]
    for strategy in ("I", "II"):
        view, _, _ = mim.view(T, strategy)
        x, m = mim.observation_features(uv, vis, strategy)
        L = torch.tensor([x.shape[0]])
        xs, ms, comp, log_b = emissions(view, x[None], m[None], L)
        if strategy == "II":                                     # rho is not scored
            assert xs.shape[-1] == 2 * x.shape[-1] // 3
        ref_x = x[None][..., view.keep] if view.space == "spherical" else x[None]
        torch.testing.assert_close(xs, ref_x, rtol=0, atol=0)
        c2, b2 = view(xs, ms, L)
        torch.testing.assert_close(log_b, b2, rtol=0, atol=0)
        torch.testing.assert_close(comp, c2, rtol=0, atol=0)
        # each state's mixture density is the logsumexp of its weighted components
        w = torch.log(view.symbols.weights.to(comp.dtype))
        torch.testing.assert_close(log_b, torch.logsumexp(comp + w, -1), rtol=1e-10, atol=1e-8)


def test_emissions_bad_input(small_setup):
    mim = small_setup["mim"]
    view, _, _ = mim.view(paper_view(0), "I")
    _, _, uv, vis = observed(small_setup, paper_view(0))[0]
    x, m = mim.observation_features(uv, vis, "I")
    L = torch.tensor([x.shape[0]])
    with pytest.raises(ValueError, match=r"x must have shape \[\.\.\., 32\]"):
        emissions(view, x[None, :, :-2], m[None, :, :-2], L)
    with pytest.raises(TypeError, match="mask must be a bool"):
        emissions(view, x[None], m[None].double(), L)
    with pytest.raises(TypeError, match="x must be"):
        emissions(view, x[None].tolist(), m[None], L)


def test_candidates_are_the_estimates_then_the_plausible_mirrors(small_setup):
    from torchmimesis.sequence_pose import mirror_hypotheses
    from torchmimesis.viewpoints import random_views

    mim = small_setup["mim"]
    T = random_views(1, mim.humanoid, mim.camera, seed=4)[0]   # a view with a plausible mirror
    obs = observed(small_setup, T, noise_px=1.0, seed=3)[:2]
    seqs = [(o[2], o[3]) for o in obs]
    poses, _ = mim.estimate_poses([u for u, _ in seqs], [v for _, v in seqs])
    plain = _candidates(poses, seqs, False, mim.humanoid, mim.camera, 1.0)
    assert isinstance(plain, Candidates) and plain.n_sequences == 2 and plain.mirrors == []
    assert [i for i, _ in plain.pairs] == [0, 1] and plain.mirror_tried == set() and plain.static_rms == {}
    cand = _candidates(poses, seqs, True, mim.humanoid, mim.camera, 1.0)
    hyps, rms = mirror_hypotheses(poses, [u for u, _ in seqs], [v for _, v in seqs], mim.humanoid, mim.camera,
                                  noise_px=1.0)
    assert len(hyps) > 0 and len(cand.pairs) == 2 + len(hyps) and cand.static_rms == dict(enumerate(rms))
    assert cand.mirror_tried == {i for i, _ in hyps}
    for (i, T), (j, H) in zip(cand.pairs[2:], hyps):
        assert i == j and torch.equal(T, H)
    for i in range(2):
        assert cand.pairs[i][0] == i and torch.equal(cand.pairs[i][1], poses[i])
