"""ProtoSymbols: batched training/scoring of K symbols, hmmlearn parity, generation, save/load."""
import json
import struct

import numpy as np
import pytest
import torch

from torchmimesis.hmm import GaussianMixtureHMM
from torchmimesis.symbols import FORMAT_VERSION, ProtoSymbols

hmmlearn_hmm = pytest.importorskip("hmmlearn.hmm")
F64 = dict(dtype=torch.float64)


def random_symbols(K=3, N=4, M=2, D=3, seed=0, **kw):
    g = torch.Generator().manual_seed(seed)
    pi = torch.softmax(torch.randn(K, N, generator=g, **F64), -1)
    A = torch.softmax(2 * torch.randn(K, N, N, generator=g, **F64), -1)
    w = torch.softmax(torch.randn(K, N, M, generator=g, **F64), -1)
    mu = 2 * torch.randn(K, N, M, D, generator=g, **F64)
    Q = torch.randn(K, N, M, D, D, generator=g, **F64)
    cov = Q @ Q.transpose(-1, -2) / D + 0.3 * torch.eye(D, **F64)
    return ProtoSymbols(pi, A, w, mu, cov, names=[f"s{k}" for k in range(K)], **kw)


def hmmlearn_of(ps, k, covars=None):
    h = hmmlearn_hmm.GMMHMM(n_components=ps.n_states, n_mix=ps.n_mix, covariance_type="full",
                            init_params="")
    h.startprob_ = ps.startprob[k].numpy()
    h.transmat_ = ps.transmat[k].numpy()
    h.weights_ = ps.weights[k].numpy()
    h.means_ = ps.means[k].numpy()
    h.covars_ = (ps.covars[k] if covars is None else covars[k]).numpy()
    h.n_features = ps.dim
    return h


def synthetic_dataset(seed=0, n=6, D=3):
    """Three classes of smooth curves (distinct shapes) with noise and variable lengths."""
    g = torch.Generator().manual_seed(seed)
    shapes = {"wave": lambda t: torch.cat([torch.sin(6 * t), torch.cos(6 * t), t], 1),
              "ramp": lambda t: torch.cat([2 * t, -t, torch.sin(3 * t)], 1),
              "bump": lambda t: torch.cat([torch.exp(-20 * (t - 0.5) ** 2), t ** 2, -t], 1)}
    out = {}
    for name, f in shapes.items():
        seqs = []
        for _ in range(n):
            T = int(torch.randint(30, 45, (1,), generator=g))
            t = torch.linspace(0, 1, T, **F64)[:, None]
            seqs.append(f(t) + 0.05 * torch.randn(T, D, generator=g, **F64))
        out[name] = seqs
    return out


def pad(seqs):
    T = max(len(s) for s in seqs)
    x = torch.zeros(len(seqs), T, seqs[0].shape[1], **F64)
    for i, s in enumerate(seqs):
        x[i, : len(s)] = s
    return x, torch.tensor([len(s) for s in seqs])


# ----------------------------------------------------------------------------- scoring

def test_log_likelihood_matches_hmmlearn_per_symbol_with_noise():
    ps = random_symbols()
    noise = 0.2 * torch.eye(3, **F64)
    ps = ps.with_emissions(ps.means, ps.covars, space="image", noise_covar=noise)
    g = torch.Generator().manual_seed(1)
    seqs = [torch.randn(T, 3, generator=g, **F64) for T in (5, 9, 2)]
    x, lengths = pad(seqs)
    ll = ps.log_likelihood(x, lengths=lengths)
    assert ll.shape == (3, 3)
    for k in range(3):
        ref = hmmlearn_of(ps, k, covars=ps.covars + noise)
        for b, s in enumerate(seqs):
            want = ref.score(s.numpy())
            assert abs(float(ll[b, k]) - want) <= 1e-8 * abs(want)
    idx, scores = ps.recognize(x, lengths=lengths)
    assert torch.equal(idx, ll.argmax(-1)) and torch.equal(scores, ll)


