"""The calibrated traffic on a CI-short run, the combined CSV's real-export disorder, and the provenance sidecar.

The bands here are wider than bench/realism.py's (the facts bands), because a 3-minute run of two periods is a
small sample of a 15-minute file; each test names its tolerance. Facts: ``shared/spec/ngsim-traffic-facts.md``.
"""

from __future__ import annotations

import csv
import hashlib
import json
from pathlib import Path

import duckdb
import numpy as np
import polars as pl
import pytest

from pipelines.ingest import list_raw_files
from pipelines.layouts import read_clean
from pipelines.rawfolder import HEAD_BYTES, detect_layout
from pipelines.synth import frame, realism, writers
from pipelines.synth.api import period_seed, simulate_periods
from pipelines.synth.cli import SIDECAR, run_dataset
from pipelines.synth.sim import SIM_VERSION
from tests.ingest.helpers import ingest

JOBS = [("us-101", 0), ("i-80", 1), ("us-101", 1)]
"""The CI files, keyed in `frames` by site ("us-101": p1, "i-80": p2) and "us-101 p2" (slow traffic with stops)."""
MINUTES = 3.0
REAL_ROWS = Path(__file__).resolve().parents[1] / "data" / "peachtree-datagov-csv-first1000.csv"
"""The first 1,000 real NGSIM rows of shared/data/ngsim/ (Peachtree; source in tests/data/README.md)."""


@pytest.fixture(scope="module")
def frames() -> dict[str, pl.DataFrame]:
    out = simulate_periods([(s, p, period_seed(0, s, p)) for s, p in JOBS], MINUTES)
    return {(s if (s, p) != ("us-101", 1) else "us-101 p2"): df for (s, p), df in zip(JOBS, out)}


def _value(results, name):
    return next(r.value for r in results if r.target.name == name)


def test_speeds_and_densities(frames):
    # facts §2.1/§2.2; tolerance: speeds ±20 % (the facts band is ±10 %; US-101 p1 -30/+40 %: its first minutes run
    # fast downstream of the merge (facts §2.2, minutes 0-5: 14.6-17.9 m/s in segments 3-4), its breakdown comes
    # at ~750-810 s, and a 3-minute file's free drain is a large share of it; simulator 2.3 gives 15.0-15.8 m/s on
    # seeds 0-1, so the +30 % of simulator 2.2, which had a queue at the end of the auxiliary lane, was widened;
    # I-80 p2 -20/+30 %: a 3-minute file holds less than one 260-s cycle of its stop-and-go, and since simulator
    # 2.5 (acceleration noise 0.1 m/s², cap about 14.5 m/s) it reads 7.40 / 5.14 / 4.88 m/s at seeds 0 / 1 / 2
    # against 6.22 / 5.66 at 15 minutes, seeds 0 / 1; 2.4 read 5.28 here), densities ±35 %
    us = realism.period_results(frames["us-101"], "us-101", 0)
    i80 = realism.period_results(frames["i-80"], "i-80", 1)
    assert 11.8 * 0.7 <= _value(us, "space-mean speed") <= 11.8 * 1.4
    assert 6.0 * 0.8 <= _value(i80, "space-mean speed") <= 6.0 * 1.3
    assert 39 * 0.65 <= _value(us, "density") <= 39 * 1.35
    assert 52 * 0.65 <= _value(i80, "density") <= 52 * 1.35


def test_us101_slowest_at_the_merge(frames):
    # facts §2.2: in US-101 p1 the slowest 160-m segment is the first (the on-ramp merge) and speeds rise towards
    # the exit (minutes 0-5: 10.3 / 11.9 / 14.6 / 17.9 m/s). Simulator 2.2 had its slowest point at segment 3, a
    # queue at the end of the auxiliary lane. Tolerance on a 3-minute run: segment 1 the slowest, segment 4 at least
    # 3 m/s faster (simulator 2.3, seeds 0-1: 11.8 / 13.3 / 15.5 / 16.8 and 10.1 / 12.0 / 15.3 / 17.2 m/s).
    seg_ft = 160 / 0.3048
    v = [realism.binned_speeds(frames["us-101"], k * seg_ft, (k + 1) * seg_ft, 180.0)[0] for k in range(4)]
    assert int(np.argmin(v)) == 0, v
    assert v[3] - v[0] >= 3.0, v


