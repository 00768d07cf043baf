"""Train proto-symbols from a motion folder (or the synthetic nine motions) and save them.

    python train/train.py --bundled                      # regenerate the bundled file
        (models/synthetic_symbols.safetensors, the same as `torchmimesis train --bundled`)
    python train/train.py --data path/to/mdb --out models/mdb.safetensors
    python train/train.py --config my_run.json           # {"data": "path/to/mdb", "n_states": 20, ...}
    torchrun --nproc-per-node 2 train/train.py --data path/to/mdb --out models/mdb.safetensors
    python train/train.py --data path/to/mdb --out models/mdb.safetensors --resume

What a run does:

- reads the options from ``--config FILE`` (a JSON object whose keys are the long options with
  ``_`` for ``-``, e.g. ``{"n_states": 20, "data": "path/to/mdb"}``); flags given on the command
  line override it;
- under ``torchrun`` (``WORLD_SIZE`` > 1) initialises ``torch.distributed`` (gloo on the CPU,
  NCCL with ``--device cuda``), gives each rank a consecutive slice of every motion's patterns
  and trains on their union (``ProtoSymbols.fit`` all-reduces the EM statistics once per
  iteration and prints their size); rank 0 writes every file;
- logs the EM curve per iteration: the tqdm bar, one JSON line per evaluated iteration in
  ``RUN/log.jsonl`` and the curve in ``RUN/em_curve.png`` (``RUN``: ``--run-dir``, default
  ``out/train/<name of --out>``);
- writes ``RUN/checkpoint.safetensors`` every ``--checkpoint-every`` iterations; ``--resume``
  continues from it bit for bit as the uninterrupted run would have gone on (same data, same
  configuration and thread count; ``--n-iter`` and ``--tol`` may change), and refuses a
  checkpoint of other data or another configuration, naming what differs;
- stops early when the relative gain of the log-likelihood falls below ``--tol``;
- saves the symbols to ``--out`` and writes (or replaces) their model-card section in the
  ``README.md`` beside ``--out``.

Every file goes through ``torchmimesis.files.atomic_write``: an interrupted run leaves the last
complete checkpoint, log and figure, never half a file.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import shlex
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

import torch  # noqa: E402

CHECKPOINT_FORMAT = "torchmimesis-train-checkpoint"
PARAMS = ("startprob", "transmat", "weights", "means", "covars")
DEFAULT_OUT = "models/symbols.safetensors"
#: Configuration keys a checkpoint must share with the run that resumes it.
RESUME_KEYS = ("data", "train_fingerprint", "n_states", "n_mix", "seed", "reg_covar", "max_jump",
               "train_fraction", "split_seed", "max_patterns", "world_size")


def build_parser() -> argparse.ArgumentParser:
    from torchmimesis.training import MAX_JUMP, REG_COVAR

    p = argparse.ArgumentParser(prog="train/train.py", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    a = p.add_argument
    a("--config", default=None, metavar="FILE", help="JSON object of options (flags override it)")
    a("--data", default="synthetic", help="motion folder of .beh files, or 'synthetic' (default)")
    a("--out", default=DEFAULT_OUT, metavar="FILE", help=f"output .safetensors (default {DEFAULT_OUT})")
    a("--run-dir", default=None, metavar="DIR",
      help="log, figure and checkpoint folder (default out/train/<stem of --out>)")
    a("--n-states", type=int, default=20, help="HMM states per symbol (default 20)")
    a("--n-mix", type=int, default=3, help="mixture components per state (default 3)")
    a("--n-iter", type=int, default=20, help="most EM iterations (default 20)")
    a("--tol", type=float, default=1e-4, help="relative tolerance for early stopping (default 1e-4)")
    a("--seed", type=int, default=0, help="k-means seed (default 0)")
    a("--reg-covar", type=float, default=REG_COVAR, help=f"covariance regularization (default {REG_COVAR})")
    a("--max-jump", type=int, default=MAX_JUMP, help=f"longest left-to-right jump (default {MAX_JUMP})")
    a("--train-fraction", type=float, default=1.0, help="seeded fraction of each motion's patterns (default 1)")
    a("--split-seed", type=int, default=0, help="seed of the --train-fraction split (default 0)")
    a("--max-patterns", type=int, default=None, help="at most this many patterns per motion")
    a("--max-memory", default=None, help="E-step memory budget, e.g. 512MB (default: one batch)")
    a("--checkpoint-every", type=int, default=5, help="checkpoint every k iterations (0: never; default 5)")
    a("--resume", action="store_true", help="continue from the run folder's checkpoint")
    a("--device", default="cpu", help="cpu (default) or cuda")
    a("--no-card", action="store_true", help="do not write the model-card section")
    a("--quiet", action="store_true", help="no progress bar")
    a("--bundled", action="store_true",
      help="regenerate models/synthetic_symbols.safetensors (runs `torchmimesis train --bundled`)")
    return p


def parse_args(argv) -> argparse.Namespace:
    p = build_parser()
    first = p.parse_args(argv)
    if first.config:
        doc = json.loads(Path(first.config).read_text())
        if not isinstance(doc, dict):
            p.error(f"--config {first.config}: expected a JSON object of options")
        known = {a.dest for a in p._actions}
        unknown = sorted(set(doc) - known - {"config"})
        if unknown:
            p.error(f"--config {first.config}: unknown options {unknown}; known: {sorted(known - {'help'})}")
        p.set_defaults(**doc)
    args = p.parse_args(argv)
    for name, low in (("n_states", 1), ("n_mix", 1), ("n_iter", 0), ("checkpoint_every", 0),
                      ("max_jump", 1)):
        if getattr(args, name) < low:
            p.error(f"--{name.replace('_', '-')}: expected an integer >= {low}, got {getattr(args, name)}")
    if not 0.0 < args.train_fraction <= 1.0:
        p.error(f"--train-fraction: expected a value in (0, 1], got {args.train_fraction}")
    if args.run_dir is None:
        args.run_dir = str(Path("out") / "train" / Path(args.out).stem)
    return args


# ----------------------------------------------------------------------------- distributed

def init_distributed(device: str):
    """``(rank, world_size)``; initialises the default process group under torchrun."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1
    import torch.distributed as dist

    if not dist.is_initialized():
        backend = "nccl" if device.startswith("cuda") else "gloo"
        if backend == "nccl":
            torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
        dist.init_process_group(backend)
    return dist.get_rank(), dist.get_world_size()


