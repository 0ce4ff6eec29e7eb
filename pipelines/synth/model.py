"""Driver models: the Intelligent Driver Model (car following) and MOBIL (lane changing), vectorised.

Parameters follow ``shared/spec/ngsim-traffic-facts.md`` §5: the IDM population fitted to NGSIM US-101
(v0 32.1 ± 6.2 m/s, T 1.29 ± 0.45 s, s0 2.02 ± 0.91 m, a 1.11 ± 0.40 m/s², b 1.69 ± 0.87 m/s², δ = 4) and the
MOBIL sets of Kesting et al. (politeness 0-1, threshold 0.1-0.2 m/s², b_safe 2-4 m/s²). Vehicle classes and sizes
follow §3 (trucks 28-43 ft, autos ~14-19 ft by ~6-7 ft, motorcycles rare). SI units throughout.
"""

from __future__ import annotations

import numpy as np

FT = 0.3048
"""Metres per foot."""
DELTA = 4.0
"""IDM acceleration exponent (fixed, facts §5)."""
A_MIN = -9.0
"""Physical braking limit, m/s²."""


S1 = 3.5
S1_SPEED = 20.0
"""The IDM's s1 term (Treiber et al. 2000: s* = s0 + s1 sqrt(v/v0) + v T, here with a fixed reference speed
S1_SPEED, m/s): drivers keep longer time gaps in slow traffic than in fast traffic (facts §4.3: median net gap 2.55 s
at 2-4 m/s, 1.5 s above 10 m/s) while standing close (standstill spacing ≈ 5.6 m: S0_MEAN, CREEP_SPEED). Metres."""

SLOW_GAP = 1.3
SLOW_GAP_SPEED = 9.0
"""Drivers stretch their desired time gap in slow traffic: T(v) = T (1 + SLOW_GAP (1 - v / SLOW_GAP_SPEED)²) below
SLOW_GAP_SPEED (m/s), T above it. Fitted to the US-101 net time gaps by speed bin (facts §4.3: median 2.55 s at
2-4 m/s, 2.03 s at 4-6, 1.78 s at 6-8, 1.5 s above 10 m/s, with the spread growing as speed falls); since the gap
v T(v) still falls to 0 with v, the standstill spacing is left to s0."""
S0_MEAN = 0.4
"""Mean standstill gap s0 of the drivers, m (front-to-front spacing at rest ≈ 5.6 m, facts §4.3, minus a car length).
A driver's slow-traffic stretch of T scales with s0 / S0_MEAN: a driver who stands back further at rest also keeps
back further in slow traffic, which spreads the gaps there (facts §4.3: interquartile range 1.48 s at 2-4 m/s,
0.99 s at 10-14 m/s)."""
CREEP_SPEED = 2.5
"""Below this speed (m/s) the speed-dependent parts of the desired gap (the s1 term and the slow-traffic stretch of T)
fade out linearly, so that a creeping queue closes up to its standstill spacing (facts §4.3: ≈ 5.6 m front to
front) instead of keeping the s1 term's steep sqrt(v) share of a metre."""

COOLNESS = 0.99
"""ACC model coolness factor c (Kesting, Treiber and Helbing 2010): how much the constant-acceleration
heuristic softens the IDM's over-reaction to a vehicle cutting in."""


