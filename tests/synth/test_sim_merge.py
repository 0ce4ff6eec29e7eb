"""The engine's merge rules on a hand-built road: what the vehicle behind a just-merged vehicle answers."""

from __future__ import annotations

import numpy as np

from pipelines.synth import sim
from pipelines.synth.model import idm
from pipelines.synth.sites import get_period


def _merge_pair(dv: float):
    """An I-80 p2 road holding only a vehicle that merged from the on-ramp into lane 6 this instant and, 8 m behind
    it, a through vehicle closing in at dv m/s; one 0.1-s step of the engine at a step with no lane-change decision
    and no noise update. Returns the follower's applied acceleration and its IDM inputs."""
    site, period = get_period("i-80", 1)
    s = sim.Simulation([(site, period, 0)], minutes=0.1)
    world = s.worlds[0]
    step = 1201  # odd and not a multiple of NOISE_EVERY: no lane-change decision, no noise update
    t = step * sim.DT
    assert step % sim.MERGE_EVERY and step % sim.LC_EVERY and step % sim.NOISE_EVERY
    cols = world.new_columns(np.array([6, 6]), np.array([300.0, 300.0]), np.array([4.0, 4.0 + dv]),
                             np.array([True, False]), t)
    lead, fol = 0, 1
    cols[sim.F_LCO, lead] = site.ramp_lane  # it came from the on-ramp, its lateral motion already done
    cols[sim.F_LCT0, lead] = t  # just now: the follower's relaxation is at MERGE_RELAX_LAG0
    cols[sim.F_LCEND, lead] = t
    cols[sim.F_Y, fol] = 300.0 - cols[sim.F_LEN, lead] - 8.0
    cols[sim.F_NOISE] = 0.0
    cols[sim.F_ACC] = 0.0
    s.S = cols
    s.arrivals[:] = 0
    s._step(step)
    f = cols[:, fol]
    v0 = min(f[sim.F_V0], period.v_max * f[sim.F_VF])
    args = (np.array([4.0 + dv]), np.array([v0]), np.array([f[sim.F_T]]), np.array([f[sim.F_S0]]),
            np.array([f[sim.F_A]]), np.array([f[sim.F_B]]), np.array([8.0]), np.array([dv]), np.array([0.0]))
    return float(s.S[sim.F_ACC, 1]), args


def test_follower_of_a_merge_relaxes_only_its_time_gap():
    # facts §4.3: right after an I-80 merge the vehicle behind keeps a shorter gap than normal, i.e. a shorter
    # time gap; its standstill gap and its braking for a closing speed stay what they are. The follower here
    # closes in at 3 m/s on a merger 8 m ahead: its acceleration is the IDM's with T * MERGE_RELAX_LAG0.
    # Before simulator 2.4 the whole desired gap was scaled (the gap answered as 1/MERGE_RELAX_LAG0 longer), which
    # also shrank the standstill gap and the braking for the closing speed: this follower braked less hard (at
    # 0.5: -1.25 instead of -1.84 m/s²), and the old code fails the first assertion.
    got, (v, v0, T, s0, a, b, gap, dv, al) = _merge_pair(dv=3.0)
    want = idm(v, v0, T * sim.MERGE_RELAX_LAG0, s0, a, b, gap, dv, al)[0]
    whole_gap = idm(v, v0, T, s0, a, b, gap / sim.MERGE_RELAX_LAG0, dv, al)[0]
    assert abs(got - want) < 1e-9, (got, want, whole_gap)
    assert got < whole_gap - 0.3, (got, whole_gap)
