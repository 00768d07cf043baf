"""The bad-input catalogue, part three: files. Symbol files, ``.beh`` files and motion folders,
observation files, symbol-space files, exported recognizers and URDF files, each refused with
one error naming the file (never a pickle executed, never an unreadable file skipped in
silence); good files under another extension, dtype or format read back equal; writes that fail
leave nothing behind.
"""
from __future__ import annotations

import io
import json
import os
import pickle
import struct
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

import torchmimesis as tm
from torchmimesis import Humanoid, ProtoSymbols, load_beh, load_motion_dir
from torchmimesis import export as tm_export
from torchmimesis import recognizers as tm_rec
from torchmimesis import symbol_file

from catalogue import (ASSETS, BAD_URDF, ERR, F64, NAN, URDF, context, fit_small, marker_lists, run_as, space_of,
                       unprivileged, write_beh)


@pytest.fixture(scope="module")
def c(tmp_path_factory):
    """The small good inputs of catalogue.context."""
    return context(tmp_path_factory.mktemp("good"))


# ------------------------------------------------------------------------------ bad files

def _st_blob(tensors, metadata=None):
    from safetensors.torch import save
    return save(tensors, metadata=metadata)


def _bad_symbol_files(c, d: Path) -> dict:
    """name -> path of a file that ProtoSymbols.load must refuse (the file named in the message)."""
    good = c.file.read_bytes()
    (n,) = struct.unpack("<Q", good[:8])
    files = {}

    def put(name, data):
        p = d / name
        if isinstance(data, str):
            p.write_text(data)
        else:
            p.write_bytes(data)
        files[name] = p

    put("empty.safetensors", b"")
    put("seven-bytes.safetensors", good[:7])
    put("truncated-header.safetensors", good[: 8 + n // 2])
    put("truncated-data.safetensors", good[:-10])
    put("extra-bytes.safetensors", good + b"\0" * 16)
    put("random.safetensors", bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8)))
    put("text.safetensors", "hello, this is not a tensor file\n")
    put("json.safetensors", json.dumps({"startprob": [1.0]}))
    put("huge-header.safetensors", struct.pack("<Q", 2 ** 62) + b"{}")
    put("header-not-object.safetensors", struct.pack("<Q", 2) + b"[]")
    put("header-not-utf8.safetensors", struct.pack("<Q", 4) + b"\xff\xfe\xfd\xfc")
    flipped = bytearray(good)
    flipped[-1] ^= 0xFF
    put("checksum.safetensors", bytes(flipped))
    put("no-metadata.safetensors", _st_blob({"a": torch.zeros(2)}))
    put("other-format.safetensors", _st_blob({"a": torch.zeros(2)}, {"format": "something.else"}))
    tensors = {k: v.contiguous() for k, v in symbol_file.model_tensors(c.syms).items()}
    md = {"format": "torchmimesis.ProtoSymbols", "format_version": "1", "names": json.dumps(c.syms.names),
          "space": "joint", "shapes": json.dumps({k: list(v.shape) for k, v in tensors.items()}), "meta": "{}"}
    put("newer-version.safetensors", _st_blob(tensors, dict(md, format_version="99")))
    put("bad-version.safetensors", _st_blob(tensors, dict(md, format_version="one")))
    put("missing-covars.safetensors", _st_blob({k: v for k, v in tensors.items() if k != "covars"}, md))
    put("bad-names.safetensors", _st_blob(tensors, dict(md, names="not json")))
    put("names-count.safetensors", _st_blob(tensors, dict(md, names=json.dumps(["a"]))))
    put("bad-space.safetensors", _st_blob(tensors, dict(md, space="bogus")))
    put("no-names.safetensors", _st_blob(tensors, {k: v for k, v in md.items() if k != "names"}))
    bad_cov = dict(tensors, covars=-tensors["covars"])
    put("negative-covars.safetensors", _st_blob(bad_cov, md))
    asym = tensors["covars"].clone()
    asym[0, 0, 0, 0, 1] += 1.0
    put("asymmetric-covars.safetensors", _st_blob(dict(tensors, covars=asym), md))
    nanc = tensors["means"].clone()
    nanc.reshape(-1)[0] = NAN
    put("nan-means.safetensors", _st_blob(dict(tensors, means=nanc), md))
    put("int-tensors.safetensors", _st_blob({k: (v * 100).long() for k, v in tensors.items()}, md))
    put("f16-tensors.safetensors", _st_blob({k: v.half() for k, v in tensors.items()}, md))
    k0 = {k: v[:0] for k, v in tensors.items()}
    put("K0.safetensors", _st_blob(k0, dict(md, names="[]", shapes=json.dumps({k: list(v.shape) for k, v in k0.items()}))))
    buf = io.BytesIO()
    torch.save({"startprob": tensors["startprob"]}, buf)
    put("pickled.safetensors", buf.getvalue())
    buf = io.BytesIO()
    np.savez(buf, a=np.zeros(3))
    put("npz.safetensors", buf.getvalue())
    return files