def test_i80_stop_and_go(frames):
    # facts §2.2: downstream 30-s speeds over 0.9-10.1 m/s in 17:00-17:30; here: below 3.5 and above 7 m/s
    df = frames["i-80"]
    v = realism.binned_speeds(df, 1650 - 100 / 0.3048, 1650, 30.0)
    assert len(v) >= 5
    assert v.min() < 3.5 and v.max() > 7.0, v


def test_i80_merges_roll_in(frames):
    # facts §2.2/§4.3: I-80 merges roll in at about 3.6 m/s and take a lead gap of 1.35 s and a lag gap of 1.68 s
    # (medians). Simulator 2.1 merged from a crawl (0.2-0.9 m/s, lead gaps 5-18 s) because a stopped ramp vehicle
    # never passes MOBIL's safety test in moving traffic. Tolerance on a 3-minute run of ~40 merges, some of them
    # from a stop-and-go trough: speed >= 1.6 m/s, lead gap <= 3.5 s, lag gap 1.0-3.0 s (simulator 2.2 on this run,
    # seeds 0/1: 41-42 merges, 2.0-2.1 m/s, lead 2.1-2.8 s, lag 2.7-2.9 s).
    m = realism.merges(frames["i-80"])
    assert m.height >= 20, m.height
    assert m["v"].median() >= 1.6, m["v"].median()
    assert m["lead"].drop_nans().median() <= 3.5, m["lead"].drop_nans().median()
    assert 1.0 <= m["lag"].drop_nans().median() <= 3.0, m["lag"].drop_nans().median()


def test_lane_changes(frames):
    us = realism.period_results(frames["us-101"], "us-101", 0)
    i80 = realism.period_results(frames["i-80"], "i-80", 1)
    # facts §4.1 ≈0.6 per vehicle-km (tolerance ±50 %); more left than right changes (issue 10: ≈3.5; the
    # 15-minute run gives 1.4-3.5, a 3-minute one fewer events: tolerance > 1)
    assert 0.3 <= _value(us, "lane changes per vehicle-km (lanes 1-6)") <= 0.9
    assert _value(us, "left:right ratio, changes among lanes 1-5") > 1.0
    assert _value(i80, "left:right ratio, changes among lanes 1-5") >= 1.3
    # I-80 has discretionary changes between its through lanes (the old engine had almost none)
    assert _value(i80, "discretionary changes (lanes 1-5) per vehicle-km") >= 0.08
    # facts §4.1: ~483 one-sample flickers per million rows in US-101 p1 (tolerance: 150-1,000)
    assert 150 <= _value(us, "one-sample Lane_ID flicker per million rows") <= 1000


def test_us101_exiting_traffic_enters_on_the_right(frames):
    # US-101's off-ramp diverges ~410-435 m after the section's entry: the vehicles bound for it mostly enter on lane 5
    # (sim.EXIT_LANE_POWER), so that their moves to the right do not make up half of the right changes among lanes
    # 1-5 (issue 10: left:right about 3.5; with simulator 2.4's power 3 US-101 p3 gave 1.95 at 15 minutes, seed 0).
    # On this run (the vehicles that reach the off-ramp, lane 8, and were first recorded at the upstream end):
    # simulator 2.4: 71 % of them on lane 5 and 10 confirmed right changes of theirs among lanes 1-5; 2.5: 96 % and 2.
    # Tolerance: at least 88 % (seed 1: 81 % against 93 %) and at most 5 changes.
    df = frames["us-101"]
    exiters = df.filter(pl.col("lane_id") == 8)["vehicle_id"].unique().implode()
    entered = realism.first_rows(df).filter(pl.col("vehicle_id").is_in(exiters) & (pl.col("local_y") < 60))
    assert entered.height >= 20, entered.height
    assert (entered["lane_id"] == 5).mean() >= 0.88, entered["lane_id"].value_counts()
    right = realism.confirmed_changes(df).filter(
        pl.col("vehicle_id").is_in(exiters) & (pl.col("to_lane") == pl.col("from_lane") + 1) & (pl.col("to_lane") <= 5))
    assert right.height <= 5, right


