"""The microscopic simulation of NGSIM periods: IDM car following, MOBIL lane changes, ramps, a bottleneck.

How a period is made (``shared/spec/ngsim-traffic-facts.md``, cited as "facts §n"):

- The road is the study section (Local_Y 0..L) plus an upstream stretch where vehicles are inserted and a
  downstream stretch holding a bottleneck (a speed cap and a longer time gap, phased in over 100 m) that is the
  cause of the congestion backing up through the section (facts §2.2: US-101 "p1 is congested from the start",
  I-80 17:00-17:30 full congestion with stop-and-go). On US-101 the on-ramp merge and the weave on the auxiliary
  lane add their own slow-down at the merge (facts §2.2 segment speeds).
- Every vehicle follows its leader with the IDM; lane changes are MOBIL decisions taken once a second,
  discretionary or mandatory (ramp merges, leaving the auxiliary lane before it ends, reaching the off-ramp).
  A vehicle that must merge and finds no gap noses in, and the vehicle behind it in the target lane yields.
  On-ramp vehicles merge the way congested I-80 merges do (facts §2.2, §4.3): on the acceleration lane they
  close up to the vehicle they would merge behind, decide every 0.2 s, take the first gap that passes the
  critical time gaps, are let in by a vehicle behind at about their speed, and keep a short gap after the merge
  that relaxes over ~10 s (so does the vehicle behind them); through traffic leaves the merge lane ahead of the
  gore. I-80's HOV lane takes only the vehicles that enter on it.
  A lane change is a minimum-jerk lateral motion of 2-7 s; until its front centre crosses the lane line the
  vehicle counts as a leader in both lanes, so nobody runs into it. Lane_ID switches when the front centre crosses the lane line.
- The road starts populated at a congested equilibrium and is warmed up before the recording window opens.
  Vehicles on the section when the window opens are recorded from its first frame (as in the real files); those
  that enter the section (Local_Y >= 0, or the visible start of the on-ramp) during the window are recorded
  from their entry, and each is followed until it leaves, so a file drains at the end. No vehicle enters the road after the window closes: it would not be
  recorded, and a vehicle behind does not change how those ahead of it drive (only their lane-change
  decisions see fewer followers), which makes the drain cheap.

Several periods ("worlds") can be simulated at once, each on its own road: the per-step work is vectorised over
all vehicles of all worlds, which is what makes the six files cheap. A world's result does not depend on which
other worlds share the run: all its randomness is drawn up front from its own seed (vehicle attributes, arrival
times) or is a hash of (vehicle, step) (lane-change noise), and every per-step operation is elementwise or
sorted by a key that keeps worlds apart.

The state of all vehicles on the road is one float matrix ``S[field, vehicle]``, so inserting and removing
vehicles is one array operation per step.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from scipy.special import erfinv as _erfinv

from pipelines.synth.model import FT, draw_vehicles, idm, min_jerk
from pipelines.synth.sites import Period, Site

SIM_VERSION = "2.5"
"""The traffic model's version, written to the sidecar: bump it whenever the simulated traffic changes
(2.0: recording window from the first frame, stochastic car following, stop-and-go bottleneck, s1 gaps,
heterogeneous desired speeds, log-normal lane-change durations; frame.py's measurement-error model.
2.1: measurement errors reshaped (slow smooth error, small heavy-tailed jitter, rare one-frame lateral
mis-detections; v_Acc over +-2 frames), off-ramp traffic entering on the right-hand lanes, through traffic
keeping off the auxiliary lane, a stronger left bias and acceleration noise, I-80 waves with a plateau.
2.2: on-ramp merges: gap seeking on the acceleration lane, critical-gap acceptance, courtesy yielding at matched
speed, short gaps relaxing after the merge, through traffic leaving I-80's lane 6 ahead of the merge; the desired
time gap stretched in slow traffic and the standstill spacing closed up (model.py), v_Acc from the staircase v_Vel
and tracking glitches instead of per-frame jitter (frame.py), I-80's HOV lane at shorter gaps, LC threshold 1.4,
I-80 p2-p3 waves that hold standstill (sites.py)).
2.3: US-101 p1's capacity drop at the on-ramp merge (sites.Period.drop, DROP_RAMP_M) with a queue upstream of it,
exiting vehicles moving onto the US-101 off-ramp from 1,150 ft, US-101 p1 ramp demand 0.14 veh/s, p1/p2 bottlenecks
retuned (sites.py); tracking glitches 0.3/s of 0.65 ft (frame.py); I-80 merge decisions every 0.2 s (MERGE_EVERY)
at the facts' critical gaps (0.24 / 0.34 s, plus 0.3 m), gap seeking up to the tail of the vehicle to merge behind
(SYNC_T_FACTOR 0.1), the follower of a merged vehicle accepting half of its whole desired gap instead of half its
time gap (replaced in 2.4), I-80's lane 1 for HOV vehicles only.
2.4: the vehicle behind a vehicle that has just merged from the on-ramp relaxes only its time gap (to
MERGE_RELAX_LAG0 = 0.3 of it), not its whole desired gap (which also shrank its standstill gap and its braking for
a closing speed); on a site with an HOV-only lane (I-80) a discretionary move to the right costs half as much
(HOV_SITE_RIGHT_PENALTY); the measurement errors' v_Vel staircase steps irregularly over 1-3 frames (2 most often;
was a fixed 3) and tracking glitches are 0.22/s of 0.62 ft (frame.py).
2.5: US-101 off-ramp traffic enters on lane 5 far more often (EXIT_LANE_POWER 3 -> 8), so that fewer exiting
vehicles cross lanes 1-5 to the right (I-80 rows unchanged by it); the drivers' acceleration noise is set per period
(sites.Period.acc_noise_sd, read per world): I-80 p2-p3 at 0.1 m/s² (sites.I80_CONGESTED_NOISE; 0.35 elsewhere) and
I-80 p2's bottleneck cap swinging about 14.5 m/s (was 13.5)."""
DT = 0.1
"""Time step = NGSIM frame, s (10 Hz)."""
UPSTREAM_M = 100.0
"""Length of the unrecorded stretch upstream of Local_Y = 0 where vehicles are inserted."""
DOWNSTREAM_M = 200.0
"""Length of the unrecorded stretch downstream of the section, holding the bottleneck."""
BOTTLENECK_START_M = 40.0
BOTTLENECK_RAMP_M = 100.0
DROP_RAMP_M = 15.0
"""A capacity drop inside the section (sites.Period.drop) is phased in and out over this distance, m."""
RAMP_SPAWN_BEFORE_M = 60.0
"""On-ramp vehicles are inserted this far upstream of the ramp's visible start."""
WARMUP_S = 120.0
MAX_DRAIN_S = 900.0
ACC_NOISE_TAU_S = 3.0
NOISE_EVERY = 5
LC_EVERY = 10
"""Steps between two MOBIL decisions (1 s)."""
LC_COOLDOWN_S = 4.0
MERGE_EVERY = 2
"""Steps between two merge decisions of an on-ramp vehicle on an acceleration lane into a through lane (0.2 s):
a gap passing it at a few m/s is acceptable for well under a second, and it takes the first one that is."""
LC_THRESHOLD = 1.4
"""MOBIL threshold of a discretionary change, m/s² (with LC_NOISE it sets the rate of discretionary changes)."""
LC_NOISE = 0.2
"""Scale of the logistic noise on a discretionary lane-change score, m/s²."""
LEFT_BIAS = 0.8
"""What a discretionary move to the left gains and one to the right costs, m/s² on the MOBIL score: drivers drift
to the faster left lanes (issue 10: about 3.5 left changes for each right one among lanes 1-5; no facts value)."""
HOV_SITE_RIGHT_PENALTY = 0.4
"""What a discretionary move to the right costs instead on a site whose left-most lane is HOV-only (I-80, facts
§1.2), m/s². There the lanes most drivers may use end at lane 2, and with LEFT_BIAS both ways through traffic piled
up against the HOV lane: 3-min I-80 p1, last 150 ft: lane 2 at 9 m/s, lanes 5-6 at 16-17 m/s; 123 left changes
among lanes 1-5 against 13 right ones (on-ramp vehicles made 2 of the left ones), 5.0-6.4 left for each right one
on 15-minute runs (seeds 0-1). At 0.4 drivers there move back right when the right-hand lane is clearly faster:
2.6-3.6 left for each right one (15-minute I-80 runs, seeds 0-1)."""
AUX_PENALTY = 1.5
MERGE_AVOID = 1.2
"""Incentive, m/s², for through traffic to leave (and not to enter) the through lane that on-ramp vehicles merge
into (I-80 lane 6), from MERGE_AVOID_BEFORE_M upstream of the gore to the end of the acceleration lane."""
MERGE_AVOID_BEFORE_M = 150.0
MERGE_CRIT_LEAD_S = 0.24
MERGE_CRIT_LAG_S = 0.34
"""Critical lead and lag time gaps of an on-ramp merge, s (facts §4.3: 0.24 s and 0.34 s, joint ML, I-80)."""
MERGE_MIN_GAP_M = 0.3
"""Room an on-ramp vehicle also needs ahead and behind, m (at a crawl the critical time gaps alone leave none)."""
NOSE_RAMP_M = 30.0
"""Within this distance of the end of the acceleration lane an on-ramp vehicle with no acceptable gap noses in."""
COURTESY_DV = 2.0
"""Before that, the vehicle behind lets it in only when their speeds differ by less than this, m/s."""
LANE_END_T_FACTOR = 0.3
"""On-ramp vehicles approach the end of an acceleration lane into a through lane at this share of their time gap."""
MERGE_END_MARGIN_M = 0.5
"""A merging on-ramp vehicle still in its lane within this distance of the lane's end stops for the end."""
MERGE_RELAX_S = 10.0
MERGE_RELAX_T0 = 0.3
MERGE_RELAX_LAG0 = 0.3
"""Right after a merge from the on-ramp, the merged vehicle's time gap is MERGE_RELAX_T0 of its own, and so is the
time gap of the vehicle behind it (MERGE_RELAX_LAG0; its standstill gap and its braking for a closing speed are
not relaxed); both relax back linearly over MERGE_RELAX_S (facts §4.3: the new leader gap is about 0.58 and the
new follower gap about 0.77 of the normal gap right after an I-80 merge, and both recover to about 0.88 within
10 s). The factors are lower than 0.58 and 0.77 because the measured gaps include the standstill and s1 terms,
which do not shrink, and because the merge is measured where the merging vehicle crosses the lane line, 1-3 s
after the follower first reacts. Before simulator 2.4 the follower's whole desired gap was scaled by 0.5, which
also halved its braking for a closing speed; with the time gap alone at 0.5 the accepted lag gap came out at
1.9-2.4 s on 6-minute I-80 runs (seed 0; facts 1.68 s [1.47, 1.87]), at 0.3 at 1.5-2.0 s (seeds 0-1)."""
EXIT_LANE_POWER = 8.0
"""How strongly off-ramp traffic enters on the right-hand lanes (the exit share of main lane k grows as k**power).
US-101's off-ramp diverges ~410-435 m after the section's entry (sites.py): its traffic is mostly in lane 5 by then.
At 3 (before simulator 2.5) 45 % of the exiting vehicles entered on lanes 1-4, and their moves to the right (0.67
per exiting vehicle) were about half of the right changes among lanes 1-5, which held US-101's left:right ratio
at 1.8-2.0 in two of six 15-minute files (seeds 0-1; issue 10 band 2-5); at 8, 16 % enter on lanes 1-4 (0.17 moves
each) and the ratios are 3.4 / 2.3 / 2.3 and 3.9 / 2.4 / 3.3 (p1 / p2 / p3, seeds 0 / 1). At 6 and 12 US-101 p1
lost more segment-speed bands (15-minute runs, seeds 0-1). I-80 has no off-ramp: its rows do not change."""
HOV_TIME_GAP_FACTOR = 0.5
SYNC_T_FACTOR = 0.1
"""A merging driver's time gap to the vehicle it means to merge behind, as a share of its own T: it closes up to
that vehicle's tail, so that the gap behind it is the one it can take (at 0.5 T it hung back beside the next
vehicle, and the lead gaps it took were 0.1-0.5 s longer on 6-minute runs)."""
SYNC_B = 2.0
"""The hardest braking, m/s², with which an on-ramp vehicle falls back behind that vehicle."""
LC_BASE_S = 4.0
"""Median duration of a lateral lane-change motion (facts §4.1: log-normal, speed dependent)."""
V_FREE_MAIN = 20.0
V_FREE_RAMP = 15.0
V_OFF_RAMP = 16.0
MAX_LANES = 16