SYMBOL_FILE_KINDS = ["empty", "seven-bytes", "truncated-header", "truncated-data", "extra-bytes", "random", "text",
                     "json", "huge-header", "header-not-object", "header-not-utf8", "checksum", "no-metadata",
                     "other-format", "newer-version", "bad-version", "missing-covars", "bad-names", "names-count",
                     "bad-space", "no-names", "negative-covars", "asymmetric-covars", "nan-means", "int-tensors",
                     "f16-tensors", "K0", "pickled", "npz"]


@pytest.mark.parametrize("kind", SYMBOL_FILE_KINDS)
def test_symbols_load_refuses_bad_file(c, tmp_path, kind):
    """A bad symbol file gives one ValueError naming the file, never another exception."""
    p = _bad_symbol_files(c, tmp_path)[f"{kind}.safetensors"]
    with pytest.raises(ValueError, match=p.name):
        ProtoSymbols.load(p)


@pytest.mark.parametrize("kind", ["missing", "folder"])
def test_symbols_load_missing_or_folder(tmp_path, kind):
    p = tmp_path / "nope.safetensors"
    if kind == "folder":
        p.mkdir()
    with pytest.raises((ValueError, FileNotFoundError, IsADirectoryError), match=p.name):
        ProtoSymbols.load(p)


@pytest.mark.parametrize("suffix", [".pt", ".bin", ""])
def test_symbols_load_any_extension(c, tmp_path, suffix):
    """The format is read from the content, not the extension: a good file renamed loads equal."""
    p = tmp_path / f"renamed{suffix}"
    p.write_bytes(c.file.read_bytes())
    s = ProtoSymbols.load(p)
    for k in ("startprob", "transmat", "weights", "means", "covars"):
        assert torch.equal(getattr(s, k), getattr(c.syms, k))
    assert s.names == c.syms.names


def test_symbols_load_dtype_float32(c):
    """A float32 load of a float64 file is the rounded float64 parameters."""
    s = ProtoSymbols.load(c.file, dtype=torch.float32)
    assert s.means.dtype == torch.float32
    assert torch.equal(s.means, c.syms.means.float())


def test_symbols_save_to_folder(c):
    """Saving onto a folder is refused naming it (an OSError of the file system is fine)."""
    with pytest.raises((ValueError, OSError), match=r"folder|directory|" + c.file.parent.name):
        c.syms.save(c.file.parent)
    assert c.file.parent.is_dir()


def test_symbols_save_is_byte_reproducible(c, tmp_path):
    """The same symbols saved twice (and a reloaded copy saved again) give the same bytes."""
    a = c.syms.save(tmp_path / "a.safetensors").read_bytes()
    b = c.syms.save(tmp_path / "b.safetensors").read_bytes()
    s = ProtoSymbols.load(tmp_path / "a.safetensors")
    s.meta = dict(reversed(list(s.meta.items())))
    r = s.save(tmp_path / "c.safetensors").read_bytes()
    assert a == b == r


def test_symbols_save_leaves_nothing_on_failure(c, tmp_path, monkeypatch):
    """A failure while writing (here a KeyboardInterrupt in fsync) leaves no file behind."""
    import torchmimesis.files as files

    def boom(fd):
        raise KeyboardInterrupt

    monkeypatch.setattr(files.os, "fsync", boom)
    with pytest.raises(KeyboardInterrupt):
        c.syms.save(tmp_path / "x.safetensors")
    assert list(tmp_path.iterdir()) == []


