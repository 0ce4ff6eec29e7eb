"""Realism statistics of NGSIM-format frames, each beside its target in ``shared/spec/ngsim-traffic-facts.md``.

Every statistic is computed from the written columns only (as one would on the real files), so it applies to
real NGSIM rows as well as to ``ngsim synth`` output. SI units in the results (m, s), feet in the frames.
``bench/realism.py`` prints the table; ``tests/synth/test_realism.py`` checks the bands on a short run with wider
tolerances.

A target is ``Target(name, facts section, facts value, lo, hi)``: the band [lo, hi] is what "realistic" means
here; where the facts give a range or a confidence interval that range is the band, otherwise a stated
tolerance around the point value (speeds ±10 % as the issue asks, other figures ±25-30 %, a sample of a few
hundred events).

The unit of the I-80 jerk figures (facts §4.3 [S24]: std 33.4, 22.8 % of values beyond ±15, no unit given; the
facts file assumed m/s³) is ft/s³, the unit of NGSIM's v_Acc over time. Evidence: :func:`acceleration_stats`
on all the real NGSIM rows we hold (the 10,000 Peachtree rows of ``shared/data/ngsim/``, split into tracks by
:func:`split_tracks`) gives a jerk std of 9.85 m/s³ = 32.3 ft/s³ (source 33.4) and 21.6 % of values beyond
±15 ft/s³ (source 22.8 %); read in m/s³ the same rows give 9.85 against 33.4 and 9.3 % beyond ±15 m/s³ against
22.8 %. Both figures are reproduced only when read as ft/s³. So the jerk row shows 33.4 ft/s³ = 10.2 m/s³ with
its band 25-42 ft/s³ converted by the same factor, and the share row counts |jerk| > 15 ft/s³ = 4.57 m/s³
(``tests/synth/test_realism.py`` runs both rows' code on a slice of those real rows). The third figure, more
than one sign change in 75 % of 1-s windows, has no unit; the Peachtree rows give 35 % (an arterial, so not a
check of that figure).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import polars as pl

from pipelines.synth.model import FT
from pipelines.synth.sites import SITES

FPS = 10.0


@dataclass(frozen=True)
class Target:
    name: str
    section: str
    facts: str
    lo: float
    hi: float
    unit: str = ""


@dataclass(frozen=True)
class Result:
    site: str
    period: str
    target: Target
    value: float

    @property
    def passed(self) -> bool:
        return bool(np.isfinite(self.value) and self.target.lo <= self.value <= self.target.hi)


def _band(point: float, tol: float) -> tuple[float, float]:
    return point * (1 - tol), point * (1 + tol)


# Space-mean speeds (facts §2.1), ±10 % (issue 10).
SPEED = {("us-101", 0): 11.8, ("us-101", 1): 10.3, ("i-80", 0): 8.2, ("i-80", 1): 6.0, ("i-80", 2): 5.2}
DENSITY = {("us-101", 0): 39.0, ("i-80", 0): 42.0, ("i-80", 1): 52.0, ("i-80", 2): 50.0}
US101_SEGMENTS = ((10.3, 11.9, 14.6, 17.9), (9.8, 10.8, 13.2, 17.3), (7.7, 8.6, 10.3, 10.3))
JERK_STD_FT = 33.4
"""I-80 raw jerk std, ft/s³ (facts §4.3 [S24]; the unit from the real rows, see the module docstring)."""
JERK_STD_BAND = (25.0 * FT, 42.0 * FT)
"""Its band, 25-42 ft/s³ (the facts file's band), in m/s³."""
JERK_THRESHOLD = 15.0 * FT
"""[S24]'s jerk threshold, 15 ft/s³, in m/s³ (22.8 % of its values lie beyond it)."""
JERK_SHARE_BAND = (0.17, 0.29)
TIME_GAP_BINS = ((2, 4, (1.90, 2.55, 3.38)), (4, 6, (1.55, 2.03, 2.67)), (6, 8, (1.35, 1.78, 2.34)),
                 (8, 10, (1.22, 1.62, 2.19)), (10, 14, (1.11, 1.51, 2.10)), (14, 20, (1.08, 1.50, 2.12)))


def sorted_tracks(df: pl.DataFrame) -> pl.DataFrame:
    return df.sort("vehicle_id", "frame_id")


def space_mean_speed(df: pl.DataFrame, site: str) -> float:
    """Section length over the mean time in section (rows / vehicles / 10), m/s: the facts' §2.1 method."""
    veh = df["vehicle_id"].n_unique()
    if not veh:
        return float("nan")
    return SITES[site].length_ft * FT / (df.height / veh / FPS)


def density(df: pl.DataFrame, site: str) -> float:
    """Mean vehicles per frame on the section over (section km x main lanes), veh/km/lane (facts §2.2 method)."""
    span = df["frame_id"].max() - df["frame_id"].min() + 1
    s = SITES[site]
    return df.height / span / (s.length_ft * FT / 1000 * s.main_lanes)


def binned_speeds(df: pl.DataFrame, y0_ft: float, y1_ft: float, bin_s: float) -> np.ndarray:
    """Space-mean speed (m/s; the mean of v over the samples of the region = Edie's) per time bin of the rows with
    y0 <= Local_Y < y1; bins with under 30 samples are dropped."""
    f0 = df["frame_id"].min()
    sub = df.filter((pl.col("local_y") >= y0_ft) & (pl.col("local_y") < y1_ft))
    g = sub.group_by(((pl.col("frame_id") - f0) // int(bin_s * FPS)).alias("bin")).agg(
        v=pl.col("v_vel").mean() * FT, n=pl.len()).filter(pl.col("n") >= 30).sort("bin")
    return g["v"].to_numpy()


def confirmed_changes(df: pl.DataFrame) -> pl.DataFrame:
    """Lane changes after removing flicker: a new Lane_ID counts when it is held >= 1 s (10 frames) and the
    lane before it was held >= 1 s too (facts §4.1: 'confirmed adjacent changes, >= 1 s dwell').
    Columns: vehicle_id, frame_id, from_lane, to_lane, local_y, v (m/s)."""
    s = sorted_tracks(df).select("vehicle_id", "frame_id", "lane_id", "local_y", "v_vel")
    s = s.with_columns(run=(pl.col("lane_id") != pl.col("lane_id").shift(1)).fill_null(True).cum_sum().over("vehicle_id"))
    runs = s.group_by("vehicle_id", "run").agg(pl.col("lane_id").first(), pl.col("frame_id").first(), pl.len(),
                                               pl.col("local_y").first(), pl.col("v_vel").first())
    stable = runs.filter(pl.col("len") >= 10).sort("vehicle_id", "run")
    ch = stable.with_columns(from_lane=pl.col("lane_id").shift(1).over("vehicle_id")).filter(
        pl.col("from_lane").is_not_null() & (pl.col("from_lane") != pl.col("lane_id")))
    return ch.select("vehicle_id", "frame_id", "from_lane", pl.col("lane_id").alias("to_lane"), "local_y",
                     (pl.col("v_vel") * FT).alias("v"))


def flicker_samples(df: pl.DataFrame) -> int:
    """Rows whose Lane_ID differs from both neighbouring rows' that agree with each other (one-sample flicker)."""
    s = sorted_tracks(df).select(
        "lane_id", prev=pl.col("lane_id").shift(1).over("vehicle_id"), nxt=pl.col("lane_id").shift(-1).over("vehicle_id"))
    return int(s.filter((pl.col("prev") == pl.col("nxt")) & (pl.col("lane_id") != pl.col("prev"))).height)


def vehicle_km(df: pl.DataFrame) -> float:
    per = df.group_by("vehicle_id").agg((pl.col("local_y").max() - pl.col("local_y").min()) * FT / 1000)
    return float(per["local_y"].sum())


def split_tracks(df: pl.DataFrame) -> pl.DataFrame:
    """Real NGSIM rows as tracks with contiguous frames, for the statistics here: a Vehicle_ID is reused across
    periods (shared/data/ngsim/SOURCES.md), so a track is one (vehicle_id, total_frames), exact duplicate rows are
    dropped and a gap in its frames starts a new track; vehicle_id is renumbered by track. Needs the columns
    vehicle_id, frame_id, total_frames."""
    s = df.unique(["vehicle_id", "total_frames", "frame_id"]).sort("vehicle_id", "total_frames", "frame_id")
    new = ((pl.col("vehicle_id") != pl.col("vehicle_id").shift(1))
           | (pl.col("total_frames") != pl.col("total_frames").shift(1))
           | (pl.col("frame_id") != pl.col("frame_id").shift(1) + 1))
    return s.with_columns(vehicle_id=new.fill_null(True).cum_sum())


def acceleration_stats(df: pl.DataFrame) -> dict[str, float]:
    """From v_Acc as written: share of |a| > 3 m/s² (facts §4.3 [S13]), and of the jerk (difference of v_Acc
    over one frame, m/s³): std, share |j| > JERK_THRESHOLD (15 ft/s³), share of 1-s windows (10 frames from a
    vehicle's first) with more than one jerk sign change (facts §4.3 [S24]). Rows of a vehicle must have
    contiguous frames (:func:`split_tracks` makes real rows so)."""
    s = sorted_tracks(df).select(
        "vehicle_id", a=pl.col("v_acc") * FT,
        k=(pl.col("frame_id") - pl.col("frame_id").min().over("vehicle_id")) // 10)
    s = s.with_columns(j=((pl.col("a").shift(-1) - pl.col("a")) * FPS).over("vehicle_id"))
    s = s.with_columns(sg=pl.col("j").sign())
    s = s.with_columns(flip=((pl.col("sg") * pl.col("sg").shift(1)) < 0).over("vehicle_id"))
    jj = s.drop_nulls("j")
    win = jj.group_by("vehicle_id", "k").agg(pl.col("flip").sum(), pl.len()).filter(pl.col("len") == 10)
    return dict(acc_over_3=float((s["a"].abs() > 3.0).mean()), jerk_std=float(jj["j"].std()),
                jerk_over_15ft=float((jj["j"].abs() > JERK_THRESHOLD).mean()), sign_windows=float((win["flip"] > 1).mean()))


def net_time_gaps(df: pl.DataFrame) -> pl.DataFrame:
    """Own-lane net time gap (bumper to bumper over own speed, s) with own speed (m/s), for rows with a leader."""
    lead = df.select(pl.col("vehicle_id").alias("preceding"), "frame_id", pl.col("v_length").alias("lead_len"))
    s = df.filter((pl.col("preceding") > 0) & (pl.col("v_vel") > 0)).join(lead, on=["preceding", "frame_id"])
    return s.select(v=pl.col("v_vel") * FT, gap=(pl.col("space_headway") - pl.col("lead_len")) / pl.col("v_vel"))


MIN_MERGES = 5
"""Merges an I-80 file needs for its merge medians (speed, accepted gaps)."""

MIN_STOPPED_ROWS = 200
"""Standstill spacing is a median over at least this many stopped rows (as the time-gap bins need 200 samples);
with fewer it is NaN, which fails its band ('too few samples')."""


def stopped_rows(df: pl.DataFrame) -> pl.DataFrame:
    """Main-lane rows (Lane_ID <= 6) where the vehicle and its leader both move slower than 0.5 m/s, with
    Space_Headway (ft)."""
    lead = df.select(pl.col("vehicle_id").alias("preceding"), "frame_id", pl.col("v_vel").alias("lead_v"))
    return df.filter((pl.col("preceding") > 0) & (pl.col("v_vel") * FT < 0.5) & (pl.col("lane_id") <= 6)).join(
        lead, on=["preceding", "frame_id"]).filter(pl.col("lead_v") * FT < 0.5)


def standstill_spacing(df: pl.DataFrame) -> float:
    """Median front-to-front spacing (m) over the stopped rows (:func:`stopped_rows`); NaN with fewer than
    MIN_STOPPED_ROWS of them."""
    s = stopped_rows(df)
    return float(s["space_headway"].median() * FT) if s.height >= MIN_STOPPED_ROWS else float("nan")


def overlap_share(df: pl.DataFrame) -> float:
    """Share of rows with a leader whose rear lies behind this vehicle's front (Space_Headway < leader length)."""
    lead = df.select(pl.col("vehicle_id").alias("preceding"), "frame_id", pl.col("v_length").alias("lead_len"))
    s = df.filter(pl.col("preceding") > 0).join(lead, on=["preceding", "frame_id"])
    return float((s["space_headway"] < s["lead_len"]).mean()) if s.height else float("nan")


def first_rows(df: pl.DataFrame) -> pl.DataFrame:
    return sorted_tracks(df).group_by("vehicle_id", maintain_order=True).first()


def merges(df: pl.DataFrame, ramp_lane: int = 7) -> pl.DataFrame:
    """Confirmed ramp -> lane 6 changes with the merging vehicle's speed and its accepted lead and lag gaps
    (net, s, over its own speed) in the target lane at the frame of the change."""
    ch = confirmed_changes(df).filter((pl.col("from_lane") == ramp_lane) & (pl.col("to_lane") == ramp_lane - 1))
    rows = df.select("vehicle_id", "frame_id", "lane_id", "local_y", "v_length", "v_vel")
    out = []
    for r in ch.iter_rows(named=True):
        fr = rows.filter((pl.col("frame_id") == r["frame_id"]) & (pl.col("lane_id") == ramp_lane - 1)
                         & (pl.col("vehicle_id") != r["vehicle_id"]))
        me = rows.filter((pl.col("frame_id") == r["frame_id"]) & (pl.col("vehicle_id") == r["vehicle_id"])).row(0, named=True)
        v = max(r["v"], 0.5)
        ahead = fr.filter(pl.col("local_y") > me["local_y"]).sort("local_y").head(1)
        behind = fr.filter(pl.col("local_y") <= me["local_y"]).sort("local_y", descending=True).head(1)
        lead = (ahead["local_y"][0] - ahead["v_length"][0] - me["local_y"]) * FT / v if ahead.height else np.nan
        lag = ((me["local_y"] - me["v_length"] - behind["local_y"][0]) * FT / max(behind["v_vel"][0] * FT, 0.5)
               if behind.height else np.nan)
        out.append((r["v"], lead, lag))
    return pl.DataFrame(out, schema=["v", "lead", "lag"], orient="row")


def period_results(df: pl.DataFrame, site: str, period: int) -> list[Result]:
    """Every statistic of one file with its target (those without a target for this period are left out)."""
    lab = f"p{period + 1}"
    res: list[Result] = []

    def add(name, section, facts, lo, hi, value, unit=""):
        res.append(Result(site, lab, Target(name, section, facts, lo, hi, unit), float(value)))

    if df.height == 0:
        return res
    if (site, period) in SPEED:
        pt = SPEED[(site, period)]
        add("space-mean speed", "§2.1", f"{pt} m/s", *_band(pt, 0.10), space_mean_speed(df, site), "m/s")
    if (site, period) in DENSITY:
        pt = DENSITY[(site, period)]
        add("density", "§2.2", f"≈{pt:g} veh/km/lane (lower bound)", *_band(pt, 0.25), density(df, site), "veh/km/lane")
    L = SITES[site].length_ft
    if site == "i-80" and period >= 1:
        v = binned_speeds(df, L - 100 / FT, L, 30.0)
        add("downstream 30-s speed, min", "§2.2", "0.9 m/s (of 0.9-10.1)", 0.0, 2.5, v.min() if len(v) else np.nan, "m/s")
        add("downstream 30-s speed, max", "§2.2", "10.1 m/s (of 0.9-10.1)", 7.5, 13.0, v.max() if len(v) else np.nan, "m/s")
    if site == "us-101" and period == 0:
        seg_ft = 160 / FT
        f0 = df["frame_id"].min()
        for wi, want in enumerate(US101_SEGMENTS):
            win = df.filter((pl.col("frame_id") - f0 >= wi * 3000) & (pl.col("frame_id") - f0 < (wi + 1) * 3000))
            if win.height < 1000:
                continue
            got = [binned_speeds(win, k * seg_ft, (k + 1) * seg_ft, 300.0) for k in range(4)]
            got = np.array([g[0] if len(g) else np.nan for g in got])
            add(f"min{wi * 5}-{wi * 5 + 5}: slowest 160-m segment (1-4)", "§2.2", str(int(np.argmin(want)) + 1),
                1, 1, float(np.nanargmin(got) + 1) if np.isfinite(got).any() else np.nan)
            for k in range(4):
                add(f"min{wi * 5}-{wi * 5 + 5}: segment {k + 1} speed", "§2.2", f"{want[k]} m/s", *_band(want[k], 0.2),
                    got[k], "m/s")
    ch = confirmed_changes(df)
    main = ch.filter((pl.col("from_lane") <= 6) & (pl.col("to_lane") <= 6))
    km = vehicle_km(df)
    if site == "us-101":
        add("lane changes per vehicle-km (lanes 1-6)", "§4.1", "≈0.6", 0.42, 0.78, main.height / km, "/veh-km")
        add("lane changes per vehicle (lanes 1-6)", "§4.1", "0.38 (p1), 0.30 (p2)", 0.25, 0.5,
            main.height / df["vehicle_id"].n_unique())
        weave = main.filter((pl.col("from_lane") == 6) | (pl.col("to_lane") == 6))
        aux = SITES[site].aux_span_ft
        zone = main.filter((pl.col("local_y") >= aux[0]) & (pl.col("local_y") <= aux[1]))
        add("share of changes in the weave zone", "§4.1", "564/1161 = 0.49", 0.35, 0.63,
            zone.height / max(main.height, 1))
        add("entering/exiting the auxiliary lane, ratio", "§4.1", "182/72 = 2.5", 1.5, 4.0,
            weave.filter(pl.col("to_lane") == 6).height / max(weave.filter(pl.col("from_lane") == 6).height, 1))
        rows_m = df.height / 1e6
        add("one-sample Lane_ID flicker per million rows", "§4.1", "570 in 1.18 M rows = 483", 250, 800,
            flicker_samples(df) / rows_m)
    left = main.filter(pl.col("to_lane") < pl.col("from_lane")).height
    right = main.filter(pl.col("to_lane") > pl.col("from_lane")).height
    through = main.filter((pl.col("from_lane") <= 5) & (pl.col("to_lane") <= 5))
    tl = through.filter(pl.col("to_lane") < pl.col("from_lane")).height
    tr = through.filter(pl.col("to_lane") > pl.col("from_lane")).height
    add("left:right ratio, changes among lanes 1-5", "issue 10", "≈3.5 (no facts section)", 2.0, 5.0,
        tl / max(tr, 1))
    if site == "i-80":
        disc = ch.filter((pl.col("from_lane") <= 5) & (pl.col("to_lane") <= 5))
        add("discretionary changes (lanes 1-5) per vehicle-km", "issue 10", "'almost none' is wrong (no value)",
            0.2, 2.0, disc.height / km, "/veh-km")
        fr = first_rows(df)
        entry = fr.filter((pl.col("local_y") < 60) & (pl.col("lane_id") <= 6))
        if entry.height:
            add("entry share of lane 1 (HOV)", "§2.2", "24.7 %", 0.20, 0.30, (entry["lane_id"] == 1).mean())
            for ln in range(2, 7):
                add(f"entry share of lane {ln}", "§2.2", "13.8-16.2 %", 0.11, 0.19, (entry["lane_id"] == ln).mean())
        m = merges(df)  # fewer than MIN_MERGES merges: NaN medians, which fail their bands ('too few samples')
        enough = m.height >= MIN_MERGES
        add("merge speed, median", "§2.2", "≈3.6 m/s", 2.5, 4.7, m["v"].median() if enough else np.nan, "m/s")
        add("accepted lead gap, median", "§4.3", "1.35 s [1.15, 1.52]", 0.95, 1.75,
            m["lead"].drop_nans().median() if enough else np.nan, "s")
        add("accepted lag gap, median", "§4.3", "1.68 s [1.47, 1.87]", 1.2, 2.2,
            m["lag"].drop_nans().median() if enough else np.nan, "s")
        ramp = df.filter(pl.col("lane_id") == 7)
        if ramp.height:
            add("ramp-lane median speed", "§2.2", "2.5-2.8 m/s", 1.8, 3.5, ramp["v_vel"].median() * FT, "m/s")
    fr = first_rows(df)
    share = float((fr["lane_id"] == 7).mean())
    if site == "us-101":
        add("on-ramp share of vehicles", "§2.2", "6.4 % (p1), 6.0 % (p2)", 0.045, 0.08, share)
    else:
        add("on-ramp share of vehicles", "§2.2", "11.6 % (p2+p3)", 0.08, 0.15, share)
    if site == "us-101":
        tg = net_time_gaps(df)
        for lo, hi, (q25, q50, q75) in TIME_GAP_BINS:
            b = tg.filter((pl.col("v") >= lo) & (pl.col("v") < hi) & (pl.col("gap") > 0) & (pl.col("gap") < 10))
            if b.height < 200:
                continue
            q = b["gap"].quantile(0.5)
            add(f"net time gap p50, {lo}-{hi} m/s", "§4.3", f"{q50} s", *_band(q50, 0.2), q, "s")
            iqr = b["gap"].quantile(0.75) - b["gap"].quantile(0.25)
            add(f"net time gap p75-p25, {lo}-{hi} m/s", "§4.3", f"{q75 - q25:.2f} s", *_band(q75 - q25, 0.3), iqr, "s")
    add("standstill spacing, median", "§4.3", "≈5.6 m (CI 4.3-6.6)", 4.3, 6.6, standstill_spacing(df), "m")
    acc = acceleration_stats(df)
    if site == "us-101":
        add("share of abs(v_Acc) > 3 m/s²", "§4.3", "8.99 %", 0.065, 0.115, acc["acc_over_3"])
    else:
        add("jerk std", "§4.3", f"{JERK_STD_FT * FT:.1f} m/s³ ({JERK_STD_FT} ft/s³, S24; unit from real rows)",
            *JERK_STD_BAND, acc["jerk_std"], "m/s³")
        add(f"share of abs(jerk) > {JERK_THRESHOLD:.2f} m/s³ (15 ft/s³)", "§4.3", "22.8 %", *JERK_SHARE_BAND,
            acc["jerk_over_15ft"])
        add("1-s windows with > 1 jerk sign change", "§4.3", "75 %", 0.6, 0.9, acc["sign_windows"])
    add("rows overlapping their leader (no facts value)", "§4.4", "'occasional'", 1e-4, 0.05, overlap_share(df))
    return res