# Rows of the state matrix S.
(F_W, F_ID, F_HASH, F_Y, F_V, F_X, F_LANE, F_LC, F_LCO, F_LCT0, F_LCDUR, F_LCX0, F_LCX1, F_LCEND, F_LEN, F_V0,
 F_T, F_S0, F_A, F_B, F_POL, F_EXIT, F_RAMP, F_ENTRY, F_FIRST, F_WISH, F_LCS, F_WA1, F_WF1, F_WP1, F_WA2, F_WF2,
 F_WP2, F_ACC, F_VF, F_NOISE, F_HOV) = range(37)
N_FIELDS = 37
KEY_LANE = 1.0e5
KEY_SHIFT = 2000.0
_U53 = float(2**53)


@dataclass
class Trace:
    """Raw output of one simulated period: one entry per recorded vehicle-frame, plus per-vehicle attributes."""

    vid: np.ndarray  # world-local vehicle index
    step: np.ndarray  # simulation step (0.1 s)
    y: np.ndarray  # m, front centre, longitudinal
    x: np.ndarray  # m, front centre, lateral from the left edge
    v: np.ndarray  # m/s
    acc: np.ndarray  # m/s², applied over the following 0.1 s
    rec_start: int  # first step of the recording window
    rec_end: int  # one past its last step
    length_ft: np.ndarray  # by vehicle index
    width_ft: np.ndarray
    cls: np.ndarray
    first: np.ndarray  # first recorded step by vehicle index (-1 never)
    stats: dict