def _bad_beh(d: Path, c) -> dict:
    good = write_beh(d / "good.beh", c.ds["squat"][0][:5]).read_text()
    lines = good.splitlines()
    files = {
        "empty": "",
        "header-only": "\n".join(lines[:4]) + "\n",
        "dof-mismatch": good.replace("#dof 20", "#dof 19"),
        "dof-not-int": good.replace("#dof 20", "#dof twenty"),
        "poses-mismatch": good.replace("#num_of_poses 5", "#num_of_poses 3"),
        "poses-zero": good.replace("#num_of_poses 5", "#num_of_poses 0"),
        "angle-type": good.replace("#angle_type 1", "#angle_type 0"),
        "sampling-negative": good.replace("#sampling_time 33", "#sampling_time -1"),
        "short-row": good + "33,1,2,3\n",
        "long-row": good.replace(lines[-1], lines[-1] + ",1,2"),
        "nan-row": good.replace(lines[-1], "33," + ",".join(["nan"] * 20)),
        "inf-row": good.replace(lines[-1], "33," + ",".join(["inf"] * 20)),
        "not-a-number": good.replace(lines[-1], "33," + ",".join(["x"] * 20)),
        "header-after-rows": good + "#dof 20\n",
        "label-empty": good.replace("#dof 20", "#label\n#dof 20"),
        "binary": bytes(range(256)) * 4,
        "latin1": good.encode() + "#é".encode("latin-1"),
        "npz": None,
    }
    out = {}
    for k, v in files.items():
        p = d / f"{k}.beh"
        if v is None:
            buf = io.BytesIO()
            np.savez(buf, a=np.zeros(3))
            v = buf.getvalue()
        p.write_bytes(v if isinstance(v, bytes) else v.encode())
        out[k] = p
    return out


BEH_KINDS = ["empty", "header-only", "dof-mismatch", "dof-not-int", "poses-mismatch", "poses-zero", "angle-type",
             "sampling-negative", "short-row", "long-row", "nan-row", "inf-row", "not-a-number", "header-after-rows",
             "label-empty", "binary", "latin1", "npz"]


@pytest.mark.parametrize("kind", BEH_KINDS)
def test_load_beh_refuses_bad_file(c, tmp_path, kind):
    p = _bad_beh(tmp_path, c)[kind]
    with pytest.raises(ValueError, match=p.name):
        load_beh(p)


@pytest.mark.parametrize("kind", BEH_KINDS)
def test_load_motion_dir_refuses_bad_file(c, tmp_path, kind):
    """One bad file among good ones: the folder's load fails naming that file."""
    write_beh(tmp_path / "squat" / "squat1.beh", c.ds["squat"][0][:5])
    src = _bad_beh(tmp_path / "src", c)[kind]
    dst = tmp_path / "squat" / f"squat2-{kind}.beh"
    dst.write_bytes(src.read_bytes())
    with pytest.raises(ValueError, match=dst.name):
        load_motion_dir(tmp_path / "squat")


@pytest.mark.parametrize("kind", ["missing", "folder"])
def test_load_beh_missing_or_folder(tmp_path, kind):
    p = tmp_path / "x.beh"
    if kind == "folder":
        p.mkdir()
    with pytest.raises((ValueError, FileNotFoundError, IsADirectoryError), match="x.beh"):
        load_beh(p)


@pytest.mark.parametrize("kind", ["missing", "a-file", "empty-folder"])
def test_load_motion_dir_bad_folder(c, tmp_path, kind):
    p = tmp_path / "mdb"
    if kind == "a-file":
        write_beh(p, c.ds["squat"][0][:5])
    elif kind == "empty-folder":
        p.mkdir()
    with pytest.raises((ValueError, FileNotFoundError, NotADirectoryError), match="mdb"):
        load_motion_dir(p)


def test_load_beh_matches_numpy(c, tmp_path):
    """A good file reads back what NumPy reads from its rows (the reference parser)."""
    p = write_beh(tmp_path / "kick3.beh", c.ds["squat"][0][:7])
    label, theta = load_beh(p)
    ref = np.loadtxt(p, delimiter=",", comments="#")[:, 1:]
    assert label == "kick"
    np.testing.assert_array_equal(theta.numpy(), ref)


