"""Study: what moves recognition in the paper's second view (the occluded back view from above).

`torchmimesis simulate` (synthetic nine motions, paper views, no noise, Strategy I) loses every
miss in the second paper view. This script reruns that evaluation under variants of the
recognizer and of training, and prints one table: overall and per-view recognition and the
conditioned joint-angle error. Then, for 3 random views with 1 px noise, how often the mirrored
pose hypothesis is tried and chosen.

Run:  python bench/view2_study.py            (about 4 minutes on 2 CPU cores)
"""
from __future__ import annotations

import torch


def main():
    from torchmimesis.camera import Camera
    from torchmimesis.kinematics import Humanoid
    from torchmimesis.mimesis import Mimesis
    from torchmimesis.simulate import (BUNDLED_CONFIG, REG_COVAR, bundled_config, evaluate, load_dataset,
                                       load_or_train, observe_dataset, parse_views, split_dataset, train_symbols)

    torch.manual_seed(0)
    h, cam = Humanoid.default(), Camera.default()
    train, test = split_dataset(load_dataset(None), BUNDLED_CONFIG["train_fraction"], seed=0)
    bundled, _ = load_or_train(bundled_config(train), train, progress=False)
    views, _ = parse_views("paper", h, cam, seed=0)
    items = observe_dataset(test, views, h, cam, noise_px=0.0, seed=0)

    def run(symbols, **kw):
        mim = Mimesis(symbols, h, cam, noise_px=0.0, conversion=kw.pop("conversion", "unscented"), seed=0, **kw)
        for it in items:
            it.pop("T_est", None)
            it.pop("results", None)
        return evaluate(mim, items, ["I"], progress=False)["I"]

    variants = [
        ("default (bundled symbols)", bundled, {}),
        ("no visibility evidence", bundled, {"visibility_evidence": False}),
        ("visibility weight 3", bundled, {"visibility_weight": 3.0}),
        ("256 visibility samples", bundled, {"visibility_samples": 256}),
        ("recognition_noise_px 8", bundled, {"recognition_noise_px": 8.0}),
        ("Monte Carlo conversion", bundled, {"conversion": "monte_carlo"}),
    ]
    for seed in (1, 2, 3):
        variants.append((f"EM seed {seed}", train_symbols(train, seed=seed, progress=False), {}))
    variants.append(("reg_covar 3e-2", train_symbols(train, reg_covar=3e-2, progress=False), {}))
    variants.append(("5 mixtures", train_symbols(train, n_mix=5, reg_covar=REG_COVAR, progress=False), {}))
    print(f"{'variant':<28}{'recognition %':>14}{'view 1 %':>10}{'view 2 %':>10}{'view 3 %':>10}{'joint deg':>11}")
    for name, syms, kw in variants:
        m = run(syms, **kw)
        pv = [100 * m["per_view"][str(v)]["recognition_rate"] for v in range(3)]
        print(f"{name:<28}{100 * m['recognition_rate']:>14.1f}{pv[0]:>10.1f}{pv[1]:>10.1f}{pv[2]:>10.1f}"
              f"{m['joint_angle_error_deg']:>11.2f}", flush=True)

    # the mirrored-pose hypothesis on 3 random views with 1 px noise
    rviews, _ = parse_views("random:3", h, cam, seed=0)
    ritems = observe_dataset(test, rviews, h, cam, noise_px=1.0, seed=0)
    mim = Mimesis(bundled, h, cam, noise_px=1.0, conversion="unscented", seed=0)
    res = mim.imitate_batch([it["uv"] for it in ritems], [it["visible"] for it in ritems], strategy="I")
    tried = sum(bool(r.diagnostics.get("pose_mirror_tried")) for r in res)
    chosen = sum(bool(r.diagnostics.get("pose_mirror_chosen")) for r in res)
    print(f"\nrandom:3 views, 1 px: mirrored pose tried for {tried} of {len(res)} sequences, chosen for {chosen}")


if __name__ == "__main__":
    main()
