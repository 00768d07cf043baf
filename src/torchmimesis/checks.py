"""Argument checks shared by every public entry point.

Each check raises at once with a message that names the argument and says what was expected,
so a bad input never travels into the math and comes back as a silent wrong result or an
internal error from deep inside torch. The classes of bad input they catch, for every
argument that goes through them:

- not a tensor, or a tensor of the wrong kind: complex (torch would drop the imaginary part),
  integer or bool where real numbers are expected, float16/bfloat16 where the math needs
  float32 or float64;
- the wrong number of dimensions or the wrong size along one;
- NaN or +-inf where every value must be finite;
- sequence lengths that are not integers (floats would be truncated), out of ``[1, T]``, or
  not one per sequence;
- scalar options that are bools, NaN, inf, negative or out of range, or not one of the
  allowed names.

They are plain functions with no state; ``TypeError`` is raised for the wrong kind of value,
``ValueError`` for a value of the right kind that is out of range.
"""
from __future__ import annotations

import math
import numbers
import os
from typing import Iterable, Optional, Sequence, Union

import torch
from torch import Tensor

__all__ = ["check_tensor", "check_float_tensor", "check_bool_tensor", "check_finite", "check_lengths",
           "check_number", "check_int", "check_choice", "check_float_dtype", "check_path", "check_device",
           "FLOAT_DTYPES"]

#: The floating-point dtypes the library computes in.
FLOAT_DTYPES = (torch.float32, torch.float64)

LengthsLike = Union[Tensor, Sequence[int], None]


def _shape_text(shape: Optional[str], ndim: Optional[int]) -> str:
    if shape:
        return f" {shape}"
    return f" with {ndim} dimensions" if ndim is not None else ""


def check_tensor(x, name: str, *, ndim: Optional[int] = None, shape: Optional[str] = None) -> Tensor:
    """``x`` is a tensor (any dtype but complex) with ``ndim`` dimensions.

    Args:
        x: the value to check.
        name: the argument's name, used in the message.
        ndim: the required number of dimensions, or ``None`` for any.
        shape: the expected shape as text for the message, e.g. ``"[B, T, D]"``.

    Returns:
        ``x`` unchanged.

    Raises:
        TypeError: ``x`` is not a tensor, or is complex.
        ValueError: ``x`` has another number of dimensions.
    """
    want = _shape_text(shape, ndim)
    if not isinstance(x, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor{want}, got {type(x).__name__}")
    if x.is_complex():
        raise TypeError(f"{name} must be real, got complex dtype {x.dtype}")
    if ndim is not None and x.dim() != ndim:
        raise ValueError(f"{name} must have shape{want or ''} ({ndim} dimensions), got {list(x.shape)}")
    return x


def check_float_tensor(x, name: str, *, ndim: Optional[int] = None, shape: Optional[str] = None,
                       finite: bool = False, dtypes: Iterable[torch.dtype] = FLOAT_DTYPES) -> Tensor:
    """``x`` is a real floating-point tensor of one of ``dtypes`` with ``ndim`` dimensions.

    Args:
        x, name, ndim, shape: as for :func:`check_tensor`.
        finite: also require every value to be finite (no NaN, no +-inf).
        dtypes: the accepted dtypes (default float32 and float64).

    Returns:
        ``x`` unchanged.

    Raises:
        TypeError: not a tensor, complex, integer, bool, or a floating dtype not in ``dtypes``.
        ValueError: wrong number of dimensions, or a non-finite value when ``finite``.
    """
    check_tensor(x, name, ndim=ndim, shape=shape)
    dtypes = tuple(dtypes)
    if x.dtype not in dtypes:
        names = " or ".join(str(d).replace("torch.", "") for d in dtypes)
        raise TypeError(f"{name} must be a {names} tensor, got dtype {x.dtype}")
    if finite:
        check_finite(x, name)
    return x


def check_bool_tensor(x, name: str, *, shape: Optional[Sequence[int]] = None, like: str = "") -> Tensor:
    """``x`` is a bool tensor, of exactly ``shape`` when given (``like`` names what it matches).

    Raises:
        TypeError: not a tensor, or not bool.
        ValueError: another shape.
    """
    if not isinstance(x, Tensor):
        raise TypeError(f"{name} must be a bool torch.Tensor, got {type(x).__name__}")
    if x.dtype != torch.bool:
        raise TypeError(f"{name} must be a bool tensor (True = observed), got dtype {x.dtype}")
    if shape is not None and tuple(x.shape) != tuple(shape):
        of = f" (the shape of {like})" if like else ""
        raise ValueError(f"{name} must have shape {list(shape)}{of}, got {list(x.shape)}")
    return x


def check_finite(x: Tensor, name: str, where: Optional[Tensor] = None) -> Tensor:
    """Every value of ``x`` (only where the bool tensor ``where`` is True, if given) is finite.

    Raises:
        ValueError: naming ``name``, how many values are NaN or infinite, and the first index.
    """
    bad = ~torch.isfinite(x)
    if where is not None:
        bad = bad & where
    n = int(bad.sum())
    if n:
        first = [int(i) for i in torch.nonzero(bad)[0].tolist()]
        nan = int(torch.isnan(x)[bad].sum())
        raise ValueError(f"{name} must be finite, got {n} non-finite value(s) ({nan} NaN) "
                         f"first at index {first}")
    return x


def check_lengths(lengths: LengthsLike, B: int, T: int, device=None) -> Tensor:
    """Validate ``lengths`` and return it as a LongTensor ``[B]`` on ``device``.

    Args:
        lengths: ``[B]`` integers in ``[1, T]`` (a tensor, or a list or tuple of ints), or
            ``None`` (every sequence has all ``T`` frames).
        B: batch size.
        T: padded number of frames.
        device: target device (default: the device of ``lengths``, else CPU).

    Raises:
        TypeError: floating-point, complex or bool lengths (they would be truncated), or
            something that is not a sequence of integers.
        ValueError: not one length per sequence, a length below 1 or above ``T``.
    """
    if lengths is None:
        return torch.full((B,), T, dtype=torch.long, device=device)
    if not isinstance(lengths, Tensor):
        if isinstance(lengths, (str, bytes)) or not isinstance(lengths, Sequence):
            raise TypeError(f"lengths must be a 1-D integer tensor or a list of ints, got "
                            f"{type(lengths).__name__}")
        items = list(lengths)
        for v in items:
            if isinstance(v, bool) or not isinstance(v, numbers.Integral):
                raise TypeError(f"lengths must hold integers, got {v!r} ({type(v).__name__})")
        lengths = torch.tensor(items, dtype=torch.long)
    if lengths.is_floating_point() or lengths.is_complex() or lengths.dtype == torch.bool:
        raise TypeError(f"lengths must hold integers, got dtype {lengths.dtype}")
    if lengths.dim() != 1 or lengths.shape[0] != B:
        raise ValueError(f"lengths must have shape [{B}] (one per sequence), got {list(lengths.shape)}")
    lengths = lengths.to(device=device if device is not None else lengths.device, dtype=torch.long)
    if B > 0:
        lo, hi = int(lengths.min()), int(lengths.max())
        if lo < 1:
            raise ValueError(f"lengths must be >= 1, got a length of {lo}")
        if hi > T:
            raise ValueError(f"lengths must be <= T = {T} (the padded number of frames), got {hi}")
    return lengths


def check_number(value, name: str, *, low: Optional[float] = None, high: Optional[float] = None,
                 low_open: bool = False, high_open: bool = False, finite: bool = True) -> float:
    """``value`` is a real number (not a bool) in the interval given by ``low`` and ``high``.

    Args:
        value: the option's value; a Python or NumPy number, or a one-element real tensor.
        name: the option's name, used in the message.
        low, high: the bounds (``None``: unbounded on that side).
        low_open, high_open: exclude the bound itself.
        finite: reject NaN and +-inf (NaN is rejected by any bound as well).

    Returns:
        ``value`` as a float.

    Raises:
        TypeError: not a real number (a bool, a string, a complex, a tensor of several values).
        ValueError: NaN, infinite, or out of range.
    """
    if isinstance(value, Tensor):
        if value.numel() != 1 or value.is_complex() or value.dtype == torch.bool:
            raise TypeError(f"{name} must be a real number, got a tensor of shape {list(value.shape)} "
                            f"and dtype {value.dtype}")
        value = value.item()
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a real number, got {value!r} ({type(value).__name__})")
    v = float(value)
    if math.isnan(v) or (finite and math.isinf(v)):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    if low is not None and (v < low or (low_open and v == low)):
        raise ValueError(f"{name} must be {'>' if low_open else '>='} {low}, got {value!r}")
    if high is not None and (v > high or (high_open and v == high)):
        raise ValueError(f"{name} must be {'<' if high_open else '<='} {high}, got {value!r}")
    return v


def check_int(value, name: str, *, low: Optional[int] = None, high: Optional[int] = None) -> int:
    """``value`` is an integer (not a bool, not a float such as ``3.0``) in ``[low, high]``.

    Returns:
        ``value`` as an int.

    Raises:
        TypeError: not an integer.
        ValueError: out of range.
    """
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name} must be an integer, got {value!r} ({type(value).__name__})")
    v = int(value)
    if low is not None and v < low:
        raise ValueError(f"{name} must be >= {low}, got {v}")
    if high is not None and v > high:
        raise ValueError(f"{name} must be <= {high}, got {v}")
    return v


