"""Deployment recognizers against the library's own scorers, exported files run where
torchmimesis cannot be imported, and the bad inputs of the export path."""
import copy
import json
import math
import os
import subprocess
import sys
from pathlib import Path
from typing import List, Tuple

import pytest
import torch

from torchmimesis import export as ex
from torchmimesis.inference import log_likelihood
from torchmimesis.symbols import ProtoSymbols

F64 = torch.float64


def _symbols(K=3, N=4, M=2, D=5, left_to_right=True, dtype=F64, seed=0):
    g = torch.Generator().manual_seed(seed)
    A = torch.rand(K, N, N, generator=g, dtype=F64) + 0.1
    if left_to_right:
        band = torch.triu(torch.ones(N, N, dtype=torch.bool)) & ~torch.triu(torch.ones(N, N, dtype=torch.bool), 2)
        A = A * band
        pi = torch.zeros(K, N, dtype=F64)
        pi[:, 0] = 1
    else:
        pi = torch.rand(K, N, generator=g, dtype=F64) + 0.1
        pi = pi / pi.sum(-1, keepdim=True)
    A = A / A.sum(-1, keepdim=True)
    w = torch.rand(K, N, M, generator=g, dtype=F64) + 0.1
    w = w / w.sum(-1, keepdim=True)
    mu = torch.randn(K, N, M, D, generator=g, dtype=F64)
    X = 0.5 * torch.randn(K, N, M, D, D, generator=g, dtype=F64)
    cov = X @ X.mT + 0.3 * torch.eye(D, dtype=F64)
    return ProtoSymbols(pi.to(dtype), A.to(dtype), w.to(dtype), mu.to(dtype), cov.to(dtype),
                        names=[f"s{k}" for k in range(K)])


def _frames(B, T, D, dtype=F64, seed=1, p_hidden=0.25):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(B, T, D, generator=g, dtype=F64).to(dtype)
    mask = torch.rand(B, T, D, generator=g) > p_hidden
    x = torch.where(mask, x, torch.full_like(x, float("nan")))  # hidden entries may hold NaN
    lengths = torch.randint(1, T + 1, (B,), generator=g)
    lengths[0] = T
    return x, mask, lengths


def _rtol(dtype):
    return 1e-4 if dtype == torch.float32 else 1e-9


def _close(a, b, dtype):
    assert torch.isclose(a.double(), b.double(), rtol=_rtol(dtype), atol=_rtol(dtype)).all(), (a - b).abs().max()


# ----------------------------------------------------------------------------- eager and scripted
@pytest.mark.parametrize("left_to_right", [True, False], ids=["band", "dense"])
def test_joint_recognizer_equals_log_likelihood(left_to_right, dtype, device):
    s = _symbols(left_to_right=left_to_right, dtype=dtype).to(device)
    x, mask, L = (t.to(device) for t in _frames(6, 9, 5, dtype))
    ref = s.log_likelihood(x, mask, L)
    r = ex.JointRecognizer(s).to(device)
    _close(r(x, mask, L), ref, dtype)
    _close(torch.jit.script(r)(x, mask, L), ref, dtype)


def test_streaming_equals_whole_sequence_after_every_frame(dtype):
    s = _symbols(dtype=dtype, left_to_right=False)
    x, mask, _ = _frames(4, 12, 5, dtype)
    for module in (ex.StreamingRecognizer(s), torch.jit.script(ex.StreamingRecognizer(s))):
        state = module.init_state(4)
        for t in range(12):
            scores, state = module(x[:, t], mask[:, t], state)
            _close(scores, s.log_likelihood(x[:, :t + 1], mask[:, :t + 1]), dtype)


class _GroupedGraph(torch.nn.Module):
    """The exported form of the grouped marginal on its own, with small windows (so runs of one
    mask cross windows)."""

    def __init__(self, mu, P, logdet, log_w, window):
        super().__init__()
        for name, t in (("mu", mu), ("P", P), ("logdet", logdet), ("log_w", log_w)):
            self.register_buffer(name, t.clone())
        self.window = window

    def forward(self, x, m):
        from torchmimesis.export_schur import partial_schur_graph
        x = torch.where(m, x, torch.zeros_like(x))
        return partial_schur_graph(x, m, self.mu, self.P, self.logdet, self.log_w, None, None,
                                   math.log(2 * math.pi), F64, 700.0, window=self.window)


