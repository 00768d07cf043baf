"""The result of an imitation (:class:`Imitation`) and the decoding of the kept candidates into
results: the Viterbi path under the recognized symbol, the generated joint angles
(:class:`~torchmimesis.decode.Decoder`) and each result's diagnostics."""
from __future__ import annotations

import dataclasses
import time

import torch
from torch import Tensor

from .decode import Decoder
from .pose_candidates import Candidates

__all__ = ["Imitation"]


@dataclasses.dataclass
class Imitation:
    """The result of :meth:`Mimesis.imitate` for one sequence.

    Attributes:
        label: name of the recognized proto-symbol.
        index: its index in ``symbols.names``.
        scores: ``[K]`` log-likelihood of the observation under every symbol.
        states: ``[T]`` Viterbi state path under the recognized symbol.
        joint_angles: ``[T, J]`` generated joint angles: the conditional mean given the observed
            markers (per mixture component, responsibility-weighted), optionally smoothed.
        joint_angles_paper: ``[T, J]`` the paper's output: each path state's joint-space
            mixture mean.
        T_CD: ``[4, 4]`` the demonstrator pose estimated from the static markers.
        diagnostics: dict (strategy, frames used by the pose, reprojection RMS, cache hit,
            what became of the mirrored pose, timings).
        body: the demonstrator's estimated body (``body_fit``, or a known height:
            :func:`torchmimesis.body_fit.estimate_bodies`): ``humanoid``, ``segments``,
            ``ratios``, ``fitted``, ``scale``, ``height_m``, ``from``, ...; one camera cannot tell
            scale from distance, so ``scale`` is None and ``humanoid`` and ``T_CD`` are in units
            of the body divided by its unknown scale unless a height is known. None without
            either (the model body, and ``T_CD`` in its units).
    """

    label: str
    index: int
    scores: Tensor
    states: Tensor
    joint_angles: Tensor
    joint_angles_paper: Tensor
    T_CD: Tensor
    diagnostics: dict = dataclasses.field(default_factory=dict)
    body: dict | None = None


def _diagnostics(pose_diag: dict, e, row: int, cand: Candidates, strategy: str, t_pose: float, t_run: float,
                log_likelihood: float) -> dict:
    """The diagnostics of the candidate ``e.members[row]`` of the scored view ``e``
    (:class:`~torchmimesis.pose_candidates.ScoredView`): its pose's (``pose_diag``), the view
    (key, cache hit, space), the timings (``t_pose`` per sequence, ``t_run`` per view) and what
    became of the sequence's mirrored pose."""
    c = e.members[row]
    i = cand.pairs[c][0]
    d = dict(pose_diag)
    d.update({"strategy": strategy, "view_key": e.key, "cache_hit": e.hit, "space": e.view.space,
              "seconds_pose": t_pose, "seconds_conversion": e.t_conv,
              "seconds_recognition_generation": t_run / len(e.members), "log_likelihood": log_likelihood})
    if i in cand.static_rms:
        d["pose_rms_px"] = cand.static_rms[i]
    if i in cand.mirror_tried:
        d["pose_mirror_tried"] = True
    if i in cand.screened_out:
        d["pose_mirror_screened_out"] = True
    if c >= cand.n_sequences:
        d["pose_mirror_chosen"] = True
    return d


def _imitations(mim, scored: list, cand: Candidates, pose_diags: list, strategy: str, t_pose: float) -> list:
    """One :class:`Imitation` per sequence from its kept candidate (``cand.chosen``): the scored
    views of :func:`~torchmimesis.pose_candidates._score_candidates` decoded for their winners
    alone, under the recognizer ``mim``'s HMMs (a :class:`~torchmimesis.mimesis.Mimesis`).
    ``pose_diags[i]`` are sequence ``i``'s pose diagnostics; ``t_pose`` the pose's seconds for
    the whole batch."""
    B = cand.n_sequences
    chosen = set(cand.chosen)
    tried = cand.mirror_tried
    results: list = [None] * B
    for e in scored:
        rows = [j for j, c in enumerate(e.members) if c in chosen]
        if not rows:
            continue
        t2 = time.perf_counter()
        sel = torch.tensor(rows, dtype=torch.long, device=mim.device)
        decoder = Decoder(e.view, mim.log_pi, mim.log_A, mim.joint_state_means, mim.config.smoothing)
        loglik = e.loglik[sel]
        index, states, th_c, th_p = decoder(e.x[sel], e.mask[sel], e.lengths[sel], e.comp[sel], e.log_b[sel], loglik)
        t_run = e.t_score + time.perf_counter() - t2
        for j, r_ in enumerate(rows):
            i, Tp = cand.pairs[e.members[r_]]
            L = int(e.lengths[r_])
            d = _diagnostics(pose_diags[i], e, r_, cand, strategy, t_pose / B, t_run, float(loglik[j, index[j]]))
            results[i] = Imitation(label=mim.names[int(index[j])], index=int(index[j]), scores=loglik[j],
                                   states=states[j, :L], joint_angles=th_c[j, :L], joint_angles_paper=th_p[j, :L],
                                   T_CD=Tp, diagnostics=d)
    return results
