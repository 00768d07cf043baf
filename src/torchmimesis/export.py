"""Deployment: recognizers saved as ``torch.export`` programs (``.pt2``) or TorchScript files
(``.pt``) that plain PyTorch loads (Python or libtorch C++), with no torchmimesis installed.

:func:`save` writes the file and a JSON sidecar beside it (``OUT.pt2.json``): what the module
is (its class, inputs and outputs with their shapes and dtypes), the symbols' names, space and
fingerprint, the view and strategy, the marker order, the dtype, the library's and torch's
versions, and the SHA-256 of the model file. The ``.pt2`` program has a dynamic batch size and
sequence length; the TorchScript file is scripted (never traced), so it holds for any size too.
Before anything is written the module is exported, loaded back from the bytes and run on the
example, and its output compared with the eager module's; a mismatch raises and writes nothing.

:func:`load` reads a file written by :func:`save`, checks it against its sidecar and returns
the callable with the sidecar. Loading executes nothing from the file beyond what
``torch.export.load`` / ``torch.jit.load`` do (a ``.pt2`` holds a graph of aten operators and
its weights; a TorchScript file holds TorchScript code that ``torch.jit.load`` compiles); load
only files from a source you trust, as for any PyTorch model file.

The recognizers themselves are in :mod:`torchmimesis.recognizers`; their names are re-exported
here.
"""
from __future__ import annotations

import hashlib
import io
import json
from pathlib import Path
from typing import Optional, Tuple

import torch
from torch import Tensor

from .recognizers import (CameraRecognizer, JointRecognizer, StreamingCameraRecognizer, StreamingRecognizer,
                          StreamingViewRecognizer, ViewDecoder, ViewRecognizer, symbols_fingerprint)

__all__ = ["save", "load", "example_inputs", "FORMATS", "SIDECAR_FORMAT", "JointRecognizer", "ViewRecognizer",
           "CameraRecognizer", "StreamingRecognizer", "StreamingViewRecognizer", "StreamingCameraRecognizer",
           "ViewDecoder", "symbols_fingerprint"]

#: ``format`` -> file suffix.
FORMATS = {"export": ".pt2", "torchscript": ".pt"}
SIDECAR_FORMAT = "torchmimesis.recognizer"
SIDECAR_VERSION = 1

_STATE = [{"name": "alpha_hat", "shape": "[B, K, N]", "dtype": "{dtype}"},
          {"name": "log_norm", "shape": "[B, K]", "dtype": "float64"},
          {"name": "t", "shape": "[B]", "dtype": "int64"}]

# class name -> (inputs as (name, shape, dtype), outputs, dynamic axes of each input)
_SPECS = {
    "JointRecognizer": ([("x", "[B, T, D]", "{dtype}"), ("mask", "[B, T, D]", "bool"), ("lengths", "[B]", "int64")],
                        [("scores", "[B, K]", "{dtype}")]),
    "ViewRecognizer": ([("uv", "[B, T, K_m, 2]", "{dtype}"), ("visible", "[B, T, K_m]", "bool"),
                        ("lengths", "[B]", "int64")], [("scores", "[B, K]", "{dtype}")]),
    "CameraRecognizer": ([("uv", "[B, T, K_m, 2]", "{dtype}"), ("visible", "[B, T, K_m]", "bool"),
                          ("lengths", "[B]", "int64"), ("T_CD", "[B, 4, 4]", "{dtype}")],
                         [("scores", "[B, K]", "{dtype}")]),
    "ViewDecoder": ([("uv", "[B, T, K_m, 2]", "{dtype}"), ("visible", "[B, T, K_m]", "bool"),
                     ("lengths", "[B]", "int64")],
                    [("index", "[B]", "int64"), ("states", "[B, T]", "int64"), ("joints", "[B, T, J]", "{dtype}")]),
    "StreamingRecognizer": ([("x_t", "[B, D]", "{dtype}"), ("mask_t", "[B, D]", "bool"), ("state", "state", "")],
                            [("scores", "[B, K]", "{dtype}"), ("state", "state", "")]),
    "StreamingViewRecognizer": ([("uv_t", "[B, K_m, 2]", "{dtype}"), ("visible_t", "[B, K_m]", "bool"),
                                 ("state", "state", "")], [("scores", "[B, K]", "{dtype}"), ("state", "state", "")]),
    "StreamingCameraRecognizer": ([("uv_t", "[B, K_m, 2]", "{dtype}"), ("visible_t", "[B, K_m]", "bool"),
                                   ("T_CD", "[B, 4, 4]", "{dtype}"), ("state", "state", "")],
                                  [("scores", "[B, K]", "{dtype}"), ("state", "state", "")]),
}


