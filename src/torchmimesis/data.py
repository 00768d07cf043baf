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
"""
from __future__ import annotations

import io
import math
import re
from pathlib import Path

import torch

__all__ = ["load_beh", "load_motion_dir", "N_JOINTS"]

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
        ValueError: a bad header (``#dof`` not ``dof``, ``#num_of_poses`` not the row count,
            ``#angle_type`` not 1, a non-integer value), or a bad row (not ``1 + dof``
            comma-separated numbers, NaN or inf), or no rows at all. The message names the
            file and the line number.
    """
    path = Path(path)
    if not isinstance(dof, int) or dof < 1:
        raise ValueError(f"dof: expected a positive int, got {dof!r}")
    if not path.is_file():
        raise FileNotFoundError(f"path: no .beh file at {path}")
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


def load_motion_dir(directory, dof: int = N_JOINTS, dtype: torch.dtype = torch.float64,
                    device="cpu", pattern: str = "*.beh", strict: bool = False) -> dict[str, list[torch.Tensor]]:
    """Read every ``.beh`` file below a folder (recursively) into a motion dataset.

    Patterns are grouped by their ``#label``; labels are sorted, and the patterns of a label
    follow the natural order of their paths (``kick2`` before ``kick10``), so the result is
    deterministic.

    Args:
        directory: a folder such as ``mdb/`` (one sub-folder per motion) or a single motion folder.
        dof, dtype, device, strict: as :func:`load_beh`.
        pattern: file glob (default ``*.beh``).

    Returns:
        ``{label: [Tensor[T_i, dof], ...]}``.

    Raises:
        FileNotFoundError: ``directory`` is not a folder.
        ValueError: no file matches, or a file is malformed (see :func:`load_beh`).
    """
    directory = Path(directory)
    if not directory.is_dir():
        raise FileNotFoundError(f"directory: not a folder: {directory}")
    files = sorted((p for p in directory.rglob(pattern) if p.is_file()), key=_natural_key)
    if not files:
        raise ValueError(f"directory: no {pattern} files under {directory}")
    out: dict[str, list[torch.Tensor]] = {}
    for f in files:
        label, theta = load_beh(f, dof=dof, dtype=dtype, device=device, strict=strict)
        out.setdefault(label, []).append(theta)
    return {k: out[k] for k in sorted(out)}
