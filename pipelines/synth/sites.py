"""The two NGSIM freeway sites and their six 15-minute periods, as the simulator models them.

Geometry, timing and traffic figures are taken from ``shared/spec/ngsim-traffic-facts.md`` (cited below as
"facts §n"); where the sources disagree the value chosen is stated. Lengths here are in **feet** (NGSIM's
unit), times in seconds, flows in vehicles per second; the simulator converts to SI internally.

Coordinates (facts §0): Local_Y runs along the direction of travel from the entry edge, Local_X is lateral,
measured from the left-most edge, both for the front centre of the vehicle. Lane_ID 1 is the left-most lane.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from datetime import datetime, timedelta, timezone

from schemas.raw import DATASETS

PDT = timezone(timedelta(hours=-7))

ACC_NOISE_SD = 0.35
"""Default std of the drivers' acceleration noise, m/s² (driver-internal variability: the waves of stochastic car
following); a period may set its own (Period.acc_noise_sd)."""


@dataclass(frozen=True)
class Period:
    """One recorded 15-minute file: its name, timing and the traffic demand that drives it."""

    index: int
    """0..2 within the site."""
    dataset_id: int
    """1..6, the reference order of schemas.raw.DATASETS."""
    label: str
    """e.g. '0750am-0805am' (schemas.raw.DATASETS)."""
    file_name: str
    """The real download name, e.g. 'trajectories-0750am-0805am.txt'."""
    nominal_start: datetime
    """The period's nominal start (local time, aware)."""
    lead_s: float
    """The first recorded Global_Time lies this many seconds before ``nominal_start`` (facts §0, §2.1)."""
    first_frame: int
    """Frame_ID of the first recorded frame (Frame_IDs need not start at 1: real I-80 p3 starts at 1813)."""
    demand: tuple[float, ...]
    """Main-line demand in veh/s for consecutive 5-minute windows (the last value holds afterwards)."""
    ramp_demand: float
    """On-ramp demand, veh/s."""
    bottleneck: tuple[tuple[float, float, float], ...]
    """Downstream bottleneck over time: (time from recording start in s, speed cap m/s, time-gap factor);
    linearly interpolated. It is the cause of the congestion that backs up through the section."""
    truck_share: float
    """Share of v_Class 3 (facts §3: I-80 4.68 / 3.81 / 2.74 %)."""
    time_gap_factor: float = 1.0
    """Scales the drivers' IDM time gap T (facts §5 population mean 1.29 s on US-101; 1.02 s reaches its
    2,068 veh/h/lane): with the bottleneck's capacity it sets the congested speed in the section."""
    v_max: float = 30.0
    """Cap on the drivers' desired speed, m/s (US-101 p1's fastest stretch runs at 17-20 m/s, facts §2.2); each
    driver's own cap is a share of it (pipelines.synth.sim: heterogeneous desired speeds)."""
    wave_amp: float = 0.0
    """Amplitude of the stop-and-go swing of the bottleneck's speed cap, m/s (0: none)."""
    wave_period_s: float = 180.0
    """Main period of that swing, s."""
    wave_top: float = math.inf
    """The swinging cap never exceeds this, m/s: the waves spend their fast phase at a plateau (facts §2.2: I-80
    downstream 30-s speeds top out near 10 m/s) and reach their slow phase, near standstill, briefly."""
    drop_ft: tuple[float, float] | None = None
    """A capacity drop inside the section: the Local_Y stretch (ft) where drivers keep a longer time gap (None: none).
    US-101 p1's slowest segment is its first, at the on-ramp merge, and traffic speeds up towards the exit
    (facts §2.2 segment speeds): the merge, not the downstream end, is what holds it back."""
    drop: tuple[tuple[float, float], ...] = ()
    """The drop over time: (time from recording start in s, time-gap factor in the stretch); linearly interpolated."""
    acc_noise_sd: float = ACC_NOISE_SD
    """Std of the drivers' acceleration noise in this period, m/s² (pipelines.synth.sim: an AR(1) noise per driver,
    faded out below 2 m/s)."""

    @property
    def first_global_ms(self) -> int:
        """Global_Time (ms since the epoch, UTC) of the first recorded frame."""
        start = self.nominal_start - timedelta(seconds=self.lead_s)
        return int(round(start.timestamp() * 1000))

    @property
    def time_offset_ms(self) -> int:
        """Global_Time = time_offset_ms + 100 * Frame_ID for every row of the period (one offset per period)."""
        return self.first_global_ms - 100 * self.first_frame


