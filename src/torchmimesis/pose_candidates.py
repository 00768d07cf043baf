"""The pose candidates of a batch of sequences, scored view by view, and the one kept for each.

Each sequence has its estimated pose and, where the planar ambiguity makes it plausible, the
mirrored pose (:func:`torchmimesis.sequence_pose.mirror_hypotheses`). Candidates that share a
view are scored in one batch (:func:`_score_views`); a mirror is first screened by a
bag-of-frames score (:func:`_screen_mirrors`, which compares bounds first: the mirror scored
without its visibility model, above its score, and for Strategy II the kept pose's best states
alone, below its score, so a mirror they rule out costs neither); one forward pass scores every
view's candidates (:func:`_forward_all`) and each sequence keeps the candidate whose best symbol
explains it better (:func:`_score_candidates`). Only the winners are decoded
(:func:`torchmimesis.imitation._imitations`).

The functions that need the recognizer's views take the :class:`~torchmimesis.mimesis.Mimesis`
(``mim``) and go through its methods (``view``, ``bag_score``, ``_bag_lower_bound``,
``_forward_all``), so a subclass that changes one of those changes what is scored here.
"""
from __future__ import annotations

import dataclasses
import time
from typing import Sequence

import torch
from torch import Tensor

from .checks import check_float_tensor
from .inference import log_likelihood
from .sequence_pose import mirror_hypotheses
from .view import ViewModel

__all__ = ["Candidates", "ScoredView", "emissions", "bag_of_frames"]


@dataclasses.dataclass
class Candidates:
    """The pose candidates of B sequences and what became of them.

    Attributes:
        pairs: ``(sequence index, T_CD [4, 4])`` per candidate: the B estimates first (candidate
            ``i`` is sequence ``i``'s), then the mirrored poses.
        n_sequences: B.
        static_rms: sequence -> reprojection RMS (px) of its static markers, where mirrors were tried.
        screened_out: the sequences whose mirror the bag-of-frames screen ruled out.
        chosen: the candidate kept for each sequence (``[B]``, filled by :func:`_score_candidates`).
    """

    pairs: list
    n_sequences: int
    static_rms: dict = dataclasses.field(default_factory=dict)
    screened_out: set = dataclasses.field(default_factory=set)
    chosen: list = dataclasses.field(default_factory=list)

    @property
    def mirrors(self) -> list:
        """The indices of the mirrored candidates."""
        return list(range(self.n_sequences, len(self.pairs)))

    @property
    def mirror_tried(self) -> set:
        """The sequences that have a mirrored candidate."""
        return {self.pairs[c][0] for c in self.mirrors}


@dataclasses.dataclass
class ScoredView:
    """The candidates of one view scored together: what the decoder reuses for the winners.

    Attributes:
        key: the view's key (:meth:`~torchmimesis.view.ViewCache.key`); members: its C candidates;
        view: its :class:`~torchmimesis.view.ViewModel`; hit: whether it came from the cache;
        t_conv: seconds its conversion took; x, mask: ``[C, T, D]`` the scored features;
        lengths: ``[C]``; comp: ``[C, T, K, N, M]`` and log_b: ``[C, T, K, N]`` log emissions;
        loglik: ``[C, K]`` once the forward pass ran; t_score: seconds of scoring.
    """

    key: tuple
    members: list
    view: ViewModel
    hit: bool
    t_conv: float
    x: Tensor
    mask: Tensor
    lengths: Tensor
    comp: Tensor
    log_b: Tensor
    loglik: Tensor | None = None
    t_score: float = 0.0


def _candidates(poses: list, seqs: list, mirrors: bool, humanoid, camera, noise_px: float) -> Candidates:
    """Each sequence's pose ``poses[i] [4, 4]`` and, with ``mirrors``, the mirrored pose of the
    planar ambiguity where it reprojects the static markers of ``seqs[i] = (uv [T, K, 2],
    visible [T, K])`` about as well."""
    cand = Candidates([(i, T) for i, T in enumerate(poses)], len(poses))
    if mirrors:
        hyps, rms = mirror_hypotheses(poses, [u for u, _ in seqs], [v for _, v in seqs], humanoid, camera,
                                      noise_px=noise_px)
        cand.pairs += hyps
        cand.static_rms = dict(enumerate(rms))
    return cand