def test_viterbi_under_given_symbols_matches_hmmlearn():
    ps = random_symbols(seed=2)
    g = torch.Generator().manual_seed(2)
    seqs = [torch.randn(T, 3, generator=g, **F64) for T in (6, 4, 8)]
    x, lengths = pad(seqs)
    sym = torch.tensor([2, 0, 2])
    path = ps.viterbi(x, lengths=lengths, symbol=sym)
    for b, s in enumerate(seqs):
        _, want = hmmlearn_of(ps, int(sym[b])).decode(s.numpy(), algorithm="viterbi")
        assert path[b, : len(s)].tolist() == want.tolist()
        assert (path[b, len(s):] == -1).all()
    assert torch.equal(ps.viterbi(x, lengths=lengths, symbol=["s2", "s0", "s2"]), path)


def test_hmm_and_from_hmms_round_trip():
    ps = random_symbols(seed=3)
    h = ps.hmm("s1")
    assert isinstance(h, GaussianMixtureHMM)
    x = torch.randn(2, 7, 3, **F64)
    torch.testing.assert_close(h.log_likelihood(x), ps.log_likelihood(x)[:, 1], rtol=1e-12, atol=0)
    back = ProtoSymbols.from_hmms([ps.hmm(n) for n in ps.names], ps.names)
    for n in ("startprob", "transmat", "weights", "means", "covars"):
        assert torch.equal(getattr(back, n), getattr(ps, n))
    with pytest.raises(ValueError, match="unknown symbol 'nope'"):
        ps.hmm("nope")


def test_with_emissions_keeps_A_pi_c():
    ps = random_symbols(seed=4)
    mu = torch.randn(3, 4, 2, 5, **F64)
    cov = torch.eye(5, **F64).expand(3, 4, 2, 5, 5).clone()
    new = ps.with_emissions(mu, cov, space="cartesian", joint_means=ps.means,
                            joint_covars=ps.covars, cross_covars=torch.zeros(3, 4, 2, 3, 5, **F64),
                            meta={"step": "test"})
    assert new.space == "cartesian" and new.dim == 5 and new.meta == {"step": "test"}
    for n in ("startprob", "transmat", "weights"):
        assert torch.equal(getattr(new, n), getattr(ps, n))
    assert torch.equal(new.joint_means, ps.means)


def test_conversions_only_delegate(monkeypatch):
    import torchmimesis.convert as convert
    calls = []
    for fn in ("symbols_to_cartesian", "symbols_transform", "symbols_to_image",
               "symbols_to_spherical"):
        monkeypatch.setattr(convert, fn, lambda *a, _fn=fn, **kw: calls.append((_fn, a, kw)) or _fn)
    ps = random_symbols()
    assert ps.to_cartesian("H", method="monte_carlo", n_samples=5) == "symbols_to_cartesian"
    assert ps.transform("T", x=1) == "symbols_transform"
    assert ps.to_image("cam") == "symbols_to_image"
    assert ps.to_spherical(y=2) == "symbols_to_spherical"
    assert calls[0] == ("symbols_to_cartesian", (ps, "H"), {"method": "monte_carlo", "n_samples": 5})
    assert calls[1][1] == (ps, "T") and calls[3][2] == {"y": 2}


# ----------------------------------------------------------------------------- training

def test_fit_recognizes_held_out_sequences():
    train = synthetic_dataset(0, n=5)
    test = synthetic_dataset(1, n=3)
    ps = ProtoSymbols.fit(train, n_states=5, n_mix=2, n_iter=10, progress=False)
    assert ps.names == ["wave", "ramp", "bump"] and ps.space == "joint"
    assert (np.diff(ps.fit_history) >= -1e-9 * np.abs(ps.fit_history[1:])).all()
    assert ps.fit_history_per_symbol.shape == (len(ps.fit_history), 3)
    np.testing.assert_allclose(ps.fit_history_per_symbol.sum(1).numpy(), ps.fit_history)
    seqs, labels = [], []
    for k, n in enumerate(ps.names):
        seqs += test[n]
        labels += [k] * len(test[n])
    x, lengths = pad(seqs)
    idx, scores = ps.recognize(x, lengths=lengths)
    assert idx.tolist() == labels
    assert torch.isfinite(scores).all()