# ----------------------------------------------------------------------------- checkpoints

def _sha(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()[:16]


def write_checkpoint(path: Path, state: dict, config: dict, log: list) -> None:
    from safetensors.torch import save

    from torchmimesis.files import atomic_write

    tensors = {f"params.{n}": t.detach().cpu().contiguous() for n, t in zip(PARAMS, state["params"])}
    tensors.update({f"best.{n}": t.detach().cpu().contiguous() for n, t in zip(PARAMS, state["best"])})
    tensors["per_symbol"] = torch.stack(state["per_symbol"]).contiguous()
    meta = {"format": CHECKPOINT_FORMAT, "config": json.dumps(config, sort_keys=True),
            "history": json.dumps(state["history"]), "iteration": str(state["iteration"]),
            "best_iteration": str(state["best_iteration"]), "log": json.dumps(log)}
    atomic_write(path, save(tensors, metadata=meta))


def read_checkpoint(path: Path, config: dict, device) -> tuple[dict, list]:
    """The loop state and log lines of a checkpoint written for ``config``.

    Raises:
        FileNotFoundError: no checkpoint.  ValueError: not a checkpoint, or one of other data or
            another configuration (the message names every key that differs).
    """
    from safetensors import safe_open

    if not path.is_file():
        raise FileNotFoundError(f"--resume: no checkpoint at {path} (see --run-dir)")
    try:
        with safe_open(str(path), "pt") as f:
            meta = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except Exception as e:
        raise ValueError(f"--resume: {path} is not a training checkpoint ({e})") from None
    if meta.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"--resume: {path} is not a training checkpoint (format {meta.get('format')!r})")
    saved = json.loads(meta["config"])
    differ = [k for k in RESUME_KEYS if saved.get(k) != config.get(k)]
    if differ:
        what = "; ".join(f"{k}: checkpoint {saved.get(k)!r}, this run {config.get(k)!r}" for k in differ)
        raise ValueError(f"--resume: {path} was written for other data or another configuration ({what}); "
                         f"use the same options, or another --run-dir to start afresh")
    state = {"params": tuple(tensors[f"params.{n}"].to(device) for n in PARAMS),
             "best": tuple(tensors[f"best.{n}"].to(device) for n in PARAMS),
             "per_symbol": list(tensors["per_symbol"].unbind(0)),
             "history": json.loads(meta["history"]), "best_iteration": int(meta["best_iteration"]),
             "iteration": int(meta["iteration"])}
    return state, json.loads(meta["log"])


