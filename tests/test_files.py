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
