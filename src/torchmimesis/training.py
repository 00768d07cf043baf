"""The motions and the trained proto-symbols of the simulation (paper section VII): the dataset,
its seeded split, EM training, and the bundled trained file with the configuration it matches.

``{label: [Tensor[T_i, 20], ...]}`` is a motion dataset throughout. :func:`load_or_train` gives
the bundled symbols when their ``meta["train_config"]`` equals the run's, else trains.
"""
from __future__ import annotations

from pathlib import Path

import torch

from .checks import check_int, check_number

__all__ = [
    "BUNDLED_SYMBOLS",
    "BUNDLED_CONFIG",
    "REG_COVAR",
    "MAX_JUMP",
    "load_dataset",
    "split_dataset",
    "train_symbols",
    "train_config",
    "dataset_fingerprint",
    "bundled_symbols_path",
    "bundled_config",
    "load_or_train",
]

#: File name of the bundled trained proto-symbols (``models/`` of the repository; shipped in the
#: wheel as ``torchmimesis/models/``).
BUNDLED_SYMBOLS = "synthetic_symbols.safetensors"
#: Covariance regularization (rad^2 added to every joint-space covariance diagonal, about 5.7
#: deg std): with 20 states x 3 full-covariance components from 10-20 patterns per motion, the
#: EM default of 1e-6 over-fits (held-out joint-space recognition of the synthetic set 70%;
#: 93% with 1e-3). 1e-2 is chosen on a validation split inside the training split
#: (``bench/studies/reg_covar.py``: fit on 2/3 of the training patterns, imitate the other 1/3; the test
#: patterns are never used): conditioned joint-angle error 4.07 / 3.72 / 3.42 / 3.36 deg for
#: 1e-3 / 3e-3 / 1e-2 / 3e-2 (synthetic, paper views), 3.53 / 3.41 / 3.43 / 3.86 deg on the
#: real mdb data (5 random views, 1 px), recognition 96.6-97.4 % and 100 %.
REG_COVAR = 1e-2
#: Left-to-right transitions may skip one state (tempo variation between patterns).
MAX_JUMP = 2
#: Configuration of the bundled file (``torchmimesis train --bundled`` regenerates it) and of
#: ``torchmimesis simulate``.
BUNDLED_CONFIG = {"data": "synthetic", "data_seed": 0, "split_seed": 0, "train_fraction": 2.0 / 3.0,
                  "n_states": 20, "n_mix": 3, "n_iter": 20, "max_patterns": None, "reg_covar": REG_COVAR,
                  "max_jump": MAX_JUMP}


def _is_synthetic(data) -> bool:
    return data in (None, "synthetic")


def load_dataset(data: str | None, seed: int = 0, max_patterns: int | None = None,
                 motions: list[str] | None = None) -> dict:
    """The synthetic nine motions (``data=None`` or ``"synthetic"``) or a ``.beh`` motion folder.

    Args:
        data: None / ``"synthetic"`` or a folder of ``.beh`` files.
        seed: seed of the synthetic motions.
        max_patterns: keep at most this many patterns per motion (None: all).
        motions: keep only these motions (None: all).

    Returns:
        ``{label: [Tensor[T_i, 20], ...]}``.
    """
    from . import data as _data

    if data is not None and (not isinstance(data, (str, Path)) or str(data) == ""):
        raise ValueError(f"data: expected None, 'synthetic' or a motion folder, got {data!r}")
    if max_patterns is not None:
        check_int(max_patterns, "max_patterns", low=1)
    if _is_synthetic(data):
        from .synthetic import synthetic_motions

        ds = synthetic_motions(seed=seed)
    else:
        if Path(data).exists() and not Path(data).is_dir():
            raise NotADirectoryError(f"data: {str(data)!r} is a file, expected a motion folder of .beh files")
        if not Path(data).is_dir():
            raise FileNotFoundError(f"data: motion folder {str(data)!r} not found")
        ds = _data.load_motion_dir(data)
    if motions:
        unknown = [m for m in motions if m not in ds]
        if unknown:
            raise ValueError(f"motions: unknown motions {unknown}; the data has {sorted(ds)}")
        ds = {m: ds[m] for m in motions}
    if max_patterns is not None:
        ds = {k: v[:max_patterns] for k, v in ds.items()}
    return ds


def split_dataset(dataset: dict, train_fraction: float = 2.0 / 3.0, seed: int = 0):
    """Seeded split of each motion's patterns: ``(train, test)`` dicts.

    Each motion keeps ``round(train_fraction * n)`` patterns for training (at least one, and at
    least one left for testing when it has two or more).
    """
    check_number(train_fraction, "train_fraction", low=0.0, high=1.0, low_open=True)
    check_int(seed, "seed", low=0)
    g = torch.Generator().manual_seed(seed)
    train, test = {}, {}
    for name in dataset:
        seqs = list(dataset[name])
        n = len(seqs)
        perm = torch.randperm(n, generator=g).tolist()
        k = min(max(1, int(round(train_fraction * n))), max(1, n - 1))
        train[name] = [seqs[i] for i in sorted(perm[:k])]
        test[name] = [seqs[i] for i in sorted(perm[k:])]
    return train, test


