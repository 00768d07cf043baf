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
    import torchmimesis.projection as projection
    calls = []
    for mod, fn in ((convert, "symbols_to_cartesian"), (convert, "symbols_transform"),
                    (projection, "symbols_to_image"), (projection, "symbols_to_spherical")):
        monkeypatch.setattr(mod, fn, lambda *a, _fn=fn, **kw: calls.append((_fn, a, kw)) or _fn)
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


# ----------------------------------------------------------------------------- validation

def _parts(ps):
    return dict(startprob=ps.startprob, transmat=ps.transmat, weights=ps.weights, means=ps.means,
                covars=ps.covars, names=list(ps.names))


def _set(t, index, value):
    t = t.clone()
    t[index] = value
    return t


def _rank_one(c):
    v = c[..., :, :1]
    return v @ v.transpose(-1, -2)


BAD_PARAMS = {
    "covars-not-symmetric": ("covars", lambda c: c + 0.3 * torch.triu(torch.ones_like(c), 1),
                             "symmetric"),
    "covars-negative-definite": ("covars", lambda c: -c, "positive definite"),
    "covars-zero": ("covars", torch.zeros_like, "positive definite"),
    "covars-singular": ("covars", _rank_one, "positive definite"),
    "covars-nan": ("covars", lambda c: _set(c, (0, 2, 0, 1, 1), float("nan")), "NaN"),
    "startprob-negative": ("startprob", lambda p: _set(_set(p, (0, 0), 1.5), (0, 1), -0.5 - float(p[0, 2:].sum())),
                           "negative"),
    "startprob-not-summing": ("startprob", lambda p: p * 0.5, "sum to 1"),
    "transmat-not-summing": ("transmat", lambda p: p * 1.1, "sum to 1"),
    "weights-nan": ("weights", lambda w: w * float("nan"), "NaN"),
    "weights-inf": ("weights", lambda w: _set(w, (0, 0, 0), float("inf")), "NaN or inf"),
}


@pytest.mark.parametrize("case", list(BAD_PARAMS))
def test_invalid_parameters_are_refused_at_construction_and_load(case, tmp_path):
    """The same class of bad parameter is refused by the constructor, by load (a file written
    with it) and by load_state_dict, each naming the parameter."""
    name, bad, match = BAD_PARAMS[case]
    ps = random_symbols()
    parts = _parts(ps)
    parts[name] = bad(parts[name])
    with pytest.raises(ValueError, match=f"{name}.*{match}|{match}.*{name}|{name} contains {match}"):
        ProtoSymbols(**parts)
    # a file holding the bad values (written by bypassing the checks) is refused on load
    broken = random_symbols()
    getattr(broken, name).copy_(parts[name])
    p = broken.save(tmp_path / "bad.safetensors")
    with pytest.raises(ValueError, match=r"bad\.safetensors: the file's parameters are not a valid model"):
        ProtoSymbols.load(p)
    good = random_symbols()
    with pytest.raises(ValueError, match=name):
        good.load_state_dict({**good.state_dict(), name: parts[name]})
    torch.testing.assert_close(good.covars, random_symbols().covars)    # left unchanged
    # the single HMM: set_params, from_params and load_state_dict
    h = ps.hmm(0)
    one = {n: parts[n][0] for n in ("startprob", "transmat", "weights", "means", "covars")}
    with pytest.raises(ValueError, match=name):
        h.set_params(**one)
    with pytest.raises(ValueError, match=name):
        GaussianMixtureHMM.from_params(**one, topology="ergodic")
    with pytest.raises(ValueError, match=name):
        h.load_state_dict({**h.state_dict(), name: one[name]})


@pytest.mark.parametrize("names,error,match", [
    (["a", "a", "b"], ValueError, "distinct"), (["a", "", "b"], ValueError, r"names\[1\] is empty"),
    (["a", 2, "b"], TypeError, r"names\[1\] must be a string"), ("abc", TypeError, "list of 3 strings"),
    (["a", "b"], ValueError, "names has 2 entries"), (None, TypeError, "names")])
