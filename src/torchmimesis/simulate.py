"""The paper's simulation (section VII, Table I).

Proto-symbols of the nine synthetic motions (20 states, 3 mixtures; the bundled trained file
when it matches, else trained on a seeded split), every held-out pattern observed from the
paper's three views (or random ones), recognized and imitated by Strategy I and II, Table I
beside the paper's numbers, plus a confusion matrix. ``torchmimesis simulate`` prints it;
:func:`run_simulation` returns it.

Each step is usable on its own: the data and the trained symbols (:mod:`torchmimesis.training`:
``load_dataset``, ``split_dataset``, ``train_symbols``, ``load_or_train``), the views
(:mod:`torchmimesis.viewpoints`: ``paper_views``, ``random_views``, ``parse_views``), and here
:func:`observe_dataset`, :func:`evaluate`, :func:`format_table`, :func:`save_figures`.
"""
from __future__ import annotations

import time

import torch
from torch import Tensor

from .checks import check_choice, check_int, check_number
from .training import BUNDLED_CONFIG, bundled_symbols_path, load_dataset, load_or_train, split_dataset, train_config
from .viewpoints import parse_views

__all__ = [
    "PAPER_TABLE",
    "observe_dataset",
    "evaluate",
    "format_table",
    "save_figures",
    "run_simulation",
    # the bundled file's place, part of the simulation's documented API
    "bundled_symbols_path",
]

#: Table I of the paper.
PAPER_TABLE = {"position_error_mm": 0.71, "yaw_error_deg": 8.87, "joint_angle_error_deg": 5.42,
               "recognition_rate": 0.96}


# ------------------------------------------------------------------------------ simulation

def observe_dataset(test: dict, views: Tensor, humanoid, camera, noise_px: float = 0.0, seed: int = 0,
                    body_scale=None, body_jitter: float = 0.0):
    """Observe every test pattern from every view.

    Args:
        body_scale: None (every pattern performed by ``humanoid``) or ``(low, high)`` within
            (0.5, 2): each (view, pattern) performed by a demonstrator drawn around ``humanoid``
            (:func:`torchmimesis.body.random_body`: uniform scale, then each named segment varied by
            up to ``body_jitter``; seeded by ``seed``).

    Returns:
        list of dicts ``{label, pattern, view, theta [T, J], T_CD [4, 4], uv [T, K, 2],
        visible [T, K]}``; with drawn bodies also ``body_scale`` (the body's
        :func:`~torchmimesis.body.body_scale`), ``body_height`` (m) and ``camera_height`` (m above
        the floor under the demonstrator's feet).
    """
    from .body import body_height, body_scale as _scale_of, camera_height, check_scale_range, random_body
    from .occlusion import observe

    if body_scale is not None:
        body_scale = check_scale_range(*body_scale)
    body_jitter = check_number(body_jitter, "body_jitter", low=0.0, high=0.5, high_open=True)
    g = torch.Generator().manual_seed(seed + 7919)
    gb = torch.Generator().manual_seed(seed + 104729)
    items = []
    for v in range(views.shape[0]):
        for label, seqs in test.items():
            for i, th in enumerate(seqs):
                body = humanoid
                if body_scale is not None:
                    body, _ = random_body(humanoid, body_scale, body_jitter, generator=gb)
                T = views[v].to(dtype=humanoid.dtype, device=humanoid.device)
                uv, vis = observe(body, th.to(dtype=humanoid.dtype, device=humanoid.device), T, camera,
                                  noise_px=noise_px, generator=g)
                item = {"label": label, "pattern": i, "view": v, "theta": th, "T_CD": views[v], "uv": uv,
                        "visible": vis}
                if body_scale is not None:
                    item.update(body_scale=_scale_of(body), body_height=body_height(body),
                                camera_height=camera_height(T, body))
                items.append(item)
    return items


