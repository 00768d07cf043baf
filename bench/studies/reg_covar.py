"""Study: choosing the EM covariance regularization on a validation split (no test data).

The training split of ``torchmimesis simulate`` (a seeded two-thirds of each motion's patterns)
is split again (seed 1) into a fitting part (two-thirds) and a validation part; proto-symbols are
trained on the fitting part for each ``reg_covar`` and the validation patterns are observed and
imitated (Strategy I, unscented conversion) from the chosen views. Prints one table:
recognition rate and conditioned joint-angle error per ``reg_covar``. The test split of
``simulate`` is never touched, so the value chosen here (``training.REG_COVAR``) is not fitted to
the figures ``simulate`` reports.

Run:  python bench/studies/reg_covar.py                              # synthetic, paper views, no noise
      python bench/studies/reg_covar.py --data path/to/mdb --views random:5 --noise-px 1
"""
from __future__ import annotations

import argparse

import torch


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=None, help="a .beh motion folder (default: the synthetic nine motions)")
    ap.add_argument("--views", default="paper", help="'paper' or 'random:N' (default paper)")
    ap.add_argument("--noise-px", type=float, default=0.0)
    ap.add_argument("--values", default="1e-3,3e-3,1e-2,3e-2", help="comma-separated reg_covar values")
    args = ap.parse_args(argv)

    from torchmimesis.camera import Camera
    from torchmimesis.kinematics import Humanoid
    from torchmimesis.mimesis import Mimesis
    from torchmimesis.simulate import evaluate, observe_dataset
    from torchmimesis.training import load_dataset, split_dataset, train_symbols
    from torchmimesis.viewpoints import parse_views

    torch.manual_seed(0)
    h, cam = Humanoid.default(), Camera.default()
    ds = load_dataset(args.data, seed=0)
    train, _test = split_dataset(ds, 2.0 / 3.0, seed=0)  # simulate's split; _test is not used
    fit, val = split_dataset(train, 2.0 / 3.0, seed=1)
    views, vname = parse_views(args.views, h, cam, seed=1)
    items = observe_dataset(val, views, h, cam, noise_px=args.noise_px, seed=1)
    print(f"data {args.data or 'synthetic'}: {sum(len(v) for v in fit.values())} fitting patterns, "
          f"{len(items)} validation sequences ({vname} views, noise {args.noise_px:g} px)")
    print(f"{'reg_covar':>10}{'recognition %':>15}{'joint err deg':>15}")
    for reg in (float(v) for v in args.values.split(",")):
        syms = train_symbols(fit, reg_covar=reg, progress=False)
        mim = Mimesis(syms, h, cam, noise_px=args.noise_px, conversion="unscented", seed=0)
        for it in items:
            it.pop("T_est", None)
            it.pop("results", None)
        m = evaluate(mim, items, ["I"], progress=False)["I"]
        print(f"{reg:>10g}{100 * m['recognition_rate']:>15.1f}{m['joint_angle_error_deg']:>15.2f}", flush=True)


if __name__ == "__main__":
    main()
