"""Study: how the mirrored-pose screen of `Mimesis` was set, on the training split only.

The planar static markers leave a mirrored pose that reprojects them about as well; `imitate`
scores it in full only when its bag-of-frames score (the sum over every `stride`-th frame of the
best state's log emission, `Mimesis.bag_score`) is at least the kept pose's. This
script observes the *training* patterns of `torchmimesis simulate` (never the test split) from 3
random views (seed 7) with 1 px noise and, for every sequence whose mirror is plausible, compares
the full decision (the best symbol's forward log-likelihood under each pose) with the screen for
each strategy, screening space and stride. A "lost" mirror is one that wins in full but that the
screen would drop; the last column says whether those losses had the better yaw.

Run:  python bench/studies/mirror_screen.py          (about 7 minutes on 2 CPU cores)
"""
from __future__ import annotations


def main():
    from torchmimesis.camera import Camera
    from torchmimesis.kinematics import Humanoid
    from torchmimesis.mimesis import Mimesis
    from torchmimesis.rigid import yaw_error_deg
    from torchmimesis.sequence_pose import mirror_hypotheses
    from torchmimesis.simulate import observe_dataset
    from torchmimesis.training import BUNDLED_CONFIG, bundled_config, load_dataset, load_or_train, split_dataset
    from torchmimesis.viewpoints import parse_views

    h, cam = Humanoid.default(), Camera.default()
    train, _test = split_dataset(load_dataset(None), BUNDLED_CONFIG["train_fraction"], seed=0)
    syms, _ = load_or_train(bundled_config(train), train, progress=False)
    views, _ = parse_views("random:3", h, cam, seed=7)
    items = observe_dataset(train, views, h, cam, noise_px=1.0, seed=7)
    mim = Mimesis(syms, h, cam, noise_px=1.0, conversion="unscented", seed=0)
    strides = (2, 3, 4, 6)
    rows = []
    for it in items:
        u, v = it["uv"], it["visible"]
        T0 = mim.estimate_poses([u], [v])[0][0]
        hyps, _ = mirror_hypotheses([T0], [u], [v], h, cam, noise_px=1.0)
        if not hyps:
            continue  # the mirror is not plausible: imitate never tries it
        T1 = hyps[0][1]
        rec = {"better_yaw": float(yaw_error_deg(T1, it["T_CD"])) < float(yaw_error_deg(T0, it["T_CD"]))}
        for s in ("I", "II", "ray"):
            full = [float(mim.imitate_batch([u], [v], strategy=s, T_CD=[Tp])[0].scores.max()) for Tp in (T0, T1)]
            rec[s] = full[1] > full[0]  # the mirror wins the full comparison
        for space in ("I", "II", "ray"):
            for k in strides:
                x, m = mim.observation_features(u[::k], v[::k], space)
                rec[space, k] = mim.bag_score(x, m, T1, space) - mim.bag_score(x, m, T0, space)
        rows.append(rec)
    print(f"{len(items)} training sequences (3 random views, 1 px), mirror plausible for {len(rows)}")
    print(f"{'strategy':<9}{'screen in':<10}{'stride':>7}{'mirror wins':>12}{'min margin of wins':>20}"
          f"{'screened out':>14}{'lost':>6}  lost had the better yaw")
    for s in ("I", "II", "ray"):
        wins = [r for r in rows if r[s]]
        for space in dict.fromkeys((s, "ray", "I")):
            for k in strides:
                lost = [r for r in wins if r[space, k] < 0]
                margin = min((r[space, k] for r in wins), default=float("nan"))
                print(f"{s:<9}{space:<10}{k:>7}{len(wins):>12}{margin:>20.1f}"
                      f"{sum(r[space, k] < 0 for r in rows):>14}{len(lost):>6}  "
                      f"{[r['better_yaw'] for r in lost]}", flush=True)


if __name__ == "__main__":
    main()
