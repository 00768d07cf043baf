"""space_file: the map's file written and read back bit for bit, the same bytes whatever the
order of the tensors, and every way a file can be refused."""
import json

import pytest
import torch

from torchmimesis import symbol_file
from torchmimesis.space_file import FORMAT, TENSORS, read, write

F64 = dict(dtype=torch.float64, device="cpu")


def _tensors(K=3, dim=2, se=True):
    g = torch.Generator().manual_seed(0)
    t = {"distances": torch.rand(K, K, generator=g, dtype=torch.float64),
         "coordinates": torch.randn(K, dim, generator=g, dtype=torch.float64),
         "eigenvalues": torch.randn(K, generator=g, dtype=torch.float64),
         "b": torch.randn(K, generator=g, dtype=torch.float64)}
    t["standard_errors"] = torch.rand(K, K, generator=g, dtype=torch.float64) if se else None
    return t


def test_round_trip_and_canonical_bytes(tmp_path):
    t = _tensors()
    p = write(tmp_path / "a.safetensors", t, ["a", "b", "c"], {"distance": "kl", "dim": None}, "f00d")
    back, options = read(p, "f00d", ["a", "b", "c"], torch.float32, "cpu")
    assert options == {"distance": "kl", "dim": None} and set(back) == set(t)
    for k, v in t.items():
        assert back[k].dtype == torch.float32
        torch.testing.assert_close(back[k], v.float(), rtol=0, atol=0)
    q = write(tmp_path / "b.safetensors", dict(reversed(list(t.items()))), ["a", "b", "c"],
              {"distance": "kl", "dim": None}, "f00d")
    assert p.read_bytes() == q.read_bytes()
    md = json.loads(p.read_bytes()[8:8 + int.from_bytes(p.read_bytes()[:8], "little")])["__metadata__"]
    assert md["format"] == FORMAT and json.loads(md["names"]) == ["a", "b", "c"] and md["fingerprint"] == "f00d"
    r = write(tmp_path / "c.safetensors", _tensors(se=False), ["a", "b", "c"], {}, "f00d")
    assert "standard_errors" not in read(r, "f00d", ["a", "b", "c"], **F64)[0]


def test_read_refuses_other_symbols_and_bad_files(tmp_path):
    p = write(tmp_path / "a.safetensors", _tensors(), ["a", "b", "c"], {}, "f00d")
    with pytest.raises(ValueError, match=r"built from other symbols \(names \['a', 'b', 'c'\], fingerprint f00d; these: \['x'\], beef"):
        read(p, "beef", ["x"], **F64)
    with pytest.raises(FileNotFoundError, match="space file"):
        read(tmp_path / "missing.safetensors", "f00d", [], **F64)
    (tmp_path / "junk.safetensors").write_bytes(b"not a file at all")
    with pytest.raises(ValueError, match="junk.safetensors: not a readable safetensors file"):
        read(tmp_path / "junk.safetensors", "f00d", [], **F64)
    blob = bytearray(p.read_bytes())
    blob[-1] ^= 0xFF
    (tmp_path / "flip.safetensors").write_bytes(bytes(blob))
    with pytest.raises(ValueError, match=r"corrupt file \(tensor data checksum mismatch\)"):
        read(tmp_path / "flip.safetensors", "f00d", [], **F64)
    t = {k: v for k, v in _tensors().items() if k != "b"}
    md = {"format": FORMAT, "format_version": "1", "names": "[]", "options": "{}", "fingerprint": "f00d"}
    (tmp_path / "nob.safetensors").write_bytes(symbol_file.encode(t, md))
    with pytest.raises(ValueError, match=r"nob.safetensors: corrupt file \('b'\)"):
        read(tmp_path / "nob.safetensors", "f00d", [], **F64)
    t = {k: v for k, v in _tensors().items() if v is not None}
    for key, value, msg in (("format", "torchmimesis.ProtoSymbols", "not a torchmimesis SymbolSpace file"),
                            ("format_version", "2", "format version 2 is newer")):
        (tmp_path / "m.safetensors").write_bytes(symbol_file.encode(t, {**md, key: value}))
        with pytest.raises(ValueError, match=msg):
            read(tmp_path / "m.safetensors", "f00d", [], **F64)


def test_write_bad_input(tmp_path):
    t = _tensors()
    with pytest.raises(ValueError, match="tensors: no 'eigenvalues'"):
        write(tmp_path / "a.safetensors", {k: v for k, v in t.items() if k != "eigenvalues"}, [], {}, "f")
    with pytest.raises(TypeError, match=r"tensors\['b'\] must be"):
        write(tmp_path / "a.safetensors", {**t, "b": [1.0, 2.0]}, [], {}, "f")
    with pytest.raises(TypeError, match="fingerprint must be a string"):
        write(tmp_path / "a.safetensors", t, [], {}, 123)
    assert not (tmp_path / "a.safetensors").exists()
    assert set(TENSORS) <= set(t)
