"""Writing files so that a failure never leaves a partial or temporary file behind.

Every file the library writes (proto-symbol files, figures, exported tensors, results) goes
through :func:`atomic_write`: the content is written to a temporary file in the destination's
folder, flushed to disk, given the permissions of an ordinary new file (``0666`` less the
process umask, so ``0644`` under the usual umask ``022``: readable by others, unlike
``tempfile.mkstemp``'s ``0600``) and renamed over the destination in one step. Readers see the
old file or the new one, never half of one.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Callable, Union

__all__ = ["atomic_write"]

Content = Union[bytes, str, Callable[[str], None]]


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write(path, content: Content, *, encoding: str = "utf-8") -> Path:
    """Write ``content`` to ``path`` atomically (temporary file in the same folder, then rename).

    Args:
        path: destination file; its parent folders are created.
        content: ``bytes``, ``str`` (encoded with ``encoding``), or a callable ``write(tmp_path)``
            that writes the file at ``tmp_path`` itself (for writers that want a file name, such
            as matplotlib's ``savefig``).
        encoding: text encoding of a ``str`` content.

    Returns:
        The destination as a :class:`~pathlib.Path`.

    Raises:
        TypeError: ``content`` is none of the above.
        OSError: the folder cannot be created or written; nothing is left behind.
    """
    if not (isinstance(content, (bytes, bytearray, str)) or callable(content)):
        raise TypeError(f"content must be bytes, str or a callable write(path), got {type(content).__name__}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        if callable(content):
            os.close(fd)
            fd = -1
            content(tmp)
        else:
            data = content.encode(encoding) if isinstance(content, str) else bytes(content)
            with os.fdopen(fd, "wb") as f:
                fd = -1
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        if fd >= 0:
            os.close(fd)
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path