def evaluate(mim, items: list, strategies=("I", "II"), progress: bool = True, batch: int = 64,
             true_pose: bool = False, body_fit: bool | None = None) -> dict:
    """Run :meth:`Mimesis.imitate_batch` on observed items and compute Table I's metrics.

    Returns:
        dict per strategy with ``position_error_mm``, ``yaw_error_deg``,
        ``joint_angle_error_deg`` (conditioned generation), ``joint_angle_error_paper_deg``
        (the paper's state means), ``recognition_rate``, ``confusion`` (rows true, columns
        recognized, in ``mim.names`` order), ``n_sequences``, ``n_failed`` (no pose) and
        ``seconds_per_sequence``; for items with a drawn body (:func:`observe_dataset`) also
        ``position_error_scaled_mm`` (the estimate against the true pose with its translation
        divided by the body's scale: what one camera can tell) and ``height_error_mm`` (the
        height :func:`~torchmimesis.body.estimate_height` gives from the known camera height).
        ``true_pose=True`` gives the pipeline the true T_CD (a study of
        recognition and generation alone). ``body_fit``: imitate through each demonstrator's
        fitted body (``MimesisConfig.body_fit``; the height error then from that body; counted
        in ``n_body_fitted``); None: where the items have drawn bodies and ``mim`` has joint-space
        symbols to convert through them.
    """
    import dataclasses

    from tqdm.auto import tqdm

    from .body import estimate_height
    from .rigid import position_error_mm, yaw_error_deg

    if body_fit is None:
        body_fit = any("body_scale" in it for it in items) and getattr(mim, "joint_symbols", None) is not None
    if body_fit and not mim.config.body_fit:
        mim = type(mim)(mim.joint_symbols, mim.humanoid, mim.camera, dataclasses.replace(mim.config, body_fit=True))
    names = list(mim.names)
    out = {}
    if not true_pose:  # one batched pose estimate per sequence, shared by the strategies
        t0 = time.perf_counter()
        for s in range(0, len(items), batch):
            chunk = [it for it in items[s: s + batch] if "T_est" not in it]
            try:
                poses, _ = mim.estimate_poses([it["uv"] for it in chunk], [it["visible"] for it in chunk])
                for it, Tp in zip(chunk, poses):
                    it["T_est"] = Tp
            except ValueError:
                for it in chunk:
                    try:
                        it["T_est"] = mim.estimate_poses([it["uv"]], [it["visible"]])[0][0]
                    except ValueError:
                        it["T_est"] = None
        seconds_pose = (time.perf_counter() - t0) / max(1, len(items))
    else:
        seconds_pose = 0.0
    for strat in strategies:
        pos, yaw, ja, jap, correct, vidx, pos_s, h_err = [], [], [], [], [], [], [], []
        n_fitted = 0
        conf = torch.zeros(len(names), len(names), dtype=torch.long)
        failed = 0
        t0 = time.perf_counter()
        bar = tqdm(total=len(items), desc=f"strategy {strat}", unit="seq", disable=not progress, leave=False)
        for s in range(0, len(items), batch):
            chunk = items[s: s + batch]
            ok = []
            for it in chunk:
                if (not true_pose and it.get("T_est") is None) or not bool(it["visible"].any()):
                    failed += 1
                else:
                    ok.append(it)
            if ok:
                def run(its):
                    return mim.imitate_batch([it["uv"] for it in its], [it["visible"] for it in its], strategy=strat,
                                             T_CD=[it["T_CD"] if true_pose else it["T_est"] for it in its],
                                             T_CD_estimated=not true_pose)
                try:
                    res = run(ok)
                except ValueError:       # one at a time: a sequence that raises counts as failed
                    res, kept = [], []
                    for it in ok:
                        try:
                            res += run([it])
                            kept.append(it)
                        except ValueError:
                            failed += 1
                    ok = kept
                for it, r in zip(ok, res):
                    T_true = it["T_CD"].to(r.T_CD)
                    pos.append(float(position_error_mm(r.T_CD, T_true)))
                    if "body_scale" in it:
                        T_s = T_true.clone()
                        T_s[:3, 3] /= it["body_scale"]
                        pos_s.append(float(position_error_mm(r.T_CD, T_s)))
                        try:
                            seen_as = mim.humanoid if r.body is None else r.body["humanoid"]
                            h_err.append(1000.0 * abs(estimate_height(r.T_CD, seen_as, it["camera_height"])[1]
                                                      - it["body_height"]))
                        except ValueError:
                            h_err.append(float("nan"))
                    yaw.append(float(yaw_error_deg(r.T_CD, T_true)))
                    n_fitted += bool(r.body is not None and r.body.get("fitted"))
                    th = it["theta"].to(r.joint_angles)
                    ja.append(float(torch.rad2deg((r.joint_angles - th).abs()).mean()))
                    jap.append(float(torch.rad2deg((r.joint_angles_paper - th).abs()).mean()))
                    ti = names.index(it["label"]) if it["label"] in names else -1
                    correct.append(r.label == it["label"])
                    vidx.append(it["view"])
                    if ti >= 0:
                        conf[ti, r.index] += 1
                    it.setdefault("results", {})[strat] = r
            bar.update(len(chunk))
        bar.close()
        n = len(pos)
        mean = (lambda v: sum(v) / len(v) if v else float("nan"))
        out[strat] = {
            "position_error_mm": mean(pos),
            "yaw_error_deg": mean(yaw),
            "joint_angle_error_deg": mean(ja),
            "joint_angle_error_paper_deg": mean(jap),
            "recognition_rate": (sum(correct) / (n + failed)) if (n + failed) else float("nan"),
            "position_error_mm_median": _median(pos),
            "yaw_error_deg_median": _median(yaw),
            "yaw_error_deg_max": max(yaw) if yaw else float("nan"),
            "n_sequences": n + failed,
            "n_failed": failed,
            "confusion": conf.tolist(),
            "per_view": {str(v): {"recognition_rate": sum(c for c, w in zip(correct, vidx) if w == v) /
                                  max(1, sum(1 for w in vidx if w == v)),
                                  "joint_angle_error_deg": mean([e for e, w in zip(ja, vidx) if w == v]),
                                  "yaw_error_deg": mean([e for e, w in zip(yaw, vidx) if w == v]),
                                  "n": sum(1 for w in vidx if w == v)}
                         for v in sorted(set(vidx))},
            "seconds_per_sequence": (time.perf_counter() - t0) / max(1, n + failed) + seconds_pose,
            "seconds_pose_per_sequence": seconds_pose,
        }
        if body_fit:
            out[strat]["n_body_fitted"] = n_fitted
        if pos_s:
            out[strat]["position_error_scaled_mm"] = mean(pos_s)
            h_ok = [e for e in h_err if e == e]   # a pose that puts the camera below the floor gives none
            out[strat]["height_error_mm"] = mean(h_ok)
            out[strat]["height_error_mm_median"] = _median(h_ok)
            out[strat]["n_height_unavailable"] = len(h_err) - len(h_ok)
    return out


