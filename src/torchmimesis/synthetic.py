"""The synthetic motion set: the paper's nine motions, generated with seeded variation.

``synthetic_motions(seed=0)`` gives 13-28 patterns of each of walk, raise_arms, dance, kick,
punch, sumo_stomp, squat, throw and bend_forward (54-69 frames at 30 Hz), in the dataset format
of :mod:`torchmimesis.data` (``dict[str, list[Tensor[T_i, 20]]]``, float64 radians, the ``.beh``
column order). Each motion is written per side in anatomical joint values
(:func:`semantic_to_columns` maps them to the 20 columns), with per-pattern variation in
amplitude, timing and style, and clipped to the humanoid's joint limits.
"""
from __future__ import annotations

import math
import numbers

import torch

from .checks import check_float_dtype, check_number
from .data import N_JOINTS

__all__ = ["synthetic_motions", "semantic_to_columns", "MOTIONS", "DEFAULT_PATTERN_COUNTS"]

#: The paper's nine motions, in this order.
MOTIONS = ("walk", "raise_arms", "dance", "kick", "punch", "sumo_stomp", "squat", "throw",
           "bend_forward")

#: Patterns per motion when ``n_patterns`` is None (fixed, 13-28 as in the paper).
DEFAULT_PATTERN_COUNTS = {"walk": 28, "raise_arms": 18, "dance": 15, "kick": 22, "punch": 20,
                          "sumo_stomp": 13, "squat": 25, "throw": 17, "bend_forward": 16}

# Per-side semantic joints (anatomical signs, the same meaning on both sides) -> .beh columns.
# Column reading (verified by rendering the real data, see the URDF header):
#   hip yaw (z), hip roll (x), hip pitch (y, negative = thigh forward), knee (+ = flexed),
#   ankle pitch (+ = toe down), ankle roll, shoulder pitch (y; 0 = arm horizontal forward,
#   +pi/2 hangs, negative = raised), shoulder swing (z of the forward arm: abduction when
#   hanging), shoulder twist (x, along the upper arm), elbow (y, negative = flexed).
YAW, ABD, FLEX, KNEE, PLANT, INV, SHP, SHA, TW, ELB = range(10)
#: column = sign * semantic value; row 0 right side (columns 1-10), row 1 left (11-20).
_SEMANTIC_SIGN = ((-1, -1, -1, 1, 1, -1, 1, -1, 1, -1),
                  (1, 1, -1, 1, 1, 1, 1, 1, -1, -1))
_FPS = 30.0


def semantic_to_columns(sem: torch.Tensor) -> torch.Tensor:
    """Per-side anatomical joint values ``[T, 2, 10]`` (side 0 right, 1 left) -> .beh columns ``[T, 20]``.

    Semantic signs: yaw = external rotation, abduction out, flexion forward, knee flexed,
    ankle toe down, shoulder pitch as the column (pi/2 hangs), shoulder abduction out, twist
    (right column sign), elbow flexed: all positive.
    """
    sign = torch.tensor(_SEMANTIC_SIGN, dtype=sem.dtype, device=sem.device)
    return (sem * sign).reshape(sem.shape[0], 20)


