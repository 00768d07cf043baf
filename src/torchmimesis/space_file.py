"""The :class:`~torchmimesis.space.SymbolSpace` file: one safetensors file holding the map (the
symbols stay in their own file) in the canonical byte layout of :mod:`torchmimesis.symbol_file`
(sorted tensors and metadata, a SHA-256 of the tensor bytes), so the same space always gives the
same bytes, written atomically. Its ``__metadata__`` holds ``format = "torchmimesis.SymbolSpace"``,
``format_version``, the JSON names and options, and the fingerprint of the symbols it was built
from (:func:`~torchmimesis.space.symbols_fingerprint`); reading refuses other symbols.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

from torch import Tensor

from . import symbol_file
from .checks import check_float_tensor
from .files import atomic_write

__all__ = ["FORMAT", "FORMAT_VERSION", "TENSORS", "write", "read"]

FORMAT = "torchmimesis.SymbolSpace"
FORMAT_VERSION = 1

#: The tensors of a space file (``standard_errors`` too, where the space has them).
TENSORS = ("distances", "coordinates", "eigenvalues", "b")


def write(path, tensors: dict, names: list, options: dict, fingerprint: str) -> Path:
    """Write the map ``tensors`` (``distances [K, K]``, ``coordinates [K, dim]``, ``eigenvalues
    [K]``, ``b [K]``, optionally ``standard_errors [K, K]``; None values are left out) of the
    symbols ``names`` with the space's ``options`` and the symbols' ``fingerprint``. Returns the
    path written.

    Raises:
        TypeError: a tensor that is not a float tensor, a fingerprint that is not a string.
        ValueError: one of ``TENSORS`` missing.
    """
    for k in TENSORS:
        if tensors.get(k) is None:
            raise ValueError(f"tensors: no {k!r} (a space file holds {list(TENSORS)})")
    for k, v in tensors.items():
        if v is not None:
            check_float_tensor(v, f"tensors[{k!r}]")
    if not isinstance(fingerprint, str):
        raise TypeError(f"fingerprint must be a string, got {type(fingerprint).__name__}")
    t = {k: v.detach().to("cpu").contiguous() for k, v in tensors.items() if v is not None}
    md = {"format": FORMAT, "format_version": str(FORMAT_VERSION), "names": json.dumps(list(names)),
          "options": json.dumps(options), "fingerprint": fingerprint}
    return atomic_write(path, symbol_file.encode(t, md))


def read(path, fingerprint: str, names: list, dtype, device) -> tuple[dict[str, Tensor], dict]:
    """The tensors (on ``device`` in ``dtype``) and the options of a file written by :func:`write`
    for the symbols ``names`` of ``fingerprint``.

    Raises:
        FileNotFoundError: no such file. ValueError: not a readable safetensors file, a corrupt
            one (checksum, missing tensors or options), not a SymbolSpace file, a newer format
            version, or built from other symbols (the fingerprints differ), each message
            starting with the path.
    """
    from safetensors.torch import load as st_load

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"space file {str(path)!r} not found")
    blob = path.read_bytes()
    try:
        tensors = st_load(blob)
        md = json.loads(blob[8:8 + int.from_bytes(blob[:8], "little")]).get("__metadata__") or {}
    except Exception as e:  # safetensors raises its own error types
        raise ValueError(f"{path}: not a readable safetensors file ({type(e).__name__}: {e})") from None
    digest = md.get("data_sha256")
    if digest is not None and hashlib.sha256(symbol_file.data_section(blob)).hexdigest() != digest:
        raise ValueError(f"{path}: corrupt file (tensor data checksum mismatch)")
    if md.get("format") != FORMAT:
        raise ValueError(f"{path}: not a torchmimesis SymbolSpace file (metadata format = {md.get('format')!r})")
    if int(md.get("format_version", "0")) > FORMAT_VERSION:
        raise ValueError(f"{path}: format version {md['format_version']} is newer than this torchmimesis reads")
    if md.get("fingerprint") != fingerprint:
        raise ValueError(f"symbols: the space {path} was built from other symbols (names "
                         f"{json.loads(md.get('names', '[]'))}, fingerprint {md.get('fingerprint')}; these: "
                         f"{list(names)}, {fingerprint})")
    try:
        t = {k: v.to(dtype=dtype, device=device) for k, v in tensors.items()}
        for k in TENSORS:
            if k not in t:
                raise KeyError(k)
        return t, json.loads(md["options"])
    except (KeyError, ValueError) as e:
        raise ValueError(f"{path}: corrupt file ({e})") from None
