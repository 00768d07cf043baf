"""What every subcommand shares: the parser class, the --seed / --device / --json / --debug options,
validators for numeric options, the device check, JSON output, and the one place where an error
becomes the one-line message and exit status the command line promises.

Exit statuses:

- 0: success;
- 1: the run completed but something it was asked to produce failed (:data:`EXIT_TARGET_FAILED`,
  returned by a command);
- 2: an error in what the command was given (an option, a file, the device), or in its
  surroundings (permissions, a full disk, out of memory);
- 3: an internal error (a bug: the message says so; ``--debug`` shows the traceback);
- 130: interrupted (Ctrl-C); no partial file is left;
- 141: stdout was closed before the output was written (``torchmimesis ... | head``); no message.

Every error is one line on stderr: ``torchmimesis COMMAND: error: WHAT`` where WHAT names the file
or option and what was expected. ``--debug`` prints the traceback before that line.
"""
from __future__ import annotations

import argparse
import math
import sys

EXIT_OK = 0
EXIT_TARGET_FAILED = 1
EXIT_USAGE = 2
EXIT_INTERNAL = 3
EXIT_INTERRUPTED = 130
EXIT_BROKEN_PIPE = 141

#: The longest error message printed (characters); longer ones are cut with "...".
MAX_MESSAGE = 1000

#: Device types a command accepts for --device.
DEVICE_TYPES = ("cpu", "cuda", "mps", "xpu")


def one_line(text) -> str:
    """``text`` with every run of whitespace (newlines included) made one space, cut to
    :data:`MAX_MESSAGE` characters."""
    s = " ".join(str(text).split())
    return s if len(s) <= MAX_MESSAGE else s[:MAX_MESSAGE - 3] + "..."


class Parser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose errors are one line: ``PROG: error: MESSAGE (see 'PROG --help')``,
    exit status 2 (argparse prints the usage as well, over several lines)."""

    def error(self, message):
        self.exit(EXIT_USAGE, f"{self.prog}: error: {one_line(message)} (see '{self.prog} --help')\n")


# ------------------------------------------------------------------------- option validators

def _range_text(low, high, low_open=False, high_open=False) -> str:
    if low is not None and high is not None:
        return f" in {'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
    if low is not None:
        return f" {'>' if low_open else '>='} {low:g}"
    if high is not None:
        return f" {'<' if high_open else '<='} {high:g}"
    return ""


def integer(low: int | None = None, high: int | None = None):
    """An argparse ``type=``: an integer in ``[low, high]``; otherwise argparse's one-line error
    ``argument --OPTION: expected an integer >= 1, got '-1'``."""
    want = f"an integer{_range_text(low, high)}"

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {want}, got {text!r}") from None
        if (low is not None and v < low) or (high is not None and v > high):
            raise argparse.ArgumentTypeError(f"expected {want}, got {text!r}")
        return v

    parse.__name__ = "integer"
    return parse


def number(low: float | None = None, high: float | None = None, low_open: bool = False,
           high_open: bool = False):
    """An argparse ``type=``: a finite number in the given interval (NaN and inf rejected)."""
    want = f"a finite number{_range_text(low, high, low_open, high_open)}"

    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {want}, got {text!r}") from None
        bad = not math.isfinite(v)
        bad = bad or (low is not None and (v < low or (low_open and v == low)))
        bad = bad or (high is not None and (v > high or (high_open and v == high)))
        if bad:
            raise argparse.ArgumentTypeError(f"expected {want}, got {text!r}")
        return v

    parse.__name__ = "number"
    return parse


def file_suffix(*suffixes: str):
    """An argparse ``type=``: a file name ending in one of ``suffixes`` (e.g. ``".npz"``)."""
    want = " or ".join(suffixes)

    def parse(text: str) -> str:
        if not text or not any(text.endswith(s) for s in suffixes):
            raise argparse.ArgumentTypeError(f"expected a file name ending in {want}, got {text!r}")
        return text

    parse.__name__ = "file_suffix"
    return parse


#: Seeds are integers in [0, 2**63 - 1] (what torch's generators take without wrapping).
seed_type = integer(0, 2 ** 63 - 1)


# --------------------------------------------------------------------------- the parsers

def add_common(p: argparse.ArgumentParser) -> None:
    """Add ``--seed``, ``--device``, ``--json`` and ``--debug`` to a subcommand's parser."""
    p.add_argument("--seed", type=seed_type, default=0, help="random seed, an integer >= 0 (default 0)")
    p.add_argument("--device", default="cpu",
                   help="torch device: cpu, cuda, cuda:N or mps, checked before anything runs (default cpu)")
    p.add_argument("--json", action="store_true",
                   help="print one JSON object (machine-readable) instead of text; no progress bars")
    add_debug(p, default=argparse.SUPPRESS)


def add_debug(p: argparse.ArgumentParser, default=False) -> None:
    """``--debug``: on an error, print the traceback before the one-line message."""
    p.add_argument("--debug", action="store_true", default=default,
                   help="on an error, print the Python traceback before the one-line message")


def add_subcommand(sub, name: str, help: str, description: str) -> argparse.ArgumentParser:
    """A subcommand parser with its one-line ``help`` (top-level list) and ``description``."""
    p = sub.add_parser(name, help=help, description=description)
    add_common(p)
    return p


# ------------------------------------------------------------------------------ the device