def test_grouped_marginal_in_an_exported_graph_equals_the_observed_block_density():
    """The grouped Schur-complement scoring as a torch.export program (windows of 3 rows, runs
    of one mask across windows, a row with nothing observed, another row count than the
    example's) against the density of the observed block of each covariance, mixed by
    logsumexp, and the residual form's component densities (a while_loop over the distinct
    masks) against the same; the grouped form refuses masks too wide for an integer key."""
    from torchmimesis.export_schur import partial_schur_graph

    K, N, M, D = 2, 3, 2, 4
    s = _symbols(K=K, N=N, M=M, D=D)
    S = s.covars.reshape(-1, D, D)
    P = torch.linalg.inv(S)
    logdet = torch.logdet(S)
    mod = _GroupedGraph(s.means.reshape(-1, D), P, logdet, torch.log(s.weights), window=3)
    g = torch.Generator().manual_seed(5)
    x = torch.randn(17, D, generator=g, dtype=F64)
    m = torch.rand(17, D, generator=g) > 0.4
    m[0] = False  # nothing observed
    m[1:5] = torch.tensor([True, False, True, True])  # one mask over two windows
    m[m.all(-1), 3] = False  # every row partly observed
    ep = torch.export.export(mod, (x[:5], m[:5]), dynamic_shapes=({0: torch.export.Dim("R")},) * 2)
    got = ep.module()(x, m)
    want = torch.empty(17, K * N, dtype=F64)
    comps = torch.empty(17, K * N * M, dtype=F64)
    mus, lw = s.means.reshape(-1, D), torch.log(s.weights).reshape(-1)
    for i in range(17):
        o = m[i].nonzero().squeeze(1)
        comp = torch.stack([torch.distributions.MultivariateNormal(mus[j, o], S[j][o][:, o]).log_prob(x[i, o])
                            if o.numel() else torch.zeros((), dtype=F64) for j in range(S.shape[0])])
        comps[i] = comp
        want[i] = torch.logsumexp((comp + lw).view(K * N, M), -1)
    assert torch.allclose(got, want, rtol=1e-9, atol=1e-9), (got - want).abs().max()
    # the residual form (one Cholesky of the hidden block per distinct mask in a while_loop)
    from torchmimesis.export_kernels import MaskedGaussians
    gauss = MaskedGaussians(mus, P, logdet)
    ep = torch.export.export(gauss, (x[:5], m[:5]), dynamic_shapes=({0: torch.export.Dim("R")},) * 2)
    got = ep.module()(x, m)
    assert torch.allclose(got, comps, rtol=1e-9, atol=1e-9), (got - comps).abs().max()
    circ = torch.tensor([True, False, False, False])  # a wrapped longitude (Strategy II's form)
    gauss = MaskedGaussians(mus, P, logdet, circular=circ, ref=torch.zeros(D, dtype=F64))
    ep = torch.export.export(gauss, (x[:5], m[:5]), dynamic_shapes=({0: torch.export.Dim("R")},) * 2)
    want_c = gauss(x, m)  # eagerly: one Cholesky per distinct mask, residuals wrapped
    assert torch.allclose(ep.module()(x, m), want_c, rtol=1e-9, atol=1e-9)
    wide = torch.zeros(2, 63, dtype=F64)
    with pytest.raises(ValueError, match="m must have at most 62 dims"):
        partial_schur_graph(wide, wide > 0, torch.zeros(2, 63, dtype=F64), torch.eye(63, dtype=F64).expand(2, 63, 63),
                            torch.zeros(2, dtype=F64), torch.zeros(1, 2, 1, dtype=F64), None, None, 1.0, F64, 700.0)


class _Replay(torch.nn.Module):
    """Feeds a stream's per-frame state log-emissions through the recognizer's carried state
    in a TorchScript loop (the Python call per frame would dominate a 100,000-frame test)."""

    def __init__(self, inner):
        super().__init__()
        self.inner = inner

    def forward(self, lb: torch.Tensor, state: Tuple[torch.Tensor, torch.Tensor, torch.Tensor],
                stops: List[int]) -> List[torch.Tensor]:
        out: List[torch.Tensor] = []
        for t in range(lb.shape[0]):
            scores, state = self.inner.advance(lb[t], state)
            if t in stops:
                out.append(scores)
        out.append(state[0])
        out.append(state[1])
        return out