def test_gaps_and_spacing(frames):
    # US-101 p2 (the facts' time gaps are US-101's, §4.3): p1's first 3 minutes have too little slow traffic for the
    # slow bins' spread since simulator 2.3 removed its queue at the end of the auxiliary lane (its 15-minute figures
    # are in bench/realism.py's table)
    us = realism.period_results(frames["us-101 p2"], "us-101", 1)
    # facts §4.3 net time-gap medians by speed bin (tolerance ±30 %) and standstill spacing ≈5.6 m (CI 4.3-6.6,
    # widened to 4.0-7.2)
    for lo, hi, (_, q50, _) in realism.TIME_GAP_BINS:
        name = f"net time gap p50, {lo}-{hi} m/s"
        got = [r.value for r in us if r.target.name == name]
        assert got, f"{name}: no value (fewer gaps in the bin than the statistic needs)"
        assert q50 * 0.7 <= got[0] <= q50 * 1.3, (name, got[0])
    # facts §4.3: the gaps are longer and more spread in slow traffic (interquartile range 1.48 s at 2-4 m/s against
    # 0.99 s at 10-14 m/s, ratio 1.5; tolerance: ratio above 1.1, where drivers alike in slow traffic give about 1)
    iqr = {r.target.name: r.value for r in us if "p75-p25" in r.target.name}
    assert iqr["net time gap p75-p25, 2-4 m/s"] > 1.1 * iqr["net time gap p75-p25, 10-14 m/s"], iqr
    # Stopped traffic with a standstill spacing near 5.6 m, in US-101 p2, with at least realism.MIN_STOPPED_ROWS
    # stopped rows (the 15-minute table's rule). Not checked here any more: US-101 p1, whose stops in simulator 2.2
    # came from the queue at the end of the auxiliary lane (facts §2.2 has its first minutes at 10-18 m/s), and I-80
    # p2, where a 3-minute file sees one or two wave troughs and whether they reach standstill is luck (simulator 2.3
    # with I-80's lane 1 HOV-only: 52-345 stopped rows by seed and variant); its stop-and-go is checked by
    # test_i80_stop_and_go, its standstill spacing by the 15-minute table.
    stopped = realism.stopped_rows(frames["us-101 p2"])
    assert stopped.height >= realism.MIN_STOPPED_ROWS, stopped.height
    sp = realism.standstill_spacing(frames["us-101 p2"])
    assert 4.0 <= sp <= 7.2, sp


def test_i80_entry_lanes(frames):
    # facts §2.2: lane 1 (HOV) takes 24.7 % of the entering vehicles (tolerance 17-32 %)
    first = realism.first_rows(frames["i-80"]).filter((pl.col("local_y") < 60) & (pl.col("lane_id") <= 6))
    assert 0.17 <= (first["lane_id"] == 1).mean() <= 0.32


def test_i80_hov_lane_is_hov_only(frames):
    # facts §1.2: I-80's lane 1 is an HOV lane; since simulator 2.3 only the vehicles entering on it use it (before,
    # lanes 2-6 cascaded into it, the fast lane, and jammed it). No confirmed lane change (>= 1 s on each side) goes
    # into lane 1, and no vehicle first recorded in another lane holds lane 1 for a second (a one-frame Lane_ID
    # flicker near the lane line is measurement error, not a change).
    df = frames["i-80"]
    into_hov = realism.confirmed_changes(df).filter(pl.col("to_lane") == 1)
    assert into_hov.height == 0, into_hov.head()
    first_lane = realism.first_rows(df).select("vehicle_id", pl.col("lane_id").alias("first_lane"))
    runs = (realism.sorted_tracks(df).with_columns(
        run=(pl.col("lane_id") != pl.col("lane_id").shift(1)).fill_null(True).cum_sum().over("vehicle_id"))
        .group_by("vehicle_id", "run").agg(pl.col("lane_id").first(), pl.len()))
    intruders = runs.join(first_lane, on="vehicle_id").filter(
        (pl.col("lane_id") == 1) & (pl.col("first_lane") != 1) & (pl.col("len") >= 10))
    assert intruders.height == 0, intruders.head()


def test_measurement_error_statistics(frames):
    # facts §4.3: 8.99 % of US-101 records above 3 m/s² (tolerance 5-14 %); more than one jerk sign change in 75 % of
    # 1-s windows (tolerance 50-95 %: v_Acc from a second difference of noisy positions gives 98 %). I-80 jerk beyond
    # 15 ft/s³ (the unit from the real rows, test below) in 22.8 %: the facts band, 17-29 %, with no extra tolerance
    # (simulator 2.4's irregular v_Vel staircase: ~0.20 on this 3-minute I-80 p2 run; 2.3's 3-frame staircase gave
    # 0.30-0.34 here and 0.33-0.42 at 15 minutes, and this was only a guard, <= 0.40).
    # (Until simulator 2.2 this checked |jerk| > 15 m/s³, 14-32 %, the wrong unit.)
    us = realism.acceleration_stats(frames["us-101"])
    i80 = realism.acceleration_stats(frames["i-80"])
    assert 0.05 <= us["acc_over_3"] <= 0.14, us
    lo_share, hi_share = realism.JERK_SHARE_BAND
    assert lo_share <= i80["jerk_over_15ft"] <= hi_share, i80
    assert 0.5 <= i80["sign_windows"] <= 0.95, i80
    # jerk std 33.4 ft/s³ = 10.2 m/s³ (band 7.6-12.8 m/s³, tolerance ±15 % on the band's ends)
    lo, hi = realism.JERK_STD_BAND
    assert 0.85 * lo <= i80["jerk_std"] <= 1.15 * hi, i80
    # occasional overlaps, never many
    for key in frames:
        assert realism.overlap_share(frames[key]) < 0.01