def _kind(module) -> str:
    name = type(module).__name__
    if name not in _SPECS:
        raise TypeError(f"module must be one of the recognizers {sorted(_SPECS)}, got {name}")
    return name


def _dims(module) -> dict:
    g = module.gauss
    d = {"K": module.K, "N": module.N, "M": module.M, "D": g.D}
    if hasattr(module, "n_markers"):
        d["K_m"] = module.n_markers
    if hasattr(module, "joint_means"):
        d["J"] = int(module.joint_means.shape[-1])
    return d


def example_inputs(module, B: int = 2, T: int = 3, T_CD: Optional[Tensor] = None, seed: int = 0) -> tuple:
    """Inputs of the right shapes and dtypes for ``module`` (random but plausible values: frames
    near the Gaussians' means, pixels near the image centre, a few entries hidden).

    Args:
        module: a recognizer of :mod:`torchmimesis.recognizers`.
        B, T: batch size and frames (>= 2 each, so the exported graph stays general).
        T_CD: ``[4, 4]`` view for the camera recognizers (required there).
    """
    from .checks import check_int
    kind = _kind(module)
    check_int(B, "B", low=2)
    check_int(T, "T", low=2)
    check_int(seed, "seed", low=0)
    g = torch.Generator().manual_seed(seed)
    dt = module.log_w.dtype
    dev = module.log_w.device
    streaming = kind.startswith("Streaming")
    lead = (B,) if streaming else (B, T)
    if kind in ("JointRecognizer", "StreamingRecognizer"):
        mu = module.gauss.mu[0, 0].to(dt)
        x = (mu + 0.1 * torch.randn(*lead, mu.shape[0], generator=g, dtype=dt)).to(dev)
        mask = torch.rand(*lead, mu.shape[0], generator=g) > 0.2
        frames: tuple = (x, mask.to(dev))
    else:
        n = module.n_markers
        c = module.center.to(dt)
        uv = (c + 20.0 * torch.randn(*lead, n, 2, generator=g, dtype=dt)).to(dev)
        vis = (torch.rand(*lead, n, generator=g) > 0.2).to(dev)
        frames = (uv, vis)
    if streaming:
        extra = ()
        if kind == "StreamingCameraRecognizer":
            extra = (_views(T_CD, B, dt, dev),)
        return frames + extra + (module.init_state(B),)
    lengths = torch.full((B,), T, dtype=torch.long, device=dev)
    lengths[-1] = max(1, T - 1)
    if kind == "CameraRecognizer":
        return frames + (lengths, _views(T_CD, B, dt, dev))
    return frames + (lengths,)


def _views(T_CD, B: int, dt, dev) -> Tensor:
    if not isinstance(T_CD, Tensor) or tuple(T_CD.shape[-2:]) != (4, 4):
        raise ValueError("T_CD must be a [4, 4] (or [B, 4, 4]) view for a camera recognizer's example")
    T = T_CD.to(dtype=dt, device=dev)
    return T.expand(B, 4, 4).contiguous() if T.dim() == 2 else T


def _dynamic_shapes(kind: str):
    from torch.export import Dim
    B, T = Dim("B", min=1), Dim("T", min=1)
    state = ({0: B}, {0: B}, {0: B})
    return {"JointRecognizer": ({0: B, 1: T}, {0: B, 1: T}, {0: B}),
            "ViewRecognizer": ({0: B, 1: T}, {0: B, 1: T}, {0: B}),
            "ViewDecoder": ({0: B, 1: T}, {0: B, 1: T}, {0: B}),
            "CameraRecognizer": ({0: B, 1: T}, {0: B, 1: T}, {0: B}, {0: B}),
            "StreamingRecognizer": ({0: B}, {0: B}, state),
            "StreamingViewRecognizer": ({0: B}, {0: B}, state),
            "StreamingCameraRecognizer": ({0: B}, {0: B}, {0: B}, state)}[kind]