def emissions(view: ViewModel, x: Tensor, mask: Tensor, lengths: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Features ``x`` / ``mask [B, T, D0]`` (the strategy's space) scored under ``view``:
    ``(x, mask [B, T, D], comp [B, T, K, N, M], log_b [B, T, K, N])``, the features reduced to
    the scored dims (:meth:`ViewModel.select <torchmimesis.view.ViewModel.select>`, whose checks
    and the model's name a bad ``x``, ``mask`` or ``lengths``)."""
    x, mask = view.select(x, mask)
    comp, log_b = view(x, mask, lengths)
    return x, mask, comp, log_b


def bag_of_frames(log_b: Tensor) -> float:
    """``sum_t max_{k, n} log_b[t, k, n]`` of ``log_b [T, K, N]`` (nats): each frame's best state
    over every symbol, summed.

    Raises:
        TypeError: ``log_b`` not a float tensor. ValueError: not 3-D, or no frame or state.
    """
    check_float_tensor(log_b, "log_b", ndim=3, shape="[T, K, N]")
    if log_b.numel() == 0:
        raise ValueError(f"log_b must have at least one frame and one state, got shape {list(log_b.shape)}")
    return float(log_b.flatten(1).max(-1).values.sum())


def _score_views(mim, pairs: list, members: Sequence[int], feats: list, strategy: str, out: list, where: dict) -> None:
    """Emissions of the candidates ``members`` of ``pairs``, those that share a view in one batch,
    appended to ``out`` as :class:`ScoredView` (``where``: candidate -> (entry, row)).
    ``feats[i]`` are sequence ``i``'s ``(x [T_i, D0], mask [T_i, D0])``. The forward pass runs
    later, once for every view (:func:`_forward_all`)."""
    by_view: dict = {}
    for c in members:
        by_view.setdefault(mim.views.key(pairs[c][1]), []).append(c)
    for key, group in by_view.items():
        t1 = time.perf_counter()
        view, _, hit = mim.view(pairs[group[0]][1], strategy)
        t_conv = time.perf_counter() - t1
        t2 = time.perf_counter()
        fm = [feats[pairs[c][0]] for c in group]
        Lm = torch.tensor([f[0].shape[0] for f in fm], dtype=torch.long, device=mim.device)
        x = torch.zeros(len(group), int(Lm.max()), fm[0][0].shape[-1], dtype=mim.dtype, device=mim.device)
        m = torch.zeros(x.shape, dtype=torch.bool, device=mim.device)
        for j, (xf, mf) in enumerate(fm):
            x[j, : xf.shape[0]] = xf
            m[j, : mf.shape[0]] = mf
        x, m, comp, log_b = emissions(view, x, m, Lm)
        for j, c in enumerate(group):
            where[c] = (len(out), j)
        out.append(ScoredView(key, group, view, hit, t_conv, x, m, Lm, comp, log_b,
                              t_score=time.perf_counter() - t2))


def _screen_mirrors(mim, pairs: list, mirrors: list, seqs: list, feats: list, strategy: str, scored: list,
                   where: dict) -> tuple[list, set]:
    """The mirrors that pass the bag-of-frames screen, and the sequences whose mirror did not.

    On every ``mirror_screen_stride``-th frame, a mirror passes where its :meth:`bag_score
    <torchmimesis.mimesis.Mimesis.bag_score>` is at least the kept pose's (in the strategy's
    space; ray space for "II"). ``scored`` / ``where`` hold the kept poses' full scoring."""
    st = mim.config.mirror_screen_stride
    if st == 0 or not mirrors:
        return mirrors, set()
    space = "ray" if strategy == "II" else strategy
    keep, screened_out = [], set()
    for c in mirrors:
        i, T1 = pairs[c]
        e, j = where[i]
        kept_log_b = scored[e].log_b[j, : int(scored[e].lengths[j]): st]
        if space == strategy:  # the kept pose's every st-th frame, from its full scoring
            s0 = bag_of_frames(kept_log_b)
            xs, ms = feats[i][0][::st], feats[i][1][::st]
        else:
            u, v = seqs[i]
            xs, ms = mim.observation_features(u[::st].to(mim.device), v[::st].to(mim.device), space)
            s0 = None
        # first the score without the mirror's visibility model, an upper bound (by more than
        # the round-off of the visibility term): below the kept pose's, the mirror is out
        # without building that model
        bound = mim.bag_score(xs, ms, T1, space, visibility=False)
        if s0 is None:
            # the kept pose in the screen's space: first a lower bound from the states that
            # explain its frames best in the strategy's own scoring, converted alone
            lb = mim._bag_lower_bound(xs, ms, pairs[i][1], space, kept_log_b)
            if lb is not None and bound + 1e-6 * (1.0 + abs(lb)) < lb - 1e-6 * (1.0 + abs(lb)):
                screened_out.add(i)
                continue
            s0 = mim.bag_score(xs, ms, pairs[i][1], space)
        if bound + 1e-6 * (1.0 + abs(s0)) < s0 or mim.bag_score(xs, ms, T1, space) < s0:
            screened_out.add(i)
        else:
            keep.append(c)
    return keep, screened_out


def _bag_lower_bound(views, x: Tensor, mask: Tensor, T_CD: Tensor, space: str, log_b: Tensor) -> float | None:
    """A lower bound of the bag-of-frames score of ``x`` / ``mask [T, D]`` under the view ``T_CD``
    in ``space``: each frame's best state among the states that are best on some frame of
    ``log_b [T, K, N]`` (the same frames scored in another space), those states' Gaussians
    converted alone by ``views`` (a :class:`~torchmimesis.view.ViewCache`; None where they
    cannot be: :meth:`~torchmimesis.view.ViewCache.state_model`)."""
    states = torch.unique(log_b.flatten(1).argmax(-1))
    view = views.state_model(T_CD, space, states)
    if view is None:
        return None
    L = torch.tensor([x.shape[0]], dtype=torch.long, device=views.device)
    _, _, _, lb = emissions(view, x.unsqueeze(0), mask.unsqueeze(0), L)
    return bag_of_frames(lb[0])


def _forward_all(scored: list, log_pi: Tensor, log_A: Tensor) -> float:
    """One forward pass (log-likelihoods only, under ``log_pi [K, N]``, ``log_A [K, N, N]``) over
    every scored view's candidates that have none yet (sets their ``loglik [C, K]``); returns
    the seconds per candidate."""
    t2 = time.perf_counter()
    pending = [e for e in scored if e.loglik is None]
    if pending:
        Tm = max(e.log_b.shape[1] for e in pending)
        lb_all = torch.cat([torch.nn.functional.pad(e.log_b, (0, 0, 0, 0, 0, Tm - e.log_b.shape[1]))
                            for e in pending])
        ll_all = log_likelihood(lb_all, log_pi, log_A, torch.cat([e.lengths for e in pending]))
        start = 0
        for e in pending:
            e.loglik = ll_all[start:start + e.log_b.shape[0]]
            start += e.log_b.shape[0]
    return (time.perf_counter() - t2) / max(sum(len(e.members) for e in scored), 1)


def _score_candidates(mim, cand: Candidates, seqs: list, feats: list, strategy: str) -> list:
    """Score every candidate of ``cand`` and keep, for each sequence, the one whose best symbol
    explains it better (``cand.chosen``; ``cand.screened_out`` the mirrors the screen ruled out).
    ``feats[i]`` are sequence ``i``'s features in the strategy's space. Returns the
    :class:`ScoredView` list (every candidate's emissions and log-likelihoods, the forward pass's
    time shared out to ``t_score``)."""
    B = cand.n_sequences
    scored: list = []
    where: dict = {}
    _score_views(mim, cand.pairs, range(B), feats, strategy, scored, where)  # the mirror screen reads these
    mirrors, cand.screened_out = _screen_mirrors(mim, cand.pairs, cand.mirrors, seqs, feats, strategy, scored,
                                                where)
    _score_views(mim, cand.pairs, mirrors, feats, strategy, scored, where)
    t_fw = mim._forward_all(scored)
    best = {}
    for e in scored:
        e.t_score += t_fw * len(e.members)
        for c, ll in zip(e.members, e.loglik.max(-1).values.tolist()):
            best[c] = ll
    cand.chosen = list(range(B))
    for c in mirrors:
        i = cand.pairs[c][0]
        if best[c] > best[cand.chosen[i]]:
            cand.chosen[i] = c
    return scored