@dataclass(frozen=True)
class Site:
    """A freeway study section: lanes, their lateral bands and longitudinal extents, ramps and periods."""

    name: str
    """'us-101' or 'i-80' (the combined CSV's Location)."""
    length_ft: float
    """Study-section length: through vehicles are recorded for 0 <= Local_Y <= length_ft."""
    lane_edges_ft: tuple[float, ...]
    """Lateral lane lines of the main and auxiliary lanes from the left edge: lane k spans
    edges[k-1]..edges[k]."""
    main_lanes: int
    """Number of through lanes (1..main_lanes)."""
    aux_lane: int | None
    """US-101: lane 6, the auxiliary lane between the on-ramp and the off-ramp; I-80: none."""
    aux_span_ft: tuple[float, float] | None
    """Local_Y extent of the auxiliary lane."""
    ramp_lane: int
    """Lane_ID of the on-ramp (7 on both sites)."""
    ramp_band_ft: tuple[float, float]
    """Lateral band of the on-ramp (and off-ramp) lane, right of the last main/aux lane."""
    ramp_span_ft: tuple[float, float]
    """Local_Y extent of the visible on-ramp; its vehicles are recorded from the first value on."""
    ramp_merge_from_ft: float
    """Ramp vehicles may merge into the lane to their left from this Local_Y on."""
    ramp_target_lane: int
    """The lane that on-ramp vehicles merge into (US-101: 6, the auxiliary lane; I-80: 6)."""
    off_lane: int | None
    """US-101: lane 8, the off-ramp; I-80: none."""
    off_span_ft: tuple[float, float] | None
    """Local_Y extent of the visible off-ramp; exiting vehicles leave the record at its end."""
    exit_share: float
    """Share of main-line vehicles that take the off-ramp."""
    ramp_exit_share: float
    """Share of on-ramp vehicles that take the off-ramp (ramp-to-ramp weaving)."""
    entry_lane_shares: tuple[float, ...]
    """Main-line demand split over lanes 1..main_lanes at the upstream boundary."""
    heading_deg: float
    """Direction of travel in the State Plane, degrees counter-clockwise from grid east."""
    origin_ft: tuple[float, float]
    """State Plane position (X, Y) of Local (0, 0)."""
    periods: tuple[Period, ...] = field(default_factory=tuple)
    hov_lane: int | None = None
    """I-80: lane 1, the HOV lane (facts §1.2)."""

    @property
    def lanes(self) -> tuple[int, ...]:
        """All Lane_IDs the site can produce."""
        ids = list(range(1, self.main_lanes + 1))
        if self.aux_lane:
            ids.append(self.aux_lane)
        ids.append(self.ramp_lane)
        if self.off_lane:
            ids.append(self.off_lane)
        return tuple(ids)


def _period(site: str, index: int, nominal: datetime, lead_s: float, first_frame: int, demand, ramp, bn, trucks,
            tgf: float = 1.0, v_max: float = 30.0, wave: tuple[float, ...] = (0.0, 180.0), drop_ft=None, drop=(),
            acc_noise_sd: float = ACC_NOISE_SD):
    dataset_id = [k for k, (loc, _, _) in DATASETS.items() if loc == site][index]
    _, label, file_name = DATASETS[dataset_id]
    return Period(index, dataset_id, label, file_name, nominal, lead_s, first_frame, tuple(demand), ramp, bn, trucks,
                  tgf, v_max, *wave, drop_ft=drop_ft, drop=tuple(drop), acc_noise_sd=acc_noise_sd)


def _origin(local_xy: tuple[float, float], global_xy: tuple[float, float], heading_deg: float) -> tuple[float, float]:
    """The State Plane position of Local (0, 0), given one known (Local, Global) pair of the front centre."""
    h = math.radians(heading_deg)
    (lx, ly), (gx, gy) = local_xy, global_xy
    return (gx - ly * math.cos(h) - lx * math.sin(h), gy - ly * math.sin(h) + lx * math.cos(h))


def _pdt(y: int, mo: int, d: int, h: int, mi: int) -> datetime:
    return datetime(y, mo, d, h, mi, tzinfo=PDT)


