"""atomic_write: whole files or none, readable by others, no temporary file left on failure."""
import os
import stat

import pytest

from torchmimesis.files import atomic_write


def _listing(d):
    return sorted(p.name for p in d.iterdir())


@pytest.mark.parametrize("content", [b"\x00\x01bytes", "text \u00e9"])
def test_writes_bytes_and_text(tmp_path, content):
    p = atomic_write(tmp_path / "sub" / "f.bin", content)
    want = content if isinstance(content, bytes) else content.encode("utf-8")
    assert p.read_bytes() == want
    assert _listing(p.parent) == ["f.bin"]


def test_mode_follows_umask(tmp_path):
    old = os.umask(0o022)
    try:
        p = atomic_write(tmp_path / "f.txt", "x")
    finally:
        os.umask(old)
    assert stat.S_IMODE(p.stat().st_mode) == 0o644


def test_callable_writer_and_replace(tmp_path):
    p = tmp_path / "f.txt"
    p.write_text("old")
    atomic_write(p, lambda tmp: open(tmp, "w").write("new"))
    assert p.read_text() == "new"
    assert _listing(tmp_path) == ["f.txt"]


def test_failure_leaves_old_file_and_no_temp(tmp_path):
    p = tmp_path / "f.txt"
    p.write_text("old")

    def boom(tmp):
        open(tmp, "w").write("partial")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        atomic_write(p, boom)
    assert p.read_text() == "old"
    assert _listing(tmp_path) == ["f.txt"]


def test_bad_content_type(tmp_path):
    with pytest.raises(TypeError, match="content must be bytes, str or a callable"):
        atomic_write(tmp_path / "f", 3.5)
    assert _listing(tmp_path) == []


# ------------------------------------------------------------ real writers, every failure mode

def _np_savez(tmp):
    import numpy as np
    np.savez(tmp, a=np.arange(5))


def _torch_save(tmp):
    import torch
    torch.save({"a": torch.arange(5)}, tmp)


def _safetensors(tmp):
    import torch
    from safetensors.torch import save_file
    save_file({"a": torch.arange(5.0)}, tmp)


def _savefig(tmp):
    from matplotlib.figure import Figure
    fig = Figure(figsize=(1, 1))
    fig.add_subplot().plot([0, 1])
    fig.savefig(tmp, dpi=20)


WRITERS = {"x.npz": _np_savez, "x.pt": _torch_save, "x.safetensors": _safetensors, "x.png": _savefig}
MAGIC = {"x.npz": b"PK", "x.pt": b"PK", "x.png": b"\x89PNG"}


@pytest.mark.parametrize("name", list(WRITERS))
def test_writers_that_want_a_file_name(tmp_path, name):
    """The temporary name keeps the destination's suffix, so np.savez adds no second ".npz" and
    savefig picks the format from it; only the destination is left."""
    p = atomic_write(tmp_path / name, WRITERS[name])
    assert _listing(tmp_path) == [name]
    assert p.stat().st_size > 0
    if name in MAGIC:
        assert p.read_bytes().startswith(MAGIC[name])


class _Halfway(Exception):
    pass


@pytest.mark.parametrize("exc", [KeyboardInterrupt, _Halfway, OSError])
@pytest.mark.parametrize("name", list(WRITERS))
def test_writer_failing_halfway_leaves_nothing(tmp_path, name, exc):
    """A writer that has written part of its file (and perhaps more beside it) and then fails:
    the destination keeps its old content and no temporary file remains."""
    dest = tmp_path / name
    dest.write_bytes(b"old")

    def write(tmp):
        WRITERS[name](tmp)
        with open(tmp + ".part", "wb") as fh:  # something a writer put beside its file
            fh.write(b"x")
        raise exc("halfway")

    with pytest.raises(exc, match="halfway"):
        atomic_write(dest, write)
    assert _listing(tmp_path) == [name]
    assert dest.read_bytes() == b"old"


@pytest.mark.parametrize("exc", [KeyboardInterrupt, OSError])
@pytest.mark.parametrize("step", ["fsync", "chmod", "replace"])
def test_bytes_write_failing_at_each_step_leaves_nothing(tmp_path, monkeypatch, step, exc):
    import torchmimesis.files as files

    def fail(*a, **k):
        raise exc("stop")

    monkeypatch.setattr(files.os, step, fail)
    with pytest.raises(exc):
        atomic_write(tmp_path / "x.npz", b"data")
    assert _listing(tmp_path) == []


def test_writer_that_adds_its_own_suffix_is_refused(tmp_path):
    """np.savez to a name without .npz writes "<name>.npz": that is refused, nothing remains."""
    with pytest.raises(ValueError, match="suffix"):
        atomic_write(tmp_path / "x.bin", _np_savez)
    assert _listing(tmp_path) == []


def test_os_errors_name_the_destination(tmp_path, monkeypatch):
    """A failure of the file system names the file asked for, not the random temporary name."""
    import tempfile

    def denied(*a, **k):
        raise PermissionError(13, "Permission denied", str(tmp_path / ".x.npz.abc.tmp.npz"))

    monkeypatch.setattr(tempfile, "mkstemp", denied)
    with pytest.raises(PermissionError) as e:
        atomic_write(tmp_path / "x.npz", b"data")
    assert e.value.filename == str(tmp_path / "x.npz")
    assert _listing(tmp_path) == []


