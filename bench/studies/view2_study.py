"""Study: what moves recognition in the paper's second view (the occluded back view from above).

`torchmimesis simulate` (synthetic nine motions, paper views, no noise, Strategy I) loses every
miss in the second paper view. This script reruns that evaluation under variants of the
recognizer and of training, and prints one table: overall and per-view recognition and the
conditioned joint-angle error. Then, for 3 random views with 1 px noise, how often the mirrored
pose hypothesis is tried and chosen.

Last, an exemplar baseline that knows the exact projection and occlusion: every training pattern
rendered in each paper view by `observe` (no noise), and each test observation labelled by its
nearest one under dynamic time warping (frame cost: the mean over markers of the pixel distance,
capped at 40 px, where both see the marker, 40 px where only one does, 0 where neither does). It
shows how much of the second view's information an HMM could use at all.

Two variants are options that `Mimesis` does not offer, re-created here by subclassing its
stages: the visibility term weighted 3x (a :class:`~torchmimesis.view.ViewModel` whose
``visibility_log_prob`` is scaled) and broader recognition emissions (``recognition_noise_px``:
the symbols' log-likelihoods, which pick the motion and decide between the pose hypotheses, are
computed with the pixel noise raised to that value, while the Viterbi path and the conditioned
generation keep the measurement noise).

Run:  python bench/studies/view2_study.py            (about 6-9 minutes on 2 CPU cores)
"""
from __future__ import annotations

import numpy as np
import torch

PENALTY_PX = 40.0


def weighted_visibility(weight: float):
    """A ``Mimesis`` whose visibility log-probability counts ``weight`` times (1: the Bernoulli
    model as it is)."""
    from torchmimesis.mimesis import Mimesis
    from torchmimesis.view import ViewModel

    class WeightedVisibility(ViewModel):
        def visibility_log_prob(self, mask):
            term = super().visibility_log_prob(mask)
            return None if term is None else weight * term

    class WeightedMimesis(Mimesis):
        view_model_class = WeightedVisibility

    return WeightedMimesis


def broad_recognition(recognition_noise_px: float):
    """A ``Mimesis`` whose recognition scores (the symbols' forward log-likelihoods) use emissions
    with pixel noise ``recognition_noise_px``, broader than the measurement noise, while the Viterbi
    path and the conditioned generation keep the measurement noise."""
    from torchmimesis.gaussian_scorer import GaussianScorer
    from torchmimesis.inference import forward
    from torchmimesis.mimesis import Mimesis
    from torchmimesis.view import ViewModel, noise_for_strategy

    class BroadRecognition(Mimesis):
        def _broad_view(self, view):
            """The view's model with the extra variance on every scored dim (cached per view)."""
            cache = self.__dict__.setdefault("_broad_views", {})
            hit = cache.get(id(view))
            if hit is not None and hit[0] is view:
                return hit[1]
            base = self.config.scoring_noise_px
            extra = recognition_noise_px ** 2 - base ** 2
            if view.space in ("spherical", "ray"):
                extra *= (noise_for_strategy("II", base, self.camera) / base) ** 2
            vis = (view.log_seen, view.log_hidden) if view.has_visibility else None
            broad = ViewModel(view.symbols, vis, missing=view.missing)
            if extra > 0:
                eye = torch.eye(broad.covars.shape[-1], dtype=broad.covars.dtype, device=broad.covars.device)
                broad.scorer = GaussianScorer(broad.means, broad.covars + extra * eye, circular=broad.circular)
            cache[id(view)] = (view, broad)
            return broad

        def _forward_all(self, scored):
            for e in scored:
                if e.loglik is None:
                    _, log_b = self._broad_view(e.view)(e.x, e.mask, e.lengths)
                    _, e.loglik = forward(log_b, self.log_pi, self.log_A, e.lengths, return_alpha=False)
            return 0.0

    return BroadRecognition


def _mirrored(theta):
    """A joint trajectory ``[T, 20]`` mirrored left-right: the sides swapped in the anatomical
    joint table of ``synthetic.semantic_to_columns`` (same meaning on both sides)."""
    from torchmimesis.synthetic import _SEMANTIC_SIGN, semantic_to_columns

    sign = torch.tensor(_SEMANTIC_SIGN, dtype=theta.dtype)
    return semantic_to_columns((theta.reshape(theta.shape[0], 2, 10) * sign).flip(1))


