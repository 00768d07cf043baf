"""decode: the Viterbi path under the recognized symbol, the conditioned generation, smoothing.

References: explicit sub-block Gaussian algebra in NumPy on the path states, brute-force
enumeration of every state path, and a direct NumPy convolution.
"""
import itertools

import numpy as np
import pytest
import torch
from scenes import F64, np_marginal_logpdf, observed, paper_view

from torchmimesis.decode import gaussian_smooth, recognized_path


def test_conditioned_generation_equals_explicit_sub_block_algebra(small_setup):
    """Recompute one sequence's conditioned joint angles with NumPy sub-blocks on its Viterbi path."""
    mim = small_setup["mim"]
    T = paper_view(0)
    label, th, uv, vis = observed(small_setup, T)[0]
    r = mim.imitate(uv, vis, strategy="I")
    syms = mim.view(r.T_CD, "I")[0].symbols
    S = (syms.covars + syms.noise_covar).numpy()
    mu, cc, jm = syms.means.numpy(), syms.cross_covars.numpy(), syms.joint_means.numpy()
    logw = np.log(syms.weights.numpy())
    x = uv.reshape(uv.shape[0], -1).numpy()
    m = vis.repeat_interleave(2, -1).numpy()
    k = r.index
    for t in range(0, uv.shape[0], 7):
        s = int(r.states[t])
        o = np.flatnonzero(m[t])
        lp, means = [], []
        for c in range(mu.shape[2]):
            Soo = S[k, s, c][np.ix_(o, o)]
            res = x[t, o] - mu[k, s, c, o]
            lp.append(logw[k, s, c] + np_marginal_logpdf(x[t], mu[k, s, c], S[k, s, c], m[t]))
            means.append(jm[k, s, c] + cc[k, s, c][:, o] @ np.linalg.solve(Soo, res))
        lp = np.array(lp)
        w = np.exp(lp - lp.max())
        w /= w.sum()
        ref = (w[:, None] * np.array(means)).sum(0)
        np.testing.assert_allclose(r.joint_angles[t].numpy(), ref, atol=1e-7)
        paper = (syms.weights[k, s].numpy()[:, None] * jm[k, s]).sum(0)
        np.testing.assert_allclose(r.joint_angles_paper[t].numpy(), paper, atol=1e-12)



@pytest.mark.parametrize("seed", [0, 1, 2])
def test_recognized_path_equals_brute_force_enumeration(seed):
    """Each sequence's path under its own recognized symbol is the argmax over every state path."""
    g = torch.Generator().manual_seed(seed)
    B, T, K, N = 3, 5, 2, 3
    log_b = torch.randn(B, T, K, N, generator=g, dtype=F64)
    log_pi = torch.log_softmax(torch.randn(K, N, generator=g, dtype=F64), -1)
    log_A = torch.log_softmax(torch.randn(K, N, N, generator=g, dtype=F64), -1)
    lengths = torch.tensor([5, 3, 4])
    index = torch.tensor([1, 0, 1])
    got = recognized_path(log_b, index, log_pi, log_A, lengths)
    for b in range(B):
        k, L = int(index[b]), int(lengths[b])
        best = max(itertools.product(range(N), repeat=L),
                   key=lambda p: float(log_pi[k, p[0]] + log_b[b, 0, k, p[0]]
                                       + sum(log_A[k, p[t - 1], p[t]] + log_b[b, t, k, p[t]] for t in range(1, L))))
        assert got[b, :L].tolist() == list(best)
        assert (got[b, L:] == -1).all()