def test_destination_that_is_a_folder_or_under_a_file(tmp_path):
    (tmp_path / "d").mkdir()
    (tmp_path / "f").write_text("x")
    with pytest.raises(IsADirectoryError) as e:
        atomic_write(tmp_path / "d", b"data")
    assert e.value.filename == str(tmp_path / "d")
    with pytest.raises(NotADirectoryError) as e:
        atomic_write(tmp_path / "f" / "sub" / "x.npz", b"data")
    assert e.value.filename == str(tmp_path / "f")
    assert _listing(tmp_path) == ["d", "f"] and _listing(tmp_path / "d") == []


# ----------------------------------------------------------------- checks before the work

def test_check_writable(tmp_path, monkeypatch):
    import torchmimesis.files as files
    from torchmimesis.files import check_writable

    (tmp_path / "f").write_text("x")
    (tmp_path / "d").mkdir()
    assert check_writable(tmp_path / "new" / "deeper" / "x.npz") == tmp_path / "new" / "deeper" / "x.npz"
    assert check_writable(tmp_path / "d", folder=True) == tmp_path / "d"
    with pytest.raises(IsADirectoryError):
        check_writable(tmp_path / "d")
    with pytest.raises(NotADirectoryError) as e:
        check_writable(tmp_path / "f", folder=True)
    assert e.value.filename == str(tmp_path / "f")
    with pytest.raises(NotADirectoryError):
        check_writable(tmp_path / "f" / "x.npz")
    monkeypatch.setattr(files.os, "access", lambda p, mode: False)
    with pytest.raises(PermissionError) as e:
        check_writable(tmp_path / "d" / "x.npz")
    assert e.value.filename == str(tmp_path / "d")
    assert _listing(tmp_path) == ["d", "f"]


def test_ensure_folder(tmp_path):
    from torchmimesis.files import ensure_folder

    assert ensure_folder(tmp_path / "a" / "b").is_dir()
    (tmp_path / "f").write_text("x")
    with pytest.raises(NotADirectoryError) as e:
        ensure_folder(tmp_path / "f" / "g")
    assert e.value.filename == str(tmp_path / "f")


# ---------------------------------------------------------------- file names from labels

@pytest.mark.parametrize("label, stem", [
    ("raise_arms", "raise_arms"), ("deep squat/2", "deep_squat_2"), ("kick/../../x", "kick_______x"),
    ("../x", "___x"), ("..", "__"), (".", "_"), ("", "motion"), ("a\\b", "a_b"), ("k\x00ick", "k_ick"),
    ("a b", "a_b"), ("\u00e9t\u00e9", "\u00e9t\u00e9"), ("x.png", "x_png"), (7, "7"),
])
def test_safe_file_name(tmp_path, label, stem):
    from torchmimesis.files import safe_file_name

    assert safe_file_name(label) == stem
    assert (tmp_path / f"{stem}.png").resolve().parent == tmp_path.resolve()


def test_safe_file_name_of_a_long_label():
    from torchmimesis.files import MAX_STEM, safe_file_name

    a, b = safe_file_name("k" * 300 + "1"), safe_file_name("k" * 300 + "2")
    assert len(a) == MAX_STEM and len(b) == MAX_STEM and a != b


@pytest.mark.parametrize("bad, exc", [(None, TypeError), (b"kick", TypeError), (1.5, TypeError), (True, TypeError)])
def test_safe_file_name_bad_label(bad, exc):
    from torchmimesis.files import safe_file_name

    with pytest.raises(exc, match="label"):
        safe_file_name(bad)
    with pytest.raises(ValueError, match="max_length"):
        safe_file_name("x", max_length=3)


def test_safe_file_names_are_distinct():
    from torchmimesis.files import safe_file_names

    names = safe_file_names(["a/b", "a_b", "A_B", "kick"])
    assert names["kick"] == "kick"
    assert len({n.lower() for n in names.values()}) == 4
    assert all(n.startswith(("a_b_", "A_B_")) for k, n in names.items() if k != "kick")
    assert safe_file_names(["a/b", "a_b"]) == safe_file_names(["a/b", "a_b"])  # deterministic


def test_a_name_near_the_length_limit(tmp_path):
    """A destination name of 250 characters still gets a temporary name the file system takes."""
    name = "n" * 246 + ".npz"
    atomic_write(tmp_path / name, _np_savez)
    assert _listing(tmp_path) == [name]


def test_data_section_reads_after_the_header_and_refuses_short_blobs():
    """The tensor bytes of a safetensors blob: everything after ``8 + header length`` (built here
    by hand: an 8-byte little-endian length, a header, the data)."""
    import struct

    from torchmimesis.symbol_file import data_section

    header = b'{"a":1}'
    blob = struct.pack("<Q", len(header)) + header + b"\x01\x02\x03"
    assert data_section(blob) == b"\x01\x02\x03"
    assert data_section(bytearray(blob)) == b"\x01\x02\x03"
    with pytest.raises(TypeError, match="blob must be the bytes"):
        data_section("not bytes")
    with pytest.raises(ValueError, match="at least the 8-byte"):
        data_section(b"\x00" * 7)
    with pytest.raises(ValueError, match="shorter"):
        data_section(struct.pack("<Q", 100) + b"{}")
