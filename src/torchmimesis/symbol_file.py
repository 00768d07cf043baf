"""The proto-symbol file: one safetensors file, in one canonical byte layout.

A file holds tensors only, so loading never executes code. Its ``__metadata__`` holds
``format = "torchmimesis.ProtoSymbols"``, ``format_version``, JSON ``names``, ``space``,
``shapes``, ``dtype``, ``meta`` and ``data_sha256``, the SHA-256 of the tensor bytes. The
layout is canonical: tensors in sorted name order, the header JSON with sorted keys (``meta``
too), padded with spaces to a multiple of 8 bytes, so the same model always gives the same
bytes. Any safetensors reader reads the file.

:func:`encode` builds the bytes, :func:`decode` checks and reads them; every problem of a file
is a ``ValueError`` whose message starts with the file's path. :func:`save` and :func:`load`
write and read a :class:`~torchmimesis.symbols.ProtoSymbols` (its ``save`` and ``load``).
"""
from __future__ import annotations

import hashlib
import json
import struct
from pathlib import Path

import torch
from torch import Tensor

from .checks import check_device, check_float_dtype, check_path
from .files import atomic_write

__all__ = ["FORMAT", "FORMAT_VERSION", "OPTIONAL", "encode", "decode", "data_section",
           "model_tensors", "save", "load"]

FORMAT = "torchmimesis.ProtoSymbols"
FORMAT_VERSION = 1
#: The tensors a file holds only when the symbols carry them.
OPTIONAL = ("noise_covar", "joint_means", "joint_covars", "cross_covars")
_CODES = {torch.float64: "F64", torch.float32: "F32"}


def encode(tensors: dict[str, Tensor], metadata: dict[str, str]) -> bytes:
    """The file's bytes: ``tensors`` (float32/float64) with ``metadata`` (strings) and the
    SHA-256 of the data section, in the canonical layout (see the module docstring)."""
    header: dict = {}
    chunks, off = [], 0
    for name in sorted(tensors):
        t = tensors[name]
        if t.dtype not in _CODES:
            raise TypeError(f"{name} must be float32 or float64 to be saved, got {t.dtype}")
        raw = t.detach().to("cpu").contiguous().reshape(-1).view(torch.uint8).numpy().tobytes()
        header[name] = {"dtype": _CODES[t.dtype], "shape": list(t.shape),
                        "data_offsets": [off, off + len(raw)]}
        chunks.append(raw)
        off += len(raw)
    data = b"".join(chunks)
    md = dict(metadata, data_sha256=hashlib.sha256(data).hexdigest())
    header["__metadata__"] = {k: md[k] for k in sorted(md)}
    h = json.dumps(header, sort_keys=True, separators=(",", ":")).encode("utf-8")
    h += b" " * (-len(h) % 8)
    return struct.pack("<Q", len(h)) + h + data


def decode(blob: bytes, path) -> tuple[dict[str, Tensor], dict]:
    """Check and read a file's bytes.

    Returns:
        ``(tensors, info)``: the tensors by name, and ``info`` with ``names`` (list),
        ``space`` (str) and ``meta`` (dict) decoded from the metadata.

    Raises:
        ValueError: truncated or corrupt (header, checksum, shapes), not a ProtoSymbols file,
            or a format version newer than this library reads; naming ``path``.
    """
    from safetensors.torch import load as st_load
    header = _parse_header(blob, path)
    md = header.get("__metadata__")
    if not isinstance(md, dict) or md.get("format") != FORMAT:
        raise ValueError(f"{path}: not a torchmimesis ProtoSymbols file (metadata format = "
                         f"{None if not isinstance(md, dict) else md.get('format')!r})")
    try:
        version = int(md["format_version"])
    except (KeyError, ValueError):
        raise ValueError(f"{path}: corrupt metadata (format_version)") from None
    if version > FORMAT_VERSION:
        raise ValueError(f"{path}: format version {version} is newer than this torchmimesis "
                         f"reads ({FORMAT_VERSION}); upgrade torchmimesis")
    digest = md.get("data_sha256")
    if digest is not None and hashlib.sha256(data_section(blob)).hexdigest() != digest:
        raise ValueError(f"{path}: corrupt file (tensor data checksum mismatch)")
    try:
        tensors = st_load(blob)
        info = {"names": json.loads(md["names"]), "meta": json.loads(md.get("meta", "{}")),
                "space": md["space"]}
        shapes = json.loads(md["shapes"])
        items = list(shapes.items())
    except Exception as e:  # safetensors raises its own error types
        raise ValueError(f"{path}: corrupt file ({type(e).__name__}: {e})") from None
    for k, shp in items:
        if k not in tensors or list(tensors[k].shape) != shp:
            raise ValueError(f"{path}: corrupt file (tensor {k!r} missing or of wrong shape)")
    if not all(k in tensors for k in ("startprob", "transmat", "weights", "means", "covars")):
        raise ValueError(f"{path}: corrupt file (a model tensor is missing)")
    return tensors, info