class Geometry:
    """One site in metres, with lookup tables indexed by Lane_ID."""

    def __init__(self, site: Site):
        self.site = site
        self.L = site.length_ft * FT
        edges = np.array(site.lane_edges_ft) * FT
        self.edges = edges
        self.centre = np.zeros(MAX_LANES)
        for k in range(1, len(edges)):
            self.centre[k] = 0.5 * (edges[k - 1] + edges[k])
        rb = np.array(site.ramp_band_ft) * FT
        self.centre[site.ramp_lane] = rb.mean()
        self.lane_end = np.full(MAX_LANES, np.inf)
        self.ramp_start, self.ramp_end = (np.array(site.ramp_span_ft) * FT).tolist()
        self.lane_end[site.ramp_lane] = self.ramp_end
        self.merge_from = site.ramp_merge_from_ft * FT
        self.aux = site.aux_lane or -1
        if site.aux_lane:
            self.aux_start, self.aux_end = (np.array(site.aux_span_ft) * FT).tolist()
            self.lane_end[site.aux_lane] = self.aux_end
        else:
            self.aux_start = self.aux_end = np.inf
        self.off = site.off_lane or -1
        if site.off_lane:
            self.off_start, self.off_end = (np.array(site.off_span_ft) * FT).tolist()
            self.centre[site.off_lane] = rb.mean()
        else:
            self.off_start = self.off_end = np.inf
        self.main = site.main_lanes
        self.ramp = site.ramp_lane
        # The point by which an exiting vehicle must be on the auxiliary lane.
        self.exit_deadline = self.aux_end - 20.0 if site.aux_lane else np.inf

    def lane_of(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Lane_ID of a front centre at (x, y) m: the band it lies in; right of the last band the on-ramp
        upstream and the off-ramp downstream."""
        k = np.searchsorted(self.edges, x, side="right")
        k = np.clip(k, 1, len(self.edges) - 1)
        right = x >= self.edges[-1]
        if self.site.off_lane:
            mid = 0.5 * (self.ramp_end + self.off_start)
            k = np.where(right, np.where(y < mid, self.site.ramp_lane, self.site.off_lane), k)
        else:
            k = np.where(right, self.site.ramp_lane, k)
        return k.astype(np.int8)


def _uniform_hash(a: np.ndarray, step: int, k: int) -> np.ndarray:
    """A uniform (0, 1) number per element, a fixed function of (a, step, k) (splitmix64)."""
    with np.errstate(over="ignore"):
        h = a.astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15)
        h += np.uint64((step * 0xBF58476D1CE4E5B9 + k * 0x94D049BB133111EB) % 2**64)
        h ^= h >> np.uint64(30)
        h *= np.uint64(0xBF58476D1CE4E5B9)
        h ^= h >> np.uint64(27)
        h *= np.uint64(0x94D049BB133111EB)
        h ^= h >> np.uint64(31)
    return ((h >> np.uint64(11)).astype(np.float64) + 0.5) / _U53


class World:
    """One period on its own road: geometry, vehicle pool, arrivals, recording window."""

    def __init__(self, w: int, site: Site, period: Period, seed: int, minutes: float):
        self.w, self.site, self.period = w, site, period
        self.g = Geometry(site)
        self.rec_start = int(round(WARMUP_S / DT))
        self.rec_end = self.rec_start + int(round(minutes * 60.0 / DT))
        self.max_steps = self.rec_end + int(round(MAX_DRAIN_S / DT))
        self.pool_rng = np.random.default_rng([seed, 2])
        self.init_rng = np.random.default_rng([seed, 1])
        self.pool: dict[str, np.ndarray] = {}
        self.pool_n = 0
        self.next_id = 0
        self._grow_pool(int((sum(period.demand) / len(period.demand) + period.ramp_demand) * self.max_steps * DT) + 2000)
        # Entry slots: the main lanes at the upstream end, and the on-ramp.
        self.slot_lane = np.array(list(range(1, site.main_lanes + 1)) + [site.ramp_lane])
        self.slot_y0 = np.where(self.slot_lane == site.ramp_lane, self.g.ramp_start - RAMP_SPAWN_BEFORE_M, -UPSTREAM_M)
        self.slot_vfree = np.where(self.slot_lane == site.ramp_lane, V_FREE_RAMP, V_FREE_MAIN)
        # Vehicles bound for the off-ramp mostly enter on the right-hand lanes (weights growing with the lane
        # number, averaging 1 over the entry-lane shares), so that the changes among lanes 1-5 stay mostly
        # leftward (issue 10: about 3.5 left for each right change).
        k = np.arange(1, site.main_lanes + 1, dtype=float)
        wgt = k ** EXIT_LANE_POWER
        wgt /= float(np.dot(site.entry_lane_shares, wgt))
        self.exit_weight = np.zeros(MAX_LANES)
        self.exit_weight[1:site.main_lanes + 1] = wgt
        self.arrivals = self._arrivals(np.random.default_rng([seed, 4]))
        # The bottleneck per step (interpolated over the recording clock).
        pts = np.array(period.bottleneck, dtype=float)
        t_rel = (np.arange(self.max_steps + 1) - self.rec_start) * DT
        self.vcap = np.interp(t_rel, pts[:, 0], pts[:, 1])
        if period.wave_amp > 0:
            # Stop-and-go arriving from downstream (facts §2.2: I-80 17:00-17:30 downstream 30-s speeds 0.9-10.1
            # m/s): the cap swings with two incommensurate periods and seed-drawn phases.
            ph = np.random.default_rng([seed, 5]).uniform(0, 2 * np.pi, 2)
            sw = 0.7 * np.sin(2 * np.pi * t_rel / period.wave_period_s + ph[0]) + 0.3 * np.sin(
                2 * np.pi * t_rel / (0.43 * period.wave_period_s) + ph[1])
            self.vcap = np.clip(self.vcap + period.wave_amp * sw, 0.3, period.wave_top)
        self.tfac = np.interp(t_rel, pts[:, 0], pts[:, 2])
        # A capacity drop inside the section (sites.Period.drop): the time-gap factor over its stretch per step.
        self.drop_y = tuple(np.array(period.drop_ft) * FT) if period.drop_ft else (-1e9, -1e9)
        dp = np.array(period.drop if period.drop else ((0.0, 1.0),), dtype=float)
        self.dfac = np.interp(t_rel, dp[:, 0], dp[:, 1])
        self.done = False
        self.stats = dict(lane_changes=0, mandatory=0, clamps=0, inserted=0, steps=0)

    def _grow_pool(self, n: int) -> None:
        new = draw_vehicles(self.pool_rng, n, self.period.truck_share, self.period.time_gap_factor)
        r = self.pool_rng
        new["u_exit"] = r.random(n)
        new["lc_scale"] = np.clip(r.lognormal(0.0, 0.25, n), 0.6, 1.8)
        new["hash"] = r.integers(0, 2**52, n).astype(np.float64)
        new["wa1"] = r.uniform(0.05, 0.22, n)
        new["wf1"] = 2 * np.pi / r.uniform(12.0, 40.0, n)
        new["wp1"] = r.uniform(0, 2 * np.pi, n)
        new["wa2"] = r.uniform(0.02, 0.1, n)
        new["wf2"] = 2 * np.pi / r.uniform(3.0, 9.0, n)
        new["wp2"] = r.uniform(0, 2 * np.pi, n)
        # Heterogeneous desired speeds under the period's cap: each driver's own share of it.
        new["v_factor"] = np.clip(r.normal(1.0, 0.12, n), 0.72, 1.3)
        for k, v in new.items():
            self.pool[k] = np.concatenate([self.pool[k], v]) if k in self.pool else v
        self.pool_n += n

    def _arrivals(self, rng: np.random.Generator) -> np.ndarray:
        """Arrivals per step and entry slot (a Poisson process with the period's 5-minute demand profile)."""
        steps = self.max_steps + 1
        t_rel = (np.arange(steps) - self.rec_start) * DT
        win = np.clip((t_rel // 300.0).astype(int), 0, len(self.period.demand) - 1)
        q = np.array(self.period.demand)[win]
        shares = np.array(self.site.entry_lane_shares)
        rates = np.concatenate([q[:, None] * shares[None, :], np.full((steps, 1), self.period.ramp_demand)], axis=1)
        arrivals = rng.poisson(rates * DT).astype(np.int16)
        # Nobody enters the road after the recording window: those vehicles would not be recorded, and vehicles
        # behind do not change how the recorded ones ahead of them drive (the drain is then much cheaper).
        arrivals[self.rec_end:] = 0
        return arrivals

    def new_columns(self, lanes: np.ndarray, y: np.ndarray, v: np.ndarray, ramp: np.ndarray, t: float) -> np.ndarray:
        m = len(lanes)
        if self.next_id + m > self.pool_n:
            self._grow_pool(max(2000, m))
        ids = np.arange(self.next_id, self.next_id + m)
        self.next_id += m
        p = self.pool
        C = np.zeros((N_FIELDS, m))
        C[F_W] = self.w
        C[F_ID] = ids
        C[F_HASH] = p["hash"][ids]
        C[F_Y] = y
        C[F_V] = v
        C[F_LANE] = lanes
        C[F_LCEND] = t - 10.0
        C[F_LEN] = p["length"][ids] * FT
        C[F_V0] = p["v0"][ids]
        C[F_T] = p["T"][ids]
        C[F_S0] = p["s0"][ids]
        C[F_A] = p["a"][ids]
        C[F_B] = p["b"][ids]
        C[F_POL] = p["polite"][ids]
        share = np.where(ramp, self.site.ramp_exit_share, self.site.exit_share * self.exit_weight[lanes.astype(int)])
        C[F_EXIT] = p["u_exit"][ids] < share
        C[F_RAMP] = ramp
        # I-80's lane 1 is an HOV lane (facts §1.2): the vehicles that enter on it are the ones allowed on it.
        C[F_HOV] = lanes == (self.site.hov_lane or -1)
        C[F_ENTRY] = np.where(ramp, self.g.ramp_start, 0.0)
        C[F_FIRST] = -1
        C[F_LCS] = p["lc_scale"][ids]
        C[F_VF] = p["v_factor"][ids]
        for f, k in ((F_WA1, "wa1"), (F_WF1, "wf1"), (F_WP1, "wp1"), (F_WA2, "wa2"), (F_WF2, "wf2"), (F_WP2, "wp2")):
            C[f] = p[k][ids]
        C[F_X] = self.g.centre[lanes.astype(int)] + wobble(C, t)
        return C

    def populate(self) -> np.ndarray:
        """A congested equilibrium on every main lane, upstream end to downstream end (through traffic)."""
        v_init = 6.0 if self.site.name == "i-80" else 10.0
        rng = self.init_rng
        cols = []
        lo, hi = -UPSTREAM_M + 5.0, self.g.L + DOWNSTREAM_M - 5.0
        for lane in range(1, self.site.main_lanes + 1):
            n = int((hi - lo) / 7.0) + 1
            c = self.new_columns(np.full(n, lane), np.zeros(n), np.full(n, v_init), np.zeros(n, bool), 0.0)
            # front to front: the leader's length, the follower's s0 and a time gap of ~1.3 s
            gaps = c[F_LEN][:-1] + c[F_S0][1:] + v_init * 1.3 * rng.uniform(0.8, 1.3, n - 1)
            c[F_Y] = hi - rng.uniform(0, 20) - np.concatenate([[0.0], np.cumsum(gaps)])
            c[F_EXIT] = 0
            cols.append(c[:, c[F_Y] > lo])
        return np.concatenate(cols, axis=1)


def wobble(S: np.ndarray, t: float) -> np.ndarray:
    """Lateral offset from the lane centre while keeping the lane, m: two slow sines per vehicle."""
    return S[F_WA1] * np.sin(S[F_WF1] * t + S[F_WP1]) + S[F_WA2] * np.sin(S[F_WF2] * t + S[F_WP2])


class Simulation:
    """Several periods, each on its own road, advanced together step by step."""

    def __init__(self, specs: Sequence[tuple[Site, Period, int]], minutes: float):
        self.worlds = [World(w, site, period, seed, minutes) for w, (site, period, seed) in enumerate(specs)]
        nw = len(self.worlds)
        ws = self.worlds

        def arr(f, dtype=float):
            return np.array([f(x.g) for x in ws], dtype=dtype)

        self.L = arr(lambda g: g.L)
        self.ramp_lane = arr(lambda g: g.ramp, np.int64)
        self.ramp_start = arr(lambda g: g.ramp_start)
        self.ramp_end = arr(lambda g: g.ramp_end)
        self.merge_from = arr(lambda g: g.merge_from)
        self.ramp_target = arr(lambda g: g.site.ramp_target_lane, np.int64)
        # Where the on-ramp merges into a through lane (I-80) rather than an auxiliary lane (US-101, whose weave
        # is calibrated on the plain MOBIL merge), the merge logic of SIM_VERSION 2.2 applies.
        self.through_merge = arr(lambda g: g.site.ramp_target_lane <= g.main, bool)
        self.any_through_merge = bool(self.through_merge.any())
        self.aux = arr(lambda g: g.aux, np.int64)
        self.aux_start = arr(lambda g: g.aux_start)
        self.aux_end = arr(lambda g: g.aux_end)
        self.off = arr(lambda g: g.off, np.int64)
        self.off_start = arr(lambda g: g.off_start)
        self.off_end = arr(lambda g: g.off_end)
        self.main = arr(lambda g: g.main, np.int64)
        self.hov = arr(lambda g: g.site.hov_lane or -1, np.int64)
        self.right_penalty = arr(lambda g: HOV_SITE_RIGHT_PENALTY if g.site.hov_lane else LEFT_BIAS)
        # The drivers' acceleration noise std per world, m/s² (sites.Period.acc_noise_sd; faded out below 2 m/s so
        # that stopped vehicles stay put).
        self.acc_noise_sd = np.array([x.period.acc_noise_sd for x in ws])
        self.drop_y0 = np.array([x.drop_y[0] for x in ws])
        self.drop_y1 = np.array([x.drop_y[1] for x in ws])
        self.any_drop = any(x.period.drop_ft for x in ws)
        self.rec_start = np.array([x.rec_start for x in ws], np.int64)
        self.exit_deadline = arr(lambda g: g.exit_deadline)
        self.lane_end = np.stack([x.g.lane_end for x in ws]).ravel()  # [w * MAX_LANES + lane]
        self.centre = np.stack([x.g.centre for x in ws]).ravel()
        self.slot_w = np.concatenate([np.full(len(x.slot_lane), x.w) for x in ws])
        self.slot_lane = np.concatenate([x.slot_lane for x in ws]).astype(float)
        self.slot_y0 = np.concatenate([x.slot_y0 for x in ws])
        self.slot_vfree = np.concatenate([x.slot_vfree for x in ws])
        self.slot_key = self.slot_w * MAX_LANES + self.slot_lane
        self.pending = np.zeros(len(self.slot_w))
        # Arrivals per step and slot for all worlds (none after a world's last step).
        steps = max(x.max_steps for x in ws) + 1 if nw else 1
        self.arrivals = np.zeros((steps, len(self.slot_w)), np.int16)
        col = 0
        for x in ws:
            k = len(x.slot_lane)
            self.arrivals[: x.arrivals.shape[0], col:col + k] = x.arrivals
            col += k
        self.rec: list[tuple[np.ndarray, ...]] = []
        self.firsts: list[tuple[np.ndarray, np.ndarray, int]] = []
        self.S = np.concatenate([x.populate() for x in ws], axis=1) if nw else np.zeros((N_FIELDS, 0))

    # ---- the run ------------------------------------------------------------------------------------------
    def run(self, progress: Callable[[float], None] | None = None) -> list[Trace]:
        step = 0
        est = max(x.rec_end for x in self.worlds) + 1500
        while not all(x.done for x in self.worlds):
            self._step(step)
            step += 1
            if progress is not None and step % 100 == 0:
                progress(min(step / est, 0.99))
            for x in self.worlds:
                if x.done or step < x.rec_end or step % LC_EVERY:
                    continue
                mine = self.S[F_W] == x.w
                first = self.S[F_FIRST, mine]
                if step >= x.max_steps or not ((first >= 0) & (first < x.rec_end)).any():
                    x.done = True
                    x.stats["steps"] = step
                    self.S = self.S[:, ~mine]
                    self.arrivals[:, self.slot_w == x.w] = 0
                    self.pending[self.slot_w == x.w] = 0
        if progress is not None:
            progress(1.0)
        return self._traces()

    def _step(self, step: int) -> None:
        S = self.S
        t = step * DT
        n = S.shape[1]
        if n == 0:
            self._insert(step, t, None)
            return
        w = S[F_W].astype(np.int64)
        y, v, length = S[F_Y], S[F_V], S[F_LEN]
        a_prev = S[F_ACC]
        lane = S[F_LANE].astype(np.int64)
        lc = S[F_LC] > 0
        wl = w * MAX_LANES

        # Effective IDM parameters: the downstream bottleneck caps the speed and stretches the time gap.
        vcap = np.array([x.vcap[min(step, x.max_steps)] for x in self.worlds])[w]
        tfac = np.array([x.tfac[min(step, x.max_steps)] for x in self.worlds])[w]
        bw = np.minimum(np.maximum((y - (self.L[w] + BOTTLENECK_START_M)) / BOTTLENECK_RAMP_M, 0.0), 1.0)
        vmax = np.array([x.period.v_max for x in self.worlds])[w]
        v0 = np.minimum(np.minimum(S[F_V0], vmax * S[F_VF]), vcap + (1.0 - bw) * 60.0)
        v0 = np.where(lane == self.off[w], np.minimum(v0, V_OFF_RAMP), v0)
        T = S[F_T] * (1.0 + bw * (tfac - 1.0))
        # A capacity drop inside the section (US-101 p1's on-ramp merge): a longer time gap over its stretch,
        # phased in and out over DROP_RAMP_M. Without one in the batch the factor is exactly 1: skipped.
        if self.any_drop:
            dfac = np.array([x.dfac[min(step, x.max_steps)] for x in self.worlds])[w]
            dw = np.clip(np.minimum(y - self.drop_y0[w], self.drop_y1[w] - y) / DROP_RAMP_M, 0.0, 1.0)
            T = T * (1.0 + dw * (dfac - 1.0))
        # I-80's lane 1 is an HOV lane: it carries 24.7 % of the entering vehicles (facts §2.2) at shorter gaps, and
        # only the vehicles that enter on it use it (F_HOV, see _lane_changes).
        T = np.where(lane == self.hov[w], T * HOV_TIME_GAP_FACTOR, T)
        # A vehicle that has just merged from the on-ramp keeps a short gap to its new leader and relaxes to its
        # own time gap over MERGE_RELAX_S (facts §4.3: the new leader gap is about 0.58 of the normal gap right
        # after an I-80 merge and recovers within about 10 s).
        # The vehicle behind it keeps a shorter time gap too and relaxes likewise (lag_relax, by leader).
        since = t - S[F_LCT0]
        merged = (S[F_LCO] == self.ramp_lane[w]) & (lane != self.ramp_lane[w]) & (since < MERGE_RELAX_S) & self.through_merge[w]
        lag_relax = np.ones(n)
        if merged.any():
            ramp_up = np.where(merged, since / MERGE_RELAX_S, 1.0)
            T = T * (MERGE_RELAX_T0 + (1.0 - MERGE_RELAX_T0) * ramp_up)
            lag_relax = MERGE_RELAX_LAG0 + (1.0 - MERGE_RELAX_LAG0) * ramp_up
        s0, a, b = S[F_S0], S[F_A], S[F_B]

        # Occupancy entries: every vehicle in its (target) lane; lane changers also in their origin lane; a
        # vehicle that must merge but finds no gap noses into the target lane (F_WISH), and the vehicle behind it
        # there treats it as a leader and opens the gap (cooperative merging).
        # A lane changer holds its origin lane until its front centre crosses the lane line (half-way).
        lc_idx = np.flatnonzero(lc & (t - S[F_LCT0] < 0.5 * S[F_LCDUR]))
        wish_idx = np.flatnonzero(S[F_WISH] > 0)
        n2 = n + len(lc_idx)
        for attempt in range(2):
            owner = np.concatenate([np.arange(n), lc_idx, wish_idx])
            elane = np.concatenate([lane, S[F_LCO, lc_idx].astype(np.int64), S[F_WISH, wish_idx].astype(np.int64)])
            keys = (w[owner] * MAX_LANES + elane) * KEY_LANE + (y[owner] + KEY_SHIFT)
            order = np.argsort(keys)
            skeys = keys[order]
            sown = owner[order]
            m = len(order)
            same_next = np.zeros(m, bool)
            slane_key = np.floor(skeys / KEY_LANE)
            same_next[:-1] = slane_key[1:] == slane_key[:-1]
            if not len(wish_idx) or attempt:
                break
            # A nosing-in vehicle only holds back a follower that is still behind it and can stop in time;
            # one that is alongside or too close by now is not asked to (the entry is dropped).
            rank0 = np.empty(m, np.int64)
            rank0[order] = np.arange(m)
            r = rank0[n2:]
            behind = r - 1
            has_b = (behind >= 0) & (slane_key[np.maximum(behind, 0)] == slane_key[r])
            fb = sown[np.maximum(behind, 0)]
            gap_b = y[wish_idx] - length[wish_idx] - y[fb]
            # (closing in on it: at about the same speed it only has to drop back)
            closing = np.where(self.through_merge[w[wish_idx]], np.maximum(v[fb] - v[wish_idx], 0.0), v[fb])
            keep = ~has_b | (gap_b > 1.0 + closing * closing / 8.0)
            if keep.all():
                break
            S[F_WISH, wish_idx[~keep]] = 0
            wish_idx = wish_idx[keep]
        lead_s = np.full(m, -1)
        lead_s[:-1] = np.where(same_next[:-1], sown[1:], -1)
        lead_e = np.empty(m, np.int64)
        lead_e[order] = lead_s
        rank = np.empty(m, np.int64)
        rank[order] = np.arange(m)

        def acc_vs(i, ld, lane_i, ends=True):
            """IDM acceleration of vehicles i behind leaders ld (-1 = none) in lanes lane_i; a lane that ends is
            a standing obstacle at its end (where `ends`)."""
            has = ld >= 0
            ldc = np.where(has, ld, 0)
            gap = np.where(has, y[ldc] - length[ldc] - y[i], np.inf)
            dv = np.where(has, v[i] - v[ldc], 0.0)
            al = np.where(has, a_prev[ldc], 0.0)
            gap_end = np.where(ends, self.lane_end[wl[i] + lane_i] - y[i], np.inf)
            use_end = gap_end < gap
            gap = np.where(use_end, gap_end, gap)
            dv = np.where(use_end, v[i], dv)
            al = np.where(use_end, 0.0, al)
            Ti = T[i]
            # Right behind a vehicle that has just merged, a driver keeps lag_relax of its time gap (its standstill
            # gap and its braking for a closing speed stay as they are).
            Ti = np.where(has & ~use_end, Ti * lag_relax[ldc], Ti)
            # Drivers on an acceleration lane that ends in a taper run closer to its end than to a stopped vehicle.
            Ti = np.where(use_end & self.through_merge[w[i]], Ti * LANE_END_T_FACTOR, Ti)
            return idm(v[i], v0[i], Ti, s0[i], a[i], b[i], gap, dv, al)

        acc = acc_vs(np.arange(n), lead_e[:n], lane)
        if len(lc_idx):
            # A vehicle merging out of the acceleration lane into a through lane is not held by that lane's end
            # (it is already steering into the gap it has taken) until it is nearly there.
            out_of_ramp = (elane[n:n2] == self.ramp_lane[w[lc_idx]]) & self.through_merge[w[lc_idx]] & (
                self.ramp_end[w[lc_idx]] - y[lc_idx] > MERGE_END_MARGIN_M)
            acc[lc_idx] = np.minimum(acc[lc_idx], acc_vs(lc_idx, lead_e[n:n2], elane[n:n2], ~out_of_ramp))
        # Gap seeking on the acceleration lane: an on-ramp vehicle also follows the vehicle that would lead it
        # in the target lane (at a merging driver's short time gap, and braking no harder than SYNC_B for it),
        # so that it rolls alongside that lane at its speed and merges into a gap behind that vehicle instead
        # of stopping at the end of the lane (facts §2.2: I-80 merges roll in at about 3.6 m/s).
        seek = np.flatnonzero((lane == self.ramp_lane[w]) & ~lc & (y >= self.merge_from[w]) & self.through_merge[w])
        if len(seek):
            nl = self._leader_in(seek, lane[seek] - 1, w, y, skeys, sown, slane_key)
            nlc = np.maximum(nl, 0)
            gap_nl = y[nlc] - length[nlc] - y[seek]
            has = (nl >= 0) & (gap_nl > 0.0)
            if has.any():
                i, ld = seek[has], nl[has]
                a_seek = idm(v[i], v0[i], T[i] * SYNC_T_FACTOR, s0[i], a[i], b[i], gap_nl[has], v[i] - v[ld], a_prev[ld])
                acc[i] = np.minimum(acc[i], np.maximum(a_seek, -SYNC_B))
        # Driver-internal variability: an AR(1) acceleration noise per driver (correlation time ACC_NOISE_TAU_S),
        # drawn from a hash of (vehicle, step) so that a world's run does not depend on the others.
        # It is updated every NOISE_EVERY steps (the hashes are a noticeable share of a step's work).
        if step % NOISE_EVERY == 0:
            u1 = _uniform_hash(S[F_HASH], step, 7)
            u2 = _uniform_hash(S[F_HASH], step, 8)
            xi = np.sqrt(-2.0 * np.log(u1)) * np.cos(2.0 * np.pi * u2)
            rho = np.exp(-NOISE_EVERY * DT / ACC_NOISE_TAU_S)
            S[F_NOISE] = rho * S[F_NOISE] + np.sqrt(1.0 - rho * rho) * xi
        acc = acc + self.acc_noise_sd[w] * S[F_NOISE] * np.minimum(v / 2.0, 1.0)

        # ---- lane changes (MOBIL), once a second ----
        if step % LC_EVERY == 0 or (step % MERGE_EVERY == 0 and self.any_through_merge):
            self._lane_changes(step, t, acc, w, lane, lc, v0, T, skeys, sown, slane_key, rank, lead_e,
                               merges_only=step % LC_EVERY != 0)
            lane = S[F_LANE].astype(np.int64)

        # ---- record the state at t (with the acceleration applied over the next step) ----
        off = self.off[w]
        exit_y = np.where(lane == off, self.off_end[w], self.L[w])
        rec = (y >= S[F_ENTRY]) & (y <= exit_y)
        fresh = rec & (S[F_FIRST] < 0)
        if fresh.any():
            S[F_FIRST, fresh] = step
            self.firsts.append((w[fresh], S[F_ID, fresh].astype(np.int64), step))
        # Rows are kept from the recording window's first frame on: vehicles already on the section then are
        # recorded from that frame (as in the real files), those that entered during the warm-up and left
        # before it are not.
        rec &= step >= self.rec_start[w]

        # ---- longitudinal update (ballistic), never through the leader ----
        v_new = v + acc * DT
        y_new = y + 0.5 * (v + v_new) * DT
        stop = v_new < 0.0
        if stop.any():
            ac = np.minimum(acc[stop], -1e-6)
            y_new[stop] = y[stop] - v[stop] * v[stop] / (2.0 * ac)
            v_new[stop] = 0.0
        lead_ok = lead_e[:n2] >= 0
        fol = owner[:n2][lead_ok]
        ld = lead_e[:n2][lead_ok]
        ymax = np.full(n, np.inf)
        np.minimum.at(ymax, fol, y_new[ld] - length[ld] - 0.1)
        bad = y_new > ymax
        if bad.any():
            for x in self.worlds:
                x.stats["clamps"] += int((bad & (w == x.w)).sum())
            yb = np.maximum(y[bad], ymax[bad])
            y_new[bad] = yb
            v_new[bad] = np.maximum(0.0, 2.0 * (yb - y[bad]) / DT - v[bad])
        acc_applied = (v_new - v) / DT
        if rec.any():
            self.rec.append((w[rec].astype(np.int8), S[F_ID, rec].astype(np.int32), np.full(int(rec.sum()), step, np.int32),
                             y[rec], S[F_X, rec], v[rec], acc_applied[rec]))
        S[F_Y] = y_new
        S[F_V] = v_new
        S[F_ACC] = acc_applied

        # ---- lateral motion ----
        t1 = t + DT
        lc = S[F_LC] > 0
        keep_x = self.centre[wl + lane] + wobble(S, t1)
        if lc.any():
            tau = (t1 - S[F_LCT0]) / np.where(lc, S[F_LCDUR], 1.0)
            x_lc = S[F_LCX0] + (S[F_LCX1] - S[F_LCX0]) * min_jerk(tau)
            done = lc & (tau >= 1.0)
            S[F_X] = np.where(lc & ~done, x_lc, keep_x)
            if done.any():
                S[F_LC, done] = 0
                S[F_LCEND, done] = t
        else:
            S[F_X] = keep_x

        # ---- leave: through vehicles at the end of the downstream stretch, exiters at the off-ramp end ----
        yN = S[F_Y]
        gone = (yN > self.L[w] + DOWNSTREAM_M) | ((lane == off) & (yN > self.off_end[w]))
        # Exiting vehicles that missed the auxiliary lane give up and go through.
        missed = (S[F_EXIT] > 0) & (yN > self.exit_deadline[w]) & (lane != self.aux[w]) & (lane != off)
        if missed.any():
            S[F_EXIT, missed] = 0
        ins = self._entry_gaps(step, skeys, sown, y, length, v)
        if gone.any():
            self.S = S[:, ~gone]
        self._insert(step, t, ins)

    @staticmethod
    def _leader_in(i, tgt, w, y, skeys, sown, slane_key):
        """The vehicle (-1: none) that would lead vehicles i in lanes tgt, skipping their own entries there (a
        nosing-in vehicle is listed in both lanes)."""
        m = len(skeys)
        key = w[i] * MAX_LANES + tgt
        pos = np.searchsorted(skeys, key * KEY_LANE + (y[i] + KEY_SHIFT))
        posc = np.minimum(pos, m - 1)
        pos = np.where((pos < m) & (sown[posc] == i), pos + 1, pos)
        posc = np.minimum(pos, m - 1)
        return np.where((pos < m) & (slane_key[posc] == key), sown[posc], -1)

    def _lane_changes(self, step, t, acc, w, lane, lc, v0, T, skeys, sown, slane_key, rank, lead_e,
                      merges_only=False):
        """MOBIL decisions of every vehicle, or (merges_only) of the on-ramp vehicles that merge into a through
        lane only."""
        S = self.S
        y, v, length = S[F_Y], S[F_V], S[F_LEN]
        s0, a, b, pol = S[F_S0], S[F_A], S[F_B], S[F_POL]
        exiting = S[F_EXIT] > 0
        aux_w, off_w, ramp_w = self.aux[w], self.off[w], self.ramp_lane[w]
        # Discretionary changes need some speed; a vehicle that must leave its lane may creep out of it.
        eligible = (~lc) & (t - S[F_LCEND] >= LC_COOLDOWN_S) & (lane != off_w)
        eligible &= (v > 0.3) | (lane == ramp_w) | (lane == aux_w) | exiting
        # Not right at the entry point, where vehicles are being inserted.
        eligible &= y > -UPSTREAM_M + 20.0
        if merges_only:
            scope = (lane == ramp_w) & self.through_merge[w]
            eligible &= scope
            S[F_WISH, scope] = 0
        else:
            S[F_WISH] = 0
        cand = np.flatnonzero(eligible)
        if not len(cand):
            return
        m = len(skeys)
        wc = w[cand]
        wlc = wc * MAX_LANES
        yc, vc, lc_ = y[cand], v[cand], lane[cand]
        ex = exiting[cand]
        aux, off, ramp = aux_w[cand], off_w[cand], ramp_w[cand]
        main = self.main[wc]

        # Own-lane leader and follower.
        own_lead = lead_e[cand]
        fr = np.maximum(rank[cand] - 1, 0)
        has_of = (rank[cand] >= 1) & (slane_key[fr] == wlc + lc_)
        own_fol = np.where(has_of, sown[fr], -1)

        def gap_to(i_y, ld):
            has = ld >= 0
            ldc = np.where(has, ld, 0)
            return np.where(has, y[ldc] - length[ldc] - i_y, np.inf), np.where(has, v[ldc], 0.0)

        # The old follower's acceleration once this vehicle has gone (it then follows this vehicle's leader).
        of_c = np.where(has_of, own_fol, 0)
        g_of, v_ld_own = gap_to(y[of_c], own_lead)
        a_prev = S[F_ACC]
        a_ld_own = np.where(own_lead >= 0, a_prev[np.maximum(own_lead, 0)], 0.0)
        a_of_new = idm(v[of_c], v0[of_c], T[of_c], s0[of_c], a[of_c], b[of_c], g_of, v[of_c] - v_ld_own, a_ld_own)
        d_of = np.where(has_of, a_of_new - acc[of_c], 0.0)

        wish_lane = np.zeros(len(cand))
        best_score = np.full(len(cand), -np.inf)
        best_dir = np.zeros(len(cand), np.int64)
        best_tgt = np.zeros(len(cand), np.int64)
        mand_best = np.zeros(len(cand), bool)
        for k, d in enumerate((-1, 1)):
            tgt = lc_ + d
            tgt = np.where((lc_ == aux) & (d > 0), off, tgt)  # right of the auxiliary lane lies the off-ramp
            # Which moves exist here.
            to_main = (tgt >= 1) & (tgt <= main)
            valid = to_main & (lc_ <= main)  # main -> main
            valid |= to_main & (lc_ == aux) & (d < 0)  # aux -> main
            valid |= (lc_ == ramp) & (d < 0) & (yc >= self.merge_from[wc]) & (yc < self.ramp_end[wc])
            # main -> aux: through traffic may use it while it lasts, exiters must.
            valid |= (tgt == aux) & (lc_ == main) & (yc >= self.aux_start[wc]) & (
                yc < self.aux_end[wc] - np.where(ex, 10.0, 200.0))
            valid |= (tgt == off) & (lc_ == aux) & ex & (yc >= self.off_start[wc]) & (yc < self.aux_end[wc])
            # exiters do not move left; through traffic does not take the off-ramp
            valid &= ~(ex & (d < 0) & (lc_ != ramp))
            # Only HOV vehicles enter the HOV lane (facts §1.2: I-80 lane 1; the periods lie in its HOV hours).
            # Open to all, it was the fast lane at its short gaps and lanes 2-6 emptied into it: 12 left changes
            # among lanes 1-5 for each right one in I-80 p1 (issue 10: about 3.5).
            valid &= ~((tgt == self.hov[wc]) & (S[F_HOV, cand] == 0))
            if not valid.any():
                continue
            # Mandatory moves and their urgency (m/s², grows towards the deadline).
            mand = (lc_ == ramp) | ((lc_ == aux) & ~ex & (d < 0)) | (ex & (d > 0))
            lanes_to_go = np.where(ex, np.maximum(aux - lc_, 1), 1)
            deadline = np.where(lc_ == ramp, self.ramp_end[wc],
                                np.where(ex & (lc_ != aux), self.exit_deadline[wc] - 60.0 * (lanes_to_go - 1),
                                         self.aux_end[wc]))
            dist = deadline - yc
            urg = np.where(mand, 0.8 + 2.5 * np.clip(1.0 - dist / 250.0, 0.0, 1.0), 0.0)
            # exiters far upstream only drift right slowly
            urg = np.where(ex & (d > 0) & (lc_ != aux) & (dist > 500.0), 0.15, urg)
            # Neighbours in the target lane (skipping this vehicle's own nosing-in entry there).
            qk = (wlc + tgt) * KEY_LANE + (yc + KEY_SHIFT)
            pos = np.searchsorted(skeys, qk)
            posc = np.minimum(pos, m - 1)
            pos = np.where((pos < m) & (sown[posc] == cand), pos + 1, pos)
            posc = np.minimum(pos, m - 1)
            has_nl = (pos < m) & (slane_key[posc] == wlc + tgt)
            nl = np.where(has_nl, sown[posc], -1)
            pf = np.maximum(pos - 1, 0)
            has_nf = (pos >= 1) & (slane_key[pf] == wlc + tgt)
            nfc = np.where(has_nf, sown[pf], 0)
            gap_f, v_nl = gap_to(yc, nl)
            gap_b = np.where(has_nf, yc - length[cand] - y[nfc], np.inf)
            end_t = self.lane_end[wlc + tgt] - yc
            use_end = end_t < gap_f
            gf = np.where(use_end, end_t, gap_f)
            dvf = np.where(use_end, vc, vc - v_nl)
            ci = cand
            a_nl = np.where(use_end | ~has_nl, 0.0, a_prev[np.maximum(nl, 0)])
            a_self_new = idm(vc, v0[ci], T[ci], s0[ci], a[ci], b[ci], gf, dvf, a_nl)
            a_nf_new = idm(v[nfc], v0[nfc], T[nfc], s0[nfc], a[nfc], b[nfc], gap_b, v[nfc] - vc, a_prev[ci])
            d_nf = np.where(has_nf, a_nf_new - acc[nfc], 0.0)
            b_safe = np.where(mand, 4.0, 2.0)
            s_min = np.where(mand, 0.5, 2.0) + np.where(mand, 0.1, 0.3) * vc
            # Safe: room for both, and each can brake to the other's speed at no more than b_safe.
            v_f = np.where(has_nf, v[nfc], 0.0)
            close_f = np.maximum(vc - v_nl, 0.0) ** 2 / (2.0 * b_safe)
            close_b = np.maximum(v_f - vc, 0.0) ** 2 / (2.0 * b_safe)
            safe = (gap_f > s_min + close_f) & (gap_b > s_min + close_b) & (a_nf_new > -b_safe) & (a_self_new > -b_safe)
            # An on-ramp vehicle accepts a gap by its critical time gaps instead (facts §4.3: I-80 critical gaps
            # 0.24 s lead, 0.34 s lag), with room for either to brake to the other's speed at b_safe.
            merge_ok = (gap_f > MERGE_MIN_GAP_M + vc * MERGE_CRIT_LEAD_S + close_f) & (gap_b > MERGE_MIN_GAP_M + v_f * MERGE_CRIT_LAG_S + close_b)
            through = self.through_merge[wc]
            safe = np.where((lc_ == ramp) & through, merge_ok, safe)
            p_eff = np.where(mand, 0.1, pol[ci])
            incentive = a_self_new - acc[ci] + p_eff * (d_nf + d_of)
            # A ramp vehicle takes the first safe gap (facts §2.2: I-80 merges roll in at ~3.6 m/s), whatever
            # the target lane's speed.
            incentive = np.where(lc_ == ramp, np.maximum(incentive, 0.0), incentive)
            # Moving left pays (faster lanes; about 3.5 left for each right change among lanes 1-5), moving right
            # costs (HOV_SITE_RIGHT_PENALTY on I-80).
            incentive = incentive + np.where(d < 0, LEFT_BIAS, -self.right_penalty[wc])
            # Through traffic entering the auxiliary lane pays a penalty (it must leave again).
            incentive = np.where((tgt == aux) & ~ex, incentive - AUX_PENALTY, incentive)
            # Through traffic keeps out of the lane that on-ramp vehicles merge into, near the merge (it leaves
            # that lane ahead of the on-ramp and does not enter it alongside the acceleration lane).
            near_merge = (lc_ <= main) & (self.ramp_target[wc] <= main) & (yc < self.ramp_end[wc]) & (
                yc >= self.merge_from[wc] - MERGE_AVOID_BEFORE_M)
            incentive = np.where(near_merge & (lc_ == self.ramp_target[wc]), incentive + MERGE_AVOID, incentive)
            incentive = np.where(near_merge & (tgt == self.ramp_target[wc]), incentive - MERGE_AVOID, incentive)
            u = _uniform_hash(S[F_HASH, ci], step, k)
            noise = LC_NOISE * np.log(u / (1.0 - u))
            score = incentive + urg - np.where(mand, 0.0, LC_THRESHOLD) + noise
            ok = valid & safe & (score > 0.0)
            better = ok & (score > best_score)
            best_score = np.where(better, score, best_score)
            best_dir = np.where(better, d, best_dir)
            best_tgt = np.where(better, tgt, best_tgt)
            mand_best = np.where(better, mand, mand_best)
            # Mandatory, no acceptable gap, deadline near: nose in if the vehicle behind there can still stop.
            # An on-ramp vehicle noses in near the end of the acceleration lane, and before that only while it
            # rolls at about the target lane's speed (the courtesy of a congested merge: the vehicle behind lets
            # in one that is alongside it, not one that is waiting).
            # At about the same speed the vehicle behind needs no room to stop: it only drops back (the ACC
            # model's constant-acceleration heuristic keeps its braking near b for a cut-in that is not closing).
            # (Into an auxiliary lane: anywhere in the merge zone, the zipper of a congested weave.)
            near = np.where(through, (dist < 150.0) & ((lc_ != ramp) | (dist < NOSE_RAMP_M)),
                            (dist < 150.0) | (lc_ == ramp))
            courtesy = (lc_ == ramp) & through & (np.abs(vc - v_f) < COURTESY_DV)
            closing = np.where(through, np.maximum(v_f - vc, 0.0), v_f)
            nose = valid & mand & ~safe & (near | courtesy) & (gap_f > 0.5) & (gap_b > 1.0 + closing * closing / 6.0)
            wish_lane = np.where(nose, tgt, wish_lane)
        go = best_dir != 0
        S[F_WISH, cand] = np.where(go, 0, wish_lane)
        if not go.any():
            return
        ci, tgt, mand_go = cand[go], best_tgt[go], mand_best[go]
        # Two vehicles must not start into the same gap: keep the front one.
        tk = w[ci] * MAX_LANES + tgt
        o = np.lexsort((y[ci], tk))
        ci, tgt, tk, mand_go = ci[o], tgt[o], tk[o], mand_go[o]
        conflict = np.zeros(len(ci), bool)
        if len(ci) > 1:
            close = y[ci[1:]] - length[ci[1:]] - y[ci[:-1]] < 3.0 + v[ci[:-1]] * 0.8
            conflict[:-1] = (tk[1:] == tk[:-1]) & close
        ci, tgt, mand_go = ci[~conflict], tgt[~conflict], mand_go[~conflict]
        if not len(ci):
            return
        # Log-normal and speed dependent (facts §4.1 [S20]): a driver factor and one per change, longer when slow.
        ue = _uniform_hash(S[F_HASH, ci], step, 9)
        z = np.sqrt(2.0) * _erfinv(2.0 * ue - 1.0)
        slow = 1.0 + 0.35 * np.clip(1.0 - v[ci] / 12.0, 0.0, 1.0)
        dur = np.clip(LC_BASE_S * S[F_LCS, ci] * slow * np.exp(0.25 * z) * np.where(mand_go, 0.8, 1.0), 1.5, 10.0)
        # A vehicle merging out of an acceleration lane near its end crosses the lane line before it gets there
        # (the end does not hold it back, see _step), accelerating at its a.
        wci = w[ci]
        out = (lane[ci] == self.ramp_lane[wci]) & self.through_merge[wci]
        if out.any():
            d_end = np.maximum(self.ramp_end[wci] - y[ci] - MERGE_END_MARGIN_M, 0.0)
            t_end = (np.sqrt(v[ci] ** 2 + 2.0 * S[F_A, ci] * d_end) - v[ci]) / S[F_A, ci]
            dur = np.where(out, np.clip(np.minimum(dur, 2.0 * t_end), 1.5, 10.0), dur)
        S[F_LCO, ci] = lane[ci]
        S[F_LANE, ci] = tgt
        S[F_LC, ci] = 1
        S[F_LCT0, ci] = t
        S[F_LCDUR, ci] = dur
        S[F_LCX0, ci] = S[F_X, ci]
        # Land on the wobble the vehicle will have when the motion ends, so there is no jump then.
        end = S[:, ci]
        S[F_LCX1, ci] = self.centre[w[ci] * MAX_LANES + tgt] + wobble(end, t + dur)
        wc = w[ci]
        for x in self.worlds:
            mine = wc == x.w
            x.stats["lane_changes"] += int(mine.sum())
            x.stats["mandatory"] += int((mine & mand_go).sum())

    def _entry_gaps(self, step, skeys, sown, y_old, length, v_old):
        """Queued arrivals and, per entry slot, the gap to the last vehicle at or beyond the entry point and
        its speed (from the positions at the start of the step: slightly conservative)."""
        self.pending += self.arrivals[min(step, self.arrivals.shape[0] - 1)]
        want = np.flatnonzero(self.pending >= 1)
        if not len(want):
            return want, np.zeros(0), np.zeros(0)
        y0 = self.slot_y0[want]
        q = self.slot_key[want] * KEY_LANE + (y0 + KEY_SHIFT)
        m = len(skeys)
        pos = np.searchsorted(skeys, q)
        posc = np.minimum(pos, m - 1)
        found = (pos < m) & (np.floor(skeys[posc] / KEY_LANE) == self.slot_key[want])
        j = sown[posc]
        gap = np.where(found, y_old[j] - length[j] - y0, np.inf)
        v_ahead = np.where(found, v_old[j] + 0.5, np.inf)
        return want, gap, v_ahead

    def _insert(self, step: int, t: float, ins) -> None:
        """Vehicles queued at an entry point enter once the gap there allows the speed of the vehicle ahead."""
        if ins is None:
            self.pending += self.arrivals[min(step, self.arrivals.shape[0] - 1)]
            want = np.flatnonzero(self.pending >= 1)
            gap, v_ahead = np.full(len(want), np.inf), np.full(len(want), np.inf)
        else:
            want, gap, v_ahead = ins
        if not len(want):
            return
        v_ins = np.minimum(v_ahead, self.slot_vfree[want])
        # A short time gap, as at capacity, so that the entry is not throttled by vehicles entering too slowly.
        ok = gap >= 2.0 + 0.9 * v_ins
        if not ok.any():
            return
        want, v_ins = want[ok], v_ins[ok]
        self.pending[want] -= 1
        cols = []
        for x in self.worlds:
            mine = self.slot_w[want] == x.w
            if not mine.any():
                continue
            lanes = self.slot_lane[want][mine]
            ramp = lanes == x.site.ramp_lane
            cols.append(x.new_columns(lanes, self.slot_y0[want][mine], v_ins[mine], ramp, t))
            x.stats["inserted"] += int(mine.sum())
        self.S = np.concatenate([self.S] + cols, axis=1)

    def _traces(self) -> list[Trace]:
        if self.rec:
            cols = [np.concatenate(c) for c in zip(*self.rec)]
        else:
            cols = [np.zeros(0, t) for t in (np.int8, np.int32, np.int32, float, float, float, float)]
        self.rec = []
        wv, vid, step, y, x, v, acc = cols
        by_w = np.argsort(wv, kind="stable")
        bounds = np.searchsorted(wv[by_w], np.arange(len(self.worlds) + 1))
        if self.firsts:
            fw = np.concatenate([f[0] for f in self.firsts]).astype(np.int64)
            fid = np.concatenate([f[1] for f in self.firsts])
            fst = np.concatenate([np.full(len(f[0]), f[2]) for f in self.firsts])
        else:
            fw = fid = fst = np.zeros(0, np.int64)
        out = []
        for wd in self.worlds:
            sl = by_w[bounds[wd.w]:bounds[wd.w + 1]]
            first = np.full(wd.next_id, -1, np.int64)
            mine = fw == wd.w
            first[fid[mine]] = fst[mine]
            p = wd.pool
            out.append(Trace(vid=vid[sl], step=step[sl], y=y[sl], x=x[sl], v=v[sl], acc=acc[sl], rec_start=wd.rec_start,
                             rec_end=wd.rec_end, length_ft=p["length"][: wd.next_id], width_ft=p["width"][: wd.next_id],
                             cls=p["cls"][: wd.next_id], first=first, stats=wd.stats))
        return out