def _check_example(module, kind: str, example) -> None:
    if not isinstance(example, tuple):
        raise TypeError(f"example must be a tuple of the module's inputs, got {type(example).__name__}")
    n_in = len(_SPECS[kind][0])
    if len(example) != n_in:
        names = [n for n, _, _ in _SPECS[kind][0]]
        raise ValueError(f"example must hold the {n_in} inputs {names} of {kind}, got {len(example)}")
    first = example[0]
    if not isinstance(first, Tensor):
        raise TypeError(f"example[0] must be a tensor, got {type(first).__name__}")
    B = first.shape[0]
    if B < 2 or (not kind.startswith("Streaming") and (first.dim() < 2 or first.shape[1] < 2)):
        raise ValueError(f"example must have a batch of at least 2 sequences of at least 2 frames (a size of "
                         f"1 would be fixed into the exported graph), got shape {list(first.shape)}")
    if kind in ("CameraRecognizer", "StreamingCameraRecognizer"):
        T_CD = example[3] if kind == "CameraRecognizer" else example[2]
        module.check_views(T_CD)
        mu = module.view_gaussians(T_CD)[0]
        if not bool(torch.isfinite(mu).all()):
            raise ValueError("example T_CD: a view puts markers of the symbols outside the camera's domain")


def _outputs_close(a, b, rtol: float) -> bool:
    if isinstance(a, Tensor):
        if a.dtype in (torch.long, torch.bool, torch.int32):
            return bool(torch.equal(a, b))
        return bool(torch.isclose(a, b, rtol=rtol, atol=rtol, equal_nan=True).all())
    return all(_outputs_close(x, y, rtol) for x, y in zip(a, b))


def _sidecar(module, kind: str, fmt: str, blob: bytes, path: Path) -> dict:
    import torchmimesis
    dt = str(module.log_w.dtype).replace("torch.", "")
    ins, outs = _SPECS[kind]
    info = {
        "format": SIDECAR_FORMAT, "format_version": SIDECAR_VERSION,
        "file": path.name, "file_format": fmt, "sha256": hashlib.sha256(blob).hexdigest(),
        "recognizer": kind, "dtype": dt,
        "inputs": [{"name": n, "shape": s, "dtype": d.format(dtype=dt)} for n, s, d in ins],
        "outputs": [{"name": n, "shape": s, "dtype": d.format(dtype=dt)} for n, s, d in outs],
        "dims": _dims(module), "names": list(module.names), "space": module.space,
        "symbols_fingerprint": module.fingerprint,
        "torchmimesis_version": torchmimesis.__version__, "torch_version": torch.__version__,
        "dynamic": ["B", "T"] if not kind.startswith("Streaming") else ["B"],
    }
    if kind.startswith("Streaming"):
        info["state"] = [dict(s, dtype=s["dtype"].format(dtype=dt)) for s in _STATE]
        info["state_init"] = "zeros (t = 0 marks a stream that has not started)"
    if hasattr(module, "strategy"):
        info["strategy"] = module.strategy
        info["marker_names"] = list(module.marker_names)
        info["camera"] = {"focal": float(module.focal), "pixel_size": module.pixel_size.tolist(),
                          "center": module.center.tolist(), "kappa": float(module.kappa)}
    options = getattr(module, "options", None)
    if isinstance(options, dict):
        info["options"] = dict(options)
    if hasattr(module, "T_CD") and isinstance(getattr(module, "T_CD"), Tensor):
        from .rigid import matrix_to_pose
        info["view"] = {"T_CD": module.T_CD.tolist(),
                        "pose": [float(v) for v in matrix_to_pose(module.T_CD.to(torch.float64).cpu())]}
    return info