def test_fit_is_reproducible():
    data = synthetic_dataset(2, n=3)
    a = ProtoSymbols.fit(data, n_states=4, n_mix=2, n_iter=3, seed=5, progress=False)
    b = ProtoSymbols.fit(data, n_states=4, n_mix=2, n_iter=3, seed=5, progress=False)
    assert torch.equal(a.means, b.means) and torch.equal(a.covars, b.covars)


def test_fit_float32_model_is_finite():
    data = {k: [s.float() for s in v] for k, v in synthetic_dataset(3, n=3).items()}
    ps = ProtoSymbols.fit(data, n_states=4, n_mix=2, n_iter=4, progress=False, dtype=torch.float32)
    assert ps.means.dtype == torch.float32
    x, lengths = pad([s.double() for s in data["wave"]])
    assert torch.isfinite(ps.log_likelihood(x.float(), lengths=lengths)).all()


# ----------------------------------------------------------------------------- generation

def test_generate_emits_joint_space_of_a_converted_set():
    """Scored in a linear 'image' space x = G theta: the Viterbi path found there indexes the
    joint-space Gaussians; method='conditional' recovers theta from x better than the means."""
    train = synthetic_dataset(4, n=5)
    ps = ProtoSymbols.fit(train, n_states=6, n_mix=1, n_iter=8, progress=False)
    G = torch.tensor([[1.0, 0.0, 0.5], [0.0, 1.0, -0.5], [0.3, 0.3, 0.3], [1.0, -1.0, 0.0]], **F64)
    noise = 1e-4 * torch.eye(4, **F64)
    img = ps.with_emissions(ps.means @ G.T, G @ ps.covars @ G.T, space="image", noise_covar=noise,
                            joint_means=ps.means, joint_covars=ps.covars,
                            cross_covars=ps.covars @ G.T)
    theta = synthetic_dataset(5, n=1)["bump"][0]
    x = (theta @ G.T)[None]
    mask = torch.ones_like(x, dtype=torch.bool)
    mask[..., 3] = False
    x = torch.where(mask, x, torch.full_like(x, float("nan")))
    y_mean, s1 = img.generate(x, mask, emit="joint", method="mean")
    y_cond, s2 = img.generate(x, mask, emit="joint", method="conditional")
    assert torch.equal(s1, s2) and y_mean.shape == (1, theta.shape[0], 3)
    assert int(img.recognize(x, mask)[0]) == ps.names.index("bump")
    torch.testing.assert_close(
        y_mean[0], (ps.weights[..., None] * ps.means).sum(-2)[2][s1[0]])
    e_mean = (y_mean[0] - theta).pow(2).mean().sqrt()
    e_cond = (y_cond[0] - theta).pow(2).mean().sqrt()
    assert e_cond < 0.5 * e_mean
    with pytest.raises(ValueError, match="emit='joint' needs joint_means"):
        img.with_emissions(img.means, img.covars, space="image",
                           noise_covar=noise).generate(x, mask, emit="joint")


def test_sample_and_expected_trajectory_shapes():
    ps = random_symbols()
    y, s = ps.sample("s1", 12, generator=torch.Generator().manual_seed(0))
    assert y.shape == (12, 3) and s.shape == (12,)
    y, s = ps.expected_trajectory(0, n_frames=15)
    assert y.shape == (15, 3) and s.shape == (15,)