class _Rng:
    """Uniform draws from one torch.Generator (CPU, so results are identical on every machine)."""

    def __init__(self, seed: int):
        self.g = torch.Generator(device="cpu")
        self.g.manual_seed(int(seed))
        self.i = 0  # index of the pattern being drawn (balanced discrete styles, see cycle)

    def cycle(self, options, shift: int = 0):
        """A discrete style that cycles with the pattern index ``i``: ``options[(i + shift * (i // n)) % n]``.

        Every option gets the same share of a motion's patterns and the first ``n`` patterns
        show every option, so a seeded two-thirds training split sees each of them (a random
        choice with weight 0.15 leaves a style with one or two patterns that may all fall in
        the test split). ``shift=1`` for a second choice of the same motion moves it by one
        option every ``n`` patterns, so the two choices run through all their combinations.
        """
        n = len(options)
        return options[(self.i + shift * (self.i // n)) % n]

    def u(self, lo: float, hi: float) -> float:
        return lo + (hi - lo) * float(torch.rand((), generator=self.g, dtype=torch.float64))

    def coin(self, p: float = 0.5) -> bool:
        return float(torch.rand((), generator=self.g, dtype=torch.float64)) < p

    def choice(self, options, weights=None):
        w = torch.tensor(weights if weights is not None else [1.0] * len(options), dtype=torch.float64)
        return options[int(torch.multinomial(w, 1, generator=self.g))]

    def vec(self, n: int, lo: float, hi: float) -> torch.Tensor:
        return lo + (hi - lo) * torch.rand(n, generator=self.g, dtype=torch.float64)


def _smooth(x: torch.Tensor) -> torch.Tensor:
    x = x.clamp(0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _keys(tau: torch.Tensor, times, values) -> torch.Tensor:
    """Smooth (smoothstep) interpolation through keyframes ``(times[i], values[i])``, held outside."""
    out = torch.full_like(tau, float(values[0]))
    for i in range(1, len(times)):
        t0, t1 = float(times[i - 1]), float(times[i])
        w = _smooth((tau - t0) / max(t1 - t0, 1e-6))
        out = out + (float(values[i]) - float(values[i - 1])) * w
    return out


def _bump(tau: torch.Tensor, t0: float, t1: float) -> torch.Tensor:
    """Raised cosine: 0 outside [t0, t1], 1 at its middle."""
    x = ((tau - t0) / max(t1 - t0, 1e-6)).clamp(0.0, 1.0)
    return 0.5 * (1.0 - torch.cos(2.0 * math.pi * x))


def _base_pose(r: _Rng, T: int) -> torch.Tensor:
    """Relaxed standing pose with a per-pattern posture style, ``[T, 2, 10]`` semantic."""
    sem = torch.zeros(T, 2, 10, dtype=torch.float64)
    # one performer: the resting posture varies a little between patterns (narrow ranges, so a
    # limb that a motion does not use stays inside what its training patterns cover)
    yaw, abd, flex, knee = r.u(0.05, 0.25), r.u(0.02, 0.12), r.u(0.0, 0.12), r.u(0.03, 0.15)
    shp, sha, tw, elb = r.u(1.38, 1.55), r.u(0.1, 0.28), r.u(-0.15, 0.15), r.u(0.2, 0.45)
    for side in (0, 1):
        j = lambda lo, hi: r.u(lo, hi)  # small left/right asymmetry  # noqa: E731
        sem[:, side, YAW] = yaw + j(-0.04, 0.04)
        sem[:, side, ABD] = abd + j(-0.02, 0.02)
        sem[:, side, FLEX] = flex + j(-0.03, 0.03)
        sem[:, side, KNEE] = knee + j(-0.03, 0.03)
        sem[:, side, SHP] = shp + j(-0.05, 0.05)
        sem[:, side, SHA] = sha + j(-0.04, 0.04)
        sem[:, side, TW] = tw + j(-0.08, 0.08)
        sem[:, side, ELB] = elb + j(-0.05, 0.05)
    _flat_feet(sem, 0.0)
    return sem


def _flat_feet(sem: torch.Tensor, lean, sides=(0, 1)) -> None:
    """Ankle pitch that keeps a foot flat when the trunk leans forward by ``lean`` (rad)."""
    for s in sides:
        sem[:, s, PLANT] = sem[:, s, FLEX] - sem[:, s, KNEE] - lean


def _stance(sem, front: int, back: int, w: torch.Tensor, flex: float, shin: float, ext: float) -> None:
    """Blend (weight ``w [T]``) into a split stance with both feet flat on the floor.

    The front hip flexes by ``flex`` with its shin ``shin`` rad behind the vertical (negative:
    ahead); the back hip extends by ``ext`` (less if the front leg cannot reach that far) and
    its knee is solved so both ankles are at the same height (thigh = shank length).
    """
    knee_f = flex + shin
    h = math.cos(flex) + math.cos(shin)
    if h >= 2.0 * math.cos(ext):
        ext, kb = math.acos(min(h / 2.0, 1.0)), 0.0
    else:
        kb = math.acos(max(-1.0, min(1.0, h - math.cos(ext)))) - ext
    for side, (f, k) in ((front, (flex, knee_f)), (back, (-ext, kb))):
        sem[:, side, FLEX] = sem[:, side, FLEX] * (1 - w) + f * w
        sem[:, side, KNEE] = sem[:, side, KNEE] * (1 - w) + k * w
    _flat_feet(sem, 0.0, sides=(front, back))
    sem[:, back, PLANT] = sem[:, back, PLANT].clamp(min=-0.6)  # the back heel comes up


def _gen_walk(r, T, tau, sec):
    sem = _base_pose(r, T)
    f = r.u(0.55, 0.9)  # gait cycles per second
    phi = r.u(0.0, 2 * math.pi)
    march = r.u(0.55, 1.0)  # 1 = stepping in place (the base is fixed), 0 = walking swing
    a_hip, a_arm = r.u(0.75, 1.4), r.u(0.25, 0.8)
    a_knee = a_hip * r.u(1.1, 1.5)
    elb0 = r.u(0.15, 0.7)
    for s in (0, 1):
        ph = 2 * math.pi * f * sec + phi + s * math.pi
        lift = torch.sin(ph).clamp(min=0.0) ** 1.5
        swing = torch.sin(ph)
        sem[:, s, FLEX] += march * a_hip * lift + (1 - march) * a_hip * 0.45 * swing
        sem[:, s, KNEE] += (march * a_knee * lift
                            + (1 - march) * a_knee * 0.6 * torch.sin(ph + 0.6).clamp(min=0.0) ** 1.3)
        # stance foot flat; the swinging foot hangs toe-down a little
        sw = march * lift + (1 - march) * torch.sin(ph + 0.6).clamp(min=0.0)
        sem[:, s, PLANT] = (1 - sw) * (sem[:, s, FLEX] - sem[:, s, KNEE]) + sw * r.u(0.0, 0.35)
        # the arm swings with the opposite leg: forward (smaller pitch) when that leg lifts
        sem[:, s, SHP] = sem[:, s, SHP] + a_arm * torch.sin(ph)
        sem[:, s, ELB] = elb0 + 0.5 * a_arm * (1 - torch.sin(ph)) / 2 + r.u(-0.1, 0.1)
    return sem


def _gen_raise_arms(r, T, tau, sec):
    sem = _base_pose(r, T)
    two = r.cycle([False, True])
    peak = r.u(-1.6, -0.95)
    sha = r.u(0.0, 0.9)
    elb_peak = r.u(0.0, 0.4)
    lean = r.u(0.05, 0.55)
    if two:
        a = r.u(0.03, 0.1)
        m = r.u(0.45, 0.55)
        env = _keys(tau, [a, a + 0.15, m - 0.08, m, m + 0.15, 0.9, 0.98], [0, 1, 1, 0.15, 1, 1, 0])
    else:
        a, b = r.u(0.05, 0.25), r.u(0.75, 0.97)
        rise = r.u(0.15, 0.3)
        env = _keys(tau, [a, a + rise, b - rise * 0.8, b], [0, 1, 1, 0])
    for s in (0, 1):
        lag = r.u(-0.03, 0.03)
        e = torch.roll(env, int(lag * T))
        shp0 = sem[:, s, SHP].clone()
        sem[:, s, SHP] = shp0 + (peak + r.u(-0.1, 0.1) - shp0) * e
        sem[:, s, SHA] = sem[:, s, SHA] + (sha - sem[:, s, SHA]) * e
        mid = 4 * e * (1 - e)  # elbows bend on the way up
        sem[:, s, ELB] = sem[:, s, ELB] * (1 - e) + elb_peak * e + r.u(0.0, 0.6) * mid
        sem[:, s, FLEX] = sem[:, s, FLEX] - lean * e  # hips extend: the trunk leans back
    _flat_feet(sem, -lean * env)
    sem[:, :, PLANT] = sem[:, :, PLANT] * 0.3
    return sem


def _arms_on_hips(r, sem, amount=1.0):
    for s in (0, 1):
        sem[:, s, SHP] = r.u(2.0, 2.45)
        sem[:, s, SHA] = r.u(0.6, 0.95)
        sem[:, s, TW] = r.u(-0.9, -0.35)
        sem[:, s, ELB] = r.u(1.55, 1.95)


def _gen_dance(r, T, tau, sec):
    sem = _base_pose(r, T)
    style = r.cycle(["hips", "out"])
    if style == "hips":
        _arms_on_hips(r, sem)
    elif style == "out":
        for s in (0, 1):
            sem[:, s, SHP] = r.u(0.9, 1.4)
            sem[:, s, SHA] = r.u(0.8, 1.2)
            sem[:, s, ELB] = r.u(0.2, 0.9)
    n = r.choice([2, 3, 4], [0.35, 0.45, 0.2])
    first = 0 if r.coin() else 1
    a_flex, a_knee0 = r.u(0.8, 1.6), r.u(0.1, 1.0)
    t0 = r.u(0.02, 0.12)
    dur = (0.98 - t0) / n
    bounce = r.u(0.05, 0.35)
    f_b = n / (T / _FPS)
    for k in range(n):
        s = (first + k) % 2
        a, b = t0 + k * dur, t0 + (k + 1) * dur
        w = _bump(tau, a, b)
        sem[:, s, FLEX] += a_flex * r.u(0.85, 1.1) * w
        sem[:, s, KNEE] += (a_knee0 + r.u(-0.1, 0.1)) * w
        sem[:, s, PLANT] += r.u(0.2, 0.6) * w
    sup = bounce * (0.5 - 0.5 * torch.cos(2 * math.pi * f_b * sec))
    sem[:, :, KNEE] += sup[:, None]
    sem[:, :, FLEX] += 0.6 * sup[:, None]
    return sem


def _gen_kick(r, T, tau, sec):
    sem = _base_pose(r, T)
    k = r.cycle([0, 1])  # kicking leg: right and left in turn (each side needs training patterns)
    o = 1 - k
    tc = r.u(0.2, 0.38)
    te = tc + r.u(0.08, 0.16)
    tr = te + r.u(0.12, 0.25)
    tend = min(tr + r.u(0.08, 0.2), 0.99)
    flex_c, knee_c = r.u(0.5, 0.95), r.u(1.1, 1.6)
    flex_e, knee_e = r.u(1.2, 1.8), r.u(0.0, 0.35)
    ts = [tc - 0.15, tc, te, tr, tend]
    f0, k0 = float(sem[0, k, FLEX]), float(sem[0, k, KNEE])
    sem[:, k, FLEX] = _keys(tau, ts, [f0, flex_c, flex_e, flex_c * 0.6, f0])
    sem[:, k, KNEE] = _keys(tau, ts, [k0, knee_c, knee_e, knee_c * 0.8, k0])
    sem[:, k, PLANT] = _keys(tau, ts, [0.0, 0.2, r.u(0.3, 0.7), 0.2, 0.0])
    sem[:, k, YAW] = sem[:, k, YAW] - r.u(0.35, 0.8) * _keys(tau, ts, [0, 0.5, 1, 0.5, 0])
    env = _keys(tau, ts, [0, 0.6, 1, 0.6, 0])
    lean = r.u(0.2, 0.5)
    sem[:, o, FLEX] = sem[:, o, FLEX] - lean * env
    sem[:, o, KNEE] = sem[:, o, KNEE] + r.u(0.0, 0.3) * env
    _flat_feet(sem, -lean * env, sides=(o,))
    sem[:, k, SHP] = sem[:, k, SHP] + r.u(0.4, 1.1) * env  # same-side arm back
    sem[:, o, SHP] = sem[:, o, SHP] - r.u(0.6, 1.6) * env  # other arm forward, for balance
    sem[:, k, TW] = sem[:, k, TW] + r.u(0.0, 1.2) * env
    sem[:, :, ELB] = sem[:, :, ELB] + r.u(0.2, 0.9) * env[:, None]
    sem[:, :, SHA] = sem[:, :, SHA] + r.u(0.0, 0.4) * env[:, None]
    return sem


def _gen_punch(r, T, tau, sec):
    sem = _base_pose(r, T)
    p = r.cycle([0, 1])  # punching arm: right and left in turn
    front = 1 - p  # the opposite leg steps forward (orthodox stance)
    step = r.coin(0.5)
    st = _keys(tau, [0.0, r.u(0.1, 0.25)], [0.0, 1.0]) if step else torch.ones_like(tau)
    _stance(sem, front, p, st, r.u(0.4, 1.1), r.u(-0.1, 0.35), r.u(0.15, 0.45))
    sem[:, p, YAW] = sem[:, p, YAW] + r.u(0.2, 0.9) * st
    guard = [(r.u(1.8, 2.25), r.u(0.25, 0.7), r.u(-0.2, 0.4), r.u(1.9, 2.45)) for _ in range(2)]
    for s in (0, 1):
        g = guard[s]
        for j, v in zip((SHP, SHA, TW, ELB), g):
            sem[:, s, j] = sem[:, s, j] + (v - sem[:, s, j]) * _keys(tau, [0.0, 0.12], [0.6, 1.0])
    n = r.cycle([1, 2], shift=1)
    alternate = r.coin(0.5)
    t0 = r.u(0.15, 0.35)
    span = (0.92 - t0) / n
    for i in range(n):
        s = p if (not alternate or i % 2 == 0) else 1 - p
        a = t0 + i * span
        ext = r.u(0.08, 0.14)
        w = _keys(tau, [a, a + ext, a + ext + r.u(0.03, 0.12), a + span * 0.95], [0, 1, 1, 0])
        target = (r.u(-0.55, 0.3), r.u(0.05, 0.45), r.u(-0.7, 0.0), r.u(0.0, 0.25))
        for j, v in zip((SHP, SHA, TW, ELB), target):
            sem[:, s, j] = sem[:, s, j] + (v - sem[:, s, j]) * w
    return sem


def _gen_sumo_stomp(r, T, tau, sec):
    sem = _base_pose(r, T)
    lift = r.cycle([0, 1])
    sup = 1 - lift
    yaw, abd = r.u(0.5, 0.9), r.u(0.25, 0.5)
    flex, knee = r.u(0.7, 1.2), r.u(0.9, 1.5)
    t_in = r.u(0.0, 0.12)
    t_up, t_top = r.u(0.3, 0.42), r.u(0.48, 0.58)
    t_down = t_top + r.u(0.06, 0.1)
    squat = _keys(tau, [t_in, t_in + 0.15], [0.3 if t_in < 0.05 else 0.0, 1.0])
    for s in (0, 1):
        sem[:, s, YAW] = sem[:, s, YAW] + (yaw - sem[:, s, YAW]) * squat
        sem[:, s, ABD] = sem[:, s, ABD] + (abd - sem[:, s, ABD]) * squat
        sem[:, s, FLEX] = sem[:, s, FLEX] + (flex - sem[:, s, FLEX]) * squat
        sem[:, s, KNEE] = sem[:, s, KNEE] + (knee - sem[:, s, KNEE]) * squat
    up = _keys(tau, [t_in + 0.15, t_up, t_top, t_down], [0, 1, 1, 0])
    sem[:, lift, FLEX] += (r.u(1.1, 1.5) - flex) * up
    sem[:, lift, KNEE] += (r.u(0.2, 0.7) - knee) * up
    sem[:, lift, ABD] += (r.u(0.55, 0.75) - abd) * up
    sem[:, lift, YAW] += (r.u(0.8, 1.1) - yaw) * up
    sem[:, sup, FLEX] += (r.u(0.1, 0.4) - flex) * up
    sem[:, sup, KNEE] += (r.u(0.1, 0.4) - knee) * up
    _flat_feet(sem, 0.0, sides=(sup,))
    sem[:, lift, PLANT] = (sem[:, lift, FLEX] - sem[:, lift, KNEE]) * (1 - up) + r.u(0.0, 0.4) * up
    style = r.cycle(["knees", "out"], shift=1)
    for s in (0, 1):
        if style == "knees":  # hands on the knees
            v = (r.u(1.0, 1.4), r.u(0.3, 0.6), r.u(0.1, 0.5))
        else:  # arms out to the sides
            v = (r.u(1.2, 1.6), r.u(0.9, 1.25), r.u(0.1, 0.5))
        for j, val in zip((SHP, SHA, ELB), v):
            sem[:, s, j] = sem[:, s, j] + (val - sem[:, s, j]) * squat
    # the arm on the lifting side rises with the leg, by a continuous amount
    sem[:, lift, SHP] = sem[:, lift, SHP] - r.u(0.0, 0.8) * up
    return sem


def _gen_squat(r, T, tau, sec):
    sem = _base_pose(r, T)
    depth = r.u(0.6, 1.0)
    F = depth * r.u(1.7, 2.45)
    K = F * r.u(0.9, 1.08)
    lean = depth * r.u(0.15, 0.65)
    two = r.cycle([False, False, True], shift=1)
    if two:
        a = r.u(0.03, 0.1)
        env = _keys(tau, [a, a + 0.2, a + 0.25, 0.5, 0.5 + 0.2, 0.75, 0.95], [0, 1, 1, 0.1, 1, 1, 0])
    else:
        a = r.u(0.05, 0.2)
        down = r.u(0.2, 0.35)
        hold = r.u(0.0, 0.12)
        env = _keys(tau, [a, a + down, a + down + hold, min(a + down + hold + r.u(0.25, 0.4), 0.99)],
                    [0, 1, 1, 0])
    yaw, abd = r.u(0.1, 0.5), r.u(0.05, 0.3)
    for s in (0, 1):
        sem[:, s, FLEX] = sem[:, s, FLEX] + (F + r.u(-0.05, 0.05)) * env
        sem[:, s, KNEE] = sem[:, s, KNEE] + (K + r.u(-0.05, 0.05)) * env
        sem[:, s, YAW] = sem[:, s, YAW] + yaw * env
        sem[:, s, ABD] = sem[:, s, ABD] + abd * env
    _flat_feet(sem, lean * env)
    style = r.cycle(["forward", "head", "hips"])
    for s in (0, 1):
        if style == "forward":
            tgt = (r.u(-0.15, 0.45), r.u(0.0, 0.3), None, r.u(0.0, 0.4))
            w = env
        elif style == "head":  # hands behind the head
            tgt = (r.u(-0.1, 0.35), r.u(0.6, 0.95), r.u(-0.4, 0.1), r.u(2.1, 2.45))
            w = torch.ones_like(env)
        elif style == "hips":
            tgt = (r.u(2.0, 2.4), r.u(0.6, 0.95), r.u(-0.9, -0.35), r.u(1.55, 1.95))
            w = torch.ones_like(env)
        else:
            tgt = (float(sem[0, s, SHP]) - lean * r.u(0.6, 1.0), None, None, None)
            w = env
        for j, v in zip((SHP, SHA, TW, ELB), tgt):
            if v is not None:
                sem[:, s, j] = sem[:, s, j] + (v - sem[:, s, j]) * w
    return sem


def _gen_throw(r, T, tau, sec):
    sem = _base_pose(r, T)
    a = r.cycle([0, 1])  # throwing arm: right and left in turn
    o = 1 - a
    t1 = r.u(0.1, 0.2)
    t2 = t1 + r.u(0.2, 0.3)     # wound up
    t3 = t2 + r.u(0.08, 0.14)   # release
    t4 = t3 + r.u(0.1, 0.2)     # follow-through
    t5 = min(t4 + r.u(0.1, 0.25), 0.99)
    ts = [t1, t2, t3, t4, t5]
    shp0, elb0 = float(sem[0, a, SHP]), float(sem[0, a, ELB])
    sem[:, a, SHP] = _keys(tau, ts, [shp0, r.u(-1.35, -0.6), r.u(-0.1, 0.6), r.u(1.2, 1.9), shp0])
    sem[:, a, ELB] = _keys(tau, ts, [elb0, r.u(1.2, 2.0), r.u(0.0, 0.3), r.u(0.3, 0.7), elb0])
    sem[:, a, SHA] = _keys(tau, ts, [float(sem[0, a, SHA]), r.u(0.3, 0.85), r.u(0.1, 0.5), r.u(0.0, 0.3),
                                     float(sem[0, a, SHA])])
    sem[:, a, TW] = _keys(tau, ts, [float(sem[0, a, TW]), r.u(-0.9, 0.0), r.u(-0.4, 0.3), 0.0,
                                    float(sem[0, a, TW])])
    shp0o = float(sem[0, o, SHP])
    sem[:, o, SHP] = _keys(tau, ts, [shp0o, r.u(0.2, 0.9), r.u(1.6, 2.1), r.u(1.8, 2.2), shp0o])
    sem[:, o, ELB] = _keys(tau, ts, [float(sem[0, o, ELB]), r.u(0.2, 0.7), r.u(1.0, 1.8), r.u(1.0, 1.8),
                                     float(sem[0, o, ELB])])
    stepv = _keys(tau, [t1, t2, t3, t5], [0, 0.6, 1, 1])
    _stance(sem, o, a, stepv, r.u(0.35, 1.0), r.u(-0.1, 0.3), r.u(0.1, 0.4))
    sem[:, a, YAW] += r.u(0.2, 0.8) * stepv
    return sem


def _gen_bend_forward(r, T, tau, sec):
    sem = _base_pose(r, T)
    L = r.u(0.7, 1.45)
    a = r.u(0.05, 0.2)
    down = r.u(0.2, 0.35)
    hold = r.u(0.0, 0.2)
    env = _keys(tau, [a, a + down, a + down + hold, min(a + down + hold + r.u(0.25, 0.4), 0.99)],
                [0, 1, 1, 0])
    kb = r.u(0.0, 0.35)
    for s in (0, 1):
        sem[:, s, FLEX] = sem[:, s, FLEX] + (L + r.u(-0.05, 0.05)) * env
        sem[:, s, KNEE] = sem[:, s, KNEE] + kb * env
        sem[:, s, PLANT] = -0.5 * kb * env
    # the arms follow the trunk down, from sliding down the thighs (0.35) to hanging to the
    # floor (1.0): a continuous amount, not separate styles
    hang = r.u(0.35, 1.0)
    for s in (0, 1):
        sem[:, s, SHP] = sem[:, s, SHP] - L * (hang + r.u(-0.05, 0.05)) * env
        sem[:, s, ELB] = sem[:, s, ELB] * (1 - env) + r.u(0.0, 0.25) * env
    return sem


_GENERATORS = {"walk": _gen_walk, "raise_arms": _gen_raise_arms, "dance": _gen_dance,
               "kick": _gen_kick, "punch": _gen_punch, "sumo_stomp": _gen_sumo_stomp,
               "squat": _gen_squat, "throw": _gen_throw, "bend_forward": _gen_bend_forward}


def _noise(r: _Rng, T: int, amp: float) -> torch.Tensor:
    """Smooth per-joint wobble ``[T, 20]``: three low-frequency sinusoids per column."""
    sec = torch.arange(T, dtype=torch.float64) / _FPS
    a = r.vec(3 * 20, 0.0, amp).reshape(3, 20)
    f = r.vec(3 * 20, 0.2, 1.5).reshape(3, 20)
    ph = r.vec(3 * 20, 0.0, 2 * math.pi).reshape(3, 20)
    return (a[None] * torch.sin(2 * math.pi * f[None] * sec[:, None, None] + ph[None])).sum(1)


def _generator_seed(s: int) -> int:
    """``s`` where a torch.Generator takes it (-2**63 to 2**64 - 1), else ``s`` modulo 2**64."""
    return s if -2 ** 63 <= s < 2 ** 64 else s % 2 ** 64


def synthetic_motions(seed: int = 0, n_patterns=None, frames=(54, 69), noise: float = 0.03,
                      joint_limits=None, motions=MOTIONS, dtype: torch.dtype = torch.float64,
                      device="cpu") -> dict[str, list[torch.Tensor]]:
    """The paper's nine motions as seeded synthetic joint-angle patterns (the .beh convention).

    Each motion is a parametric choreography in the 20-DOF column order of the real data
    (:func:`load_beh`), shaped after the real data where it has the motion (walk = ashibum,
    raise_arms = banzai, dance, kick, punch, squat, throw). Every pattern draws its own
    amplitude (depth, height, reach), tempo (duration and a monotone time warp), phase (start
    offset, leading side), style (e.g. hands on hips or arms out, left or right leg, one or two
    repetitions) and a resting posture, plus a smooth per-joint wobble; the result is clamped
    into the joint limits. Sampling is at 30 Hz.

    The variation is bounded like one performer's: the resting posture of a limb that a motion
    does not use varies in narrow ranges, continuous choices are continuous amounts (how far
    the arms follow a forward bend), and each discrete style (arm carriage, side, number of
    repetitions) cycles with the pattern index (``_Rng.cycle``), so every style has an equal
    share of a motion's patterns and any seeded two-thirds training split covers it: proto-
    symbols trained on such a split recognize the held-out patterns in joint space (100% for
    the split seeds 0-5 of seed 0, 20 states, 3 mixtures), while no single joint's mean
    separates the motions (``bench/studies/synthetic_baseline.py``).

    Args:
        seed: the seed of a ``torch.Generator``; the same seed gives identical tensors.
        n_patterns: patterns per motion: None (the fixed counts of ``DEFAULT_PATTERN_COUNTS``,
            13-28), an int for every motion, or a dict ``{motion: count}``.
        frames: ``(min, max)`` frames per pattern (inclusive; default 54-69, about 2 s).
        noise: amplitude (rad) of each of the three wobble sinusoids per joint.
        joint_limits: ``(lower[20], upper[20])``; default ``Humanoid.default().joint_limits``.
        motions: which motions (a subset of :data:`MOTIONS`).
        dtype, device: of the returned tensors (generation itself runs on the CPU in float64).

    Returns:
        ``{motion: [Tensor[T_i, 20], ...]}`` in the order of ``motions``.

    Raises:
        TypeError: a seed or count that is not an int (a float would be truncated), ``motions``
            given as one string, a ``dtype`` other than float32 or float64.
        ValueError: an unknown motion or none, a count below 1 or for a motion not generated, bad
            ``frames`` (not two ints, or not ``2 <= min <= max``), a negative or non-finite
            ``noise``, or limits of the wrong shape or not finite.
    """
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise TypeError(f"seed: expected an int, got {type(seed).__name__}")
    if isinstance(motions, str):
        raise TypeError(f"motions: expected a list of motion names, got the string {motions!r}")
    motions = tuple(motions)
    for m in motions:
        if m not in _GENERATORS:
            raise ValueError(f"motions: unknown motion {m!r}; expected some of {MOTIONS}")
    if not motions:
        raise ValueError(f"motions: expected at least one of {MOTIONS}")
    if n_patterns is None:
        counts = {m: DEFAULT_PATTERN_COUNTS[m] for m in motions}
    elif isinstance(n_patterns, dict):
        unknown = sorted(set(n_patterns) - set(motions), key=str)
        if unknown:
            raise ValueError(f"n_patterns: counts for motions not generated: {unknown}; motions are {motions}")
        counts = {m: n_patterns.get(m, DEFAULT_PATTERN_COUNTS[m]) for m in motions}
    else:
        counts = {m: n_patterns for m in motions}
    for m, c in counts.items():
        if isinstance(c, bool) or not isinstance(c, numbers.Integral):
            raise TypeError(f"n_patterns: expected integer counts, got {c!r} for {m!r}")
    if any(c < 1 for c in counts.values()):
        raise ValueError(f"n_patterns: every count must be >= 1, got {counts}")
    try:
        fmin, fmax = frames
    except (TypeError, ValueError):
        raise ValueError(f"frames: expected (min, max) ints, got {frames!r}") from None
    if any(isinstance(f, bool) or not isinstance(f, numbers.Integral) for f in (fmin, fmax)):
        raise ValueError(f"frames: expected (min, max) ints, got {frames!r}")
    fmin, fmax = int(fmin), int(fmax)
    if not 2 <= fmin <= fmax:
        raise ValueError(f"frames: expected 2 <= min <= max, got {frames!r}")
    check_number(noise, "noise", low=0.0)
    check_float_dtype(dtype, "dtype")
    if joint_limits is None:
        from .kinematics import Humanoid
        joint_limits = Humanoid.default().joint_limits
    lo = torch.as_tensor(joint_limits[0], dtype=torch.float64).cpu()
    hi = torch.as_tensor(joint_limits[1], dtype=torch.float64).cpu()
    if lo.shape != (N_JOINTS,) or hi.shape != (N_JOINTS,):
        raise ValueError(f"joint_limits: expected two [{N_JOINTS}] tensors, got {tuple(lo.shape)}, "
                         f"{tuple(hi.shape)}")
    if not (torch.isfinite(lo).all() and torch.isfinite(hi).all()) or bool((lo >= hi).any()):
        raise ValueError("joint_limits: expected finite limits with lower < upper for every joint")
    out: dict[str, list[torch.Tensor]] = {}
    for ci, m in enumerate(motions):
        r = _Rng(_generator_seed(int(seed) * 1009 + MOTIONS.index(m) * 7919 + 1))
        pats = []
        for i in range(counts[m]):
            r.i = i
            T = int(torch.randint(fmin, fmax + 1, (), generator=r.g))
            t = torch.linspace(0.0, 1.0, T, dtype=torch.float64)
            w = r.u(-0.2, 0.2)  # monotone tempo warp (|w| < 1/pi)
            tau = t + w * torch.sin(math.pi * t) / math.pi * 1.0
            sec = t * (T - 1) / _FPS
            sem = _GENERATORS[m](r, T, tau, sec)
            theta = semantic_to_columns(sem) + _noise(r, T, noise)
            theta = torch.maximum(torch.minimum(theta, hi - 1e-6), lo + 1e-6)
            pats.append(theta.to(dtype=dtype, device=device))
        out[m] = pats
    return out