def test_bad_names_are_refused(names, error, match):
    with pytest.raises(error, match=match):
        ProtoSymbols(**{**_parts(random_symbols()), "names": names})


@pytest.mark.parametrize("shape", [(0, 4, 2, 3), (3, 0, 2, 3), (3, 4, 0, 3), (3, 4, 2, 0)])
def test_empty_dimensions_are_refused(shape):
    K, N, M, D = shape
    with pytest.raises(ValueError, match="K, N, M, D >= 1"):
        ProtoSymbols(torch.ones(K, N, **F64), torch.ones(K, N, N, **F64), torch.ones(K, N, M, **F64),
                     torch.zeros(K, N, M, D, **F64), torch.zeros(K, N, M, D, D, **F64),
                     names=[str(k) for k in range(K)])


def test_converted_covariances_may_be_singular_with_noise():
    """A converted set's covariances are singular (markers depend on fewer joints): accepted
    with a noise_covar that makes the scoring covariances positive definite, refused without,
    and refused when negative even with noise."""
    ps = random_symbols()
    G = torch.tensor([[1.0, 0, 0], [0, 1, 0], [1, 1, 0], [0, 0, 1]], **F64)    # rank 3 in 4-D
    mu, cov = ps.means @ G.T, G @ ps.covars @ G.T
    noise = 1e-4 * torch.eye(4, **F64)
    ok = ps.with_emissions(mu, cov, space="cartesian", noise_covar=noise)
    torch.linalg.cholesky(ok.scoring_covars())
    with pytest.raises(ValueError, match="covars must be positive definite.*without noise_covar"):
        ps.with_emissions(mu, cov, space="cartesian")
    with pytest.raises(ValueError, match="covars must be positive semi-definite"):
        ps.with_emissions(mu, -cov, space="cartesian", noise_covar=10 * torch.eye(4, **F64))
    with pytest.raises(ValueError, match="noise_covar must be positive semi-definite"):
        ps.with_emissions(mu, cov, space="cartesian", noise_covar=-noise)


