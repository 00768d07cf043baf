"""Writing files so that a failure never leaves a partial or temporary file behind, and file
names made from labels.

Every file the library writes (proto-symbol files, figures, exported tensors, results) goes
through :func:`atomic_write`: the content is written to a temporary file in the destination's
folder, flushed to disk, given the permissions of an ordinary new file (``0666`` less the
process umask, so ``0644`` under the usual umask ``022``: readable by others, unlike
``tempfile.mkstemp``'s ``0600``) and renamed over the destination in one step. Readers see the
old file or the new one, never half of one. The temporary name ends with the destination's
suffix (``.x.npz.k3j9.tmp.npz`` for ``x.npz``), so writers that add a suffix of their own when
it is missing (``numpy.savez`` adds ``.npz``, ``matplotlib`` picks the format from it) write
the temporary file itself; on any failure (an exception, ``KeyboardInterrupt`` included) the
temporary file, and anything a writer put beside it under its name, is removed.

Every file name the library builds from a label (a motion name read from a data file, a
strategy) goes through :func:`safe_file_name`, so a label such as ``kick/../../x`` names a
file inside the chosen folder, never a path outside it.
"""
from __future__ import annotations

import errno
import glob
import hashlib
import os
import tempfile
from pathlib import Path
from typing import Callable, Iterable, Union

__all__ = ["atomic_write", "check_writable", "ensure_folder", "safe_file_name", "safe_file_names", "MAX_STEM"]

Content = Union[bytes, str, Callable[[str], None]]

#: The longest stem :func:`safe_file_name` returns (characters): well inside the 255-byte
#: file-name limit of common file systems, with room for a prefix and a suffix.
MAX_STEM = 96


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def ensure_folder(path) -> Path:
    """Create the folder ``path`` and its parents if needed; the folder as a :class:`~pathlib.Path`.

    Raises:
        NotADirectoryError: ``path`` or one of its parents exists and is not a folder (the
            error's ``filename`` is that path).
        PermissionError, OSError: the folder cannot be created (``filename`` names it).
    """
    path = Path(path)
    for p in (path, *path.parents):
        if p.exists() or p.is_symlink():
            if not p.is_dir():
                raise NotADirectoryError(errno.ENOTDIR, "exists and is not a folder", str(p))
            break
    path.mkdir(parents=True, exist_ok=True)
    return path


def check_writable(path, folder: bool = False) -> Path:
    """Check, before any work, that a file can be written at ``path`` (``folder=True``: that
    files can be written in the folder ``path``), so a long run does not fail at its last step.

    The nearest existing folder on the way must be a folder the process may write in; the
    folders below it are created by :func:`atomic_write` / :func:`ensure_folder` later.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.

    Raises:
        IsADirectoryError: ``path`` is an existing folder (``folder=False``).
        NotADirectoryError: ``path`` (``folder=True``) or a parent exists and is not a folder.
        PermissionError: the nearest existing folder is not writable.
        In each case the error's ``filename`` is the offending path.
    """
    path = Path(path)
    if folder:
        where = path
    else:
        if path.is_dir():
            raise IsADirectoryError(errno.EISDIR, "is a folder, expected a file name", str(path))
        where = path.parent
    p = where
    while not (p.exists() or p.is_symlink()) and p != p.parent:
        p = p.parent
    if not p.is_dir():
        raise NotADirectoryError(errno.ENOTDIR, "exists and is not a folder", str(p))
    if not os.access(p, os.W_OK | os.X_OK):
        raise PermissionError(errno.EACCES, "permission denied: cannot write in this folder", str(p))
    return path


def _remove_temporaries(tmp: str) -> None:
    """Remove the temporary file and whatever a writer created beside it under its name."""
    for p in [tmp, *glob.glob(glob.escape(tmp) + "*")]:
        try:
            os.unlink(p)
        except OSError:  # already gone, or not ours to remove: the original error matters
            pass