# ----------------------------------------------------------------------------- logs and figure

def log_lines(history: list, per_symbol: list, names: list, start: int, t0: float) -> list:
    out = []
    for i in range(start, len(history)):
        gain = None if i == 0 else (history[i] - history[i - 1]) / abs(history[i - 1])
        out.append({"iteration": i, "log_likelihood": history[i], "relative_gain": gain,
                    "per_symbol": dict(zip(names, [float(v) for v in per_symbol[i]])),
                    "seconds": round(time.perf_counter() - t0, 3)})
    return out


def write_log(path: Path, lines: list) -> None:
    from torchmimesis.files import atomic_write

    atomic_write(path, "".join(json.dumps(line) + "\n" for line in lines))


def plot_curve(path: Path, lines: list, title: str) -> None:
    from matplotlib.figure import Figure

    from torchmimesis.files import atomic_write

    fig = Figure(figsize=(5, 3.2))
    ax = fig.add_subplot(1, 1, 1)
    ax.plot([ln["iteration"] for ln in lines], [ln["log_likelihood"] for ln in lines], "o-", ms=3)
    ax.set_xlabel("EM iteration (M-steps)")
    ax.set_ylabel("total log-likelihood")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110))


def model_card(symbols, out: Path, config: dict, argv: list) -> str:
    m = symbols.meta
    sha = hashlib.sha256(out.read_bytes()).hexdigest()
    K, N, M, D = symbols.means.shape
    counts = ", ".join(f"{k} {v}" for k, v in m["n_sequences"].items())
    cmd = "python train/train.py " + " ".join(shlex.quote(a) for a in argv)
    return (f"## {out.name}\n\n| | |\n|---|---|\n"
            f"| what | `ProtoSymbols` in joint space: {K} left-to-right Gaussian-mixture HMMs stacked, "
            f"{str(symbols.means.dtype).replace('torch.', '')} |\n"
            f"| motions | {', '.join(symbols.names)} |\n"
            f"| shapes | means [{K}, {N}, {M}, {D}], covars [{K}, {N}, {M}, {D}, {D}] |\n"
            f"| data | {config['data']} (fingerprint of the training patterns `{config['train_fingerprint']}`); "
            f"patterns per motion: {counts} |\n"
            f"| configuration | {N} states, {M} mixtures, max_jump {config['max_jump']}, reg_covar "
            f"{config['reg_covar']:g}, seed {config['seed']}, train_fraction {config['train_fraction']:g} "
            f"(split seed {config['split_seed']}), {config['world_size']} process(es) |\n"
            f"| EM | {m['n_iterations']} iterations, stop: {m['stop_reason']}, best iteration "
            f"{m['best_iteration']}, log-likelihood {m['best_log_likelihood']:.6g} |\n"
            f"| SHA-256 of the file | `{sha}` |\n\n"
            f"Regenerate it: `{cmd}`\n")


def write_card(readme: Path, section: str) -> None:
    """Add ``section`` (starting ``## NAME``) to ``readme``, replacing an older one of that name."""
    from torchmimesis.files import atomic_write

    head = section.split("\n", 1)[0]
    text = readme.read_text() if readme.is_file() else "# Trained models\n"
    lines = text.split("\n")
    if head in lines:
        i = lines.index(head)
        j = next((k for k in range(i + 1, len(lines)) if lines[k].startswith("## ")), len(lines))
        lines[i:j] = section.rstrip("\n").split("\n") + ([""] if j < len(lines) else [])
        text = "\n".join(lines)
    else:
        text = text.rstrip("\n") + "\n\n" + section
    atomic_write(readme, text if text.endswith("\n") else text + "\n")