def _median(v):
    if not v:
        return float("nan")
    return float(torch.tensor(v).median())


def _fmt(fmt: str, value, scale: float) -> str:
    """``value * scale`` in ``fmt``; "n/a" for a value that is undefined (NaN or None: no sequence)."""
    if value is None or value != value:
        return "n/a"
    return fmt.format(value * scale)


def format_table(metrics: dict, names: list[str]) -> str:
    """Table I beside the paper's numbers, then one confusion matrix per strategy (an undefined
    figure, such as the mean error when every sequence failed, prints as "n/a")."""
    strats = list(metrics)
    head = f"{'Table I':<38}{'paper':>10}" + "".join(f"{'strategy ' + s:>14}" for s in strats)
    rows = [head, "-" * len(head)]

    def row(title, key, paper, fmt, scale=1.0):
        p = "" if paper is None else fmt.format(paper * scale)
        vals = "".join(f"{_fmt(fmt, metrics[s][key], scale):>14}" for s in strats)
        rows.append(f"{title:<38}{p:>10}{vals}")

    row("position error (mm)", "position_error_mm", PAPER_TABLE["position_error_mm"], "{:.2f}")
    row("yaw angle error (deg)", "yaw_error_deg", PAPER_TABLE["yaw_error_deg"], "{:.2f}")
    row("joint angle error, state means (deg)", "joint_angle_error_paper_deg", PAPER_TABLE["joint_angle_error_deg"],
        "{:.2f}")
    row("joint angle error, conditioned (deg)", "joint_angle_error_deg", None, "{:.2f}")
    if all("position_error_scaled_mm" in metrics[s] for s in strats):
        row("position error, scale-normalised (mm)", "position_error_scaled_mm", None, "{:.2f}")
        row("height error, camera height known (mm)", "height_error_mm", None, "{:.1f}")
    row("motion recognition success (%)", "recognition_rate", PAPER_TABLE["recognition_rate"], "{:.1f}", 100.0)
    rows.append(f"{'sequences (no pose: failed)':<38}{'':>10}" + "".join(
        f"{str(metrics[s]['n_sequences']) + ' (' + str(metrics[s]['n_failed']) + ')':>14}" for s in strats))
    text = "\n".join(rows)
    first = max([len(n) for n in names] + [4]) + 2  # the row labels: full motion names
    width = max([len(n) for n in names] + [5]) + 2  # one column per motion, its full name
    for s in strats:
        conf = metrics[s]["confusion"]
        lines = [f"\nconfusion, strategy {s} (rows: true motion, columns: recognized)",
                 f"{'':<{first}}" + "".join(f"{n:>{width}}" for n in names)]
        for i, n in enumerate(names):
            lines.append(f"{n:<{first}}" + "".join(f"{c:>{width}}" for c in conf[i]))
        text += "\n" + "\n".join(lines)
    return text


