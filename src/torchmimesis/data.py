"""Motion data: the ``.beh`` joint-angle files of a motion database (the synthetic set that ships
with the package is :mod:`torchmimesis.synthetic`).

A motion dataset is a ``dict[str, list[Tensor[T_i, 20]]]`` (label -> patterns), float64, radians,
the 20 joint columns in the order of the ``.beh`` files (see :mod:`torchmimesis.kinematics`).

``.beh`` format (text)::

    #dof            20
    #num_of_poses   62
    #sampling_time  33       (milliseconds per frame)
    #angle_type     1        (1 = radians, the only value accepted)
    #label          kick
    33,q1,...,q20            (one row per frame: sampling time, then the joint angles)

Every header line is optional; a header that is present must be consistent with the rows.

An observation file (what ``torchmimesis recognize`` reads, :func:`load_observation`) holds one
observed sequence of 2D markers: ``uv [T, K, 2]`` (pixels) and optionally ``visible [T, K]``
(bool), as a NumPy archive (``.npz``), a safetensors file (``.safetensors``) or a dict of tensors
saved by ``torch.save`` (``.pt``, read with ``weights_only=True``: a file that holds any other
pickled object is refused, since unpickling it could run code).

Every malformed file raises ``ValueError`` naming the file (and the line, for ``.beh``) and what
was expected; a missing, unreadable or misplaced path raises the matching ``OSError``
(``FileNotFoundError``, ``PermissionError``, ``IsADirectoryError``) with the path as its
``filename``.
"""
from __future__ import annotations

import errno
import fnmatch
import io
import math
import os
import re
import warnings
from pathlib import Path

import torch

from .checks import check_choice, check_device, check_float_dtype, check_int, check_path

__all__ = ["load_beh", "load_motion_dir", "load_observation", "N_JOINTS", "OBSERVATION_SUFFIXES"]

#: Number of joint columns of the bundled humanoid and of the real data.
N_JOINTS = 20


def _int_field(value: str, key: str, where: str) -> int:
    try:
        return int(value)
    except ValueError:
        raise ValueError(f"{where}: header {key} expects an integer, got {value!r}") from None