# US-101 southbound, 2005-06-15 (facts §1.1, §2). Main lanes: CAD lane lines ~11 ft apart with ~12 ft outer
# lanes, 57 ft in total; auxiliary lane 12 ft. Ramp vehicles first appear at ~490-540 ft and lane-6 samples
# span ~619-1,336 ft (replay environment 560-1,426 ft): on-ramp visible 440-640 ft, merging from 560 ft,
# auxiliary lane 560-1,430 ft. The off-ramp diverges downstream of ~1,340-1,430 ft, and the real lane-6 samples end
# at ~1,336 ft (99.5 % quantile). Exiting vehicles move onto it from 1,150 ft: a move confined to 1,300-1,430 ft made
# them brake for the end of lane 6 and queued the auxiliary lane, which made segment 3 the slowest of US-101 p1
# instead of segment 1. Known deviation: they now show Lane_ID 8 from ~1,257 ft (median), upstream of the real
# diverge, and through traffic on lane 6 still reaches ~1,430 ft. Main-line inflow p1 2.44 / 2.36 / 2.01 veh/s in
# 5-minute windows, on-ramp 6.4 % (p1) and 6.0 % (p2) of vehicles. The first US-101 Global_Time is 1118846979700 = 07:49:39.7 PDT;
# p2 starts 08:04:03.0. Heading: southbound US-101 at the Hollywood section runs south-east.
US101 = Site(
    name="us-101",
    length_ft=2100.0,
    lane_edges_ft=(0.0, 12.0, 23.0, 34.0, 45.0, 57.0, 69.0),
    main_lanes=5,
    aux_lane=6,
    aux_span_ft=(560.0, 1430.0),
    ramp_lane=7,
    ramp_band_ft=(69.0, 81.0),
    ramp_span_ft=(440.0, 720.0),
    ramp_merge_from_ft=560.0,
    ramp_target_lane=6,
    off_lane=8,
    off_span_ft=(1150.0, 1760.0),
    exit_share=0.1,
    ramp_exit_share=0.65,
    entry_lane_shares=(0.21, 0.21, 0.2, 0.19, 0.19),
    heading_deg=-38.0,
    origin_ft=(6451137.641, 1873344.962),
    periods=(
        # p1: the on-ramp merge holds the traffic back (facts §2.2 segment speeds: segment 1 the slowest, speeds
        # rising towards the exit in every 5 minutes): a capacity drop at 480-800 ft (the merge taper and the start
        # of the weave), growing over the period, with a queue upstream of it; the downstream end runs at 17-20 m/s
        # for ~9 min, sags, then breaks down at ~750-810 s (facts §2.2 "Regime"). Ramp demand 0.14 veh/s: 6.4 % of
        # the vehicles recorded (facts §2.2).
        _period("us-101", 0, _pdt(2005, 6, 15, 7, 50), 20.3, 12, (2.44, 2.36, 2.01), 0.14,
                ((0, 19.0, 1.0), (540, 18.0, 1.0), (600, 13.0, 1.3), (690, 9.0, 1.55), (900, 8.5, 1.55)), 0.035,
                0.76, 22.5, drop_ft=(480.0, 800.0),
                drop=((-120, 1.45), (0, 1.35), (300, 1.4), (600, 1.45), (750, 1.6), (900, 1.6))),
        _period("us-101", 1, _pdt(2005, 6, 15, 8, 5), 57.0, 30, (2.25, 2.2, 2.2), 0.17,
                ((0, 14.0, 1.32), (900, 14.0, 1.32)), 0.035, 0.8, 24.0),
        _period("us-101", 2, _pdt(2005, 6, 15, 8, 20), 40.0, 25, (2.2, 2.2, 2.2), 0.17,
                ((0, 14.0, 1.3), (900, 14.0, 1.3)), 0.035, 0.76, 24.0),
    ),
)

I80_CONGESTED_NOISE = 0.1
"""The drivers' acceleration noise in I-80 p2-p3 (17:00-17:30), m/s² (ACC_NOISE_SD elsewhere). Measured on 15-minute
files, seeds 0 / 1 (facts §2.1: 6.0 and 5.2 m/s):
- at ACC_NOISE_SD, space-mean speeds of 4.65 / 4.58 m/s in p2 and 4.42 / 4.71 in p3;
- at 0.1, with p2's cap swinging about 14.5 m/s instead of 13.5: 6.22 / 5.66 in p2 and 5.06 / 5.29 in p3, p2's
  downstream 30-s speeds 1.8-12.5 m/s, stopped rows p2 261 / 159, p3 1,128 / 345.
Lower noise also raises the I-80 left:right ratio (p2 2.64 / 2.72 at 0.35, 4.61 / 5.79 at 0.1; cause not traced)."""

