"""Scoring at scale: memory budgets, chunked batches and streams.

References: an independent NumPy/SciPy forward algorithm (exact marginalization of the masked
dimensions with ``scipy.stats.multivariate_normal`` on the observed block, ``logsumexp``
recursions) on a few sequences, and the unchunked batch.
"""
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.special import logsumexp
from scipy.stats import multivariate_normal

from torchmimesis.chunking import (DEFAULT_MAX_MEMORY, parse_memory, rows_per_chunk,
                                   scoring_bytes_per_frame, scoring_fixed_bytes,
                                   stream_log_likelihood, stream_recognize)
from torchmimesis.symbols import ProtoSymbols


@pytest.fixture(scope="module")
def symbols():
    g = torch.Generator().manual_seed(3)
    data = {}
    for k, name in enumerate(("a", "b", "c")):
        seqs = []
        for _ in range(4):
            T = int(torch.randint(10, 16, (1,), generator=g))
            t = torch.linspace(0, 1, T, dtype=torch.float64)[:, None]
            seqs.append(torch.cat([torch.sin((2 + k) * t + d) for d in range(3)], 1)
                        + 0.1 * torch.randn(T, 3, generator=g, dtype=torch.float64))
        data[name] = seqs
    return ProtoSymbols.fit(data, n_states=3, n_mix=2, n_iter=3, progress=False)