# ----------------------------------------------------------------------------- the run

def run(args, argv) -> dict:
    from torchmimesis.distributed import shard_dataset
    from torchmimesis.training import dataset_fingerprint, load_dataset, split_dataset
    from torchmimesis.symbols import ProtoSymbols

    t0 = time.perf_counter()
    rank, world = init_distributed(args.device)
    device = torch.device(args.device)
    if device.type == "cuda" and world > 1:
        device = torch.device("cuda", torch.cuda.current_device())
    data = load_dataset(None if args.data == "synthetic" else args.data, seed=0,
                        max_patterns=args.max_patterns)
    train = split_dataset(data, args.train_fraction, seed=args.split_seed)[0] \
        if args.train_fraction < 1.0 else data
    n_states = min(args.n_states, min(s.shape[0] for v in train.values() for s in v))
    config = {"data": "synthetic" if args.data == "synthetic" else str(Path(args.data).resolve()),
              "train_fingerprint": dataset_fingerprint(train), "n_states": n_states,
              "n_mix": args.n_mix, "seed": args.seed, "reg_covar": args.reg_covar,
              "max_jump": args.max_jump, "train_fraction": args.train_fraction,
              "split_seed": args.split_seed, "max_patterns": args.max_patterns, "world_size": world,
              "n_iter": args.n_iter, "tol": args.tol}
    run_dir, names = Path(args.run_dir), list(train)
    ckpt, log_path, png = run_dir / "checkpoint.safetensors", run_dir / "log.jsonl", run_dir / "em_curve.png"
    resume, log = None, []
    if args.resume:
        resume, log = read_checkpoint(ckpt, config, device)
    title = f"{Path(args.out).name}: {len(names)} symbols, {n_states} states, {args.n_mix} mixtures"

    def callback(state):
        if rank != 0:
            return
        log.extend(log_lines(state["history"], state["per_symbol"], names, len(log), t0))
        write_log(log_path, log)
        if args.checkpoint_every and state["iteration"] % args.checkpoint_every == 0:
            write_checkpoint(ckpt, state, config, log)
            plot_curve(png, log, title)

    shard = shard_dataset(train, rank, world) if world > 1 else train
    symbols = ProtoSymbols.fit(
        {k: [s.to(device=device, dtype=torch.float64) for s in v] for k, v in shard.items()},
        n_states=n_states, n_mix=args.n_mix, n_iter=args.n_iter, tol=args.tol, seed=args.seed,
        reg_covar=args.reg_covar, max_jump=args.max_jump, progress=not args.quiet and rank == 0,
        device=device, meta={"train_config": config}, callback=callback, resume=resume,
        max_memory=args.max_memory)
    res = {"rank": rank, "world_size": world, "symbols": symbols}
    comm = symbols.meta.get("distributed")
    if comm and rank == 0:
        print(f"all-reduce per EM iteration: {comm['allreduce_bytes_per_iteration']} bytes on each of "
              f"{comm['world_size']} ranks (the statistics' size, independent of the data)")
    if rank == 0:
        log.extend(log_lines(symbols.fit_history, list(symbols.fit_history_per_symbol), names, len(log), t0))
        write_log(log_path, log)
        plot_curve(png, log, title)
        out = symbols.save(args.out)
        if not args.no_card:
            write_card(out.parent / "README.md", model_card(symbols, out, config, argv))
        m = symbols.meta
        print(f"trained {len(names)} proto-symbols ({n_states} states, {args.n_mix} mixtures) in "
              f"{m['n_iterations']} EM iterations (stop: {m['stop_reason']}), "
              f"{time.perf_counter() - t0:.1f} s -> {out}; log {log_path}, curve {png}")
        res.update(out=out, log=log_path, png=png, checkpoint=ckpt)
    return res


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--bundled" in argv:
        from torchmimesis.cli import main as cli_main

        return cli_main(["train"] + argv)
    args = parse_args(argv)
    try:
        run(args, argv)
    finally:
        if int(os.environ.get("WORLD_SIZE", "1")) > 1:
            import torch.distributed as dist

            if dist.is_initialized():
                dist.destroy_process_group()
    return 0


if __name__ == "__main__":
    sys.exit(main())