def test_streaming_stays_finite_over_100000_frames_float32():
    s = _symbols(K=2, N=3, M=1, D=2, dtype=torch.float32)
    T = 100_000
    g = torch.Generator().manual_seed(3)
    x = torch.randn(T, 2, generator=g)
    mask = torch.ones(T, 2, dtype=torch.bool)
    module = ex.StreamingRecognizer(s)
    # the frames' state log-emissions in one call (the same ones forward computes per frame)
    lb = module.log_emissions(x, mask).unsqueeze(1)  # [T, 1, K, N]
    one, _ = module(x[:1], mask[:1], module.init_state(1))
    _close(one, module.advance(lb[0], module.init_state(1))[0], torch.float32)
    stops = [999, 49_999, T - 1]
    with torch.no_grad():
        *got, alpha, log_norm = torch.jit.script(_Replay(module))(lb, module.init_state(1), stops)
    assert torch.isfinite(log_norm).all() and not torch.isnan(alpha).any() and (alpha <= 0).all()
    from hmmlearn.hmm import GaussianHMM  # independent reference (one mixture component)
    X = x.double().numpy()
    for k in range(2):
        ref = GaussianHMM(n_components=3, covariance_type="full", init_params="", params="")
        ref.startprob_ = s.startprob[k].double().numpy()
        ref.transmat_ = s.transmat[k].double().numpy()
        ref.means_ = s.means[k, :, 0].double().numpy()
        ref.covars_ = s.covars[k, :, 0].double().numpy()
        for t, scores in zip(stops, got):
            assert torch.isfinite(scores).all()
            want = torch.tensor([[ref.score(X[:t + 1])]], dtype=F64)
            _close(scores[:, k:k + 1], want, torch.float32)


@pytest.fixture(scope="module")
def view_setup(small_setup):
    from torchmimesis.occlusion import observe
    from torchmimesis.viewpoints import paper_views

    h, cam, syms = small_setup["humanoid"], small_setup["camera"], small_setup["symbols"]
    seqs = [s for k in small_setup["test"] for s in small_setup["test"][k]][:5]
    views = paper_views()

    def batch(T_CD):
        Tm = max(s.shape[0] for s in seqs)
        uv = torch.zeros(len(seqs), Tm, h.n_markers, 2, dtype=F64)
        vis = torch.zeros(len(seqs), Tm, h.n_markers, dtype=torch.bool)
        L = torch.zeros(len(seqs), dtype=torch.long)
        for i, s in enumerate(seqs):
            u, v = observe(h, s, T_CD, cam)
            uv[i, :len(s)] = torch.nan_to_num(u)
            vis[i, :len(s)] = v
            L[i] = len(s)
        return uv, vis, L

    return {"h": h, "cam": cam, "symbols": syms, "views": views, "batch": batch}


def _library_view_scores(mim, T_CD, strategy, uv, vis, L):
    """The library's recognition pass for one view: Mimesis' view model, then the forward pass."""
    view, _, _ = mim.view(T_CD, strategy)
    x, m = mim.observation_features(uv, vis, strategy)
    x, m = view.select(x, m)
    _, log_b = view(x, m, L)
    return log_likelihood(log_b, mim.log_pi, mim.log_A, L)


@pytest.mark.parametrize("strategy", ["I", "II", "ray"])
def test_view_recognizer_equals_mimesis(view_setup, strategy):
    from torchmimesis.mimesis import Mimesis

    v = view_setup
    T = v["views"][0]
    uv, vis, L = v["batch"](T)
    mim = Mimesis(v["symbols"], v["h"], v["cam"])
    ref = _library_view_scores(mim, T, strategy, uv, vis, L)
    r = ex.ViewRecognizer(v["symbols"], v["h"], v["cam"], T, strategy)
    _close(r(uv, vis, L), ref, F64)
    _close(torch.jit.script(r)(uv, vis, L), ref, F64)
    stream = ex.StreamingViewRecognizer(v["symbols"], v["h"], v["cam"], T, strategy)
    state = stream.init_state(uv.shape[0])
    for t in range(4):
        scores, state = stream(uv[:, t], vis[:, t], state)
    _close(scores, _library_view_scores(mim, T, strategy, uv[:, :4], vis[:, :4], torch.full_like(L, 4)), F64)