def test_gaussian_smooth_equals_direct_normalized_convolution():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(2, 11, 3, generator=g, dtype=F64)
    lengths = torch.tensor([11, 6])
    sigma = 1.3
    got = gaussian_smooth(x, lengths, sigma)
    half = int(np.ceil(3 * sigma))
    for b in range(2):
        L = int(lengths[b])
        xn = x[b, :L].numpy()
        for t in range(L):
            js = [j for j in range(t - half, t + half + 1) if 0 <= j < L]
            w = np.exp(-0.5 * ((np.array(js) - t) / sigma) ** 2)
            np.testing.assert_allclose(got[b, t].numpy(), (w[:, None] * xn[js]).sum(0) / w.sum(), atol=1e-12)
        np.testing.assert_array_equal(got[b, L:].numpy(), x[b, L:].numpy())  # padding untouched
    assert torch.equal(gaussian_smooth(x, lengths, 0.0), x)


def test_decoder_stage_recognizes_decodes_and_generates(small_setup):
    """The Decoder stage of a view: the argmax symbol, the log-space max-product path under it
    (written out in NumPy), the paper's state means along that path, and the smoothed conditioned
    generation equal to an independent NumPy smoothing of the unsmoothed one."""
    from torchmimesis.decode import Decoder

    mim = small_setup["mim"]
    T = paper_view(0)
    label, th, uv, vis = observed(small_setup, T)[0]
    view, _, _ = mim.view(T, "I")
    x, m = mim.observation_features(uv[None], vis[None], "I")
    L = torch.tensor([uv.shape[0]])
    comp, log_b = view(x, m, L)
    loglik = torch.randn(1, len(mim.names), dtype=F64, generator=torch.Generator().manual_seed(3))
    index, states, joints, paper = Decoder(view, mim.log_pi, mim.log_A, mim.joint_state_means)(
        x, m, L, comp, log_b, loglik)
    k = int(loglik.argmax())
    assert int(index[0]) == k
    # max-product recursion with back-pointers, NumPy (ties: lowest state, as the library)
    lb, lp, lA = log_b[0, :, k].numpy(), mim.log_pi[k].numpy(), mim.log_A[k].numpy()
    with np.errstate(divide="ignore"):
        d, back = lp + lb[0], []
        for t in range(1, lb.shape[0]):
            cand = d[:, None] + lA
            back.append(cand.argmax(0))
            d = cand.max(0) + lb[t]
    path = [int(d.argmax())]
    for bp in reversed(back):
        path.append(int(bp[path[-1]]))
    assert states[0].tolist() == path[::-1]
    jsm = mim.joint_state_means[k].numpy()
    np.testing.assert_array_equal(paper[0].numpy(), jsm[states[0].numpy()])
    sigma = 1.0
    smoothed = Decoder(view, mim.log_pi, mim.log_A, mim.joint_state_means, smoothing=sigma)(
        x, m, L, comp, log_b, loglik)[2][0].numpy()
    raw = joints[0].numpy()
    half = int(np.ceil(3 * sigma))
    for t in (0, 5, raw.shape[0] - 1):
        js = [j for j in range(t - half, t + half + 1) if 0 <= j < raw.shape[0]]
        w = np.exp(-0.5 * ((np.array(js) - t) / sigma) ** 2)
        np.testing.assert_allclose(smoothed[t], (w[:, None] * raw[js]).sum(0) / w.sum(), atol=1e-12)