def atomic_write(path, content: Content, *, encoding: str = "utf-8") -> Path:
    """Write ``content`` to ``path`` atomically (temporary file in the same folder, then rename).

    Args:
        path: destination file; its parent folders are created.
        content: ``bytes``, ``str`` (encoded with ``encoding``), or a callable ``write(tmp_path)``
            that writes the file at ``tmp_path`` itself (for writers that want a file name, such
            as matplotlib's ``savefig``, ``numpy.savez``, ``torch.save`` or safetensors'
            ``save_file``); ``tmp_path`` ends with the suffix of ``path``.
        encoding: text encoding of a ``str`` content.

    Returns:
        The destination as a :class:`~pathlib.Path`.

    Raises:
        TypeError: ``content`` is none of the above.
        ValueError: the writer wrote another file than ``tmp_path`` (a suffix it adds).
        IsADirectoryError: ``path`` is an existing folder.
        NotADirectoryError: a parent of ``path`` exists and is not a folder.
        OSError: the folder cannot be created or written (``PermissionError`` for a read-only
            folder); the error's ``filename`` is the destination, not the temporary file.
        BaseException: whatever ``content(tmp_path)`` raises, ``KeyboardInterrupt`` included.
        In every case nothing is left behind and an existing destination is unchanged.
    """
    if not (isinstance(content, (bytes, bytearray, str)) or callable(content)):
        raise TypeError(f"content must be bytes, str or a callable write(path), got {type(content).__name__}")
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(errno.EISDIR, "is a folder, expected a file name", str(path))
    ensure_folder(path.parent)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name[:64]}.", suffix=f".tmp{path.suffix}", dir=path.parent)
    except OSError as exc:  # a read-only or full folder: name the destination, not a random name
        raise type(exc)(exc.errno, exc.strerror, str(path)) from None
    try:
        if callable(content):
            os.close(fd)
            fd = -1
            content(tmp)
            beside = glob.glob(glob.escape(tmp) + "?*")
            if beside:  # e.g. numpy.savez adds ".npz" to a name without it
                raise ValueError(f"path: the writer wrote {Path(beside[0]).name!r} beside the temporary file "
                                 f"instead of it; give {str(path)!r} the suffix the writer keeps (such as .npz "
                                 f"for numpy.savez)")
        else:
            data = content.encode(encoding) if isinstance(content, str) else bytes(content)
            with os.fdopen(fd, "wb") as f:
                fd = -1
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException as exc:
        if fd >= 0:
            os.close(fd)
        _remove_temporaries(tmp)
        if isinstance(exc, OSError) and exc.errno is not None and (
                exc.filename == tmp or (exc.filename is None and not callable(content))):
            raise type(exc)(exc.errno, exc.strerror, str(path)) from None
        raise
    return path


def safe_file_name(label, max_length: int = MAX_STEM) -> str:
    """``label`` as a file-name stem: letters, digits, ``-`` and ``_`` kept, anything else ``_``.

    The result never contains a path separator or ``.``, so ``folder / (stem + ".png")`` stays
    inside ``folder`` whatever the label (``"kick/../../x"`` gives ``"kick_______x"``). An empty
    result is ``"motion"``. A stem longer than ``max_length`` is cut and ends with 8 hex digits of
    the label's SHA-1, so long labels that share a beginning still get distinct names.

    Raises:
        TypeError: ``label`` is not a string (or an int).
        ValueError: ``max_length`` is below 16.
    """
    if isinstance(label, bool) or not isinstance(label, (str, int)):
        raise TypeError(f"label must be a str, got {type(label).__name__}")
    if isinstance(max_length, bool) or not isinstance(max_length, int) or max_length < 16:
        raise ValueError(f"max_length must be an int >= 16, got {max_length!r}")
    label = str(label)
    stem = "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in label) or "motion"
    if len(stem) > max_length:
        stem = stem[:max_length - 9] + "_" + _digest(label)
    return stem


def _digest(label: str) -> str:
    return hashlib.sha1(label.encode("utf-8", "surrogatepass")).hexdigest()[:8]


def safe_file_names(labels: Iterable) -> dict:
    """``{label: stem}``: :func:`safe_file_name` of each label, made distinct.

    Labels that give the same stem (``"a/b"`` and ``"a_b"``), or the same stem up to case (two
    files that would be one on a case-insensitive file system), each get 8 hex digits of their
    SHA-1 appended, so no file of one label is written over by another's.
    """
    labels = list(dict.fromkeys(labels))
    stems = {lab: safe_file_name(lab) for lab in labels}
    count: dict = {}
    for s in stems.values():
        count[s.lower()] = count.get(s.lower(), 0) + 1
    return {lab: (s if count[s.lower()] == 1 else f"{s[:MAX_STEM - 9]}_{_digest(str(lab))}")
            for lab, s in stems.items()}