def test_load_beh_float32_is_rounded_float64(c, tmp_path):
    p = write_beh(tmp_path / "a.beh", c.ds["squat"][0][:7])
    assert torch.equal(load_beh(p, dtype=torch.float32)[1], load_beh(p)[1].float())


def test_unreadable_file_is_named(c, tmp_path):
    """An unreadable file or sub-folder (a .beh file, a motion sub-folder, a symbol file) is an
    error naming it (never skipped in silence); the three cases, each in its own folder, run in
    one unprivileged process (a process imports torch anew: seconds each)."""
    uid = unprivileged()
    if uid is None:
        pytest.skip("no unprivileged process to read with")
    calls, targets = {}, {}
    for what in ("beh", "motion-subfolder", "symbols"):
        d = tmp_path / what
        write_beh(d / "mdb" / "squat" / "squat1.beh", c.ds["squat"][0][:5])
        write_beh(d / "mdb" / "punch" / "punch1.beh", c.ds["punch"][0][:5])
        c.syms.save(d / "s.safetensors")
        if what == "beh":
            targets[what], calls[what] = d / "mdb" / "squat" / "squat1.beh", f"load_beh('{what}/mdb/squat/squat1.beh')"
        elif what == "motion-subfolder":
            targets[what], calls[what] = d / "mdb" / "punch", f"load_motion_dir('{what}/mdb')"
        else:
            targets[what], calls[what] = d / "s.safetensors", f"ProtoSymbols.load('{what}/s.safetensors')"
        os.chmod(targets[what], 0)
    prog = ("import json\nfrom torchmimesis import load_beh, load_motion_dir, ProtoSymbols\nout = {}\n"
            + "".join(f"try:\n    {code}\n    out[{what!r}] = 'no error'\n"
                      f"except (ValueError, TypeError, PermissionError) as e:\n"
                      f"    out[{what!r}] = type(e).__name__ + ' ' + str(e)\n" for what, code in calls.items())
            + "print(json.dumps(out))\n")
    r = run_as(uid, prog, tmp_path)
    assert r.returncode == 0, (r.stdout, r.stderr)
    out = json.loads(r.stdout.strip().splitlines()[-1])
    for what, target in targets.items():
        assert out[what] != "no error" and target.name in out[what], (what, out[what])


# ------------------------------------------------------------------------------ URDF files

@pytest.mark.parametrize("kind", list(BAD_URDF))
def test_from_urdf_refuses_bad_file(tmp_path, kind):
    p = tmp_path / f"{kind}.urdf"
    p.write_text(BAD_URDF[kind])
    with pytest.raises(ValueError, match=r"path|DOCTYPE|ENTITY|urdf"):
        Humanoid.from_urdf(p, *marker_lists())


@pytest.mark.parametrize("kind", ["missing", "folder", "int"])
def test_from_urdf_bad_path(tmp_path, kind):
    p = tmp_path / "x.urdf"
    if kind == "folder":
        p.mkdir()
    with pytest.raises(ERR, match="path"):
        Humanoid.from_urdf(3 if kind == "int" else p, *marker_lists())


def test_humanoid_text_equals_file():
    """The constructor on the URDF text and from_urdf on the file build the same body."""
    a = Humanoid(URDF, *marker_lists())
    b = Humanoid.from_urdf(ASSETS / "humanoid.urdf", *marker_lists())
    th = torch.linspace(-0.3, 0.3, 20, dtype=F64)[None]
    assert torch.equal(a.marker_positions(th), b.marker_positions(th))


# ------------------------------------------------------------------------------ more files