def batch(B=23, T=14, D=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(B, T, D, generator=g, dtype=torch.float64)
    mask = torch.rand(B, T, D, generator=g) > 0.25
    lengths = torch.randint(4, T + 1, (B,), generator=g)
    x[~mask] = float("nan")               # never read where unobserved
    return x, mask, lengths


def numpy_loglik(sym, x, mask, L):
    """log p(x[:L] | symbol k) for every k, by the textbook forward recursion."""
    pi, A, w = sym.startprob.numpy(), sym.transmat.numpy(), sym.weights.numpy()
    mu, S = sym.means.numpy(), sym.scoring_covars().numpy()
    K, N, M, D = mu.shape
    out = []
    with np.errstate(divide="ignore"):
        for k in range(K):
            lb = np.zeros((L, N))
            for t in range(L):
                o = mask[t]
                if not o.any():
                    continue
                for n in range(N):
                    lb[t, n] = logsumexp([np.log(w[k, n, m]) + multivariate_normal.logpdf(
                        x[t, o], mu[k, n, m, o], S[k, n, m][np.ix_(o, o)]) for m in range(M)])
            a = np.log(pi[k]) + lb[0]
            for t in range(1, L):
                a = logsumexp(a[:, None] + np.log(A[k]), axis=0) + lb[t]
            out.append(logsumexp(a))
    return np.array(out)


def test_parse_memory_units_and_bad_values():
    assert parse_memory(None) == DEFAULT_MAX_MEMORY
    assert parse_memory("512MB") == 512 * 10 ** 6
    assert parse_memory("1.5 GiB") == int(1.5 * 2 ** 30)
    assert parse_memory("2k") == 2000 and parse_memory(4096) == 4096
    assert parse_memory(math.inf) > 10 ** 18
    for bad in ("lots", "512 XB", "", "-1MB"):
        with pytest.raises(ValueError, match="max_memory"):
            parse_memory(bad)
    for bad in (0, -5, float("nan")):
        with pytest.raises(ValueError, match="max_memory must be a positive"):
            parse_memory(bad)
    for bad in (True, [1], b"1MB"):
        with pytest.raises(TypeError, match="max_memory"):
            parse_memory(bad)


def test_budget_smaller_than_one_sequence(symbols):
    with pytest.raises(ValueError, match="smaller than the working memory of one sequence"):
        rows_per_chunk(10_000, 100)
    assert rows_per_chunk(10, 1000, fixed_bytes=900) == 10
    with pytest.raises(ValueError, match=r"\(1010 bytes, of which 1000 do not grow with the batch\)"):
        rows_per_chunk(10, 1000, fixed_bytes=1000)
    x, mask, lengths = batch()
    with pytest.raises(ValueError, match="max_memory"):
        symbols.log_likelihood(x, mask, lengths, max_memory="1KB")
    with pytest.raises(ValueError, match="max_memory"):
        symbols.recognize(x, mask, lengths, max_memory=10)
    with pytest.raises(TypeError, match="max_memory"):
        symbols.log_likelihood(x, mask, lengths, max_memory=True)


def test_chunks_equal_one_batch_and_numpy(symbols):
    x, mask, lengths = batch()
    per_row = scoring_bytes_per_frame(3, 3, 2, 3) * x.shape[1]
    fixed = scoring_fixed_bytes(3, 3, 2, 3)
    whole = symbols.log_likelihood(x, mask, lengths, max_memory=math.inf)
    for rows in (1, 5, 22):
        chunked = symbols.log_likelihood(x, mask, lengths, max_memory=fixed + per_row * rows)
        torch.testing.assert_close(chunked, whole, rtol=1e-13, atol=1e-12)
        idx, sc = symbols.recognize(x, mask, lengths, max_memory=fixed + per_row * rows)
        torch.testing.assert_close(sc, whole, rtol=1e-13, atol=1e-12)
        assert torch.equal(idx, whole.argmax(-1))
    for b in (0, 7, 22):
        ref = numpy_loglik(symbols, x[b].numpy(), mask[b].numpy(), int(lengths[b]))
        np.testing.assert_allclose(whole[b].numpy(), ref, rtol=1e-10)


def test_chunk_errors_name_the_chunk(symbols):
    x, mask, lengths = batch()
    x[9, 0, 0], mask[9, 0, 0] = float("nan"), True
    per_row = scoring_bytes_per_frame(3, 3, 2, 3) * x.shape[1]
    budget = scoring_fixed_bytes(3, 3, 2, 3) + per_row * 5
    with pytest.raises(ValueError, match=r"x\[5:10\]: x contains NaN"):
        symbols.log_likelihood(x, mask, lengths, max_memory=budget)


def test_stream_yields_every_sequence_in_order_within_the_budget(symbols, monkeypatch):
    g = torch.Generator().manual_seed(1)
    seqs = []
    for i in range(17):
        T = int(torch.randint(3, 20, (1,), generator=g))
        x = torch.randn(T, 3, generator=g, dtype=torch.float64)
        seqs.append(x if i % 2 else (x, torch.rand(T, 3, generator=g) > 0.3))
    per_frame = scoring_bytes_per_frame(3, 3, 2, 3)
    fixed = scoring_fixed_bytes(3, 3, 2, 3)
    budget = fixed + per_frame * 60         # a few sequences per chunk
    seen = []
    real = ProtoSymbols.log_likelihood

    def spy(self, x, *a, **k):
        seen.append(x.shape[0] * x.shape[1] * per_frame)
        return real(self, x, *a, **k)

    monkeypatch.setattr(ProtoSymbols, "log_likelihood", spy)
    out = list(stream_log_likelihood(symbols, iter(seqs), max_memory=budget))
    monkeypatch.undo()
    assert len(out) == 17 and len(seen) > 3 and max(seen) <= budget - fixed
    for i in (0, 5, 16):
        x, m = (seqs[i], torch.ones_like(seqs[i], dtype=torch.bool)) if i % 2 else seqs[i]
        ref = numpy_loglik(symbols, x.numpy(), m.numpy(), x.shape[0])
        np.testing.assert_allclose(out[i].numpy(), ref, rtol=1e-10)
    rec = list(stream_recognize(symbols, seqs, max_memory=budget))
    assert [r[0] for r in rec] == [int(s.argmax()) for s in out]


_PEAK_SCRIPT = r"""
import json, sys
import torch
from torchmimesis.symbols import ProtoSymbols
K, N, M, D, T, B, masked, bits = json.loads(sys.argv[1])
torch.set_num_threads(1)
g = torch.Generator().manual_seed(0)
f = dict(dtype=torch.float64)
A = torch.diag_embed(torch.full((K, N), 0.8, **f)) + torch.diag_embed(torch.full((K, N - 1), 0.2, **f), 1)
A[:, -1, -1] = 1.0
pi = torch.zeros(K, N, **f)
pi[:, 0] = 1.0
L = 0.3 * torch.randn(K, N, M, D, D, generator=g, **f)
sym = ProtoSymbols(pi, A, torch.full((K, N, M), 1.0 / M, **f), torch.randn(K, N, M, D, generator=g, **f),
                   L @ L.transpose(-1, -2) + torch.eye(D, **f), [str(k) for k in range(K)], space="image")
sym = sym.to(torch.float32 if bits == 32 else torch.float64)
x = torch.randn(B, T, D, generator=g).to(sym.means.dtype)
mask = (torch.rand(8, D, generator=g) > 0.2)[torch.randint(0, 8, (B, T), generator=g)] if masked else None
sym.log_likelihood(x[:2], None if mask is None else mask[:2], max_memory=float("inf"))


def status(key):                 # this process's own memory (kB): ru_maxrss may hold the parent's
    with open("/proc/self/status") as fh:
        return next(int(ln.split()[1]) for ln in fh if ln.startswith(key + ":")) * 1024


with open("/proc/self/clear_refs", "w") as fh:          # the peak restarts from the resident memory
    fh.write("5")
base = status("VmRSS")
sym.log_likelihood(x, mask, max_memory=float("inf"))
print(max(0, status("VmHWM") - base))
"""


@pytest.mark.slow
@pytest.mark.parametrize("shape", [(9, 20, 3, 32, 60, 300, True, 32), (3, 5, 4, 10, 50, 2000, True, 64),
                                   (2, 4, 8, 40, 50, 2000, False, 32)],
                         ids=["image-space-f32-masked", "f64-masked", "f32-complete"])
def test_scoring_memory_estimate_bounds_the_measured_peak(shape):
    """The peak RSS while scoring one batch (a fresh process) exceeds the memory resident before
    it by less than ``scoring_bytes_per_frame * frames + scoring_fixed_bytes``, the estimate
    the chunks are cut by."""
    import json
    import subprocess
    import sys

    if not Path("/proc/self/clear_refs").is_file():
        pytest.skip("needs /proc/self/status and clear_refs (Linux) for the peak resident memory")
    K, N, M, D, T, B, _, bits = shape
    out = subprocess.run([sys.executable, "-c", _PEAK_SCRIPT, json.dumps(list(shape))],
                         capture_output=True, text=True, timeout=300,
                         env={**__import__("os").environ, "OMP_NUM_THREADS": "1"})
    assert out.returncode == 0, out.stderr[-2000:]
    grown = int(out.stdout.split()[-1])
    item = bits // 8
    estimate = scoring_bytes_per_frame(K, N, M, D, item) * B * T + scoring_fixed_bytes(K, N, M, D, item)
    assert 0 <= grown <= estimate, (grown, estimate)
    assert grown > estimate / 10        # the batch did grow the peak: the check measures something


def test_stream_bad_items(symbols):
    with pytest.raises(TypeError, match=r"sequences\[1\]"):
        list(stream_log_likelihood(symbols, [torch.zeros(4, 3, dtype=torch.float64), "x"]))
    with pytest.raises(ValueError, match=r"sequences\[0\] must be a \[T, D\]"):
        list(stream_log_likelihood(symbols, [torch.zeros(2, 4, 3)]))
    with pytest.raises(ValueError, match=r"working memory of sequences\[0\]"):
        list(stream_log_likelihood(symbols, [torch.zeros(50, 3, dtype=torch.float64)],
                                   max_memory=1000))
    blind = (torch.zeros(5, 3, dtype=torch.float64), torch.zeros(5, 3, dtype=torch.bool))
    with pytest.raises(ValueError, match=r"sequences\[0:2\].*no observed value"):
        list(stream_recognize(symbols, [torch.zeros(5, 3, dtype=torch.float64), blind]))


# ----------------------------------------------------------------------------- recognize many

@pytest.fixture(scope="module")
def observed(tmp_path_factory):
    """A symbol file of three motions and three observed sequences (paper view 1)."""
    from torchmimesis.camera import Camera
    from torchmimesis.kinematics import Humanoid
    from torchmimesis.occlusion import observe
    from torchmimesis.viewpoints import paper_views
    from torchmimesis.synthetic import synthetic_motions

    root = tmp_path_factory.mktemp("many")
    ds = synthetic_motions(seed=0, n_patterns=3, motions=["walk", "squat", "punch"])
    sym = ProtoSymbols.fit(ds, n_states=4, n_mix=1, n_iter=3, reg_covar=1e-2, progress=False)
    path = sym.save(root / "sym.safetensors")
    obs = [observe(Humanoid.default(), ds[m][0], paper_views()[0], Camera.default())
           for m in ("walk", "squat", "punch")]
    return root, path, obs


def _lines(text):
    import json
    return [json.loads(s) for s in text.splitlines() if s.strip()]


def test_recognize_a_folder_and_a_batch_file(observed, tmp_path, capsys):
    from safetensors.torch import save_file

    from torchmimesis.cli import main

    root, sym, obs = observed
    singles = []
    for i, (uv, vis) in enumerate(obs):
        f = tmp_path / f"s{i}.npz"
        np.savez(f, uv=uv.numpy(), visible=vis.numpy())
        assert main(["recognize", str(sym), str(f), "--json"]) == 0
        singles.append(_lines(capsys.readouterr().out)[0])
    folder = tmp_path / "folder"
    folder.mkdir()
    np.savez(folder / "a10.npz", uv=obs[2][0].numpy(), visible=obs[2][1].numpy())
    save_file({"uv": obs[0][0], "visible": obs[0][1]}, str(folder / "a2.safetensors"))
    torch.save({"uv": obs[1][0], "visible": obs[1][1]}, folder / "a3.pt")
    np.savez(folder / "bad.npz", nothing=np.zeros(3))
    assert main(["recognize", str(sym), str(folder), "--json"]) == 1      # one file failed
    got = _lines(capsys.readouterr().out)
    assert [g["sequence"] for g in got] == ["a2.safetensors", "a3.pt", "a10.npz", "bad.npz"]
    assert "no 'uv'" in got[3]["error"]
    for g, s in zip(got[:3], singles):
        assert g["label"] == s["label"]
        assert g["scores"] == pytest.approx(s["scores"], rel=1e-9)
    # one file of many sequences, padded, with lengths
    T = max(uv.shape[0] for uv, _ in obs)
    uv = torch.full((3, T, 16, 2), float("nan"), dtype=torch.float64)
    vis = torch.zeros(3, T, 16, dtype=torch.bool)
    for b, (u, v) in enumerate(obs):
        uv[b, :u.shape[0]], vis[b, :u.shape[0]] = u, v
    lengths = torch.tensor([u.shape[0] for u, _ in obs])
    save_file({"uv": uv, "visible": vis, "lengths": lengths}, str(tmp_path / "many.safetensors"))
    np.savez(tmp_path / "many.npz", uv=uv.numpy(), visible=vis.numpy(), lengths=lengths.numpy())
    for f in ("many.safetensors", "many.npz"):
        out = tmp_path / f"{f}.jsonl"
        assert main(["recognize", str(sym), str(tmp_path / f), "--jsonl", str(out),
                     "--batch-size", "2"]) == 0
        assert "recognized 3 sequence(s), 0 failed" in capsys.readouterr().err
        got = _lines(out.read_text())
        assert [g["sequence"] for g in got] == [f"{f}[{b}]" for b in range(3)]
        for g, s in zip(got, singles):
            assert g["label"] == s["label"] and g["n_frames"] == s["n_frames"]
            assert g["scores"] == pytest.approx(s["scores"], rel=1e-9)
    assert main(["recognize", str(sym), str(folder), "--out", str(tmp_path / "x.npz")]) == 2
    assert "--out writes one imitation" in capsys.readouterr().err
    assert main(["recognize", str(sym), str(tmp_path / "s0.npz"), "--jsonl", str(tmp_path / "y")]) == 2
    assert "--jsonl is for many sequences" in capsys.readouterr().err


# ----------------------------------------------------------------------------- host syncs

class _CountSyncs:
    """Counts ``aten._local_scalar_dense`` (every ``.item()``, ``bool(tensor)``, ``.tolist()``
    element read back to the host) inside the block."""

    def __enter__(self):
        from torch.utils._python_dispatch import TorchDispatchMode

        counter = self

        class Mode(TorchDispatchMode):
            def __torch_dispatch__(self, func, types, args=(), kwargs=None):
                if func is torch.ops.aten._local_scalar_dense.default:
                    counter.n += 1
                return func(*args, **(kwargs or {}))

        self.n = 0
        self.mode = Mode()
        self.mode.__enter__()
        return self

    def __exit__(self, *exc):
        self.mode.__exit__(*exc)


def _em_problem(T, topology, device, tiny=False):
    from torchmimesis.em import pad_by_symbol
    from torchmimesis.em_init import init_params

    g = torch.Generator().manual_seed(0)
    seqs = [torch.randn(T, 3, generator=g, dtype=torch.float64).cumsum(0).to(device)
            for _ in range(4)]
    syms = [0, 0, 1, 1]
    params = init_params(seqs, syms, 2, 4, 2, topology=topology, device=device)
    if tiny:    # every way into the last state is 1e-300: the dense products underflow there
        A = params[1].clone()
        A[..., -1] = 1e-300
        params = (params[0], A / A.sum(-1, keepdim=True)) + tuple(params[2:])
    return seqs, syms, params, pad_by_symbol(seqs, syms, 2)


def _sync_counts(T, topology, device, tiny=False):
    from torchmimesis.em import fit_em
    from torchmimesis.em_steps import e_step
    from torchmimesis.hmm import score

    seqs, syms, params, (X, L) = _em_problem(T, topology, device, tiny)
    x = torch.stack(seqs)
    with _CountSyncs() as a:
        e_step(X, L, *params)
    with _CountSyncs() as b:
        score(x, None, torch.full((4,), T, device=device), *params)
    fits = []
    for n_iter in (1, 2):
        with _CountSyncs() as c:
            fit_em(seqs, syms, params, n_iter=n_iter, tol=float("-inf"), progress=False)
        fits.append(c.n)
    return a.n, b.n, fits[1] - fits[0]


def test_no_host_sync_per_frame_in_forward_and_e_step(device):
    """The left-to-right (banded) kernels read nothing back to the host inside the time loop:
    the syncs of one E-step, one scoring pass and one EM iteration do not grow with T."""
    short, long = _sync_counts(10, "left-to-right", device), _sync_counts(40, "left-to-right", device)
    assert short == long, (short, long)
    assert long[0] <= 20 and long[1] <= 20          # a few per call: checks, band detection


class _Reruns:
    """Records the flags of the pairs the dense kernel's recursions rerun exactly (read after
    the block, so the recording itself reads nothing back inside it)."""

    def __enter__(self):
        import torchmimesis.inference as inference

        self.flags, self.module, self.real = [], inference, inference._exact_rows

        def spy(flag, outs, run):
            self.flags.append(flag)
            return self.real(flag, outs, run)

        inference._exact_rows = spy
        return self

    def __exit__(self, *exc):
        self.module._exact_rows = self.real

    def any(self):
        return any(f is not None and bool(f.any()) for f in self.flags)


@pytest.mark.parametrize("tiny", [False, True], ids=["plain", "underflowing"])
def test_no_host_sync_per_frame_with_the_dense_kernel(device, tiny):
    """The dense (ergodic) kernel neither: it marks the (model, sequence) pairs whose product
    underflowed in a flag on the device, read once after the time loop (and the marked pairs
    rerun exactly), so the count is the same at T = 10 and T = 40, reruns included."""
    with _Reruns() as reruns:
        short, long = _sync_counts(10, "ergodic", device, tiny), _sync_counts(40, "ergodic", device, tiny)
    assert short == long, (short, long)
    # checks, kernel detection (scoring detects it twice: the fused scorer's band test and the
    # recursion's), plus the flag reads
    bound = 25 if tiny else 21
    assert long[0] <= bound and long[1] <= bound, long
    assert reruns.any() == tiny                     # the underflowing model takes the rerun path


def _dense_rerun_syncs(T, device):
    """Host reads of the inference calls on a padded batch in which some (model, sequence) pairs
    need the exact rerun: 3-state models whose ways into state 2 from states 0 and 1 are
    exp(-750), and data that makes state 2 1000 nats unlikely early and needed late."""
    from torchmimesis.inference import backward, forward, log_likelihood, posteriors, viterbi

    A = torch.tensor([[0.9, 0.1, 0.0], [0.2, 0.8, 0.0], [0.3, 0.2, 0.5]], dtype=torch.float64)
    log_A = A.log()[None].repeat(2, 1, 1)
    log_A[0, 0, 2] = log_A[0, 1, 2] = log_A[1, 1, 2] = -750.0
    log_pi = torch.tensor([[0.5, 0.3, 0.2]] * 2, dtype=torch.float64).log()
    g = torch.Generator().manual_seed(0)
    log_b = torch.randn(3, T, 2, 3, generator=g, dtype=torch.float64) * 0.5
    h = T // 2
    log_b[1, :h, :, 2] = -1000.0
    log_b[1, h:, :, :2] = -2000.0
    log_b[2, :h, 0, 2] = -1000.0
    log_b[2, h:, 0, :2] = -2000.0
    lengths = torch.tensor([T, T, T - 3], device=device)
    log_b, log_pi, log_A = log_b.to(device), log_pi.to(device), log_A.to(device)
    calls = [lambda: forward(log_b, log_pi, log_A, lengths),
             lambda: backward(log_b, log_A, lengths),
             lambda: posteriors(log_b, log_pi, log_A, lengths),
             lambda: log_likelihood(log_b, log_pi, log_A, lengths),
             lambda: log_likelihood(log_b.clone().requires_grad_(True), log_pi, log_A, lengths),
             lambda: viterbi(log_b, log_pi, log_A, lengths)]
    counts = []
    for call in calls:
        with _CountSyncs() as c:
            out = call()
        counts.append(c.n)
    assert torch.isfinite(out[1]).all()
    return counts


def test_no_host_sync_per_frame_when_some_pairs_rerun_exactly(device):
    """forward, backward, posteriors, log_likelihood (with and without autograd) and viterbi on a
    batch where the dense kernel reruns some pairs: as many host reads at T = 40 as at T = 10."""
    with _Reruns() as reruns:
        short, long = _dense_rerun_syncs(10, device), _dense_rerun_syncs(40, device)
    assert reruns.any()
    assert short == long, (short, long)
    assert max(long) <= 16, long                    # checks, kernel detection, the flag reads


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("topology", ["left-to-right", "ergodic"])
def test_cuda_synchronizations_do_not_grow_with_the_frames(topology):
    import warnings

    from torchmimesis.em_steps import e_step
    from torchmimesis.hmm import score

    counts = []
    for T in (10, 40):
        seqs, syms, params, (X, L) = _em_problem(T, topology, "cuda")
        x = torch.stack(seqs)
        lengths = torch.full((4,), T, device="cuda")
        torch.cuda.synchronize()
        torch.cuda.set_sync_debug_mode("warn")
        try:
            with warnings.catch_warnings(record=True) as w:
                warnings.simplefilter("always")
                e_step(X, L, *params)
                score(x, None, lengths, *params)
        finally:
            torch.cuda.set_sync_debug_mode("default")
        counts.append(sum("synchroniz" in str(m.message) for m in w))
    assert counts[0] == counts[1], counts


def test_imitate_batch_in_chunks_equals_one_batch(observed):
    from torchmimesis.camera import Camera
    from torchmimesis.kinematics import Humanoid
    from torchmimesis.mimesis import Mimesis

    _, path, obs = observed
    mim = Mimesis(ProtoSymbols.load(path), Humanoid.default(), Camera.default(), noise_px=1.0)
    uv, vis = [u for u, _ in obs], [v for _, v in obs]
    whole = mim.imitate_batch(uv, vis, max_memory=math.inf)
    one = (2 * scoring_bytes_per_frame(3, 4, 1, 32) * max(u.shape[0] for u in uv)
           + scoring_fixed_bytes(3, 4, 1, 32))  # the per-call work counted once, as in the budget
    parts = mim.imitate_batch(uv, vis, max_memory=one)        # one sequence per chunk
    for a, b in zip(whole, parts):
        assert a.label == b.label and torch.equal(a.states, b.states)
        torch.testing.assert_close(a.scores, b.scores, rtol=1e-12, atol=1e-9)
        torch.testing.assert_close(a.joint_angles, b.joint_angles, rtol=1e-10, atol=1e-10)
    with pytest.raises(ValueError, match="max_memory"):
        mim.imitate_batch(uv, vis, max_memory="1KB")


def test_e_step_in_chunks_gives_the_one_batch_fit():
    from torchmimesis.chunking import em_bytes_per_frame

    g = torch.Generator().manual_seed(5)
    ds = {name: [torch.randn(int(torch.randint(20, 40, (1,), generator=g)), 20, generator=g,
                             dtype=torch.float64).cumsum(0) * 0.1 for _ in range(5)]
          for name in ("walk", "squat")}
    opts = dict(n_states=4, n_mix=2, n_iter=3, tol=float("-inf"), progress=False)
    whole = ProtoSymbols.fit(ds, **opts)
    T = max(s.shape[0] for v in ds.values() for s in v)
    per_slot = em_bytes_per_frame(2, 4, 2, 20) * T * 2
    parts = ProtoSymbols.fit(ds, max_memory=2 * per_slot, **opts)      # slots in chunks of 2
    for p in ("startprob", "transmat", "weights", "means", "covars"):
        torch.testing.assert_close(getattr(parts, p), getattr(whole, p), rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(parts.fit_history, whole.fit_history, rtol=1e-12)
    with pytest.raises(ValueError, match="max_memory"):
        ProtoSymbols.fit(ds, max_memory="10KB", **opts)
    with pytest.raises(ValueError, match="max_memory must be a number and a unit"):
        ProtoSymbols.fit(ds, max_memory="much", **opts)


def test_size_helpers_refuse_bad_sizes():
    from torchmimesis.chunking import em_bytes_per_frame
    from torchmimesis.distributed import shard, shard_dataset, stats_nbytes

    with pytest.raises(ValueError, match="n_states"):
        scoring_bytes_per_frame(3, 0, 2, 3)
    with pytest.raises(TypeError, match="dim"):
        em_bytes_per_frame(3, 3, 2, 2.5)
    with pytest.raises(ValueError, match="itemsize"):
        scoring_bytes_per_frame(3, 3, 2, 3, itemsize=0)
    with pytest.raises(ValueError, match="n_mix"):
        scoring_fixed_bytes(3, 3, 0, 3)
    with pytest.raises(ValueError, match="itemsize"):
        scoring_fixed_bytes(3, 3, 2, 3, itemsize=-1)
    with pytest.raises(ValueError, match="device must name a torch device"):
        scoring_fixed_bytes(3, 3, 2, 3, device="abacus")
    # the block of frames is larger on an accelerator
    assert scoring_fixed_bytes(3, 3, 2, 3, device="cuda") > scoring_fixed_bytes(3, 3, 2, 3)
    with pytest.raises(ValueError, match="rank"):
        shard([1, 2], 2, 2)
    with pytest.raises(ValueError, match="world_size"):
        shard([1, 2], 0, 0)
    with pytest.raises(TypeError, match="dataset"):
        shard_dataset([torch.zeros(3, 2)], 0, 1)
    with pytest.raises(TypeError, match="K"):
        stats_nbytes(True, 2, 2, 2)