# I-80 eastbound (northbound on the grid), Emeryville, 2005-04-13 (facts §1.2, §2). Six 12-ft lanes (lane 1 HOV),
# section ~1,650 ft (fact sheet 1,640, observed 1,657). Powell St on-ramp (lane 7) visible from ~220 ft, gore
# at ~386 ft, acceleration lane ending at ~664 ft; no off-ramp. Main-line inflow 1.2-2.1 veh/s, ramp 0.17-0.26
# veh/s (~11 % of vehicles). p1 16:00 is the transition, 17:00-17:30 full stop-and-go congestion with
# downstream speeds often < 5 m/s. Real period origins: p1 first row frame 12 at 1113433136100 (15:58:56.1);
# p2 frame 27 at 1113436769600 (16:59:29.6); p3 frames from 1813. Heading from the first two rows of p1
# (dGlobal = (-0.104, 1.247) ft while dLocal_Y = 1.25 ft).
I80 = Site(
    name="i-80",
    length_ft=1650.0,
    lane_edges_ft=(0.0, 12.0, 24.0, 36.0, 48.0, 60.0, 72.0),
    main_lanes=6,
    aux_lane=None,
    aux_span_ft=None,
    ramp_lane=7,
    ramp_band_ft=(72.0, 84.0),
    ramp_span_ft=(220.0, 664.0),
    ramp_merge_from_ft=386.0,
    ramp_target_lane=6,
    off_lane=None,
    off_span_ft=None,
    exit_share=0.0,
    ramp_exit_share=0.0,
    entry_lane_shares=(0.247, 0.15, 0.15, 0.151, 0.151, 0.151),
    heading_deg=94.77,
    origin_ft=_origin((16.884, 48.213), (6042842.116, 2133117.662), 94.77),
    periods=(
        # p1 (16:00) is the transition, p2-p3 (17:00-17:30) full stop-and-go congestion (facts §2.2). In p1 the cap
        # swings by 7.5 m/s under a 13 m/s plateau, so the transition has slow phases (facts §2.2: it has some
        # stops). In p2-p3 the cap swings by more than its base over a 260-s period: its slow phase holds the queue
        # at standstill for a while (facts §2.2: downstream 30-s speeds down to 0.9 m/s; real stop-and-go has many stopped rows) and its
        # fast phase lets it recover. In full congestion nobody wants to go much faster than the waves let them: the
        # drivers' desired speeds are capped at 16 m/s (v_max; facts §2.2: the downstream 30-s speeds top out at 10.1
        # m/s; with 24 m/s the vehicles sped up to 14-15 m/s in the section's last 100 m, upstream of the capped
        # stretch). In p2-p3 the drivers' acceleration noise is I80_CONGESTED_NOISE, and p2's cap swings about 14.5
        # m/s.
        _period("i-80", 0, _pdt(2005, 4, 13, 16, 0), 63.9, 12, (2.3, 2.3, 2.3), 0.26,
                ((0, 13.0, 1.0), (900, 12.5, 1.0)), 0.047, 0.9, 24.0, (7.5, 240.0, 13.0)),
        _period("i-80", 1, _pdt(2005, 4, 13, 17, 0), 30.4, 27, (2.2, 2.2, 2.2), 0.3,
                ((0, 14.5, 1.0), (900, 14.0, 1.0)), 0.038, 1.05, 16.0, (15.0, 260.0, 14.0),
                acc_noise_sd=I80_CONGESTED_NOISE),
        _period("i-80", 2, _pdt(2005, 4, 13, 17, 15), 45.0, 1813, (2.2, 2.2, 2.2), 0.3,
                ((0, 13.0, 1.0), (900, 12.5, 1.0)), 0.027, 1.15, 16.0, (15.0, 260.0, 13.5),
                acc_noise_sd=I80_CONGESTED_NOISE),
    ),
    hov_lane=1,
)


SITES: dict[str, Site] = {US101.name: US101, I80.name: I80}


def get_period(site: str, period: int) -> tuple[Site, Period]:
    """The site and period for 'us-101'|'i-80' and 0..2; ValueError otherwise."""
    if site not in SITES:
        raise ValueError(f"unknown site {site!r}: expected one of {sorted(SITES)}")
    s = SITES[site]
    if not 0 <= period < len(s.periods):
        raise ValueError(f"period must be 0..{len(s.periods) - 1}, got {period}")
    return s, s.periods[period]