def _obs_files(c, d: Path) -> dict:
    """name -> (path, what the ValueError names) of observation files the reader must refuse."""
    from safetensors.torch import save_file
    uv, vis = c.uv.numpy(), c.vis.numpy()
    out = {}

    def npz(name, **arrays):
        np.savez(d / name, **arrays)
        out[name] = d / name

    npz("no-uv.npz", visible=vis)
    npz("uv-bool.npz", uv=uv > 0)
    npz("uv-rank2.npz", uv=uv[:, :, 0])
    npz("uv-last3.npz", uv=np.concatenate([uv, uv[..., :1]], -1))
    npz("uv-T0.npz", uv=uv[:0])
    npz("uv-K0.npz", uv=uv[:, :0])
    npz("uv-strings.npz", uv=np.array([["a", "b"]]))
    npz("visible-shape.npz", uv=uv, visible=vis[:, :5])
    npz("visible-values.npz", uv=uv, visible=vis.astype(float) * 2)
    npz("nan-visible.npz", uv=np.where(vis[..., None], np.nan, uv), visible=vis)
    npz("uv-complex.npz", uv=uv.astype(complex), visible=vis)
    (d / "pickled.npz").write_bytes(b"\x80\x04K\x01.")
    out["pickled.npz"] = d / "pickled.npz"
    buf = io.BytesIO()
    np.save(buf, np.array([{"uv": 1}], dtype=object), allow_pickle=True)
    import zipfile
    with zipfile.ZipFile(d / "object-array.npz", "w") as z:
        z.writestr("uv.npy", buf.getvalue())
    out["object-array.npz"] = d / "object-array.npz"
    save_file({"visible": torch.tensor(vis)}, d / "no-uv.safetensors")
    out["no-uv.safetensors"] = d / "no-uv.safetensors"
    save_file({"uv": torch.tensor(uv)[:, :, 0].contiguous()}, d / "uv-rank2.safetensors")
    out["uv-rank2.safetensors"] = d / "uv-rank2.safetensors"
    torch.save({"uv": torch.tensor(uv), "visible": torch.tensor(vis)[:, :3]}, d / "visible-shape.pt")
    out["visible-shape.pt"] = d / "visible-shape.pt"
    torch.save(torch.tensor(uv), d / "bare-tensor.pt")
    out["bare-tensor.pt"] = d / "bare-tensor.pt"
    with open(d / "pickled-class.pt", "wb") as fh:
        pickle.dump(SimpleNamespace(uv=1), fh)
    out["pickled-class.pt"] = d / "pickled-class.pt"
    (d / "obs.txt").write_text("uv")
    out["obs.txt"] = d / "obs.txt"
    return out


OBS_KINDS = ["no-uv.npz", "uv-bool.npz", "uv-rank2.npz", "uv-last3.npz", "uv-T0.npz", "uv-K0.npz", "uv-strings.npz",
             "visible-shape.npz", "visible-values.npz", "nan-visible.npz", "uv-complex.npz", "pickled.npz",
             "object-array.npz", "no-uv.safetensors", "uv-rank2.safetensors", "visible-shape.pt", "bare-tensor.pt",
             "pickled-class.pt", "obs.txt"]


@pytest.mark.parametrize("name", OBS_KINDS)
def test_load_observation_refuses_bad_file(c, tmp_path, name):
    """Observation files: one ValueError naming the file (never a pickle executed)."""
    from torchmimesis.data import load_observation
    p = _obs_files(c, tmp_path)[name]
    with pytest.raises(ValueError, match=p.name):
        load_observation(p)


def test_load_observation_n_markers(c, tmp_path):
    from torchmimesis.data import load_observation
    np.savez(tmp_path / "o.npz", uv=c.uv.numpy(), visible=c.vis.numpy())
    with pytest.raises(ValueError, match="o.npz"):
        load_observation(tmp_path / "o.npz", n_markers=5)
    uv, vis = load_observation(tmp_path / "o.npz", n_markers=16)
    assert torch.equal(vis, c.vis) and torch.equal(torch.isnan(uv), torch.isnan(c.uv))
    torch.testing.assert_close(uv[vis], c.uv[vis])


@pytest.mark.parametrize("suffix", [".npz", ".pt", ".safetensors"])
def test_load_observation_formats_agree(c, tmp_path, suffix):
    """The three formats give the same observation; without 'visible' it is where uv is finite."""
    from safetensors.torch import save_file
    from torchmimesis.data import load_observation
    p = tmp_path / f"o{suffix}"
    if suffix == ".npz":
        np.savez(p, uv=c.uv.numpy())
    elif suffix == ".pt":
        torch.save({"uv": c.uv}, p)
    else:
        save_file({"uv": c.uv.contiguous()}, p)
    uv, vis = load_observation(p)
    assert torch.equal(vis, c.vis)
    torch.testing.assert_close(uv[vis], c.uv[vis])