def test_generate_padding_is_nan_and_minus_one():
    ps = random_symbols()
    x = torch.randn(2, 6, 3, **F64)
    y, s = ps.generate(x, lengths=torch.tensor([6, 3]), symbol=1)
    assert torch.isnan(y[1, 3:]).all() and (s[1, 3:] == -1).all()
    assert torch.isfinite(y[0]).all() and torch.isfinite(y[1, :3]).all()


# ----------------------------------------------------------------------------- save / load

def _with_extras():
    ps = random_symbols(seed=6)
    return ps.with_emissions(ps.means, ps.covars, space="image",
                             noise_covar=0.1 * torch.eye(3, **F64), joint_means=ps.means[..., :2],
                             joint_covars=ps.covars[..., :2, :2],
                             cross_covars=ps.covars[..., :2, :], meta={"view": [1, 2, 3]})


def test_save_load_round_trip(tmp_path):
    ps = _with_extras()
    p = ps.save(tmp_path / "sub" / "m.safetensors")
    assert [f.name for f in p.parent.iterdir()] == ["m.safetensors"]       # no temp file left
    back = ProtoSymbols.load(p)
    assert back.names == ps.names and back.space == "image" and back.meta == {"view": [1, 2, 3]}
    for n in ("startprob", "transmat", "weights", "means", "covars", "noise_covar", "joint_means",
              "joint_covars", "cross_covars"):
        assert torch.equal(getattr(back, n), getattr(ps, n)), n
    x = torch.randn(2, 5, 3, **F64)
    assert torch.equal(back.log_likelihood(x), ps.log_likelihood(x))
    plain = random_symbols(seed=7)
    plain.save(tmp_path / "plain.safetensors")
    assert ProtoSymbols.load(tmp_path / "plain.safetensors").noise_covar is None


def test_save_failure_leaves_previous_file_and_no_temp_file(tmp_path, monkeypatch):
    import os
    import stat

    import torchmimesis.files as files
    p = random_symbols(seed=7).save(tmp_path / "m.safetensors")
    before = p.read_bytes()
    old_umask = os.umask(0o022)
    os.umask(old_umask)
    assert stat.S_IMODE(p.stat().st_mode) == 0o666 & ~old_umask  # readable by others

    def fail(*a, **k):
        raise OSError("disk full")
    monkeypatch.setattr(files.os, "replace", fail)
    with pytest.raises(OSError, match="disk full"):
        _with_extras().save(p)
    assert [f.name for f in tmp_path.iterdir()] == ["m.safetensors"]
    assert p.read_bytes() == before


def test_load_truncated_file(tmp_path):
    p = _with_extras().save(tmp_path / "m.safetensors")
    blob = p.read_bytes()
    for cut in (0, 5, 100, len(blob) - 1):
        (tmp_path / "t.safetensors").write_bytes(blob[:cut])
        with pytest.raises(ValueError, match="truncated or corrupt"):
            ProtoSymbols.load(tmp_path / "t.safetensors")


def test_load_corrupt_file(tmp_path):
    p = _with_extras().save(tmp_path / "m.safetensors")
    blob = bytearray(p.read_bytes())
    blob[-20] ^= 0xFF                                                    # flip bits in the data
    (tmp_path / "c.safetensors").write_bytes(bytes(blob))
    with pytest.raises(ValueError, match="checksum"):
        ProtoSymbols.load(tmp_path / "c.safetensors")
    (tmp_path / "g.safetensors").write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00not json at all!")
    with pytest.raises(ValueError, match="corrupt"):
        ProtoSymbols.load(tmp_path / "g.safetensors")


def _rewrite_metadata(path, **changes):
    blob = path.read_bytes()
    (n,) = struct.unpack("<Q", blob[:8])
    header = json.loads(blob[8:8 + n])
    header["__metadata__"].update(changes)
    h = json.dumps(header).encode()
    h += b" " * (-len(h) % 8)
    path.write_bytes(struct.pack("<Q", len(h)) + h + blob[8 + n:])