def idm(v, v0, T, s0, a, b, gap, dv, a_lead=None):
    """IDM acceleration (Treiber et al. 2000) for speed v, desired speed v0 and a leader at net gap `gap`
    closing at `dv` = v - v_leader; `gap` = inf means no leader. Above v0 (a speed cap downstream) the free term
    relaxes like the IIDM's instead of the IDM's steep (v/v0)^4 braking. Given the leader's acceleration
    `a_lead`, it is the ACC model: the IDM blended with the constant-acceleration heuristic (CAH), so that a
    short gap left by a merging vehicle that is not closing in is not answered with emergency braking."""
    ratio = v / v0
    r2 = ratio * ratio
    free = a * (1.0 - r2 * r2)
    over = ratio > 1.0
    if over.any():
        ro, ao, bo = ratio[over], a[over], b[over]
        free[over] = -bo * (1.0 - (1.0 / ro) ** (ao * DELTA / bo))
    creep = np.minimum(v / CREEP_SPEED, 1.0)
    slow = np.maximum(1.0 - v / SLOW_GAP_SPEED, 0.0)
    T = T * (1.0 + SLOW_GAP * (s0 / S0_MEAN) * slow * slow * creep)
    s_star = s0 + creep * S1 * np.sqrt(np.minimum(v / S1_SPEED, 1.0)) + np.maximum(0.0, v * T + v * dv / (2.0 * np.sqrt(a * b)))
    gap_c = np.maximum(gap, 0.05)
    a_idm = free - a * (s_star / gap_c) ** 2
    if a_lead is not None:
        lead = np.isfinite(gap)
        if lead.any():
            al = np.minimum(a_lead, a)
            vl = v - dv
            gap_c = np.where(lead, gap_c, 1.0)
            with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
                denom = vl * vl - 2.0 * gap_c * al
                cah_a = v * v * al / np.where(denom > 0, denom, 1.0)
                cah_b = al - np.where(dv > 0, dv * dv, 0.0) / (2.0 * gap_c)
            cah = np.where((vl * dv <= -2.0 * gap_c * al) & (denom > 0), cah_a, cah_b)
            blend = (1.0 - COOLNESS) * a_idm + COOLNESS * (cah + b * np.tanh((a_idm - cah) / b))
            a_idm = np.where(lead & (a_idm < cah), blend, a_idm)
    return np.maximum(a_idm, A_MIN)


def draw_vehicles(rng: np.random.Generator, n: int, truck_share: float, time_gap_factor: float = 1.0,
                  moto_share: float = 0.006) -> dict[str, np.ndarray]:
    """Class, size (ft, one decimal, fixed per vehicle) and IDM/MOBIL parameters of n new vehicles."""
    u = rng.random(n)
    cls = np.where(u < moto_share, 1, np.where(u < moto_share + truck_share, 3, 2)).astype(np.int8)
    length = np.clip(rng.normal(15.6, 1.6, n), 12.5, 22.0)
    width = np.clip(rng.normal(6.4, 0.45, n), 5.2, 7.6)
    trucks = cls == 3
    length[trucks] = rng.uniform(28.0, 48.0, trucks.sum())
    width[trucks] = rng.uniform(8.0, 8.5, trucks.sum())
    motos = cls == 1
    length[motos] = rng.uniform(6.5, 8.0, motos.sum())
    width[motos] = rng.uniform(2.5, 3.2, motos.sum())
    length = np.round(length, 1)
    width = np.round(width, 1)

    # IDM: the NGSIM US-101 population (facts §5), truncated to plausible ranges.
    v0 = np.clip(rng.normal(30.0, 4.0, n), 22.0, 38.0)
    T = np.clip(rng.lognormal(np.log(1.2), 0.4, n), 0.6, 3.2) * time_gap_factor
    # standstill gap: front-to-front spacing at rest ≈ 5.6 m (facts §4.3: rho_jam 180 veh/km/lane) minus a length
    s0 = np.clip(rng.normal(S0_MEAN, 0.3, n), 0.2, 2.0)
    a = np.clip(rng.lognormal(np.log(1.05), 0.3, n), 0.6, 2.0)
    b = np.clip(rng.lognormal(np.log(1.6), 0.3, n), 1.0, 3.0)
    v0[trucks] *= 0.85
    T[trucks] *= 1.25
    a[trucks] *= 0.6
    a[motos] *= 1.4
    s0[motos] *= 0.7
    polite = rng.uniform(0.1, 0.6, n)
    return dict(cls=cls, length=length, width=width, v0=v0, T=T, s0=s0, a=a, b=b, polite=polite)


def min_jerk(tau):
    """Normalised minimum-jerk profile 0 -> 1 on tau in [0, 1] (lateral motion of a lane change)."""
    t = np.clip(tau, 0.0, 1.0)
    return t * t * t * (10.0 + t * (-15.0 + 6.0 * t))