def check_choice(value, name: str, choices: Iterable) -> object:
    """``value`` is one of ``choices``.

    Raises:
        ValueError: naming the allowed values.
    """
    choices = tuple(choices)
    try:
        ok = value in choices
    except TypeError:  # unhashable or uncomparable value
        ok = False
    if not ok:
        raise ValueError(f"{name} must be one of {', '.join(repr(c) for c in choices)}, got {value!r}")
    return value


def check_float_dtype(dtype, name: str = "dtype") -> torch.dtype:
    """``dtype`` is ``torch.float32`` or ``torch.float64``.

    Raises:
        TypeError: another dtype (integer dtypes would truncate, float16 loses the precision the
            Cholesky factors need) or not a dtype at all.
    """
    if dtype not in FLOAT_DTYPES:
        raise TypeError(f"{name} must be torch.float32 or torch.float64, got {dtype!r}")
    return dtype


def check_path(path, name: str = "path"):
    """``path`` is a ``str`` or ``os.PathLike`` (TypeError naming ``name`` otherwise)."""
    if not isinstance(path, (str, os.PathLike)):
        raise TypeError(f"{name} must be a file path (str or os.PathLike), got {path!r} "
                        f"({type(path).__name__})")
    return path


def check_device(device, name: str = "device") -> torch.device:
    """``device`` names a torch device (``"cpu"``, ``"cuda:0"``, a ``torch.device``).

    Raises:
        ValueError: an unknown device string.  TypeError: something else.
    """
    if isinstance(device, torch.device):
        return device
    if not isinstance(device, (str, int)) or isinstance(device, bool):
        raise TypeError(f"{name} must be a torch.device or a device string such as 'cpu', got "
                        f"{device!r} ({type(device).__name__})")
    try:
        return torch.device(device)
    except (RuntimeError, ValueError) as e:
        raise ValueError(f"{name} must name a torch device such as 'cpu' or 'cuda:0', got "
                         f"{device!r} ({e})") from None