def check_device(spec: str):
    """The :class:`torch.device` named by ``--device``, checked before a command runs.

    Raises:
        ValueError: not a device string, a device type other than :data:`DEVICE_TYPES`, or a
            device this machine does not have (CUDA not available, ``cuda:N`` beyond the
            visible GPUs, MPS not available). The message starts with ``--device``.
    """
    import torch

    try:
        device = torch.device(spec)
    except (RuntimeError, TypeError, ValueError):
        raise ValueError(f"--device: {spec!r} is not a torch device; expected cpu, cuda, cuda:N or mps") from None
    if device.type not in DEVICE_TYPES:
        raise ValueError(f"--device: device type {device.type!r} is not supported here; expected cpu, cuda, "
                         f"cuda:N or mps")
    if device.type == "cuda":
        if not torch.cuda.is_available():
            why = ("this torch is built without CUDA" if torch.version.cuda is None
                   else "no CUDA GPU is visible")
            raise ValueError(f"--device {spec}: CUDA is not available ({why}); use --device cpu")
        n = torch.cuda.device_count()
        if device.index is not None and device.index >= n:
            raise ValueError(f"--device {spec}: only {n} CUDA device(s) visible (cuda:0 to cuda:{n - 1})")
    elif device.type == "mps":
        mps = getattr(torch.backends, "mps", None)
        if mps is None or not mps.is_available():
            raise ValueError(f"--device {spec}: MPS is not available on this machine; use --device cpu")
    elif device.type == "xpu":
        xpu = getattr(torch, "xpu", None)
        if xpu is None or not xpu.is_available():
            raise ValueError(f"--device {spec}: XPU is not available on this machine; use --device cpu")
    return device


def setup(args):
    """``(humanoid, camera, device)``: the bundled humanoid and camera on ``args.device``, with
    torch's global generator seeded by ``args.seed``."""
    import torch

    from ..camera import Camera
    from ..kinematics import Humanoid

    torch.manual_seed(args.seed)
    device = check_device(args.device)
    return Humanoid.default(device=device), Camera.default(device=device), device


# ---------------------------------------------------------------------------- JSON output

def json_safe(obj):
    """``obj`` with every NaN or infinite float made ``None`` (JSON ``null``: a value that is
    undefined, such as the mean error of no sequence), tuples made lists; other values unchanged."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    return obj


def dumps_json(obj) -> str:
    """Strict JSON text of ``obj`` (:func:`json_safe`, then ``allow_nan=False``: never a bare
    ``NaN`` or ``Infinity``, which JSON does not have)."""
    import json

    return json.dumps(json_safe(obj), allow_nan=False)


def print_json(obj) -> None:
    """Print :func:`dumps_json` of ``obj`` on stdout."""
    print(dumps_json(obj))


# ------------------------------------------------------------------------------ the errors

def _os_message(exc: OSError) -> str:
    name = exc.filename
    what = exc.strerror or type(exc).__name__
    what = what[:1].lower() + what[1:]
    if name is None:  # a message of the library's own, or an error of no particular file
        return what if exc.errno is not None and exc.strerror else str(exc)
    where = f"{name} -> {exc.filename2}" if exc.filename2 is not None else f"{name}"
    hint = ""
    if isinstance(exc, PermissionError):
        hint = " (check the permissions of the file and of its folder)"
    return f"{where}: {what}{hint}"


def error_message(exc: BaseException) -> tuple[str, int]:
    """``(message, exit status)`` for an exception that ends a command.

    The library's own errors (``ValueError``, ``TypeError``: a bad argument or a malformed file,
    their message names it) and the operating system's (``OSError``: a missing, unreadable or
    unwritable file, the file named) are errors in what the command was given: status 2.
    Running out of memory is status 2 as well. Anything else is an internal error (status 3),
    reported as such with the advice to rerun with ``--debug``.
    """
    if isinstance(exc, KeyboardInterrupt):
        return "interrupted", EXIT_INTERRUPTED
    if isinstance(exc, MemoryError) or type(exc).__name__ == "OutOfMemoryError":
        return f"out of memory ({one_line(exc) or type(exc).__name__})", EXIT_USAGE
    if isinstance(exc, OSError):
        return one_line(_os_message(exc)), EXIT_USAGE
    if isinstance(exc, (ValueError, TypeError)):
        return one_line(exc) or type(exc).__name__, EXIT_USAGE
    text = one_line(exc)
    return (f"internal error: {type(exc).__name__}{': ' + text if text else ''} "
            f"(rerun with --debug for the traceback)", EXIT_INTERNAL)


def _close_progress_bars() -> None:
    """Close (and clear) the progress bars an error left open, so the message starts its own line."""
    tqdm = sys.modules.get("tqdm")
    if tqdm is None:
        return
    for bar in list(getattr(tqdm.tqdm, "_instances", ())):
        try:
            bar.leave = False
            bar.close()
        except Exception:  # a bar that cannot close must not hide the error itself
            pass


def report_error(prog: str, exc: BaseException, debug: bool = False) -> int:
    """Print the one-line message of ``exc`` (after its traceback when ``debug``) on stderr; the
    exit status. Progress bars still open are closed first."""
    _close_progress_bars()
    message, status = error_message(exc)
    if debug:
        import traceback

        traceback.print_exception(type(exc), exc, exc.__traceback__, file=sys.stderr)
    print(f"{prog}: error: {message}", file=sys.stderr)
    return status