# --------------------------------------------------------------------------------- figures

def save_figures(items: list, out_dir, strategy: str, humanoid, camera) -> list[str]:
    """One PNG per motion (its first imitated item): the 2D observation beside the 3D imitation.

    ``items`` are :func:`observe_dataset`'s after :func:`evaluate` (which stores each
    ``Imitation`` in ``item["results"][strategy]``); files are
    ``<out_dir>/mimesis_<strategy>_<label>.png``, the label made safe for a file name.
    """
    from .files import ensure_folder, safe_file_name, safe_file_names
    from .plots import render_imitation

    out = ensure_folder(out_dir)
    stems = safe_file_names(it["label"] for it in items)
    written, done = [], set()
    for it in items:
        r = it.get("results", {}).get(strategy)
        if r is None or it["label"] in done:
            continue
        done.add(it["label"])
        path = out / f"mimesis_{safe_file_name(strategy)}_{stems[it['label']]}.png"
        render_imitation(it["uv"], it["visible"], r.joint_angles, humanoid, path, theta_observed=it["theta"],
                         image_size=camera.image_size,
                         title_2d=f"{it['label']}: 2D observation (view {it['view']})",
                         title_3d=f"generated 3D motion: {r.label} (grey: observed)")
        written.append(str(path))
    return written


# ----------------------------------------------------------------------------- the whole run