def test_sample_uses_the_models_own_cholesky_factor(monkeypatch):
    """No jitter: sampling never goes through cholesky_safe; one state, one component: the
    sample covariance is the model's (a model with -Sigma cannot even be built)."""
    import torchmimesis.gaussian as gaussian
    monkeypatch.setattr(gaussian, "cholesky_safe", lambda *a, **k: pytest.fail("jitter path"))
    Q = torch.tensor([[1.0, 0.4, 0.0], [0.4, 0.5, 0.1], [0.0, 0.1, 0.2]], **F64)
    one = ProtoSymbols(torch.ones(1, 1, **F64), torch.ones(1, 1, 1, **F64), torch.ones(1, 1, 1, **F64),
                       torch.zeros(1, 1, 1, 3, **F64), Q[None, None, None], names=["q"])
    x, _ = one.sample("q", 20000, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(torch.cov(x.T), Q, atol=0.03, rtol=0)
    with pytest.raises(ValueError, match="positive definite"):
        ProtoSymbols(one.startprob, one.transmat, one.weights, one.means, -one.covars, names=["q"])
    with pytest.raises(ValueError, match="covars must be positive definite"):
        one.sample("q", 5, means=one.means, covars=-one.covars)
    with pytest.raises(ValueError, match="covars must have shape"):
        one.sample("q", 5, means=one.means, covars=one.covars[..., :2, :2])
    for bad, error in ((0, ValueError), (2.0, TypeError), (True, TypeError)):
        with pytest.raises(error, match="n_frames"):
            one.sample("q", bad)


def test_load_with_a_bad_dtype_or_device_names_it(tmp_path):
    p = random_symbols().save(tmp_path / "m.safetensors")
    for dtype in (torch.int64, torch.float16, torch.complex128, "float64"):
        with pytest.raises(TypeError, match="dtype must be torch.float32 or torch.float64"):
            ProtoSymbols.load(p, dtype=dtype)
    with pytest.raises(ValueError, match="device"):
        ProtoSymbols.load(p, device="bogus")
    for bad in (3, None, ["m"]):
        with pytest.raises(TypeError, match="path"):
            ProtoSymbols.load(bad)
        with pytest.raises(TypeError, match="path"):
            random_symbols().save(bad)
    assert ProtoSymbols.load(p, dtype=torch.float32).means.dtype == torch.float32


def test_save_is_byte_reproducible(tmp_path):
    """The same symbols saved twice, saved after a load round trip, or with their meta keys
    inserted in another order: identical bytes; an independent reader (safetensors) reads the
    file back."""
    from safetensors.torch import load_file
    ps = _with_extras()
    ps.meta = {"b": 1, "a": {"y": 2, "x": [3, 4]}}
    a = ps.save(tmp_path / "a.safetensors").read_bytes()
    b = ps.save(tmp_path / "b.safetensors").read_bytes()
    assert a == b
    back = ProtoSymbols.load(tmp_path / "a.safetensors")
    assert back.save(tmp_path / "c.safetensors").read_bytes() == a
    back.meta = {"a": {"x": [3, 4], "y": 2}, "b": 1}
    assert back.save(tmp_path / "d.safetensors").read_bytes() == a
    got = load_file(str(tmp_path / "a.safetensors"))
    for n in ("startprob", "transmat", "weights", "means", "covars", "noise_covar", "joint_means",
              "joint_covars", "cross_covars"):
        assert torch.equal(got[n], getattr(ps, n)), n
    assert [f.name for f in tmp_path.iterdir() if f.name.endswith(".tmp")] == []


# ----------------------------------------------------------------------------- unobserved sequences

def test_a_wholly_unobserved_sequence_cannot_be_recognized():
    """mask False everywhere inside lengths: log-likelihood exactly 0 for every symbol (log p
    of nothing), and recognize refuses, naming the sequences; partly observed ones are fine."""
    ps = random_symbols()
    x = torch.randn(4, 6, 3, **F64)
    mask = torch.ones_like(x, dtype=torch.bool)
    mask[1] = False                           # nothing observed
    mask[2, :, :2] = False                    # one dimension observed
    mask[3, :3] = False                       # observed only in padding (lengths 3)
    lengths = [6, 6, 6, 3]
    ll = ps.log_likelihood(x, mask, lengths)
    assert torch.equal(ll[1], torch.zeros(3, **F64)) and torch.equal(ll[3], torch.zeros(3, **F64))
    assert (ll[[0, 2]] < 0).all()
    with pytest.raises(ValueError, match=r"2 sequence\(s\) have no observed value.*x\[1\], x\[3\]"):
        ps.recognize(x, mask, lengths)
    with pytest.raises(ValueError, match="no observed value"):
        ps.viterbi(x, mask, lengths)               # symbol=None recognizes first
    idx, _ = ps.recognize(x[[0, 2]], mask[[0, 2]])
    assert idx.shape == (2,)
    h = ps.hmm(0)
    assert float(h.log_likelihood(x[1:2], mask[1:2])[0]) == 0.0


@pytest.mark.parametrize("lengths,error,match", [
    ([4.0], TypeError, "integers"), ([True], TypeError, "integers"),
    (torch.tensor([4.0]), TypeError, "integers"), ("4", TypeError, "lengths"),
    ([4, 4], ValueError, r"shape \[1\]"), ([0], ValueError, ">= 1"), ([5], ValueError, "<= T")])
def test_bad_lengths_are_refused_everywhere(lengths, error, match):
    ps = random_symbols()
    x = torch.randn(1, 4, 3, **F64)
    for call in (ps.log_likelihood, ps.recognize, ps.viterbi, ps.generate, ps.hmm(1).log_likelihood,
                 ps.hmm(1).viterbi):
        with pytest.raises(error, match=match):
            call(x, None, lengths)
    assert torch.equal(ps.log_likelihood(x, None, [3]), ps.log_likelihood(x, None, torch.tensor([3])))


@pytest.mark.parametrize("dtype", [torch.complex128, torch.int64, torch.bool])
def test_observations_of_another_kind_are_refused(dtype):
    ps = random_symbols()
    x = torch.randn(1, 4, 3, **F64).to(dtype)
    for call in (ps.log_likelihood, ps.recognize, ps.hmm(0).log_likelihood):
        with pytest.raises(TypeError, match="x must be"):
            call(x)


def test_observations_whose_squares_overflow_are_refused():
    ps = random_symbols()
    x = torch.zeros(1, 4, 3, **F64)
    x[0, 2, 1] = 1e200
    with pytest.raises(ValueError, match="x has values up to 1e\\+200"):
        ps.log_likelihood(x)
    mask = torch.ones_like(x, dtype=torch.bool)
    mask[0, 2, 1] = False                     # unobserved values may hold anything
    assert torch.isfinite(ps.log_likelihood(x, mask)).all()


# ----------------------------------------------------------------------------- the functions behind the methods

def test_expected_trajectory_is_the_durations_a_implies():
    from torchmimesis.generation import expected_trajectory
    A = torch.tensor([[0.75, 0.25, 0.0], [0.0, 0.5, 0.5], [0.0, 0.0, 1.0]], **F64)
    w = torch.tensor([[0.5, 0.5], [1.0, 0.0], [0.25, 0.75]], **F64)
    mu = torch.arange(12, **F64).reshape(3, 2, 2)
    y, s = expected_trajectory(torch.tensor([1.0, 0, 0], **F64), A, w, mu)
    # durations 1 / (1 - a_ii) = 4 and 2; the absorbing state gets their mean, 3
    assert s.tolist() == [0] * 4 + [1] * 2 + [2] * 3
    by_hand = [[1.0, 2.0], [4.0, 5.0], [9.5, 10.5]]
    assert y.tolist() == [by_hand[i] for i in s.tolist()]
    with pytest.raises(ValueError, match="n_frames"):
        expected_trajectory(torch.tensor([1.0, 0, 0], **F64), A, w, mu, n_frames=0)


def test_emitted_and_sampling_moments_refuse_bad_choices():
    from torchmimesis.generation import check_method, emitted_moments, sampling_moments
    ps = random_symbols()
    assert check_method("conditional") == "conditional"
    with pytest.raises(ValueError, match="method must be 'mean', 'responsibility' or 'conditional'"):
        check_method("median")
    mu, cov, cross = emitted_moments(ps, "scored", None, None, None)
    assert mu is ps.means and cov is ps.covars and cross is ps.covars
    with pytest.raises(ValueError, match="emit must be"):
        emitted_moments(ps, "bogus", None, None, None)
    with pytest.raises(ValueError, match="emit='joint' needs joint_means"):
        emitted_moments(random_symbols(space="image"), "joint", None, None, None)
    with pytest.raises(ValueError, match="means must have shape"):
        emitted_moments(ps, "scored", ps.means[:1], None, None)
    with pytest.raises(ValueError, match="sampling needs covars"):
        sampling_moments(ps, "scored", ps.means, None)
    with pytest.raises(ValueError, match="covars must have shape"):
        sampling_moments(ps, "scored", ps.means, ps.covars[..., :2, :2])
    noisy = ps.with_emissions(ps.means, ps.covars, "joint", noise_covar=0.5 * torch.eye(3, **F64))
    torch.testing.assert_close(sampling_moments(noisy, "scored", None, None)[1],
                               ps.covars + 0.5 * torch.eye(3, **F64), rtol=0, atol=0)


def test_symbol_indices_resolve_names_and_refuse_the_rest():
    from torchmimesis.validate import name_index, symbol_indices
    names = ["a", "b", "c"]
    assert symbol_indices("b", names, 3, "cpu").tolist() == [1, 1, 1]
    assert symbol_indices(["c", 0], names, 2, "cpu").tolist() == [2, 0]
    assert symbol_indices(torch.tensor([2, 1]), names, 2, "cpu").dtype == torch.long
    assert name_index(names, "c") == 2
    with pytest.raises(ValueError, match="unknown symbol 'z'; known"):
        name_index(names, "z")
    with pytest.raises(ValueError, match="unknown symbol 'z'"):
        symbol_indices(["a", "z"], names, 2, "cpu")
    with pytest.raises(TypeError, match="symbol must hold integer"):
        symbol_indices(torch.tensor([0.0, 1.0]), names, 2, "cpu")
    with pytest.raises(ValueError, match="symbol must have shape"):
        symbol_indices([0, 1, 2], names, 2, "cpu")
    with pytest.raises(ValueError, match="symbol indices must lie in"):
        symbol_indices(3, names, 2, "cpu")


def test_fit_hmm_from_given_parameters_scores_as_hmmlearn():
    from torchmimesis.em_fit import fit_hmm
    ps = random_symbols(K=1, N=3, seed=4)
    g = torch.Generator().manual_seed(5)
    seqs = [torch.randn(n, 3, generator=g, **F64) for n in (7, 9)]
    current = (ps.startprob, ps.transmat, ps.weights, ps.means, ps.covars)
    params, hist, info = fit_hmm(seqs, current, "ergodic", 1, n_iter=0, init=False,
                                 progress=False)
    for p, c in zip(params, current):
        torch.testing.assert_close(p, c, rtol=0, atol=0)
    ref = sum(hmmlearn_of(ps, 0).score(s.numpy()) for s in seqs)
    assert hist[0] == pytest.approx(ref, rel=1e-10)
    assert info["n_iterations"] == 0
    with pytest.raises(ValueError, match="n_iter"):
        fit_hmm(seqs, current, "ergodic", 1, n_iter=-1, progress=False)
    with pytest.raises(ValueError, match="n_states=3 needs sequences of at least 3 frames"):
        fit_hmm([s[:2] for s in seqs], current, "left-to-right", 1, progress=False)


def test_fit_symbols_refuses_bad_data_and_options():
    from torchmimesis.em_fit import fit_symbols
    data = {"a": [torch.randn(12, 2, **F64)], "b": [torch.randn(12, 2, **F64)]}
    with pytest.raises(TypeError, match="dataset must be a dict"):
        fit_symbols([torch.randn(12, 2, **F64)], n_states=2, progress=False)
    with pytest.raises(ValueError, match="reg_covar"):
        fit_symbols(data, n_states=2, reg_covar=0.0, progress=False)
    with pytest.raises(ValueError, match="space"):
        fit_symbols(data, n_states=2, space="bogus", progress=False)
    params, names, meta, hist, hist_k = fit_symbols(data, n_states=2, n_mix=1, n_iter=2,
                                                    progress=False, meta={"tag": 1})
    assert names == ["a", "b"] and meta["tag"] == 1 and meta["n_sequences"] == {"a": 1, "b": 1}
    assert hist_k.shape == (len(hist), 2) and params[3].shape == (2, 2, 1, 2)


def test_symbol_file_functions_refuse_what_is_not_symbols(tmp_path):
    from torchmimesis import symbol_file
    ps = _with_extras()
    t = symbol_file.model_tensors(ps)
    assert sorted(t) == sorted(["startprob", "transmat", "weights", "means", "covars",
                                "noise_covar", "joint_means", "joint_covars", "cross_covars"])
    assert all(v.device.type == "cpu" and v.is_contiguous() for v in t.values())
    with pytest.raises(TypeError, match="symbols must be a ProtoSymbols"):
        symbol_file.model_tensors(object())
    with pytest.raises(TypeError, match="symbols must be a ProtoSymbols"):
        symbol_file.save({"means": 1}, tmp_path / "x.safetensors")
    with pytest.raises(TypeError, match="path"):
        symbol_file.save(ps, 3)
    p = symbol_file.save(ps, tmp_path / "m.safetensors")
    with pytest.raises(TypeError, match="dtype"):
        symbol_file.load(ProtoSymbols, p, dtype=torch.int64)
    back = symbol_file.load(ProtoSymbols, p)
    torch.testing.assert_close(back.cross_covars, ps.cross_covars, rtol=0, atol=0)