def dtw_distances(A, B, penalty=PENALTY_PX):
    """Length-normalized DTW distances ``[len(A), len(B)]`` between observations ``(uv [T, K, 2],
    visible [T, K])`` (NumPy arrays), all of B at once for each item of A."""
    TB = max(b[0].shape[0] for b in B)
    UB = np.zeros((len(B), TB, B[0][0].shape[1], 2), np.float32)
    VB = np.zeros((len(B), TB, B[0][0].shape[1]), bool)
    nB = np.array([b[0].shape[0] for b in B])
    for j, (u, v) in enumerate(B):
        UB[j, : u.shape[0]], VB[j, : u.shape[0]] = u, v
    out = np.empty((len(A), len(B)))
    for i, (u, v) in enumerate(A):
        Ta = u.shape[0]
        both = v[None, :, None, :] & VB[:, None, :, :]  # [nB, Ta, TB, K]
        d = np.linalg.norm(u[None, :, None] - UB[:, None], axis=-1)
        C = (np.where(both, np.minimum(d, penalty), 0.0) + penalty * (v[None, :, None, :] ^ VB[:, None])).mean(-1)
        D = np.full((len(B), Ta + 1, TB + 1), np.inf)
        D[:, 0, 0] = 0.0
        for a in range(1, Ta + 1):
            for b in range(1, TB + 1):
                D[:, a, b] = C[:, a - 1, b - 1] + np.minimum(np.minimum(D[:, a - 1, b], D[:, a, b - 1]), D[:, a - 1, b - 1])
        out[i] = D[np.arange(len(B)), Ta, nB] / (Ta + nB)
    return out


def main():
    from torchmimesis.camera import Camera
    from torchmimesis.kinematics import Humanoid
    from torchmimesis.mimesis import Mimesis
    from torchmimesis.simulate import evaluate, observe_dataset
    from torchmimesis.training import (BUNDLED_CONFIG, bundled_config, load_dataset, load_or_train,
                                       split_dataset, train_symbols)
    from torchmimesis.viewpoints import parse_views

    torch.manual_seed(0)
    h, cam = Humanoid.default(), Camera.default()
    train, test = split_dataset(load_dataset(None), BUNDLED_CONFIG["train_fraction"], seed=0)
    bundled, _ = load_or_train(bundled_config(train), train, progress=False)
    views, _ = parse_views("paper", h, cam, seed=0)
    items = observe_dataset(test, views, h, cam, noise_px=0.0, seed=0)

    def run(symbols, cls=Mimesis, **kw):
        mim = cls(symbols, h, cam, noise_px=0.0, conversion=kw.pop("conversion", "unscented"), seed=0, **kw)
        for it in items:
            it.pop("T_est", None)
            it.pop("results", None)
        return evaluate(mim, items, ["I"], progress=False)["I"]

    variants = [
        ("default (bundled symbols)", bundled, {}),
        ("no visibility evidence", bundled, {"visibility_evidence": False}),
        ("visibility weight 3", bundled, {"cls": weighted_visibility(3.0)}),
        ("256 visibility samples", bundled, {"visibility_samples": 256}),
        ("Monte Carlo conversion", bundled, {"conversion": "monte_carlo"}),
    ]
    for rn in (8.0, 16.0, 32.0, 64.0):
        variants.append((f"recognition_noise_px {rn:g}", bundled, {"cls": broad_recognition(rn)}))
    for seed in (1, 2, 3):
        variants.append((f"EM seed {seed}", train_symbols(train, seed=seed, progress=False), {}))
    variants.append(("reg_covar 3e-2", train_symbols(train, reg_covar=3e-2, progress=False), {}))
    variants.append(("5 mixtures", train_symbols(train, n_mix=5, progress=False), {}))
    mirrored = {k: v + [_mirrored(th) for th in v] for k, v in train.items()}
    variants.append(("+ left-right mirror images", train_symbols(mirrored, progress=False), {}))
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
    out = sum(bool(r.diagnostics.get("pose_mirror_screened_out")) for r in res)
    print(f"\nrandom:3 views, 1 px: mirrored pose plausible for {tried} of {len(res)} sequences, screened out "
          f"for {out}, chosen for {chosen}")

    # the exemplar baseline: 1-NN under DTW against the training patterns rendered in the same view
    from torchmimesis.occlusion import observe

    print("\n1-NN DTW against the rendered training patterns (exemplar baseline); 'no arms': the elbow and "
          "wrist markers left out of both sides:")
    arms = [h.marker_names.index(n) for n in ("l_elbow", "r_elbow", "l_wrist", "r_wrist")]

    def no_arms(u, w):
        w = w.copy()
        w[:, arms] = False
        return u, w

    for v, T in enumerate(views):
        tr = [(k, *[t.numpy() for t in observe(h, th, T, cam)]) for k, seqs in train.items() for th in seqs]
        te = [it for it in items if int(it["view"]) == v]
        obs = [(it["uv"].numpy(), it["visible"].numpy()) for it in te]
        for tag, f in (("all markers", lambda u, w: (u, w)), ("no arms", no_arms)):
            dist = dtw_distances([f(*o) for o in obs], [f(u, w) for _, u, w in tr])
            pred = [tr[int(j)][0] for j in dist.argmin(1)]
            ok = sum(p == it["label"] for p, it in zip(pred, te))
            sq = [p == "squat" for p, it in zip(pred, te) if it["label"] == "squat"]
            miss = ", ".join(f"{it['label']} -> {p}" for p, it in zip(pred, te) if p != it["label"]) or "none"
            print(f"  view {v + 1}, {tag:<11}: {ok} / {len(te)} ({100 * ok / len(te):.1f} %), squats {sum(sq)} / "
                  f"{len(sq)}; misses: {miss}", flush=True)


if __name__ == "__main__":
    main()
