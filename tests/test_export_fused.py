"""The joint recognizer's fused scorer (no emission tensor) against the library's scores, eagerly,
scripted and as an exported program, with partly observed frames and ragged lengths."""
import copy
import tempfile
from pathlib import Path

import pytest
import torch

from torchmimesis import export as ex
from torchmimesis.export_forward import HMMForward
from torchmimesis.export_fused import FusedScores, _frame_widths

from test_export import _close, _frames, _symbols

F64 = torch.float64


def _brute_widths(pi, A, T):
    """One more than the highest state any model can occupy at frame t, by enumeration."""
    reach = pi > 0
    out = []
    for _ in range(T):
        out.append(int(reach.any(0).nonzero().max()) + 1)
        reach = (reach.double().unsqueeze(1) @ (A > 0).double()).squeeze(1) > 0
    return out


def test_frame_widths_cover_the_reachable_states():
    s = _symbols(K=2, N=12, M=1, D=2)
    widths = _frame_widths(torch.log(s.startprob), torch.log(s.transmat))
    brute = _brute_widths(s.startprob, s.transmat, 20)
    assert widths == [min(12, -(-w // 3) * 3) for w in brute[:len(widths)]]
    assert all(w == 12 for w in brute[len(widths):])


@pytest.mark.parametrize("dtype", [torch.float32, F64], ids=["float32", "float64"])
def test_fused_joint_recognizer_equals_the_library_with_hidden_entries_and_ragged_lengths(dtype):
    s = _symbols(K=3, N=9, M=3, D=4, dtype=dtype)
    r = ex.JointRecognizer(s)
    assert r.fused_scoring and r.fused.widths[:3] == [3, 3, 3]
    scripted = torch.jit.script(r)
    # blocks of several frames (small B) and of one frame (B > 1024), partly observed frames
    # (a whole frame hidden too), sequences shorter than T and longer than the narrow frames
    for B, T, p in ((5, 23, 0.2), (1100, 4, 0.1), (3, 2, 0.0), (6, 1, 0.3)):
        x, mask, L = _frames(B, T, 4, dtype, seed=B + T, p_hidden=p)
        mask[0, 0] = False
        ref = s.log_likelihood(x, mask, L)
        _close(r(x, mask, L), ref, dtype)
        _close(scripted(x, mask, L), ref, dtype)


def test_fused_joint_recognizer_exported_equals_the_library():
    s = _symbols(K=2, N=8, M=2, D=3, dtype=torch.float32)
    s64 = copy.deepcopy(s).to(F64)
    r = ex.JointRecognizer(s)
    with tempfile.TemporaryDirectory() as d:
        p, _ = ex.save(r, Path(d) / "joint.pt2", format="export")
        m = ex.load(p)[0]
    for B, T, p_ in ((1, 1, 0.0), (4, 3, 0.3), (7, 37, 0.2), (2, 60, 0.0)):
        x, mask, L = _frames(B, T, 3, torch.float32, seed=B * T, p_hidden=p_)
        _close(m(x, mask, L), s64.log_likelihood(x.double(), mask, L), torch.float32)


def test_fused_scores_reject_bad_arguments():
    band = ex.JointRecognizer(_symbols())
    dense = ex.JointRecognizer(_symbols(left_to_right=False))
    assert not dense.fused_scoring
    with pytest.raises(ValueError, match="does not take"):
        dense.fused(*_frames(2, 3, 5))
    with pytest.raises(TypeError, match="emit"):
        FusedScores(band.gauss, band.hmm)
    with pytest.raises(TypeError, match="hmm"):
        FusedScores(band.emit, band.emit)
    with pytest.raises(ValueError, match="banded"):
        FusedScores(dense.emit, dense.hmm)
    other = HMMForward(band.hmm.log_pi[:2], band.hmm.log_A[:2], (0, 1))
    with pytest.raises(ValueError, match="K = 3"):
        FusedScores(band.emit, other)
    x, mask, L = _frames(2, 3, 5)
    with pytest.raises(ValueError, match="x must have shape"):
        band.fused(x[..., :4], mask, L)
    with pytest.raises(ValueError, match="mask must have the shape"):
        band.fused(x, mask[:, :2], L)
    with pytest.raises(ValueError, match="lengths must have shape"):
        band.fused(x, mask, L[:1])