@pytest.fixture(scope="module")
def space_file(c, tmp_path_factory):
    d = tmp_path_factory.mktemp("space")
    return space_of(c).save(d / "space.safetensors")


@pytest.mark.parametrize("kind", ["missing", "folder", "empty", "random", "truncated", "symbols-file", "text",
                                  "other-symbols"])
def test_space_load_refuses_bad_file(c, tmp_path, space_file, kind):
    """SymbolSpace.load: a bad file, or a space of other symbols, is refused naming the file or
    the symbols (FileNotFoundError / IsADirectoryError for a missing path or a folder)."""
    p = tmp_path / "s.safetensors"
    symbols = c.syms
    if kind == "folder":
        p.mkdir()
    elif kind == "empty":
        p.write_bytes(b"")
    elif kind == "random":
        p.write_bytes(bytes(range(256)) * 3)
    elif kind == "truncated":
        p.write_bytes(space_file.read_bytes()[:-20])
    elif kind == "symbols-file":
        p.write_bytes(c.file.read_bytes())
    elif kind == "text":
        p.write_text("a space")
    elif kind == "other-symbols":
        p.write_bytes(space_file.read_bytes())
        symbols = fit_small(c, seed=3, n_iter=1)
    exc = (FileNotFoundError, IsADirectoryError, ValueError) if kind in ("missing", "folder") else ValueError
    with pytest.raises(exc, match=r"s\.safetensors|symbols"):
        tm.SymbolSpace.load(p, symbols)


def test_space_save_load_round_trip(c, space_file):
    s = tm.SymbolSpace.load(space_file, c.syms)
    torch.testing.assert_close(s.coordinates, space_of(c).coordinates)
    torch.testing.assert_close(s.distances, space_of(c).distances)


@pytest.fixture(scope="module")
def exported(c, tmp_path_factory):
    d = tmp_path_factory.mktemp("export")
    return tm_export.save(tm_rec.JointRecognizer(c.syms), d / "j.pt", format="torchscript")


@pytest.mark.parametrize("kind", ["no-sidecar", "sidecar-not-json", "sidecar-other-format", "sidecar-newer",
                                  "model-changed", "renamed-suffix", "sidecar-wrong-sha", "missing-model"])
def test_export_load_refuses_bad_file(c, tmp_path, exported, kind):
    """export.load checks the model file against its sidecar before loading it."""
    model, side = exported
    p = tmp_path / "j.pt"
    p.write_bytes(model.read_bytes())
    sp = tmp_path / "j.pt.json"
    sp.write_text(side.read_text())
    info = json.loads(side.read_text())
    if kind == "no-sidecar":
        sp.unlink()
    elif kind == "sidecar-not-json":
        sp.write_text("{not json")
    elif kind == "sidecar-other-format":
        sp.write_text(json.dumps(dict(info, format="other")))
    elif kind == "sidecar-newer":
        sp.write_text(json.dumps(dict(info, format_version=99)))
    elif kind == "model-changed":
        p.write_bytes(model.read_bytes() + b"\0")
    elif kind == "renamed-suffix":
        p2 = tmp_path / "j.pt2"
        p.rename(p2)
        sp.rename(tmp_path / "j.pt2.json")
        p = p2
    elif kind == "sidecar-wrong-sha":
        sp.write_text(json.dumps(dict(info, sha256="0" * 64)))
    elif kind == "missing-model":
        p.unlink()
    with pytest.raises((ValueError, FileNotFoundError), match=r"j\.pt"):
        tm_export.load(p)


def test_export_round_trip_scores(c, exported):
    """The loaded file scores as the symbols do (the reference: ProtoSymbols.log_likelihood)."""
    fn, info = tm_export.load(exported[0])
    x = torch.cat([c.x, c.x])
    mask = torch.ones_like(x, dtype=torch.bool)
    mask[1, 3:, :4] = False
    L = torch.tensor([10, 7])
    torch.testing.assert_close(fn(x, mask, L), c.syms.log_likelihood(x, mask, L))
    assert info.get("names", c.syms.names) == c.syms.names
