"""From a simulated trace to the 18 FHWA columns of one NGSIM file (``shared/spec/ngsim-traffic-facts.md`` §0).

- Recording window: the rows of the window's frames only. Vehicles already on the section when it opens are
  recorded from its first frame; the others from their entry until they leave.
- Vehicle_ID: ascending by the first recorded frame, restarting at 1 in each file.
- Rows sorted by Vehicle_ID then Frame_ID; frames contiguous per vehicle; Total_Frames = the vehicle's row count.
- Global_Time (ms, UTC epoch) = the period's offset + 100 * Frame_ID.
- Local_X/Local_Y: front centre, feet, with NGSIM's measurement errors (:class:`MeasurementErrors`, on unless
  ``noise_ft`` is 0): a slow smooth position error, short tracking glitches and rare one-frame lateral
  mis-detections; v_Vel derived from the recorded positions (a staircase) and v_Acc from v_Vel (clipped at
  +-11.2 ft/s², facts §0); Lane_ID from the recorded lateral position (so it flickers, facts
  §4.1); and a per-vehicle bias of the detected front edge (so queued vehicles occasionally overlap). With ``noise_ft`` = 0
  every column is exact: v_Vel/v_Acc the simulated ones, Lane_ID from the true lateral position. Global_X/Y are a fixed rotation + offset of the recorded Local_X/Y.
- Preceding/Following: the nearest recorded vehicle ahead/behind in the same Lane_ID in the same frame (0 =
  none); Space_Headway front centre to front centre (ft), Time_Headway = Space_Headway / v_Vel (s), 9999.99
  when v_Vel is 0, and both 0 without a preceding vehicle.
- Every value is rounded here as NGSIM writes it (positions 3 decimals, speeds, accelerations and headways 2,
  sizes 1), so that each writer is lossless and every layout carries exactly the same values.
"""

from __future__ import annotations

import math

from dataclasses import asdict, dataclass

import numpy as np
import polars as pl
from scipy.signal import lfilter

from pipelines.synth.model import FT
from pipelines.synth.sim import DT, Geometry, Trace
from pipelines.synth.sites import Period, Site

SCHEMA: dict[str, pl.DataType] = {
    "vehicle_id": pl.Int32,
    "frame_id": pl.Int32,
    "total_frames": pl.Int32,
    "global_time": pl.Int64,
    "local_x": pl.Float64,
    "local_y": pl.Float64,
    "global_x": pl.Float64,
    "global_y": pl.Float64,
    "v_length": pl.Float64,
    "v_width": pl.Float64,
    "v_class": pl.Int8,
    "v_vel": pl.Float64,
    "v_acc": pl.Float64,
    "lane_id": pl.Int8,
    "preceding": pl.Int32,
    "following": pl.Int32,
    "space_headway": pl.Float64,
    "time_headway": pl.Float64,
}
"""The 18 FHWA columns (schemas.raw.SOURCE_COLUMNS names) with the Polars types of their DuckDB types."""
NO_SPEED_HEADWAY = 9999.99
DEFAULT_NOISE_FT = 0.35
"""The fitted amplitude of the measurement-error model (MeasurementErrors.noise_ft), ft."""


