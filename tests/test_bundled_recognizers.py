"""The recognizers shipped in models/ are the bundled symbols' recognizers: each file loads with
plain PyTorch, its sidecar names the bundled symbols, and its scores equal the library's own
(``ProtoSymbols.log_likelihood`` in joint space, frame by frame for the streaming files, the view
recognizer built for the view for the camera file) on sequences and views it was not exported
with."""
from pathlib import Path

import pytest
import torch

from torchmimesis import Camera, Humanoid, ProtoSymbols
from torchmimesis import export as ex
from torchmimesis.occlusion import observe
from torchmimesis.training import bundled_symbols_path
from torchmimesis.viewpoints import paper_views

MODELS = Path(__file__).resolve().parents[1] / "models"
RTOL = 1e-4  # float32 files against the float64 library

pytestmark = pytest.mark.skipif(not (MODELS / "joint_recognizer.pt2").is_file(),
                                reason="the exported recognizers are not in this checkout")


@pytest.fixture(scope="module")
def bundled():
    symbols = ProtoSymbols.load(bundled_symbols_path())
    g = torch.Generator().manual_seed(7)
    # sequences of three lengths drawn from three symbols, 10 % of the angles hidden
    seqs = [symbols.sample(k, n, generator=g)[0] for k, n in ((0, 37), (4, 23), (8, 50))]
    B, T, D = len(seqs), max(s.shape[0] for s in seqs), symbols.dim
    x = torch.zeros(B, T, D, dtype=torch.float64)
    L = torch.tensor([s.shape[0] for s in seqs])
    for i, s in enumerate(seqs):
        x[i, :len(s)] = s
    mask = torch.rand(B, T, D, generator=g) > 0.1
    return dict(symbols=symbols, seqs=seqs, x=x, mask=mask, L=L)


def _close(got, want):
    got, want = got.double(), want.double()
    assert torch.isfinite(got).all()
    assert torch.allclose(got, want, rtol=RTOL, atol=0.0), (got - want).abs().max()


def _load(name, **expect):
    module, info = ex.load(MODELS / name, **expect)
    return module, info


@pytest.mark.parametrize("name", ["joint_recognizer.pt2", "joint_recognizer.pt"])
def test_bundled_joint_recognizer_scores_as_the_library(bundled, name):
    s = bundled
    module, info = _load(name, recognizer="JointRecognizer", dtype="float32",
                         symbols_fingerprint=ex.symbols_fingerprint(s["symbols"]))
    assert info["names"] == list(s["symbols"].names)
    want = s["symbols"].log_likelihood(s["x"], s["mask"], s["L"])
    _close(module(s["x"].float(), s["mask"], s["L"]), want)
    # B = 1 and a length the export never saw
    _close(module(s["x"][1:2, :5].float(), s["mask"][1:2, :5], torch.tensor([5])),
           s["symbols"].log_likelihood(s["x"][1:2, :5], s["mask"][1:2, :5], torch.tensor([5])))


@pytest.mark.parametrize("name", ["streaming_recognizer.pt2", "streaming_recognizer.pt"])
def test_bundled_streaming_recognizer_equals_the_prefix_scores(bundled, name):
    s = bundled
    module, info = _load(name, recognizer="StreamingRecognizer",
                         symbols_fingerprint=ex.symbols_fingerprint(s["symbols"]))
    x, mask = s["x"][:1], s["mask"][:1]
    K, N = s["symbols"].n_symbols, s["symbols"].n_states
    state = (torch.zeros(1, K, N), torch.zeros(1, K, dtype=torch.float64), torch.zeros(1, dtype=torch.long))
    for t in range(int(s["L"][0])):
        scores, state = module(x[:, t].float(), mask[:, t], state)
        if t in (0, 1, 17, int(s["L"][0]) - 1):
            _close(scores, s["symbols"].log_likelihood(x[:, :t + 1], mask[:, :t + 1], torch.tensor([t + 1])))


def test_bundled_camera_recognizer_equals_the_view_recognizer(bundled):
    s = bundled
    module, info = _load("camera_recognizer.pt2", recognizer="CameraRecognizer", strategy="I",
                         symbols_fingerprint=ex.symbols_fingerprint(s["symbols"]))
    opts = info["options"]
    h, cam = Humanoid.default(), Camera.default()
    assert info["marker_names"] == list(h.marker_names)
    for T_CD in paper_views()[:2]:
        uv = torch.zeros(len(s["seqs"]), s["x"].shape[1], h.n_markers, 2, dtype=torch.float64)
        vis = torch.zeros(uv.shape[:3], dtype=torch.bool)
        for i, q in enumerate(s["seqs"]):
            u, v = observe(h, q, T_CD, cam)
            uv[i, :len(q)], vis[i, :len(q)] = torch.nan_to_num(u), v
        want = ex.ViewRecognizer(s["symbols"], h, cam, T_CD, "I", conversion=opts["conversion"],
                                 noise_px=opts["noise_px"])(uv, vis, s["L"])
        Tb = T_CD.expand(len(s["seqs"]), 4, 4).float()
        _close(module(uv.float(), vis, s["L"], Tb), want)


def test_bundled_files_refuse_an_expectation_they_do_not_meet():
    with pytest.raises(ValueError, match="dtype"):
        ex.load(MODELS / "joint_recognizer.pt2", dtype="float64")
    with pytest.raises(ValueError, match="strategy"):
        ex.load(MODELS / "camera_recognizer.pt2", strategy="II")


@pytest.mark.parametrize("name", ["joint_recognizer.pt2", "joint_recognizer.pt", "streaming_recognizer.pt2",
                                  "streaming_recognizer.pt", "camera_recognizer.pt2"])
def test_bundled_files_hold_no_source_paths(name):
    """No record of a shipped file names a source file of the machine that exported it (the
    exported graphs' stack traces and TorchScript's debug records are left out)."""
    import zipfile

    with zipfile.ZipFile(MODELS / name) as z:
        assert not [n for n in z.namelist() if n.endswith(".debug_pkl")]
        for n in z.namelist():
            assert b'.py", line' not in z.read(n), n
            assert b"site-packages" not in z.read(n), n