def _parse_header(blob: bytes, path) -> dict:
    if len(blob) < 8:
        raise ValueError(f"{path}: truncated or corrupt file ({len(blob)} bytes)")
    (n,) = struct.unpack("<Q", blob[:8])
    if n > len(blob) - 8 or n > 100_000_000:
        raise ValueError(f"{path}: truncated or corrupt file (header of {n} bytes, file of "
                         f"{len(blob)})")
    try:
        header = json.loads(blob[8:8 + n].decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise ValueError(f"{path}: corrupt file (unreadable header)") from None
    if not isinstance(header, dict):
        raise ValueError(f"{path}: corrupt file (header is not an object)")
    end = 0
    for k, v in header.items():
        if k == "__metadata__":
            continue
        try:
            end = max(end, int(v["data_offsets"][1]))
        except (TypeError, KeyError, ValueError, IndexError):
            raise ValueError(f"{path}: corrupt file (bad entry {k!r})") from None
    if 8 + n + end != len(blob):
        raise ValueError(f"{path}: truncated or corrupt file (expected {8 + n + end} bytes, "
                         f"found {len(blob)})")
    return header


def data_section(blob: bytes) -> bytes:
    """The tensor bytes of a safetensors file ``blob`` (after the 8-byte length and the header).

    Raises:
        TypeError: ``blob`` is not bytes.  ValueError: too short for its own header length.
    """
    if not isinstance(blob, (bytes, bytearray, memoryview)):
        raise TypeError(f"blob must be the bytes of a file, got {type(blob).__name__}")
    if len(blob) < 8:
        raise ValueError(f"blob must hold at least the 8-byte header length, got {len(blob)} bytes")
    (n,) = struct.unpack("<Q", blob[:8])
    if 8 + n > len(blob):
        raise ValueError(f"blob is shorter ({len(blob)} bytes) than its header length says ({8 + n})")
    return bytes(blob[8 + n:])


def model_tensors(symbols) -> dict[str, Tensor]:
    """The tensors of ``symbols`` that a file holds (the optional ones they carry), detached,
    contiguous, on the CPU.

    Raises:
        TypeError: ``symbols`` is not a :class:`~torchmimesis.symbols.ProtoSymbols`.
    """
    names = ("startprob", "transmat", "weights", "means", "covars")
    if not all(isinstance(getattr(symbols, n, None), Tensor) for n in names):
        raise TypeError(f"symbols must be a ProtoSymbols, got {type(symbols).__name__}")
    t = {n: getattr(symbols, n) for n in names}
    for n in OPTIONAL:
        if getattr(symbols, n) is not None:
            t[n] = getattr(symbols, n)
    return {k: v.detach().to("cpu").contiguous() for k, v in t.items()}


def save(symbols, path) -> Path:
    """Write ``symbols`` to one safetensors file atomically (nothing is left behind on failure).

    The bytes depend only on the model: metadata keys and tensors are written in sorted
    order, so saving the same symbols twice (or after a load round trip) gives identical
    files.

    Returns:
        The destination as a :class:`~pathlib.Path`.
    """
    check_path(path)
    tensors = model_tensors(symbols)
    md = {"format": FORMAT, "format_version": str(FORMAT_VERSION),
          "names": json.dumps(symbols.names), "space": symbols.space,
          "shapes": json.dumps({k: list(v.shape) for k, v in tensors.items()}, sort_keys=True),
          "dtype": str(symbols.means.dtype).replace("torch.", ""),
          "meta": json.dumps(symbols.meta, sort_keys=True)}
    return atomic_write(path, encode(tensors, md))


def load(cls, path, device=None, dtype=None):
    """Read a file written by :func:`save` (never executes code) into a ``cls``
    (:class:`~torchmimesis.symbols.ProtoSymbols`), whose constructor validates the parameters.

    Args:
        path: the ``.safetensors`` file.
        device: where to put the tensors (default: CPU).
        dtype: ``torch.float32`` or ``torch.float64`` (default: the file's).

    Raises:
        TypeError: ``dtype`` is not float32 or float64, ``path`` not a path.
        ValueError: truncated or corrupt file, not a ProtoSymbols file, a format version
            newer than this library reads, parameters that are not a valid model, or an
            unknown device; each message about the file starts with its path.
        OSError: the file cannot be read.
    """
    if dtype is not None:
        check_float_dtype(dtype)
    if device is not None:
        device = check_device(device)
    path = Path(check_path(path))
    tensors, info = decode(path.read_bytes(), path)
    f = {}
    if device is not None:
        f["device"] = device
    if dtype is not None:
        f["dtype"] = dtype
    try:
        tensors = {k: v.to(**f) if f else v for k, v in tensors.items()}
    except (RuntimeError, AssertionError) as e:   # a device this build or machine lacks
        raise ValueError(f"{path}: cannot put the parameters on device {device} ({e})") from None
    try:
        return cls(tensors["startprob"], tensors["transmat"], tensors["weights"],
                   tensors["means"], tensors["covars"], info["names"], space=info["space"],
                   **{n: tensors.get(n) for n in OPTIONAL}, meta=info["meta"])
    except (ValueError, TypeError) as e:
        raise ValueError(f"{path}: the file's parameters are not a valid model ({e})") from None