def run_simulation(data: str | None = None, views: str = "paper", noise_px: float = 0.0,
                   strategies=("I", "II"), conversion: str = "unscented", visibility_evidence: bool = True,
                   smoothing: float = 0.0, symbols=None, retrain: bool = False, out=None, seed: int = 0,
                   device="cpu", progress: bool = True, body_scale=None, body_jitter: float = 0.0) -> dict:
    """Table I: train (or load) the proto-symbols, observe the test split, recognize and imitate.

    Args:
        data: None (the synthetic nine motions) or a folder of ``.beh`` files.
        views: ``"paper"`` or ``"random:N"`` (:func:`parse_views`).
        noise_px: Gaussian pixel noise std of the observations (and of the recognition model).
        strategies: strategies to run, of ``"I"``, ``"II"``, ``"ray"``.
        conversion: joint-to-Cartesian conversion of the symbols (``Mimesis(conversion=...)``).
        visibility_evidence: also score which markers are hidden.
        smoothing: std (frames) of the temporal smoothing of the conditioned generation.
        symbols: a saved symbol file to use instead of training (None: bundled or trained).
        retrain: train even when the bundled symbols match.
        out: folder for one PNG per motion and strategy (None: no figures).
        seed: the split, the random views, the pixel noise and Mimesis' own draws.
        device: torch device.
        progress: tqdm progress bars.
        body_scale: None (the demonstrator is the model body) or ``(low, high)`` within (0.5, 2):
            each test sequence performed by a body of a uniform scale in that range, with its
            named segments varied by up to ``body_jitter`` (:func:`observe_dataset`); the
            result then also holds ``body_scale`` and ``body_jitter``.

    Returns:
        ``{"strategies": {s: evaluate()'s metrics}, "n_test_sequences", "views", "view_poses",
        "noise_px", "seconds", "seconds_training", "seconds_cartesian_conversion",
        "symbols_source", "names", "n_states", "n_mix", "conversion", "visibility_evidence",
        "data", "seed", "paper", "figures"}``.
    """
    from .camera import Camera
    from .kinematics import Humanoid
    from .mimesis import Mimesis
    from .symbols import ProtoSymbols

    strategies = tuple(strategies)
    for s in strategies:
        check_choice(s, "strategies", ("I", "II", "ray"))
    if not strategies:
        raise ValueError("strategies: expected at least one of 'I', 'II', 'ray'")
    check_number(noise_px, "noise_px", low=0.0)
    check_number(smoothing, "smoothing", low=0.0)
    check_int(seed, "seed", low=0)
    t0 = time.perf_counter()
    torch.manual_seed(seed)
    device = torch.device(device)
    humanoid = Humanoid.default(device=device)
    camera = Camera.default(device=device)
    dataset = load_dataset(data, seed=0)
    train, test = split_dataset(dataset, BUNDLED_CONFIG["train_fraction"], seed=seed)
    if not any(test.values()):
        raise ValueError(f"data: no test pattern: every motion of {data or 'the data'} has fewer than two "
                         f"patterns, and the split keeps at least one of each for training (two-thirds "
                         f"train, the rest test)")
    config = train_config(data, train, split_seed=seed, train_fraction=BUNDLED_CONFIG["train_fraction"],
                          n_states=BUNDLED_CONFIG["n_states"], n_mix=BUNDLED_CONFIG["n_mix"],
                          n_iter=BUNDLED_CONFIG["n_iter"])
    if symbols is not None:
        syms, source = ProtoSymbols.load(symbols, device=device), "file"
    else:
        syms, source = load_or_train(config, train, device=device, progress=progress, retrain=retrain)
    t_train = time.perf_counter() - t0
    view_poses, views_name = parse_views(views, humanoid, camera, seed=seed)
    items = observe_dataset(test, view_poses, humanoid, camera, noise_px=noise_px, seed=seed,
                            body_scale=body_scale, body_jitter=body_jitter)
    t1 = time.perf_counter()
    mim = Mimesis(syms, humanoid, camera, noise_px=noise_px, conversion=conversion, smoothing=smoothing,
                  seed=seed, visibility_evidence=visibility_evidence)
    t_conv = time.perf_counter() - t1
    metrics = evaluate(mim, items, strategies, progress=progress)
    figures = []
    if out is not None:
        for s in strategies:
            figures += save_figures(items, out, s, humanoid, camera)
    return {
        "strategies": metrics,
        "n_test_sequences": len(items),
        "views": views_name,
        "view_poses": view_poses.tolist(),
        "noise_px": noise_px,
        "seconds": time.perf_counter() - t0,
        "seconds_training": t_train,
        "seconds_cartesian_conversion": t_conv,
        "symbols_source": source,
        "names": list(mim.names),
        "n_states": syms.n_states,
        "n_mix": syms.n_mix,
        "conversion": conversion,
        "visibility_evidence": bool(visibility_evidence),
        "data": config["data"],
        "seed": seed,
        "paper": PAPER_TABLE,
        "figures": figures,
    } | ({} if body_scale is None else {"body_scale": list(body_scale), "body_jitter": body_jitter})