def unused_buffers(module, ep) -> list:
    """The buffers of ``module`` that its exported program ``ep`` never reads (no placeholder of
    the tensor, under any of its names where a submodule is shared, has a user)."""
    used_names = {n.name for n in ep.graph.nodes if n.op == "placeholder" and len(n.users) > 0}
    by_name = dict(module.named_buffers(remove_duplicate=False))
    used = {id(by_name[b]) for p, b in ep.graph_signature.inputs_to_buffers.items() if p in used_names and b in by_name}
    return sorted(n for n, t in by_name.items() if id(t) not in used)


def _without(module, names: list):
    """A copy of ``module`` whose buffers ``names`` are empty tensors of their dtype."""
    import copy
    out = copy.deepcopy(module)
    for name in names:
        owner, _, leaf = name.rpartition(".")
        sub = out.get_submodule(owner) if owner else out
        old = getattr(sub, leaf)
        sub.register_buffer(leaf, torch.zeros(0, dtype=old.dtype, device=old.device))
    return out


def _empty_unused_buffers(ep) -> list:
    """Replace, in place, each buffer of the exported program ``ep`` that its graph never reads
    (a buffer placeholder with no user) by an empty tensor of its dtype and device, in the
    program's weights and in its placeholder's metadata: the program then equals the export of
    the module with those buffers emptied (what :func:`_without` makes), without exporting it
    again. A tensor that a read placeholder also holds is kept. Returns the emptied buffers'
    names."""
    from torch.export.graph_signature import InputKind
    from torch.fx.passes.shape_prop import _extract_tensor_metadata
    if not isinstance(ep, torch.export.ExportedProgram):
        raise TypeError(f"ep must be a torch.export.ExportedProgram, got {type(ep).__name__}")
    nodes = {n.name: n for n in ep.graph.nodes if n.op == "placeholder"}
    specs = [s for s in ep.graph_signature.input_specs if s.kind == InputKind.BUFFER]

    def store(target):
        return ep.state_dict if target in ep.state_dict else ep.constants

    used = {id(store(s.target)[s.target]) for s in specs if len(nodes[s.arg.name].users) > 0}
    emptied = []
    for s in specs:
        node = nodes[s.arg.name]
        weights = store(s.target)
        old = weights[s.target]
        if len(node.users) > 0 or id(old) in used or old.numel() == 0:
            continue
        weights[s.target] = torch.zeros(0, dtype=old.dtype, device=old.device)
        val = node.meta["val"]
        with val.fake_mode:
            node.meta["val"] = torch.empty(0, dtype=val.dtype, device=val.device)
        node.meta["tensor_meta"] = _extract_tensor_metadata(node.meta["val"])
        emptied.append(s.target)
    return sorted(emptied)


def _serialize(module, kind: str, fmt: str, example: tuple) -> bytes:
    """The file's bytes. A ``.pt2`` is exported once and the buffers its graph never reads (the
    forms' other paths keep weights the exported one does not use) are emptied in the program,
    so the file holds only what it runs."""
    buf = io.BytesIO()
    if fmt == "export":
        ep = torch.export.export(module, example, dynamic_shapes=_dynamic_shapes(kind))
        _empty_unused_buffers(ep)
        _drop_source_locations(ep)
        torch.export.save(ep, buf)
    else:
        torch.jit.save(torch.jit.script(module), buf)
        return _without_debug_records(buf.getvalue())
    return buf.getvalue()


def _drop_source_locations(ep) -> None:
    """Remove the nodes' ``stack_trace`` (absolute paths of the exporting source files) from an
    exported program, in place: the file then depends neither on where the library is
    installed nor on the source lines of its graph, and tells no reader about the exporting
    machine's file system."""
    for gm in ep.graph_module.modules():
        graph = getattr(gm, "graph", None)
        if graph is None:
            continue
        for node in graph.nodes:
            node.meta.pop("stack_trace", None)


def _without_debug_records(blob: bytes) -> bytes:
    """A TorchScript archive without its ``*.debug_pkl`` records (source ranges for error messages,
    holding absolute paths of the exporting source files); ``torch.jit.load`` does not need them."""
    import zipfile
    src = zipfile.ZipFile(io.BytesIO(blob))
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", zipfile.ZIP_STORED) as z:
        for info in src.infolist():
            if not info.filename.endswith(".debug_pkl"):
                z.writestr(info, src.read(info.filename))
    return out.getvalue()