def test_decoder_functions_bad_input():
    from torchmimesis.decode import conditioned_joints, state_means

    g = torch.Generator().manual_seed(0)
    B, T, K, N, M, D, J = 2, 4, 2, 3, 2, 5, 3
    log_b = torch.randn(B, T, K, N, generator=g, dtype=F64)
    log_pi, log_A = torch.zeros(K, N, dtype=F64), torch.zeros(K, N, N, dtype=F64)
    L, idx = torch.tensor([4, 2]), torch.tensor([0, 1])
    with pytest.raises(ValueError, match="log_b"):
        recognized_path(log_b[0], idx, log_pi, log_A, L)
    with pytest.raises(ValueError, match="index"):
        recognized_path(log_b, torch.tensor([0, 2]), log_pi, log_A, L)
    with pytest.raises(ValueError, match="lengths"):
        recognized_path(log_b, idx, log_pi, log_A, torch.tensor([5, 2]))
    with pytest.raises(ValueError, match="log_pi"):
        recognized_path(log_b, idx, log_pi[:, :2], log_A, L)
    x = torch.randn(B, T, J, generator=g, dtype=F64)
    with pytest.raises(ValueError, match="sigma"):
        gaussian_smooth(x, L, -1.0)
    with pytest.raises(TypeError, match="lengths"):
        gaussian_smooth(x, torch.tensor([1.5, 2.0]), 1.0)
    with pytest.raises(TypeError, match="x"):
        gaussian_smooth(x.numpy(), L, 1.0)
    kw = dict(means=torch.zeros(K, N, M, D, dtype=F64), covars=torch.eye(D, dtype=F64).expand(K, N, M, D, D),
              cross=torch.zeros(K, N, M, J, D, dtype=F64), joint_means=torch.zeros(K, N, M, J, dtype=F64),
              log_weights=torch.zeros(K, N, M, dtype=F64))
    xo, mo = torch.zeros(B, T, D, dtype=F64), torch.ones(B, T, D, dtype=torch.bool)
    comp, states = torch.zeros(B, T, K, N, M, dtype=F64), torch.zeros(B, T, dtype=torch.long)
    assert conditioned_joints(xo, mo, comp, idx, states, **kw).shape == (B, T, J)
    with pytest.raises(TypeError, match="mask"):
        conditioned_joints(xo, mo.float(), comp, idx, states, **kw)
    with pytest.raises(ValueError, match="comp"):
        conditioned_joints(xo, mo, comp[..., :1], idx, states, **kw)
    with pytest.raises(ValueError, match="states"):
        conditioned_joints(xo, mo, comp, idx, states[:, :2], **kw)
    with pytest.raises(ValueError, match="weights"):
        state_means(kw["joint_means"], torch.ones(K, N, dtype=F64))


# ----------------------------------------------------------------------------- classes of bad input
def _decode_entries():
    from torchmimesis.decode import gaussian_smooth, recognized_path

    g = torch.Generator().manual_seed(0)
    B, T, K, N = 2, 5, 2, 3
    log_b = torch.randn(B, T, K, N, generator=g, dtype=F64)
    log_pi, log_A = torch.log(torch.full((K, N), 1 / N, dtype=F64)), torch.log(torch.full((K, N, N), 1 / N, dtype=F64))
    x = torch.randn(B, T, 3, generator=g, dtype=F64)
    return {
        "gaussian_smooth": lambda L: gaussian_smooth(x, L, 1.0),
        "recognized_path": lambda L: recognized_path(log_b, torch.tensor([0, 1]), log_pi, log_A, L),
    }


@pytest.mark.parametrize("entry", ["gaussian_smooth", "recognized_path"])
@pytest.mark.parametrize("lengths,err,msg", [
    ([2.5, 3.0], TypeError, "integers"), (torch.tensor([2.5, 3.0]), TypeError, "integers"),
    ([True, True], TypeError, "integers"), (torch.tensor([True, False]), TypeError, "integers"),
    ([0, 3], ValueError, ">= 1"), ([3, 6], ValueError, "<= T = 5"), ([3], ValueError, r"shape \[2\]"),
    ("35", TypeError, "lengths"), (torch.tensor([3, 4], dtype=torch.complex64), TypeError, "integers"),
])
def test_lengths_of_the_wrong_kind_are_refused_by_every_decoder_function(entry, lengths, err, msg):
    with pytest.raises(err, match=msg):
        _decode_entries()[entry](lengths)


@pytest.mark.parametrize("entry", ["gaussian_smooth", "recognized_path"])
def test_lengths_as_a_list_of_ints_equal_a_long_tensor(entry):
    f = _decode_entries()[entry]
    assert torch.equal(f([5, 3]), f(torch.tensor([5, 3])))