def test_camera_recognizer_equals_view_recognizer_at_three_views(view_setup):
    from torchmimesis.mimesis import Mimesis

    v = view_setup
    mim = Mimesis(v["symbols"], v["h"], v["cam"], conversion="unscented", visibility_evidence=False)
    cam_r = ex.CameraRecognizer(v["symbols"], v["h"], v["cam"], "I", visibility_evidence=False)
    for i in range(3):
        T = v["views"][i]
        uv, vis, L = v["batch"](T)
        T_key = mim.views.key_matrix(mim.views.key(T))  # the view the cached conversion is made for
        view_r = ex.ViewRecognizer(v["symbols"], v["h"], v["cam"], T, "I", conversion="unscented",
                                   visibility_evidence=False)
        want = view_r(uv, vis, L)
        _close(want, _library_view_scores(mim, T, "I", uv, vis, L), F64)
        _close(cam_r(uv, vis, L, T_key.expand(uv.shape[0], 4, 4)), want, F64)
    _close(torch.jit.script(cam_r)(uv, vis, L, T_key.expand(uv.shape[0], 4, 4)), want, F64)
    # one batch holding two views, interleaved: each sequence scored under its own view
    uv0, vis0, L0 = v["batch"](v["views"][0])
    keys = [mim.views.key_matrix(mim.views.key(v["views"][i])) for i in (0, 2)]
    B = uv0.shape[0]
    which = torch.arange(B) % 2
    uvm = torch.where((which == 0)[:, None, None, None], uv0, uv)
    vism = torch.where((which == 0)[:, None, None], vis0, vis)
    Lm = torch.where(which == 0, L0, L)
    Tm = torch.stack([keys[int(w)] for w in which])
    got = cam_r(uvm, vism, Lm, Tm)
    _close(got[0::2], cam_r(uv0, vis0, L0, keys[0].expand(B, 4, 4))[0::2], F64)
    _close(got[1::2], want[1::2], F64)


def test_view_decoder_equals_decoder(view_setup):
    from torchmimesis.decode import Decoder
    from torchmimesis.mimesis import Mimesis

    v = view_setup
    T = v["views"][0]
    uv, vis, L = v["batch"](T)
    mim = Mimesis(v["symbols"], v["h"], v["cam"])
    view, _, _ = mim.view(T, "I")
    x, m = view.select(*mim.observation_features(uv, vis, "I"))
    comp, log_b = view(x, m, L)
    ll = log_likelihood(log_b, mim.log_pi, mim.log_A, L)
    index, states, joints, _ = Decoder(view, mim.log_pi, mim.log_A, mim.joint_state_means)(x, m, L, comp, log_b, ll)
    dec = ex.ViewDecoder(v["symbols"], v["h"], v["cam"], T, "I")
    for module in (dec, torch.jit.script(dec)):
        i2, s2, j2 = module(uv, vis, L)
        assert torch.equal(i2, index) and torch.equal(s2, states)
        valid = states >= 0
        assert torch.allclose(j2[valid], joints[valid], atol=1e-9)


# ----------------------------------------------------------------------------- exported files
_RUNNER = r'''
import json, sys
sys.path[:0] = [sys.argv[1]]


class _NoTorchmimesis:
    """Refuses torchmimesis wherever it is installed (an ordinary install sits in torch's own
    site-packages), so neither the runner nor the loaded files can use it."""

    def find_spec(self, name, path=None, target=None):
        if name == "torchmimesis" or name.startswith("torchmimesis."):
            raise ImportError(f"{name} is hidden from this deployment check")
        return None


sys.meta_path.insert(0, _NoTorchmimesis())
try:
    import torchmimesis  # noqa: F401
except ImportError:
    hidden = True
else:
    hidden = False
assert hidden, "torchmimesis must not be importable here"
import torch
cases = torch.load(sys.argv[2], weights_only=True)
out = {}
for name, case in cases.items():
    path = case["path"]
    m = torch.export.load(path).module() if path.endswith(".pt2") else torch.jit.load(path)
    worst = 0.0
    for inp, want in zip(case["inputs"], case["expected"]):
        if case["streaming"]:
            x, mask, extra, state = inp["frames"], inp["masks"], inp["extra"], tuple(inp["state"])
            for t in range(x.shape[1]):
                args = (x[:, t], mask[:, t]) + tuple(extra) + (state,)
                scores, state = m(*args)
                err = ((scores.double() - want[:, t]).abs() / want[:, t].abs().clamp_min(1.0)).max()
                worst = max(worst, float(err))
        else:
            got = m(*inp)
            got = got if isinstance(got, tuple) else (got,)
            for g_, w_ in zip(got, want):
                if g_.dtype == torch.int64:
                    worst = max(worst, float((g_ != w_).any()))
                else:
                    w_ = w_.to(g_.dtype)
                    ok = torch.isfinite(w_)
                    err = ((g_ - w_).abs() / w_.abs().clamp_min(1.0))[ok]
                    worst = max(worst, float(err.max()) if err.numel() else 0.0)
    out[name] = worst
print(json.dumps({"hidden": hidden, "worst": out}))
'''