def _deserialize(blob: bytes, fmt: str):
    buf = io.BytesIO(blob)
    if fmt == "export":
        return torch.export.load(buf).module()
    return torch.jit.load(buf)


def save(module, path, format: str = "export", example: Optional[tuple] = None) -> Tuple[Path, Path]:
    """Export a recognizer to ``path`` and write its sidecar ``path + ".json"``, atomically.

    Args:
        module: a recognizer of :mod:`torchmimesis.recognizers`.
        path: the model file; its suffix must be ``.pt2`` for ``format="export"`` and ``.pt`` for
            ``format="torchscript"``.
        format: ``"export"`` (a ``torch.export`` program with dynamic batch size and sequence
            length) or ``"torchscript"`` (a scripted module).
        example: a tuple of the module's inputs (default: :func:`example_inputs`; a camera
            recognizer needs one, for its view); at least 2 sequences of at least 2 frames.

    Returns:
        ``(model path, sidecar path)``.

    Raises:
        TypeError / ValueError: not a recognizer, unknown format, wrong suffix, a bad example
            (wrong count or sizes, a view with markers behind the camera), or an exported file
            whose output differs from the module's. Nothing is written then.
    """
    from .files import atomic_write
    kind = _kind(module)
    if format not in FORMATS:
        raise ValueError(f"format must be 'export' or 'torchscript', got {format!r}")
    path = Path(path)
    if path.suffix != FORMATS[format]:
        raise ValueError(f"path must end in {FORMATS[format]} for format={format!r}, got {str(path)!r}")
    if example is None:
        if kind in ("CameraRecognizer", "StreamingCameraRecognizer"):
            raise ValueError(f"a {kind} needs an example (its inputs include a view T_CD)")
        example = example_inputs(module)
    _check_example(module, kind, example)
    # own contiguous copies: a view's strides would be fixed into the exported graph
    example = tuple(tuple(t.contiguous().clone() for t in e) if isinstance(e, tuple) else
                    (e.contiguous().clone() if isinstance(e, Tensor) else e) for e in example)
    module = module.eval()
    with torch.no_grad():
        want = module(*example)
        blob = _serialize(module, kind, format, example)
        got = _deserialize(blob, format)(*example)
    rtol = 1e-4 if module.log_w.dtype == torch.float32 else 1e-9
    if not _outputs_close(got, want, rtol):
        raise ValueError(f"the {format} file of the {kind} does not reproduce the module's output on the example")
    info = _sidecar(module, kind, format, blob, path)
    side = path.with_name(path.name + ".json")
    atomic_write(path, blob)
    try:
        atomic_write(side, json.dumps(info, indent=1))
    except BaseException:
        path.unlink(missing_ok=True)
        raise
    return path, side