def load_beh(path, dof: int = N_JOINTS, dtype: torch.dtype = torch.float64,
             device="cpu", strict: bool = False) -> tuple[str, torch.Tensor]:
    """Read one ``.beh`` motion pattern.

    Args:
        path: the ``.beh`` file.
        dof: expected number of joint columns (20 for the bundled humanoid). A ``#dof`` header
            must equal it.
        dtype: floating dtype of the result (float64 default).
        device: device of the result.
        strict: when False (default) a file with exactly one row more than ``#num_of_poses``
            is read as its first ``#num_of_poses`` rows: 10 of the 19 real ``ashibum`` files
            end with such a row, a copy of the row before it with column 9 (the right
            shoulder's third joint) shifted by -2 pi, a recording artefact that the header does
            not count. When True any mismatch raises.

    Returns:
        ``(label, theta)``: the ``#label`` header (when absent, the file name without its
        trailing digits and extension) and the joint angles ``[T, dof]`` in radians.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        IsADirectoryError: ``path`` is a folder.
        PermissionError: ``path`` cannot be read.
        TypeError: ``path`` is not a str or path, ``dtype`` is not float32 or float64 (an
            integer dtype would truncate the angles), ``dof`` is not an int, ``strict`` not a bool.
        ValueError: an unknown ``device``; a bad header (``#dof`` not ``dof``,
            ``#num_of_poses`` not the row count, ``#angle_type`` not 1, a non-integer value), a
            bad row (not ``1 + dof`` comma-separated numbers, NaN or inf), or no rows at all:
            the message names the file and the line number.
    """
    path = Path(check_path(path, "path"))
    check_int(dof, "dof", low=1)
    check_float_dtype(dtype, "dtype")
    device = check_device(device)
    if not isinstance(strict, bool):
        raise TypeError(f"strict must be a bool, got {strict!r}")
    if path.is_dir():
        raise IsADirectoryError(errno.EISDIR, "is a folder, expected a .beh file", str(path))
    if not path.is_file():
        raise FileNotFoundError(errno.ENOENT, "no .beh file at this path", str(path))
    label = None
    n_poses = None
    n_poses_line = 0
    rows: list[list[float]] = []
    skip_next = False
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    with io.StringIO(text) as fh:
        for lineno, raw in enumerate(fh, start=1):
            where = f"{path}:{lineno}"
            line = raw.strip()
            if skip_next:  # the tag list that follows a '#type_tag' header line
                skip_next = False
                continue
            if not line:
                continue
            if line.startswith("#"):
                if rows:
                    raise ValueError(f"{where}: header line {line!r} after the first data row")
                parts = line.split(None, 1)
                key = parts[0]
                value = parts[1].split()[0] if len(parts) > 1 and parts[1].split() else ""
                if key == "#dof":
                    d = _int_field(value, key, where)
                    if d != dof:
                        raise ValueError(f"{where}: #dof is {d}, expected {dof}")
                elif key == "#num_of_poses":
                    n_poses = _int_field(value, key, where)
                    n_poses_line = lineno
                    if n_poses < 1:
                        raise ValueError(f"{where}: #num_of_poses must be positive, got {n_poses}")
                elif key == "#sampling_time":
                    if _int_field(value, key, where) <= 0:
                        raise ValueError(f"{where}: #sampling_time must be positive, got {value}")
                elif key == "#angle_type":
                    if _int_field(value, key, where) != 1:
                        raise ValueError(f"{where}: #angle_type is {value}, expected 1 (radians)")
                elif key == "#label":
                    if not value:
                        raise ValueError(f"{where}: #label has no value")
                    label = value
                elif key == "#type_tag":
                    skip_next = True
                # any other '#' line is a comment
                continue
            fields = line.split(",")
            if fields and fields[-1].strip() == "":  # tolerate one trailing comma
                fields = fields[:-1]
            if len(fields) != 1 + dof:
                raise ValueError(f"{where}: expected {1 + dof} comma-separated values "
                                 f"(sampling time + {dof} joint angles), got {len(fields)}")
            try:
                values = [float(f) for f in fields]
            except ValueError:
                bad = next(f for f in fields if not _is_float(f))
                raise ValueError(f"{where}: {bad.strip()!r} is not a number") from None
            if not all(math.isfinite(v) for v in values):
                raise ValueError(f"{where}: NaN or inf in the row")
            rows.append(values[1:])
    if not rows:
        raise ValueError(f"{path}: no data rows")
    if n_poses is not None and not strict and len(rows) == n_poses + 1:
        rows = rows[:n_poses]  # the trailing artefact row the header does not count
    if n_poses is not None and len(rows) != n_poses:
        raise ValueError(f"{path}:{n_poses_line}: #num_of_poses is {n_poses} but the file has "
                         f"{len(rows)} rows")
    if label is None:
        label = re.sub(r"\d+$", "", path.stem) or path.stem
    return label, torch.tensor(rows, dtype=dtype, device=device)