def train_symbols(train: dict, n_states: int = 20, n_mix: int = 3, n_iter: int = 20, seed: int = 0,
                  device="cpu", progress: bool = True, meta: dict | None = None,
                  reg_covar: float = REG_COVAR, max_jump: int = MAX_JUMP):
    """Proto-symbols in joint space trained by EM (``ProtoSymbols.fit``, left-to-right).

    ``train`` is ``{label: [Tensor[T_i, J], ...]}``; ``n_states`` is capped by the shortest
    training pattern.
    """
    from .symbols import ProtoSymbols

    for name, value in (("n_states", n_states), ("n_mix", n_mix), ("n_iter", n_iter)):
        check_int(value, name, low=1)
    empty = [k for k, v in train.items() if not len(v)]
    if not train or empty:
        raise ValueError(f"train: every motion needs at least one training pattern; none for {empty or 'any'}")
    ds = {k: [s.to(device=device, dtype=torch.float64) for s in v] for k, v in train.items()}
    min_len = min(s.shape[0] for v in ds.values() for s in v)
    n_states = min(n_states, min_len)
    return ProtoSymbols.fit(ds, n_states=n_states, n_mix=n_mix, n_iter=n_iter, seed=seed, reg_covar=reg_covar,
                            max_jump=max_jump, progress=progress, device=device, meta=meta)


def dataset_fingerprint(dataset: dict) -> str:
    """SHA-256 (first 16 hex digits) of the names and float64 bytes of a motion dataset: a bundled
    file trained on other data (a changed synthetic generator) does not match."""
    import hashlib

    hsh = hashlib.sha256()
    for name in sorted(dataset):
        hsh.update(name.encode())
        for s in dataset[name]:
            hsh.update(s.detach().to("cpu", torch.float64).contiguous().numpy().tobytes())
    return hsh.hexdigest()[:16]


def train_config(data, train: dict, split_seed: int = 0, train_fraction: float = 2.0 / 3.0,
                 n_states: int = 20, n_mix: int = 3, n_iter: int = 20, max_patterns: int | None = None) -> dict:
    """The ``meta["train_config"]`` of symbols trained on ``train`` (drawn from ``data``).

    A saved file matches a run when its train_config equals the run's (:func:`load_or_train`).
    """
    synthetic = _is_synthetic(data)
    return {"data": "synthetic" if synthetic else str(Path(data).resolve()),
            "data_seed": 0 if synthetic else None, "split_seed": split_seed,
            "train_fraction": train_fraction, "n_states": n_states, "n_mix": n_mix,
            "n_iter": n_iter, "max_patterns": max_patterns, "reg_covar": REG_COVAR, "max_jump": MAX_JUMP,
            "train_fingerprint": dataset_fingerprint(train)}


def bundled_symbols_path() -> Path:
    """Where the bundled symbols are: ``torchmimesis/models/`` in an installed wheel, ``models/``
    at the top of a source checkout (editable install). When neither holds the file, the
    checkout's (or else the package's) location, where ``torchmimesis train --bundled`` writes."""
    package = Path(__file__).resolve().parent
    installed = package / "models" / BUNDLED_SYMBOLS
    checkout = package.parents[1] / "models" / BUNDLED_SYMBOLS
    for path in (installed, checkout):
        if path.is_file():
            return path
    return checkout if checkout.parent.is_dir() else installed


def bundled_config(train: dict) -> dict:
    """The configuration of the bundled file, with the fingerprint of ``train``."""
    return dict(BUNDLED_CONFIG, train_fingerprint=dataset_fingerprint(train))


def _config_matches(meta: dict, config: dict) -> bool:
    want = meta.get("train_config")
    if not isinstance(want, dict):
        return False
    for k, v in config.items():
        w = want.get(k)
        if isinstance(v, float) or isinstance(w, float):
            if w is None or v is None or abs(float(w) - float(v)) > 1e-9:
                return False
        elif w != v:
            return False
    return True


def load_or_train(config: dict, train: dict, device="cpu", progress: bool = True,
                  retrain: bool = False):
    """The bundled symbols when their ``meta["train_config"]`` equals ``config``; else train.

    Returns:
        ``(symbols, source)`` with ``source`` "bundled" or "trained".
    """
    from .symbols import ProtoSymbols

    path = bundled_symbols_path()
    if not retrain and path.is_file():
        try:
            syms = ProtoSymbols.load(path, device=device)
        except (ValueError, OSError):
            syms = None
        if syms is not None and _config_matches(syms.meta or {}, config) and sorted(syms.names) == sorted(train):
            return syms, "bundled"
    syms = train_symbols(train, n_states=config["n_states"], n_mix=config["n_mix"], n_iter=config["n_iter"],
                         seed=config["split_seed"], device=device, progress=progress,
                         meta={"train_config": dict(config)})
    return syms, "trained"