def read_sidecar(path) -> dict:
    """The sidecar of a model file ``path`` (``path + ".json"``), checked against the file.

    Raises:
        OSError: the sidecar is missing.
        ValueError: it is not a recognizer sidecar, names another file or format, the file's
            SHA-256 differs from the one it records, or its recognizer, dtype, inputs or options are
            not ones this library writes.
    """
    path = Path(path)
    side = path.with_name(path.name + ".json")
    if not side.is_file():
        raise FileNotFoundError(f"{side}: the sidecar of {path.name} is missing")
    try:
        info = json.loads(side.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{side}: not a JSON sidecar ({e})") from None
    if not isinstance(info, dict) or info.get("format") != SIDECAR_FORMAT:
        raise ValueError(f"{side}: not a torchmimesis recognizer sidecar")
    if int(info.get("format_version", 0)) > SIDECAR_VERSION:
        raise ValueError(f"{side}: sidecar version {info.get('format_version')} is newer than this library reads")
    fmt = info.get("file_format")
    if fmt not in FORMATS or path.suffix != FORMATS[fmt]:
        raise ValueError(f"{side}: records a {fmt!r} file but {path.name} does not end in "
                         f"{FORMATS.get(fmt, '.pt2 or .pt')}")
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    if digest != info.get("sha256"):
        raise ValueError(f"{path}: the file does not match its sidecar (SHA-256 {digest[:12]}... but the sidecar "
                         f"records {str(info.get('sha256'))[:12]}...): a different or damaged file")
    _check_sidecar_fields(info, side)
    return info


def _check_sidecar_fields(info: dict, side: Path) -> None:
    """The sidecar's own consistency: its recognizer, dtype and options are ones this library
    writes (a hand-edited or foreign sidecar is refused here, not when the file is run)."""
    kind = info.get("recognizer")
    if kind not in _SPECS:
        raise ValueError(f"{side}: recognizer {kind!r} is not one of {sorted(_SPECS)}")
    if info.get("dtype") not in ("float32", "float64"):
        raise ValueError(f"{side}: dtype {info.get('dtype')!r} is not float32 or float64")
    want = [i["name"] for i in info.get("inputs", []) if isinstance(i, dict)]
    if want != [n for n, _, _ in _SPECS[kind][0]]:
        raise ValueError(f"{side}: inputs {want} are not those of a {kind} {[n for n, _, _ in _SPECS[kind][0]]}")
    opts = info.get("options")
    if opts is None:
        return
    if not isinstance(opts, dict):
        raise ValueError(f"{side}: options must be a JSON object, got {type(opts).__name__}")
    for key, typ in _OPTION_TYPES.items():
        v = opts.get(key)
        if key in opts and (not isinstance(v, typ) or (typ is not bool and isinstance(v, bool))):
            what = "a number" if isinstance(typ, tuple) else typ.__name__
            raise ValueError(f"{side}: option {key} must be {what}, got {v!r}")
    if "strategy" in opts and opts["strategy"] != info.get("strategy"):
        raise ValueError(f"{side}: option strategy {opts['strategy']!r} differs from the sidecar's strategy "
                         f"{info.get('strategy')!r}")


#: the options a camera recognizer's sidecar records, and their JSON types
_OPTION_TYPES = {"noise_px": (int, float), "scoring_noise_px": (int, float), "min_noise_px": (int, float),
                 "conversion": str, "visibility_evidence": bool, "visibility_samples": int, "seed": int,
                 "missing": str, "strategy": str}


def load(path, **expect):
    """Load a recognizer written by :func:`save`: ``(callable, sidecar dict)``.

    A ``.pt2`` gives ``torch.export.load(path).module()``, a ``.pt`` gives ``torch.jit.load(path)``;
    the file is first checked against its sidecar (:func:`read_sidecar`).

    Args:
        path: the model file.
        expect: what the caller relies on, checked against the sidecar before the file is loaded:
            ``recognizer``, ``dtype``, ``strategy``, ``symbols_fingerprint`` or any recorded
            option (``noise_px``, ``visibility_evidence``, ...); e.g. ``load(p, noise_px=1.0)``.

    Raises:
        ValueError: the sidecar does not match the file, is inconsistent, or differs from
            ``expect`` (the message names the field and both values).
    """
    path = Path(path)
    info = read_sidecar(path)
    side = path.with_name(path.name + ".json")
    for key, want in expect.items():
        if key in ("recognizer", "dtype", "strategy", "symbols_fingerprint", "space"):
            have = info.get(key)
        elif key in _OPTION_TYPES:
            have = (info.get("options") or {}).get(key)
        else:
            raise TypeError(f"load: unknown expectation {key!r} (one of recognizer, dtype, strategy, "
                            f"symbols_fingerprint, space, {', '.join(_OPTION_TYPES)})")
        same = have == want if not (isinstance(want, float) and isinstance(have, (int, float))) else \
            abs(float(have) - want) <= 1e-12 * max(1.0, abs(want))
        if have is None or not same:
            raise ValueError(f"{side}: {key} is {have!r} but {want!r} was expected; the file was made with "
                             f"other settings")
    if info["file_format"] == "export":
        return torch.export.load(str(path)).module(), info
    return torch.jit.load(str(path)), info