def _site_dir() -> str:
    return str(Path(torch.__file__).resolve().parents[1])


@pytest.fixture(scope="module")
def joint_pt2(tmp_path_factory):
    """The float32 joint recognizer of ``_symbols`` saved as a ``.pt2`` once for this module (an
    export costs seconds): the deployment check and the input-shape check load the same file."""
    p, _ = ex.save(ex.JointRecognizer(_symbols(dtype=torch.float32)), tmp_path_factory.mktemp("joint") / "joint.pt2",
                   format="export")
    return p


def test_exported_files_run_without_torchmimesis(tmp_path, view_setup, joint_pt2):
    """Each format of each recognizer, loaded by plain torch in a fresh interpreter that cannot
    import torchmimesis (isolated mode, no site processing: the editable install's finder is
    never installed), on batch sizes and lengths other than the example's, against the library."""
    from torchmimesis.mimesis import Mimesis

    cases = {}
    s32 = _symbols(dtype=torch.float32)
    s64 = copy.deepcopy(s32).to(F64)  # the same (float32-rounded) parameters, for the reference
    joint = ex.JointRecognizer(s32)
    sizes = [(1, 1), (1, 37), (7, 37), (7, 500), (64, 1), (64, 37), (64, 500)]
    inputs, expected = [], []
    for B, T in sizes:
        x, mask, L = _frames(B, T, 5, torch.float32, seed=B + T)
        inputs.append((x, mask, L))
        expected.append((s64.log_likelihood(x.double(), mask, L),))
    p, _ = ex.save(joint, tmp_path / "joint.pt", format="torchscript")
    for fmt, path in (("export", joint_pt2), ("torchscript", p)):
        cases[f"joint-{fmt}"] = {"path": str(path), "streaming": False, "inputs": inputs, "expected": expected}
    stream = ex.StreamingRecognizer(s32)
    s_in, s_want = [], []
    for B in (1, 7, 64):
        x, mask, _ = _frames(B, 6, 5, torch.float32, seed=B)
        s_in.append({"frames": x, "masks": mask, "extra": [], "state": list(stream.init_state(B))})
        s_want.append(torch.stack([s64.log_likelihood(x[:, :t + 1].double(), mask[:, :t + 1])
                                   for t in range(6)], 1))
    for fmt in ("export", "torchscript"):
        p, _ = ex.save(stream, tmp_path / f"stream{ex.FORMATS[fmt]}", format=fmt)
        cases[f"streaming-{fmt}"] = {"path": str(p), "streaming": True, "inputs": s_in, "expected": s_want}
    v = view_setup
    T0 = v["views"][0]
    uv, vis, L = v["batch"](T0)
    mim = Mimesis(v["symbols"], v["h"], v["cam"])
    view_r = ex.ViewRecognizer(v["symbols"], v["h"], v["cam"], T0, "I")
    v_in = [(uv[:1, :1], vis[:1, :1], torch.ones(1, dtype=torch.long)), (uv, vis, L)]
    v_want = [(_library_view_scores(mim, T0, "I", *a),) for a in v_in]
    p, _ = ex.save(view_r, tmp_path / "view.pt2", format="export", example=(uv[:2, :3], vis[:2, :3], L[:2].clamp(max=3)))
    cases["view-export"] = {"path": str(p), "streaming": False, "inputs": v_in, "expected": v_want}
    view_2 = ex.ViewRecognizer(v["symbols"], v["h"], v["cam"], T0, "II")  # wrapped longitudes
    p, _ = ex.save(view_2, tmp_path / "view2.pt2", format="export", example=(uv[:2, :3], vis[:2, :3], L[:2].clamp(max=3)))
    cases["view-II-export"] = {"path": str(p), "streaming": False, "inputs": v_in[1:],
                               "expected": [(_library_view_scores(mim, T0, "II", *v_in[1]),)]}
    mim_u = Mimesis(v["symbols"], v["h"], v["cam"], conversion="unscented", visibility_evidence=False)
    cam_r = ex.CameraRecognizer(v["symbols"], v["h"], v["cam"], "I", visibility_evidence=False)
    c_in, c_want = [], []
    for i in range(3):
        T = mim_u.views.key_matrix(mim_u.views.key(v["views"][i]))
        u, s_, L_ = v["batch"](T)
        c_in.append((u, s_, L_, T.expand(u.shape[0], 4, 4).contiguous()))
        c_want.append((_library_view_scores(mim_u, T, "I", u, s_, L_),))
    p, _ = ex.save(cam_r, tmp_path / "camera.pt2", format="export", example=tuple(t[:2] for t in c_in[0]))
    cases["camera-export"] = {"path": str(p), "streaming": False, "inputs": c_in, "expected": c_want}
    torch.save(cases, tmp_path / "cases.pt")
    script = tmp_path / "runner.py"
    script.write_text(_RUNNER)
    env = {k: v_ for k, v_ in os.environ.items() if not k.startswith("PYTHON")}
    run = subprocess.run([sys.executable, "-I", "-S", str(script), _site_dir(), str(tmp_path / "cases.pt")],
                         capture_output=True, text=True, env=env, cwd=tmp_path, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    res = json.loads(run.stdout.strip().splitlines()[-1])
    assert res["hidden"] is True
    for name, worst in res["worst"].items():
        tol = 1e-4 if name.startswith(("joint", "streaming")) else 1e-9
        assert worst <= tol, (name, worst)


def test_libtorch_loads_the_torchscript_file(tmp_path):
    """A C++ program linked against the libtorch inside the torch wheel loads the scripted joint
    recognizer and prints its scores (opt-in, TORCHMIMESIS_TEST_LIBTORCH=1: the build takes about
    a minute; skipped where no C++ toolchain is installed)."""
    import shutil
    if os.environ.get("TORCHMIMESIS_TEST_LIBTORCH") != "1":
        pytest.skip("building a libtorch program takes about a minute: set TORCHMIMESIS_TEST_LIBTORCH=1 to run it")
    if not (shutil.which("g++") and (Path(torch.__file__).parent / "include" / "torch").is_dir()):
        pytest.skip("no g++ or no libtorch headers in the torch wheel")
    s = _symbols()
    p, _ = ex.save(ex.JointRecognizer(s), tmp_path / "joint.pt", format="torchscript")
    src = tmp_path / "load.cpp"
    src.write_text(r'''
#include <torch/script.h>
#include <iomanip>
#include <iostream>
int main(int argc, char** argv) {
  auto m = torch::jit::load(argv[1]);
  auto x = torch::ones({2, 4, 5}, torch::kFloat64);
  auto mask = torch::ones({2, 4, 5}, torch::kBool);
  auto L = torch::full({2}, 4, torch::kLong);
  auto out = m.forward({x, mask, L}).toTensor();
  std::cout << std::setprecision(17);
  for (int b = 0; b < 2; ++b) for (int k = 0; k < 3; ++k) std::cout << out[b][k].item<double>() << "\n";
}''')
    tdir = Path(torch.__file__).parent
    exe = tmp_path / "load"
    cmd = ["g++", "-O0", "-std=c++17", str(src), "-o", str(exe), f"-I{tdir / 'include'}",
           f"-I{tdir / 'include' / 'torch' / 'csrc' / 'api' / 'include'}", f"-L{tdir / 'lib'}",
           f"-Wl,-rpath,{tdir / 'lib'}", "-ltorch", "-ltorch_cpu", "-lc10", "-D_GLIBCXX_USE_CXX11_ABI=1"]
    build = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    if build.returncode != 0:
        pytest.skip(f"libtorch program does not build here: {build.stderr[-500:]}")
    run = subprocess.run([str(exe), str(p)], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr[-2000:]
    got = torch.tensor([float(v) for v in run.stdout.split()], dtype=F64).reshape(2, 3)
    ref = s.log_likelihood(torch.ones(2, 4, 5, dtype=F64))
    _close(got, ref, F64)


# ----------------------------------------------------------------------------- bad input
def test_recognizers_reject_bad_symbols(view_setup):
    with pytest.raises(TypeError, match="symbols must be a ProtoSymbols"):
        ex.JointRecognizer(torch.zeros(3))
    s = _symbols()
    s.means[0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="means contains NaN"):
        ex.JointRecognizer(s)
    v = view_setup
    with pytest.raises(ValueError, match="strategy"):
        ex.ViewRecognizer(v["symbols"], v["h"], v["cam"], v["views"][0], "III")
    with pytest.raises(ValueError, match="strategy"):
        ex.CameraRecognizer(v["symbols"], v["h"], v["cam"], "III")
    behind = v["views"][0].clone()
    behind[2, 3] = -behind[2, 3]  # the demonstrator behind the camera
    with pytest.raises(ValueError, match="behind the camera"):
        ex.ViewRecognizer(v["symbols"], v["h"], v["cam"], behind, "I")
    cam_r = ex.CameraRecognizer(v["symbols"], v["h"], v["cam"], "I")
    with pytest.raises(ValueError, match="needs an example"):
        ex.save(cam_r, "unused.pt2")
    ex_in = ex.example_inputs(cam_r, T_CD=behind)
    with pytest.raises(ValueError, match="behind the camera"):
        ex.save(cam_r, "unused.pt2", example=ex_in)
    with pytest.raises(ValueError, match="T_CD"):
        ex.example_inputs(cam_r)


def test_save_and_load_reject_bad_arguments(tmp_path):
    r = ex.JointRecognizer(_symbols())
    with pytest.raises(TypeError, match="recognizers"):
        ex.save(torch.nn.Linear(2, 2), tmp_path / "a.pt2")
    with pytest.raises(ValueError, match="format"):
        ex.save(r, tmp_path / "a.pt2", format="onnx")
    with pytest.raises(ValueError, match=r"\.pt2"):
        ex.save(r, tmp_path / "a.pt", format="export")
    with pytest.raises(ValueError, match="3 inputs"):
        ex.save(r, tmp_path / "a.pt", format="torchscript", example=ex.example_inputs(r)[:2])
    with pytest.raises(ValueError, match="at least 2"):
        ex.save(r, tmp_path / "a.pt", format="torchscript", example=tuple(t[:1] for t in ex.example_inputs(r)))
    for bad in (1, 0, True, 2.5):
        with pytest.raises((TypeError, ValueError), match="B"):
            ex.example_inputs(r, B=bad)
    with pytest.raises(ValueError, match="T"):
        ex.example_inputs(r, T=1)
    with pytest.raises(TypeError, match="tuple"):
        ex.save(r, tmp_path / "a.pt", format="torchscript", example=[1, 2, 3])
    assert list(tmp_path.iterdir()) == []  # nothing written, no temporary file left
    p, side = ex.save(r, tmp_path / "a.pt", format="torchscript")
    assert sorted(f.name for f in tmp_path.iterdir()) == ["a.pt", "a.pt.json"]
    info = json.loads(side.read_text())
    assert info["recognizer"] == "JointRecognizer" and info["names"] == ["s0", "s1", "s2"]
    assert info["symbols_fingerprint"] == ex.symbols_fingerprint(_symbols())
    m, _ = ex.load(p)
    x, mask, L = _frames(3, 4, 5)
    _close(m(x, mask, L), _symbols().log_likelihood(x, mask, L), F64)
    with pytest.raises(Exception, match="shape|D = 5"):
        m(x[..., :4], mask[..., :4], L)  # the module checks its inputs
    p.write_bytes(p.read_bytes()[:-10] + b"0123456789")
    with pytest.raises(ValueError, match="does not match its sidecar"):
        ex.load(p)
    side.unlink()
    with pytest.raises(OSError, match="sidecar"):
        ex.load(p)


class _SpareBuffers(torch.nn.Module):
    """Buffers the graph never reads (of two dtypes, under a shared submodule's two names) beside
    read ones, and a read tensor under a second, unread name."""

    def __init__(self):
        super().__init__()
        self.inner = torch.nn.Module()
        self.inner.register_buffer("w", torch.arange(3.0, dtype=F64))
        self.inner.register_buffer("spare", torch.ones(5, dtype=F64))
        self.alias = self.inner
        self.register_buffer("other_path", torch.randn(4, 3, dtype=F64))
        self.register_buffer("idx", torch.arange(6))
        self.register_buffer("same", self.inner.w)

    def forward(self, x):
        return (x * self.alias.w).sum(-1)


def test_emptied_buffers_equal_the_export_of_the_module_without_them():
    """A program whose unread buffers are emptied in place against the export of the module with
    those buffers emptied: the same signature, weights (shapes, dtypes, values), placeholder
    shapes and output, and it saves and loads back."""
    import io

    m = _SpareBuffers().eval()
    x = torch.randn(2, 3, 3, dtype=F64)
    dyn = ({0: torch.export.Dim("B", min=1)},)
    ep = torch.export.export(m, (x,), dynamic_shapes=dyn)
    unused = ex.unused_buffers(m, ep)
    assert unused == ["alias.spare", "idx", "inner.spare", "other_path"]
    ref = torch.export.export(ex._without(m, unused), (x,), dynamic_shapes=dyn)
    assert ex._empty_unused_buffers(ep) == ["alias.spare", "idx", "inner.spare", "other_path"]
    assert ep.graph_signature.input_specs == ref.graph_signature.input_specs
    assert sorted(ep.state_dict) == sorted(ref.state_dict)
    for k, v in ref.state_dict.items():
        assert ep.state_dict[k].dtype == v.dtype and torch.equal(ep.state_dict[k], v), k
    shapes = [(n.name, tuple(n.meta["val"].shape), tuple(n.meta["tensor_meta"].shape))
              for n in ep.graph.nodes if n.op == "placeholder"]
    assert shapes == [(n.name, tuple(n.meta["val"].shape), tuple(n.meta["tensor_meta"].shape))
                      for n in ref.graph.nodes if n.op == "placeholder"]
    buf = io.BytesIO()
    torch.export.save(ep, buf)
    back = torch.export.load(io.BytesIO(buf.getvalue()))
    assert {k: v.numel() for k, v in back.state_dict.items()} == {k: v.numel() for k, v in ref.state_dict.items()}
    x5 = torch.randn(5, 3, 3, dtype=F64)
    assert torch.equal(back.module()(x5), m(x5))
    assert ex._empty_unused_buffers(ep) == []  # nothing left to empty
    with pytest.raises(TypeError, match="ep must be"):
        ex._empty_unused_buffers(m)


def test_saved_program_holds_exactly_the_buffers_it_reads(joint_pt2):
    """In a saved joint recognizer every buffer its graph reads keeps its weights and every other
    one is empty, unless it holds a read buffer's tensor (a submodule shared under two names)."""
    from torch.export.graph_signature import InputKind

    ep = torch.export.load(str(joint_pt2))
    users = {n.name: len(n.users) for n in ep.graph.nodes if n.op == "placeholder"}
    specs = [s for s in ep.graph_signature.input_specs if s.kind == InputKind.BUFFER]
    read = {s.target for s in specs if users[s.arg.name] > 0}
    assert read and len(read) < len(specs)
    sd = ep.state_dict
    for s in specs:
        t = sd[s.target]
        if s.target in read:
            assert t.numel() > 0, s.target
        elif t.numel() > 0:
            assert any(sd[r].shape == t.shape and torch.equal(sd[r], t) for r in read), s.target


def test_exported_program_checks_input_shapes(joint_pt2):
    m, info = ex.load(joint_pt2)
    assert info["dynamic"] == ["B", "T"] and info["dims"]["D"] == 5
    x, mask, L = _frames(3, 4, 5, torch.float32)
    with pytest.raises(Exception, match="shape|size|dim|rank"):
        m(x[..., :4], mask[..., :4], L)
    with pytest.raises(Exception, match="shape|size|dim|rank|index"):
        m(x[0], mask[0], L)  # torch.export's own input check (its message is torch's)


# ----------------------------------------------------------------------------- command line
def test_cli_exports_a_recognizer_and_rejects_bad_options(tmp_path, capsys):
    from torchmimesis.cli import main

    s = _symbols(dtype=torch.float32)
    sym = tmp_path / "s.safetensors"
    s.save(sym)
    out = tmp_path / "j.pt"
    assert main(["export", str(sym), str(out), "--recognizer", "joint", "--json"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["recognizer"] == "JointRecognizer" and Path(res["sidecar"]).is_file()
    m, info = ex.load(out)
    assert info["dtype"] == "float32" and info["symbols_fingerprint"] == ex.symbols_fingerprint(s)
    x, mask, L = _frames(2, 5, 5, torch.float32)
    _close(m(x, mask, L), copy.deepcopy(s).to(F64).log_likelihood(x.double(), mask, L), torch.float32)
    before = sorted(p.name for p in tmp_path.iterdir())
    assert main(["export", str(sym), str(tmp_path / "v.pt"), "--recognizer", "view", "--view", "1,2,3"]) == 2
    assert "--view" in capsys.readouterr().err
    assert main(["export", str(sym), str(tmp_path / "j.onnx")]) == 2
    assert "OUT must end in" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # nothing left behind