def test_load_newer_version_and_foreign_file(tmp_path):
    p = _with_extras().save(tmp_path / "m.safetensors")
    _rewrite_metadata(p, format_version=str(FORMAT_VERSION + 1))
    with pytest.raises(ValueError, match="newer than this torchmimesis reads"):
        ProtoSymbols.load(p)
    from safetensors.torch import save_file
    save_file({"a": torch.zeros(2)}, str(tmp_path / "other.safetensors"))
    with pytest.raises(ValueError, match="not a torchmimesis ProtoSymbols file"):
        ProtoSymbols.load(tmp_path / "other.safetensors")


# ----------------------------------------------------------------------------- bad input

def test_bad_empty_dataset_and_class():
    with pytest.raises(ValueError, match="dataset is empty"):
        ProtoSymbols.fit({}, progress=False)
    with pytest.raises(ValueError, match=r"dataset\['b'\] is empty"):
        ProtoSymbols.fit({"a": [torch.zeros(30, 2, **F64)], "b": []}, n_states=3, progress=False)


def test_bad_dataset_dims_and_short_sequences():
    with pytest.raises(ValueError, match=r"dataset\['b'\]\[0\] has D = 3, expected D = 2"):
        ProtoSymbols.fit({"a": [torch.zeros(30, 2, **F64)], "b": [torch.zeros(30, 3, **F64)]},
                         n_states=3, progress=False)
    with pytest.raises(ValueError, match=r"n_states=20 needs .* dataset\['a'\] has one of 12"):
        ProtoSymbols.fit({"a": [torch.randn(12, 2, **F64)]}, progress=False)


def test_bad_scoring_inputs():
    ps = random_symbols()
    with pytest.raises(ValueError, match="x has D = 2"):
        ps.log_likelihood(torch.zeros(1, 4, 2, **F64))
    with pytest.raises(ValueError, match=r"x must have shape \[B, T, D\]"):
        ps.log_likelihood(torch.zeros(4, 3, **F64))
    x = torch.zeros(1, 4, 3, **F64)
    x[0, 1, 2] = float("nan")
    with pytest.raises(ValueError, match="x contains NaN"):
        ps.log_likelihood(x)
    with pytest.raises(ValueError, match="mask must have shape"):
        ps.log_likelihood(x, mask=torch.ones(1, 4, 2, dtype=torch.bool))
    with pytest.raises(TypeError, match="mask must be a bool tensor"):
        ps.log_likelihood(x, mask=torch.ones(1, 4, 3))
    with pytest.raises(ValueError, match=r"lengths must be <= T = 4"):
        ps.log_likelihood(x.nan_to_num(), lengths=torch.tensor([5]))
    with pytest.raises(ValueError, match="symbol indices must lie"):
        ps.viterbi(x.nan_to_num(), symbol=torch.tensor([3]))


def test_bad_constructor():
    ps = random_symbols()
    args = [ps.startprob, ps.transmat, ps.weights, ps.means, ps.covars]
    with pytest.raises(ValueError, match="names has 2 entries"):
        ProtoSymbols(*args, names=["a", "b"])
    with pytest.raises(ValueError, match="names must be distinct"):
        ProtoSymbols(*args, names=["a", "a", "b"])
    with pytest.raises(ValueError, match="space must be one of"):
        ProtoSymbols(*args, names=["a", "b", "c"], space="moon")
    with pytest.raises(TypeError, match="covars has dtype torch.float32"):
        ProtoSymbols(*args[:4], args[4].float(), names=["a", "b", "c"])
    with pytest.raises(ValueError, match=r"noise_covar must have shape \[3, 3\]"):
        ProtoSymbols(*args, names=["a", "b", "c"], noise_covar=torch.eye(2, **F64))
    with pytest.raises(ValueError, match="meta must be JSON-serialisable"):
        ProtoSymbols(*args, names=["a", "b", "c"], meta={"x": object()})