def test_decoder_inputs_of_the_wrong_kind():
    from torchmimesis.decode import Decoder, decode, gaussian_smooth, state_means

    x = torch.zeros(1, 4, 3, dtype=F64)
    with pytest.raises(TypeError, match="x must be real"):
        gaussian_smooth(x.to(torch.complex128), [4], 1.0)
    with pytest.raises(ValueError, match="sigma must be <= 10000"):
        gaussian_smooth(x, [4], 1e308)
    with pytest.raises(TypeError, match="sigma"):
        gaussian_smooth(x, [4], True)
    with pytest.raises(TypeError, match="weights must be a float32 or float64"):
        state_means(torch.zeros(1, 1, 1, 2, dtype=F64), torch.ones(1, 1, 1, dtype=torch.long))
    with pytest.raises(TypeError, match="joint_means must be a float32 or float64"):
        state_means(torch.zeros(1, 1, 1, 2, dtype=torch.long), torch.ones(1, 1, 1, dtype=F64))
    with pytest.raises(TypeError, match="index must be an integer"):
        recognized_path(torch.zeros(1, 4, 2, 3, dtype=F64), torch.tensor([0.0]), torch.zeros(2, 3, dtype=F64),
                        torch.zeros(2, 3, 3, dtype=F64), [4])
    with pytest.raises(ValueError, match="index must hold symbols in"):
        recognized_path(torch.zeros(1, 4, 2, 3, dtype=F64), torch.tensor([2]), torch.zeros(2, 3, dtype=F64),
                        torch.zeros(2, 3, 3, dtype=F64), [4])
    with pytest.raises(ValueError, match="at least one symbol"):
        decode(x, x > 0, [4], None, None, torch.zeros(1, 0, dtype=F64), log_pi=None, log_A=None, means=None,
               covars=None, cross=None, joint_means=None, log_weights=None, joint_state_means=None)
    with pytest.raises(ValueError, match="smoothing"):
        Decoder(None, torch.zeros(1, 1), torch.zeros(1, 1, 1), torch.zeros(1, 1, 1), smoothing=-1.0)


@pytest.mark.parametrize("circular", [False, True])
def test_conditioned_joints_from_the_scorer_factors_equal_the_per_frame_factorization(circular):
    """The conditioned generation from the scorer's per-mask factors (decoupled dims, wrapped
    longitudes, empty frames) equals condition_gaussian's factorization per frame and component."""
    from torchmimesis.decode import conditioned_joints
    from torchmimesis.gaussian_scorer import GaussianScorer

    g = torch.Generator().manual_seed(6)
    B, T, K, N, M, D, J = 2, 6, 2, 3, 2, 6, 3
    dec = torch.tensor([False, False, True, False, False, True])
    A = torch.randn(K, N, M, D, D, generator=g, dtype=F64)
    S = A @ A.mT + 0.5 * torch.eye(D, dtype=F64)
    keep = (~dec[:, None] & ~dec[None, :]) | torch.eye(D, dtype=torch.bool)
    S = torch.where(keep, S, torch.zeros_like(S))
    circ = torch.tensor([True, False] * 3) if circular else None
    kw = dict(means=torch.randn(K, N, M, D, generator=g, dtype=F64), covars=S,
              cross=torch.randn(K, N, M, J, D, generator=g, dtype=F64),
              joint_means=torch.randn(K, N, M, J, generator=g, dtype=F64),
              log_weights=torch.log_softmax(torch.randn(K, N, M, generator=g, dtype=F64), -1), circular=circ)
    x = 3.0 * torch.randn(B, T, D, generator=g, dtype=F64)
    mask = torch.rand(B, T, D, generator=g) > 0.3
    mask[0, 0], mask[0, 1], mask[1, 2] = False, ~dec, dec
    comp = torch.randn(B, T, K, N, M, generator=g, dtype=F64)
    index, states = torch.tensor([1, 0]), torch.randint(0, N, (B, T), generator=g)
    scorer = GaussianScorer(kw["means"], S, circular=circ)
    got = conditioned_joints(x, mask, comp, index, states, scorer=scorer, **kw)
    want = conditioned_joints(x, mask, comp, index, states, **kw)
    torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-10)