def _is_float(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def _natural_key(p: Path):
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", str(p))]


def _walk_files(directory: Path, pattern: str, unreadable: str) -> list[Path]:
    """Every file below ``directory`` whose name matches ``pattern``, following links to folders
    (each folder once, so a link cycle ends)."""
    def onerror(exc: OSError):
        if unreadable == "skip":
            warnings.warn(f"load_motion_dir: skipped the folder {exc.filename}, which cannot be read "
                          f"({exc.strerror})", stacklevel=4)
            return
        raise type(exc)(exc.errno, f"cannot read this folder ({exc.strerror}); pass unreadable='skip' "
                        f"to skip such folders", exc.filename)

    files, seen = [], set()
    for root, dirs, names in os.walk(directory, onerror=onerror, followlinks=True):
        real = os.path.realpath(root)
        if real in seen:
            dirs[:] = []
            continue
        seen.add(real)
        dirs.sort()
        for n in names:
            p = Path(root) / n
            if fnmatch.fnmatchcase(n, pattern) and p.is_file():
                files.append(p)
    return files


def load_motion_dir(directory, dof: int = N_JOINTS, dtype: torch.dtype = torch.float64,
                    device="cpu", pattern: str = "*.beh", strict: bool = False,
                    unreadable: str = "raise") -> dict[str, list[torch.Tensor]]:
    """Read every ``.beh`` file below a folder (recursively) into a motion dataset.

    Patterns are grouped by their ``#label``; labels are sorted, and the patterns of a label
    follow the natural order of their paths (``kick2`` before ``kick10``), so the result is
    deterministic. Links to folders are followed (each folder read once).

    Args:
        directory: a folder such as ``mdb/`` (one sub-folder per motion) or a single motion folder.
        dof, dtype, device, strict: as :func:`load_beh`.
        pattern: file-name glob (default ``*.beh``).
        unreadable: what a sub-folder or file that cannot be read (no permission, an I/O error)
            gets: ``"raise"`` (default: the error, naming it) or ``"skip"`` (a ``UserWarning``
            naming it, then the rest is read). A malformed file always raises.

    Returns:
        ``{label: [Tensor[T_i, dof], ...]}``.

    Raises:
        FileNotFoundError: ``directory`` does not exist.
        NotADirectoryError: ``directory`` is a file.
        PermissionError, OSError: a folder or file below it cannot be read (with
            ``unreadable="raise"``); the error's ``filename`` names it.
        TypeError: ``directory`` is not a str or path, ``dtype`` is not float32 or float64, or
            ``pattern`` not a string.
        ValueError: an unknown ``device``, no file matches, ``unreadable`` is not ``"raise"``
            or ``"skip"``, or a file is malformed (see :func:`load_beh`).
    """
    directory = Path(check_path(directory, "directory"))
    check_choice(unreadable, "unreadable", ("raise", "skip"))
    check_float_dtype(dtype, "dtype")
    device = check_device(device)
    check_int(dof, "dof", low=1)
    if not isinstance(pattern, str) or not pattern:
        raise TypeError(f"pattern must be a non-empty str (a file-name glob), got {pattern!r}")
    if not directory.exists():
        raise FileNotFoundError(errno.ENOENT, "directory: no such folder", str(directory))
    if not directory.is_dir():
        raise NotADirectoryError(errno.ENOTDIR, "directory: not a folder", str(directory))
    files = sorted(_walk_files(directory, pattern, unreadable), key=_natural_key)
    if not files:
        raise ValueError(f"directory: no {pattern} files under {directory}")
    out: dict[str, list[torch.Tensor]] = {}
    for f in files:
        try:
            label, theta = load_beh(f, dof=dof, dtype=dtype, device=device, strict=strict)
        except OSError as exc:
            if unreadable != "skip" or isinstance(exc, FileNotFoundError):
                raise
            warnings.warn(f"load_motion_dir: skipped the file {f}, which cannot be read ({exc.strerror})",
                          stacklevel=2)
            continue
        out.setdefault(label, []).append(theta)
    if not out:
        raise ValueError(f"directory: no readable {pattern} files under {directory}")
    return {k: out[k] for k in sorted(out)}


# ----------------------------------------------------------------------- observation files

#: The observation file types :func:`load_observation` reads, by suffix.
OBSERVATION_SUFFIXES = (".npz", ".pt", ".safetensors")

_OBS_KEYS = "'uv' [T, K, 2] (pixels) and optionally 'visible' [T, K] (bool)"


def _parse_error(path: Path, kind: str, exc: Exception) -> ValueError:
    text = " ".join(str(exc).split())[:300]
    return ValueError(f"{path}: not a readable {kind} ({type(exc).__name__}{': ' + text if text else ''})")


def _system_error(exc: BaseException) -> bool:
    """An error of the file system (to pass on as it is), not of the file's content."""
    return isinstance(exc, OSError) and exc.errno is not None


def _read_npz(path: Path) -> tuple[dict, list]:
    import numpy as np

    try:
        z = np.load(path, allow_pickle=False)
    except Exception as exc:
        if _system_error(exc):
            raise
        if isinstance(exc, ValueError) and "pickled" in str(exc):
            raise ValueError(f"{path}: not a NumPy .npz archive (it reads as pickled data, which is refused "
                             f"since unpickling can run code); expected {_OBS_KEYS}") from None
        raise _parse_error(path, "NumPy .npz archive", exc) from None
    if isinstance(z, np.ndarray):
        raise ValueError(f"{path}: holds a single NumPy array (a .npy file), expected a .npz archive of the "
                         f"named arrays {_OBS_KEYS}")
    with z:
        keys = list(z.files)
        out = {}
        for k in ("uv", "visible"):
            if k in keys:
                try:
                    out[k] = z[k]
                except Exception as exc:
                    if _system_error(exc):
                        raise
                    if isinstance(exc, ValueError) and "allow_pickle" in str(exc):
                        raise ValueError(f"{path}: array {k!r} holds Python objects (refused: unpickling can "
                                         f"run code); expected numbers") from None
                    raise _parse_error(path, f"array {k!r} of a .npz archive", exc) from None
    return out, keys


def _read_safetensors(path: Path) -> tuple[dict, list]:
    from safetensors.torch import load_file

    try:
        d = load_file(str(path))
    except Exception as exc:
        if _system_error(exc):
            raise
        raise _parse_error(path, "safetensors file", exc) from None
    return d, list(d)


def _read_pt(path: Path) -> tuple[dict, list]:
    import pickle

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            d = torch.load(path, weights_only=True, map_location="cpu")
    except Exception as exc:
        if _system_error(exc):
            raise
        if isinstance(exc, pickle.UnpicklingError) and "Weights only load failed" in str(exc):
            raise ValueError(f"{path}: refused: it holds pickled Python objects other than tensors, and "
                             f"unpickling them could run code (torch.load weights_only=True); save a dict of "
                             f"tensors {_OBS_KEYS}, or use .npz or .safetensors") from None
        raise _parse_error(path, "torch .pt file", exc) from None
    if not isinstance(d, dict):
        raise ValueError(f"{path}: holds a {type(d).__name__}, expected a dict with {_OBS_KEYS}")
    return d, [str(k) for k in d]


def _as_array(value, path: Path, key: str) -> torch.Tensor:
    """``value`` (a NumPy array, a tensor, nested lists of numbers) as a real tensor (NumPy
    numbers as float64), or a ValueError naming the file and the key."""
    import numpy as np

    kind = value.dtype.kind if isinstance(value, np.ndarray) else None
    if kind == "c" or (isinstance(value, torch.Tensor) and value.is_complex()):
        raise ValueError(f"{path}: {key!r} must be real numbers, got complex dtype {value.dtype}")
    try:
        if kind is not None:
            if kind not in "biuf":
                raise TypeError(f"dtype {value.dtype}")
            return torch.from_numpy(value.astype(bool if kind == "b" else np.float64))
        t = torch.as_tensor(value)
    except (TypeError, ValueError, RuntimeError) as exc:
        raise ValueError(f"{path}: {key!r} must be an array of real numbers, got {type(value).__name__} "
                         f"({' '.join(str(exc).split())[:200]})") from None
    if t.is_complex():
        raise ValueError(f"{path}: {key!r} must be real numbers, got complex dtype {t.dtype}")
    return t


def load_observation(path, n_markers: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """One observed marker sequence from a file: ``(uv [T, K, 2], visible [T, K])``.

    Args:
        path: a ``.npz`` (NumPy archive), ``.safetensors`` or ``.pt`` (a dict of tensors saved by
            ``torch.save``; loaded with ``weights_only=True``) file holding ``uv`` ``[T, K, 2]``
            (pixels; any real dtype) and optionally ``visible`` ``[T, K]`` (bool, or numbers that
            are all 0 or 1). Other keys are ignored.
        n_markers: the required K (the humanoid's marker count), or None for any K >= 1.

    Returns:
        ``uv`` as float64 ``[T, K, 2]`` and ``visible`` as bool ``[T, K]`` on the CPU; without
        ``visible`` in the file, a marker is visible where both its coordinates are finite.

    Raises:
        TypeError: ``path`` is not a str or path.
        FileNotFoundError: no such file. IsADirectoryError: ``path`` is a folder.
        PermissionError: the file cannot be read.
        ValueError: naming the file and what is wrong: an unknown suffix, a file that is not of
            its suffix's format (a ``.npy`` named ``.npz``, a text file named ``.pt``, a truncated
            file), a pickled object (refused), no ``uv`` (the message lists the keys found), a
            ``uv`` or ``visible`` of the wrong dtype or shape, no frame (T = 0), or a ``uv`` that
            is NaN or infinite where ``visible`` is True.
    """
    path = Path(check_path(path, "path"))
    if path.is_dir():
        raise IsADirectoryError(errno.EISDIR, "is a folder, expected an observation file "
                                "(.npz, .pt or .safetensors)", str(path))
    if not path.exists():
        raise FileNotFoundError(errno.ENOENT, "no such observation file", str(path))
    if n_markers is not None:
        check_int(n_markers, "n_markers", low=1)
    suffix = path.suffix.lower()
    readers = {".npz": _read_npz, ".safetensors": _read_safetensors, ".pt": _read_pt}
    if suffix not in readers:
        raise ValueError(f"{path}: unknown observation file type {path.suffix!r}; expected one of "
                         f"{', '.join(OBSERVATION_SUFFIXES)}")
    d, keys = readers[suffix](path)
    if "uv" not in d:
        raise ValueError(f"{path}: no 'uv' in the file; expected {_OBS_KEYS}, found "
                         f"{sorted(keys) if keys else 'nothing'}")
    uv = _as_array(d["uv"], path, "uv")
    if uv.dtype == torch.bool:
        raise ValueError(f"{path}: 'uv' must be pixel coordinates (real numbers), got dtype bool")
    if uv.dim() != 3 or uv.shape[-1] != 2:
        raise ValueError(f"{path}: 'uv' must have shape [T, K, 2], got {list(uv.shape)}")
    T, K = uv.shape[0], uv.shape[1]
    if T == 0 or K == 0:
        raise ValueError(f"{path}: 'uv' must hold at least one frame of at least one marker, got "
                         f"shape {list(uv.shape)}")
    if n_markers is not None and K != n_markers:
        raise ValueError(f"{path}: 'uv' has {K} markers, expected {n_markers} (shape [T, {n_markers}, 2])")
    uv = uv.to(torch.float64)
    finite = torch.isfinite(uv).all(-1)
    if "visible" in d:
        vis = _as_array(d["visible"], path, "visible")
        if tuple(vis.shape) != (T, K):
            raise ValueError(f"{path}: 'visible' must have shape [T, K] = [{T}, {K}] (that of 'uv'), got "
                             f"{list(vis.shape)}")
        if vis.dtype != torch.bool:
            if not bool(((vis == 0) | (vis == 1)).all()):
                raise ValueError(f"{path}: 'visible' must be bool (or 0 and 1), got dtype {vis.dtype} with "
                                 f"other values")
            vis = vis != 0
        bad = vis & ~finite
        if bool(bad.any()):
            t, k = (int(i) for i in torch.nonzero(bad)[0])
            raise ValueError(f"{path}: 'uv' is NaN or infinite where 'visible' is True ({int(bad.sum())} "
                             f"markers, first frame {t} marker {k})")
    else:
        vis = finite
    return uv.contiguous(), vis.contiguous()