def _real_rows() -> pl.DataFrame:
    """The real slice typed by the ingest's own reader of the data.gov layout."""
    data = REAL_ROWS.read_bytes()
    rows = read_clean(data, REAL_ROWS, detect_layout(REAL_ROWS.name, data[:HEAD_BYTES]))
    assert rows is not None, "the real slice no longer parses clean"
    return rows


def test_jerk_rows_hold_on_real_ngsim_rows():
    # facts §4.3 [S24] states no unit for its jerk figures; the real rows reproduce them only in ft/s³ (realism's
    # module docstring: all 10,000 Peachtree rows give 32.3 ft/s³ against 33.4 and 21.6 % beyond ±15 ft/s³
    # against 22.8 %). On this slice the jerk row's code lands inside its band (33.4 ft/s³ as 10.2 m/s³, band
    # 25-42 ft/s³ in m/s³) and the share row's inside 17-29 %; the old m/s³ reading (band 25-42 m/s³) fails it.
    st = realism.acceleration_stats(realism.split_tracks(_real_rows()))
    lo, hi = realism.JERK_STD_BAND
    assert lo <= st["jerk_std"] <= hi, st
    assert st["jerk_std"] < 25.0, st
    share_lo, share_hi = realism.JERK_SHARE_BAND
    assert share_lo <= st["jerk_over_15ft"] <= share_hi, st


def test_staircase_speed_holds_each_step():
    # v_Vel (frame._staircase_speed): the k-th step of a vehicle lasts holds[first + k] frames, holds the displacement
    # over those frames divided by their time, and the last step of a vehicle ends at its last frame.
    y = np.array([0.0, 1.0, 3.0, 6.0, 10.0, 15.0, 0.0, 2.0, 4.0, 6.0])  # two vehicles: 6 and 4 frames
    ids = np.array([1, 1, 1, 1, 1, 1, 2, 2, 2, 2])
    holds = np.array([1, 3, 2, 1, 1, 1, 2, 2, 9, 9])  # vehicle 1: steps of 1, 3, 2 frames; vehicle 2: 2, 2
    v = frame._staircase_speed(y, ids, holds)
    dt = 0.1
    # a step cut short by the vehicle's last frame keeps its length, ending there: vehicle 1's last step (rows 4-5)
    # spans rows 3-5, vehicle 2's (rows 8-9) rows 7-9
    want = [1.0 / dt, 9.0 / (3 * dt), 9.0 / (3 * dt), 9.0 / (3 * dt), 9.0 / (2 * dt), 9.0 / (2 * dt), 4.0 / (2 * dt),
            4.0 / (2 * dt), 4.0 / (2 * dt), 4.0 / (2 * dt)]
    assert np.allclose(v, want), v
    # a vehicle never drives backwards on v_Vel, however the recorded position jitters
    assert (frame._staircase_speed(np.array([0.0, -0.5, 0.2]), np.array([1, 1, 1]), np.array([1, 1, 1])) >= 0).all()


def test_measurement_errors_spare_the_short_displacements():
    # The constant-velocity baseline extrapolates the last 0.2-s displacement of Local_X/Local_Y (CS-LSTM protocol),
    # so the error model must leave it nearly intact for the published CV RMSE (0.73 m at 1 s) to be reachable:
    # its RMS error over 2 frames stays below 0.5 ft (synth 2.0's model gave ~0.9 ft and a CV RMSE of 1.58 m).
    # The rows are the same traffic with and without errors (one simulation, errors added when writing).
    job = [("us-101", 1, period_seed(0, "us-101", 1))]
    exact = simulate_periods(job, 1.0, noise_ft=0.0)[0]
    noisy = simulate_periods(job, 1.0)[0]
    assert exact.select("vehicle_id", "frame_id").equals(noisy.select("vehicle_id", "frame_id"))

    def disp(df):
        d = df.select(pl.col("local_x").diff(2).over("vehicle_id"), pl.col("local_y").diff(2).over("vehicle_id"))
        return d.to_numpy()

    err = disp(noisy) - disp(exact)
    err = err[np.isfinite(err).all(axis=1)]
    rms = float(np.sqrt((err**2).sum(axis=1).mean()))
    assert 0.05 < rms < 0.5, rms