def to_local_global(site: Site, local_x: np.ndarray, local_y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """State Plane (Global_X, Global_Y) in ft of Local (X, Y) in ft: origin + Y * heading + X * right."""
    h = math.radians(site.heading_deg)
    ox, oy = site.origin_ft
    gx = ox + local_y * math.cos(h) + local_x * math.sin(h)
    gy = oy + local_y * math.sin(h) - local_x * math.cos(h)
    return gx, gy


def empty_frame() -> pl.DataFrame:
    return pl.DataFrame(schema=SCHEMA)


@dataclass(frozen=True)
class MeasurementErrors:
    """NGSIM's measurement errors, as added to the simulated positions (facts §4.3, §4.4). No source gives the
    position error in feet (§4.4), so the amplitudes are fitted. The longitudinal error has three parts:

    - a slow, smooth error (a second-order Gauss-Markov process, correlated over ``tau_s``): the bulk of the
      error in feet, which shifts a track without making it jerky (the video tracker's box drifts);
    - tracking glitches, the box jumping by N(0, ``glitch_ft``) for a few frames: the staircase v_Vel turns each
      into a step up and a step down, and v_Acc, the difference of v_Vel, into NGSIM's bursts of large
      accelerations and jerk (§4.3);
    - a per-vehicle bias of the detected front edge.

    ``noise_ft`` is the model's one amplitude knob: the std of the slow longitudinal error, and every other
    amplitude below (given for the default, DEFAULT_NOISE_FT) scales with it; 0 switches the model off. The
    shape was fitted so that v_Acc and its jerk reproduce §4.3 (share of |a| > 3 m/s², jerk spread and sign
    changes), Lane_ID flickers about as often as in US-101 p1 (§4.1), and the constant-velocity RMSE at 1 s is
    near the published one. bench/realism.py prints the resulting statistics beside the facts."""

    noise_ft: float
    """Stationary std of the slow longitudinal position error, ft (0 switches the whole model off)."""
    tau_s: float = 2.0
    """Correlation time of the slow error (each of its two first-order stages), s."""
    lateral_ratio: float = 0.5
    """Std of the slow lateral error relative to the longitudinal one."""
    lateral_white_ft: float = 0.15
    """Std of an independent per-frame lateral error, ft (the detection jitter that makes Lane_ID flicker)."""
    jump_per_s: float = 0.01
    """Rate of one-frame lateral mis-detections per vehicle and second: the box lands on a neighbouring lane's
    markings for a frame, a lateral jump of N(0, ``jump_ft``) (facts §4.1: US-101 p1 has 570 one-sample Lane_ID
    flickers and 143 jumps over two lanes; per-frame jitter alone large enough for those would add its own
    error to every 0.2-s displacement, which the constant-velocity RMSE at 1 s does not leave room for)."""
    jump_ft: float = 6.0
    bias_ft: float = 1.5
    """Std of a per-vehicle constant offset of the detected front edge, ft (queued vehicles overlap now and then)."""
    hold_frames: tuple[int, ...] = (1, 2, 2, 3)
    """v_Vel is the recorded displacement over a step of h frames, held for those h frames (a staircase); each step's
    h is drawn from these values with equal chance (1, 2 or 3 frames, 2 most often). Simulator 2.3 held every step
    for 3 frames: v_Acc, the central difference of v_Vel over +-1 frame, was then a/0.2 s at the two frames around
    each step and 0 between, so every true |a| above 0.3 m/s² (30-50 % of the rows) gave two jerk values beyond
    15 ft/s³ per 0.3 s: the I-80 share beyond 15 ft/s³ was 0.33-0.42 against the facts' 22.8 % (§4.3), of which the
    noiseless trajectories give 0.4 % and the glitches about 0.1. The real rows we hold show no fixed step (the
    Peachtree v_Vel above 2 m/s keeps a value for 1 frame in 86 % of its runs, 2-5 frames in 5 %, 6 in 7 %); with
    irregular steps a smooth acceleration no longer turns into a regular train of jerk spikes (15 min, seed 0:
    0.21-0.26). The mix of step lengths was fitted with the glitches below to §4.3's jerk share, jerk std and sign
    changes and the share of |v_Acc| > 3 m/s²; steps of 1 frame only give 99 % sign-change windows (band 60-90 %)."""
    glitch_per_s: float = 0.22
    """Rate of tracking glitches per vehicle and second: the detected box jumps by N(0, glitch_ft) for a few frames
    (0.22/s of 0.62 ft since simulator 2.4, 0.3/s of 0.65 ft in 2.3: with the shorter steps of v_Vel each glitch gives
    a larger v_Acc, so fewer and smaller ones keep the share of |v_Acc| > 3 m/s² near 7 % (facts §4.3: 8.99 %) and
    the I-80 jerk std inside its band)."""
    glitch_ft: float = 0.62
    acc_frames: int = 1
    """v_Acc is the central difference of the staircase v_Vel over this many frames either side: zero inside a step
    of the staircase and a jump at each step, so that its jerk changes sign far less often than that of a second
    difference of the positions, which changes sign at nearly every frame (facts §4.3: more than one sign change
    in 75 % of 1-s windows)."""
    acc_clip_ft: float = 11.2
    """v_Acc saturates at this magnitude, ft/s² (facts §0)."""

    @property
    def on(self) -> bool:
        return self.noise_ft > 0

    @property
    def scale(self) -> float:
        """The amplitude relative to the default (every amplitude field is given for the default)."""
        return self.noise_ft / DEFAULT_NOISE_FT

    def settings(self) -> dict:
        return asdict(self)

    def longitudinal(self, rng: np.random.Generator, n: int, n_vehicles: int, vid: np.ndarray) -> np.ndarray:
        """The error of Local_Y (ft) for n rows of vehicles `vid` (rows sorted by vehicle then frame)."""
        k = self.scale
        return (_smooth(rng, n, self.noise_ft, self.tau_s)
                + rng.normal(0.0, k * self.bias_ft, n_vehicles)[vid] + _glitches(rng, n, self.glitch_per_s,
                                                                                 k * self.glitch_ft))

    def lateral(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """The error of Local_X (ft) for n rows."""
        k = self.scale
        jumps = np.where(rng.random(n) < self.jump_per_s * DT, rng.normal(0.0, k * self.jump_ft, n), 0.0)
        return (_smooth(rng, n, self.lateral_ratio * self.noise_ft, self.tau_s)
                + rng.normal(0.0, k * self.lateral_white_ft, n) + jumps)


def _smooth(rng: np.random.Generator, n: int, sd: float, tau_s: float) -> np.ndarray:
    """A stationary second-order Gauss-Markov series of n samples at DT with std sd: white noise through two
    first-order stages of correlation time tau_s (one series over the concatenated tracks: the correlation
    across a track boundary is harmless). Its increments are smooth, unlike those of a first-order process."""
    if n == 0 or sd == 0:
        return np.zeros(n)
    rho = math.exp(-DT / tau_s)
    # variance of the doubly filtered unit white noise: (1 + rho²) / (1 - rho²)³
    gain = sd / math.sqrt((1.0 + rho * rho) / (1.0 - rho * rho) ** 3)
    warm = int(10 * tau_s / DT)
    e = lfilter([gain], [1.0, -2.0 * rho, rho * rho], rng.standard_normal(n + warm))
    return e[warm:]


def _glitches(rng: np.random.Generator, n: int, rate_per_s: float, sd_ft: float) -> np.ndarray:
    """Short position jumps: at a Poisson rate a jump of N(0, sd_ft) that lasts 2-8 frames."""
    if n == 0 or rate_per_s <= 0 or sd_ft <= 0:
        return np.zeros(n)
    starts = np.flatnonzero(rng.random(n) < rate_per_s * DT)
    size = rng.normal(0.0, sd_ft, len(starts))
    ends = np.minimum(starts + rng.integers(2, 9, len(starts)), n)
    d = np.zeros(n + 1)
    np.add.at(d, starts, size)
    np.add.at(d, ends, -size)
    return np.cumsum(d[:n])


def _staircase_speed(y_ft: np.ndarray, ids: np.ndarray, holds: np.ndarray) -> np.ndarray:
    """v_Vel as NGSIM's: the recorded displacement over a step of h frames, held constant for those h frames, ft/s,
    never negative (rows sorted by vehicle then frame, contiguous frames). The k-th step of a vehicle lasts
    holds[first + k] frames (one value drawn per row; a vehicle uses as many as it has steps); its last step ends
    at the vehicle's last frame."""
    n = len(y_ft)
    start = np.flatnonzero(np.r_[True, ids[1:] != ids[:-1]])
    end = np.r_[start[1:], n]
    first = np.repeat(start, end - start)
    last = np.repeat(end - 1, end - start)
    before = np.cumsum(holds) - holds
    offset = before - before[first]  # frame offset of step k within the vehicle, stored at row first + k
    begins = offset <= last - first
    step_row = (first + offset)[begins]  # ascending: the first row of every step
    step_hold = holds[begins]
    k = np.searchsorted(step_row, np.arange(n), side="right") - 1
    hi = np.minimum(step_row[k] + step_hold[k], last)
    lo = np.maximum(hi - step_hold[k], first)
    span = np.maximum(hi - lo, 1)
    v = (y_ft[hi] - y_ft[lo]) / (span * DT)
    return np.maximum(v, 0.0)


def _speed_difference(vel_ft: np.ndarray, ids: np.ndarray, k: int) -> np.ndarray:
    """v_Acc from the recorded speeds: (v[t+k] - v[t-k]) / (2 k DT), ft/s², with the offsets clamped to each vehicle's
    first and last frame (rows sorted by vehicle then frame, contiguous frames); 0 for a one-frame track."""
    n = len(vel_ft)
    start = np.flatnonzero(np.r_[True, ids[1:] != ids[:-1]])
    end = np.r_[start[1:], n]
    first = np.repeat(start, end - start)
    last = np.repeat(end - 1, end - start)
    i = np.arange(n)
    lo = np.maximum(i - k, first)
    hi = np.minimum(i + k, last)
    span = (hi - lo) * DT
    return np.where(span > 0, (vel_ft[hi] - vel_ft[lo]) / np.where(span > 0, span, 1.0), 0.0)


def build_frame(trace: Trace, site: Site, period: Period, noise_ft: float, seed: int,
                errors: MeasurementErrors | None = None) -> pl.DataFrame:
    """The recorded vehicles of `trace` as an NGSIM frame (see the module docstring); `errors` overrides the
    default shape of the measurement-error model (its noise_ft wins over `noise_ft`)."""
    first = trace.first
    keep_v = (first >= 0) & (first < trace.rec_end)
    sel = keep_v[trace.vid] & (trace.step >= trace.rec_start)
    if not sel.any():
        return empty_frame()
    vid, step = trace.vid[sel], trace.step[sel]
    y_m, x_m, v_ms, acc = trace.y[sel], trace.x[sel], trace.v[sel], trace.acc[sel]

    # Vehicle_ID by the first recorded frame (ties: the vehicle further downstream first, then the left-most).
    start = np.full(len(first), np.iinfo(np.int64).max)
    np.minimum.at(start, vid, step)
    kept = np.flatnonzero(start < np.iinfo(np.int64).max)
    is_first = step == start[vid]
    fy = np.zeros(len(first))
    fx = np.zeros(len(first))
    fy[vid[is_first]] = y_m[is_first]
    fx[vid[is_first]] = x_m[is_first]
    o = np.lexsort((fx[kept], -fy[kept], start[kept]))
    new_id = np.zeros(len(first), np.int64)
    new_id[kept[o]] = np.arange(1, len(kept) + 1)

    ids = new_id[vid]
    order = np.lexsort((step, ids))
    ids, step = ids[order], step[order]
    y_m, x_m, v_ms, acc, vid = y_m[order], x_m[order], v_ms[order], acc[order], vid[order]
    n = len(ids)

    g = Geometry(site)
    me = errors if errors is not None else MeasurementErrors(noise_ft)
    rng = np.random.default_rng([seed, 3])
    local_y = y_m / FT
    local_x = x_m / FT
    if me.on:
        local_y = local_y + me.longitudinal(rng, n, len(first), vid)
        local_x = local_x + me.lateral(rng, n)
    local_x = np.round(local_x, 3) + 0.0
    local_y = np.round(local_y, 3) + 0.0
    gx, gy = to_local_global(site, local_x, local_y)
    gx, gy = np.round(gx, 3), np.round(gy, 3)
    if me.on:
        lane = g.lane_of(local_x * FT, y_m)
        holds = rng.choice(np.array(me.hold_frames, np.int64), n)  # drawn after the positions: they stay the same
        vel = np.round(_staircase_speed(local_y, ids, holds), 2) + 0.0
        a_ft = _speed_difference(vel, ids, me.acc_frames)
        vacc = np.round(np.clip(a_ft, -me.acc_clip_ft, me.acc_clip_ft), 2) + 0.0
    else:
        lane = g.lane_of(x_m, y_m)
        vel = np.round(v_ms / FT, 2) + 0.0
        vacc = np.round(acc / FT, 2) + 0.0

    frame = (step - trace.rec_start + period.first_frame).astype(np.int64)
    gtime = period.time_offset_ms + 100 * frame
    counts = np.bincount(ids, minlength=ids.max() + 1)
    total = counts[ids]

    # Preceding / Following: neighbours in (frame, lane) ordered by Local_Y.
    o2 = np.lexsort((local_y, lane, frame))
    fs, ls, ys, is_ = frame[o2], lane[o2], local_y[o2], ids[o2]
    same = np.zeros(n, bool)
    same[:-1] = (fs[1:] == fs[:-1]) & (ls[1:] == ls[:-1])
    prec_s = np.zeros(n, np.int64)
    prec_s[:-1] = np.where(same[:-1], is_[1:], 0)
    foll_s = np.zeros(n, np.int64)
    foll_s[1:] = np.where(same[:-1], is_[:-1], 0)
    sh_s = np.zeros(n)
    sh_s[:-1] = np.where(same[:-1], ys[1:] - ys[:-1], 0.0)
    prec = np.empty(n, np.int64)
    foll = np.empty(n, np.int64)
    sh = np.empty(n)
    prec[o2], foll[o2], sh[o2] = prec_s, foll_s, sh_s
    sh = np.round(sh, 2) + 0.0
    with np.errstate(divide="ignore", invalid="ignore"):
        th = np.where(vel > 0, np.minimum(sh / np.where(vel > 0, vel, 1.0), NO_SPEED_HEADWAY), NO_SPEED_HEADWAY)
    th = np.where(prec > 0, np.round(th, 2), 0.0) + 0.0

    return pl.DataFrame(
        {
            "vehicle_id": ids.astype(np.int32),
            "frame_id": frame.astype(np.int32),
            "total_frames": total.astype(np.int32),
            "global_time": gtime.astype(np.int64),
            "local_x": local_x,
            "local_y": local_y,
            "global_x": gx,
            "global_y": gy,
            "v_length": trace.length_ft[vid].astype(np.float64),
            "v_width": trace.width_ft[vid].astype(np.float64),
            "v_class": trace.cls[vid].astype(np.int8),
            "v_vel": vel,
            "v_acc": vacc,
            "lane_id": lane.astype(np.int8),
            "preceding": prec.astype(np.int32),
            "following": foll.astype(np.int32),
            "space_headway": sh,
            "time_headway": th,
        },
        schema=SCHEMA,
    )