def test_vehicles_on_the_section_at_the_start_are_recorded(frames):
    for site, df in frames.items():
        f0 = df["frame_id"].min()
        at_start = df.filter(pl.col("frame_id") == f0)
        # the section is full in its first frame (facts §2.1: ~124-158 vehicles per frame on average)
        assert at_start.height >= 80, (site, at_start.height)
        assert at_start["local_y"].max() > 1000


def _raw_rows(db) -> pl.DataFrame:
    with duckdb.connect(str(db), read_only=True) as con:
        return con.sql("select * exclude (source_file, line_number) from raw.trajectories").pl()


def test_combined_csv_disorder_ingests_to_the_same_rows(tmp_path):
    frames = simulate_periods([(s, p, period_seed(5, s, p)) for s, p in [("us-101", 1), ("i-80", 0)]], 0.1)
    parts = [(frames[0], "us-101"), (frames[1], "i-80")]
    ordered, messy = tmp_path / "ordered", tmp_path / "messy"
    ordered.mkdir()
    messy.mkdir()
    writers.write_datagov_csv(parts, ordered / writers.DATAGOV_FILE)
    writers.write_datagov_csv(parts, messy / writers.DATAGOV_FILE, writers.Disorder(seed=5))
    ingest(ordered, tmp_path / "a.duckdb")
    ingest(messy, tmp_path / "b.duckdb")
    a, b = _raw_rows(tmp_path / "a.duckdb"), _raw_rows(tmp_path / "b.duckdb")
    key = ["dataset_id", "vehicle_id", "frame_id"]
    # the same distinct rows (the staging dedup removes exact duplicates, README "Deviations")
    assert a.height == sum(df.height for df, _ in parts) and a.n_unique() == a.height
    assert b.unique().sort(key).equals(a.sort(key))
    # exact duplicates on US-101 at the real export's share (facts §0: 21.5 %), none on I-80
    us = b.filter(pl.col("location") == "us-101")
    dup_share = 1 - us.n_unique() / us.height
    assert abs(dup_share - writers.US101_DUPLICATE_SHARE) < 0.04, dup_share
    i80 = b.filter(pl.col("location") == "i-80")
    assert i80.n_unique() == i80.height
    # rows as written: not sorted, vehicles interleaved, a vehicle's frames sometimes descending
    text = (messy / writers.DATAGOV_FILE).read_text(encoding="utf-8-sig").splitlines()[1:]
    rows = list(csv.reader(text))
    vid = np.array([int(r[0]) for r in rows])
    frame = np.array([int(r[1]) for r in rows])
    same = vid[1:] == vid[:-1]
    assert (vid[1:] != vid[:-1]).sum() > 10 * len(np.unique(vid)) * 0.2  # interleaved: many vehicle switches
    assert ((frame[1:] == frame[:-1] - 1) & same).sum() > 1000  # descending runs
    assert ((frame[1:] == frame[:-1] + 1) & same).sum() > 1000  # and ascending ones
    # deterministic for the seed, different for another
    again = tmp_path / "again.csv"
    writers.write_datagov_csv(parts, again, writers.Disorder(seed=5))
    assert again.read_bytes() == (messy / writers.DATAGOV_FILE).read_bytes()
    other = tmp_path / "other.csv"
    writers.write_datagov_csv(parts, other, writers.Disorder(seed=6))
    assert other.read_bytes() != again.read_bytes()


def test_sidecar(tmp_path):
    paths, _ = run_dataset(tmp_path, seed=2, minutes=0.05, fmt="fhwa-csv", noise_ft=0.0, workers=1)
    side = tmp_path / SIDECAR
    rec = json.loads(side.read_text())
    assert rec["generator"] == "ngsim synth" and rec["version"] == SIM_VERSION
    assert rec["seed"] == 2 and rec["minutes"] == 0.05 and rec["format"] == "fhwa-csv"
    assert rec["noise"]["noise_ft"] == 0.0 and rec["noise"]["on"] is False
    assert rec["files"] == {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in paths}
    assert len(rec["files"]) == 6
    # hidden: the ingest does not take it for raw data, and no temporary file is left behind
    assert side not in list_raw_files(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([SIDECAR] + [p.name for p in paths])
