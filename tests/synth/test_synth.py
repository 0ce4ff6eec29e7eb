"""The simulator's traffic is plausible NGSIM traffic and its files follow the NGSIM conventions.

Ranges cite ``shared/spec/ngsim-traffic-facts.md`` ("facts §n"); they are deliberately wider than the facts'
point values, since a one-minute run is a small sample of a 15-minute file.
"""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from pipelines.synth import SCHEMA, period_seed, simulate_period, write_dataset
from pipelines.synth import writers
from pipelines.synth.api import simulate_periods
from pipelines.synth.frame import to_local_global
from pipelines.synth.sites import SITES
from schemas.raw import DATAGOV_HEADER, DATASETS, FHWA_HEADER, SOURCE_COLUMNS

FT = 0.3048
MINUTES = 1.0
JOBS = [("us-101", 0, 11), ("i-80", 1, 12)]


@pytest.fixture(scope="module")
def clean() -> dict[str, pl.DataFrame]:
    """One minute of US-101 p1 and I-80 p2 without position noise."""
    frames = simulate_periods(JOBS, MINUTES, noise_ft=0.0)
    return {site: df for (site, _, _), df in zip(JOBS, frames)}


@pytest.fixture(scope="module")
def noisy() -> pl.DataFrame:
    return simulate_period("i-80", 0, 0.5, 5)


def _both(clean):
    return [(site, clean[site]) for site, _, _ in JOBS]


def test_schema_and_types(clean):
    expected = [c for c in SOURCE_COLUMNS if c.upper() in {h.upper() for h in FHWA_HEADER}]
    types = {"INTEGER": pl.Int32, "BIGINT": pl.Int64, "DOUBLE": pl.Float64, "TINYINT": pl.Int8}
    for _, df in _both(clean):
        assert df.columns == expected == list(SCHEMA)
        assert dict(df.schema) == {c: types[SOURCE_COLUMNS[c]] for c in expected}
        assert df.height > 10_000


def test_lane_sets(clean):
    # facts §0 / §1: US-101 lanes 1-5, 6 auxiliary, 7 on-ramp, 8 off-ramp; I-80 lanes 1-6 and the 7 on-ramp.
    us = set(clean["us-101"]["lane_id"].unique().to_list())
    i80 = set(clean["i-80"]["lane_id"].unique().to_list())
    assert {1, 2, 3, 4, 5, 6, 7} <= us <= set(range(1, 9))
    assert i80 == set(range(1, 8))
    # ramp vehicles enter on lane 7 (facts §2.2: ~6 % on US-101, ~11 % on I-80) and none ends there
    for site, df in _both(clean):
        ends = df.sort("frame_id").group_by("vehicle_id").agg(pl.col("lane_id").first().alias("l0"),
                                                             pl.col("lane_id").last().alias("l1"))
        share = (ends["l0"] == 7).mean()
        assert 0.01 <= share <= 0.2, (site, share)
        assert (ends["l1"] == 7).sum() == 0


def test_speeds_congested(clean):
    # facts §2.2: congested peak periods, speeds mostly 5-45 mph; US-101 7-18 m/s, I-80 17:00 ~6 m/s.
    for site, df in _both(clean):
        mph = df["v_vel"] * 3600 / 5280
        assert ((mph >= 5) & (mph <= 45)).mean() >= 0.6, site
        assert mph.max() < 80
        assert 2.0 <= df["v_vel"].mean() * FT <= 16.0, site
        assert df["v_vel"].min() >= 0.0


def test_headways(clean):
    # facts §4.3: net time gaps while following mostly 1-4 s; Time_Headway = Space_Headway / v_Vel.
    for site, df in _both(clean):
        fol = df.filter((pl.col("preceding") > 0) & (pl.col("v_vel") > 15))
        med = fol["time_headway"].median()
        assert 1.0 <= med <= 4.0, (site, med)
        th = fol["space_headway"] / fol["v_vel"]
        assert ((th - fol["time_headway"]).abs() <= 0.006 + 1e-9).all()
        stopped = df.filter((pl.col("preceding") > 0) & (pl.col("v_vel") == 0))
        assert (stopped["time_headway"] == 9999.99).all()
        none = df.filter(pl.col("preceding") == 0)
        assert (none["space_headway"] == 0).all() and (none["time_headway"] == 0).all()


def _lane_changes(df: pl.DataFrame) -> pl.DataFrame:
    return df.sort("vehicle_id", "frame_id").with_columns(
        changed=(pl.col("lane_id") != pl.col("lane_id").shift(1).over("vehicle_id")).fill_null(False))


def test_lane_change_rate(clean):
    # facts §4.1: ~0.3-0.4 confirmed changes per vehicle, ~0.6 per vehicle-km (US-101 p1).
    for site, df in _both(clean):
        lc = _lane_changes(df)
        n_veh = df["vehicle_id"].n_unique()
        km = df.group_by("vehicle_id").agg((pl.col("local_y").max() - pl.col("local_y").min()) * FT / 1000)
        per_km = lc["changed"].sum() / km["local_y"].sum()
        per_veh = lc["changed"].sum() / n_veh
        assert 0.15 <= per_km <= 2.0, (site, per_km)
        assert 0.05 <= per_veh <= 1.0, (site, per_veh)
        # changes are to an adjacent lane (7 -> 6 and 6 -> 8 are adjacent on the road)
        ch = lc.with_columns(prev=pl.col("lane_id").shift(1).over("vehicle_id")).filter(pl.col("changed"))
        pairs = set(zip(ch["prev"].to_list(), ch["lane_id"].to_list()))
        adjacent = {(a, b) for a in range(1, 7) for b in range(1, 7) if abs(a - b) == 1} | {(7, 6), (6, 8)}
        assert pairs <= adjacent, pairs - adjacent
        # and take a few seconds: a vehicle keeps its new lane for at least 1 s (no flicker)
        runs = lc.with_columns(run=pl.col("changed").cum_sum().over("vehicle_id")).group_by("vehicle_id", "run").len()
        inner = runs.join(runs.group_by("vehicle_id").agg(pl.col("run").max().alias("last")), on="vehicle_id")
        inner = inner.filter((pl.col("run") > 0) & (pl.col("run") < pl.col("last")))
        assert (inner["len"] >= 10).all()


def test_no_overlap_in_lane(clean):
    # The leader's rear is never behind the follower's front in the same lane and frame.
    for site, df in _both(clean):
        s = df.sort("frame_id", "lane_id", "local_y")
        nxt = s.select(
            pl.col("frame_id"), pl.col("lane_id"), pl.col("local_y"),
            lead_y=pl.col("local_y").shift(-1), lead_len=pl.col("v_length").shift(-1),
            same=(pl.col("frame_id").shift(-1) == pl.col("frame_id")) & (pl.col("lane_id").shift(-1) == pl.col("lane_id")),
        ).filter(pl.col("same"))
        gap = nxt["lead_y"] - nxt["lead_len"] - nxt["local_y"]
        assert gap.min() >= 0.0, (site, gap.min())


def test_frames_contiguous_and_ids(clean):
    for site, df in _both(clean):
        assert df.equals(df.sort("vehicle_id", "frame_id"))
        per = df.group_by("vehicle_id").agg(
            n=pl.len(), f0=pl.col("frame_id").min(), f1=pl.col("frame_id").max(), tf=pl.col("total_frames").unique(),
            L=pl.col("v_length").n_unique(), W=pl.col("v_width").n_unique(), C=pl.col("v_class").n_unique(),
        ).sort("vehicle_id")
        assert (per["f1"] - per["f0"] + 1 == per["n"]).all(), site
        assert (per["tf"].list.len() == 1).all() and (per["tf"].list.first() == per["n"]).all()
        assert (per["L"] == 1).all() and (per["W"] == 1).all() and (per["C"] == 1).all()
        # Vehicle_ID 1..N, ascending by entry time
        assert per["vehicle_id"].to_list() == list(range(1, per.height + 1))
        assert per["f0"].is_sorted()
        # reference preprocessing needs >= 31 frames; almost every vehicle that enters during the window has
        # hundreds (those on the section when it opens are recorded from its first frame, facts §0 / issue 10)
        entered = per.filter(pl.col("f0") > per["f0"].min())
        assert (entered["n"] >= 31).mean() >= 0.99
        assert entered["n"].median() >= 200
        assert (per["f0"] == per["f0"].min()).sum() >= 50, "vehicles already on the section are recorded"


def test_global_time_and_periods(clean):
    for (site, period, _), df in zip(JOBS, [clean[s] for s, _, _ in JOBS]):
        p = SITES[site].periods[period]
        offset = df["global_time"] - 100 * df["frame_id"].cast(pl.Int64)
        assert offset.n_unique() == 1 and offset[0] == p.time_offset_ms
        first = df["global_time"].min() / 1000
        nominal = p.nominal_start.timestamp()
        assert nominal - 120 <= first <= nominal, (site, first - nominal)
    offsets = {s.periods[i].time_offset_ms for s in SITES.values() for i in range(3)}
    assert len(offsets) == 6
    assert SITES["us-101"].periods[0].first_global_ms == 1118846979700  # 07:49:39.7 PDT, facts §0


def test_preceding_following_consistent(clean):
    for site, df in _both(clean):
        s = df.sort("frame_id", "lane_id", "local_y").with_columns(
            same_next=(pl.col("frame_id").shift(-1) == pl.col("frame_id")) & (pl.col("lane_id").shift(-1) == pl.col("lane_id")),
            same_prev=(pl.col("frame_id").shift(1) == pl.col("frame_id")) & (pl.col("lane_id").shift(1) == pl.col("lane_id")),
        ).with_columns(
            exp_prec=pl.when(pl.col("same_next")).then(pl.col("vehicle_id").shift(-1)).otherwise(0),
            exp_foll=pl.when(pl.col("same_prev")).then(pl.col("vehicle_id").shift(1)).otherwise(0),
            exp_sh=pl.when(pl.col("same_next")).then(pl.col("local_y").shift(-1) - pl.col("local_y")).otherwise(0.0),
        )
        assert (s["preceding"] == s["exp_prec"]).all(), site
        assert (s["following"] == s["exp_foll"]).all(), site
        assert ((s["space_headway"] - s["exp_sh"]).abs() <= 0.0051).all(), site


def test_global_is_rotation_of_local(clean, noisy):
    for site, df in [*_both(clean), ("i-80", noisy)]:
        gx, gy = to_local_global(SITES[site], df["local_x"].to_numpy(), df["local_y"].to_numpy())
        assert np.abs(gx - df["global_x"].to_numpy()).max() <= 0.0006
        assert np.abs(gy - df["global_y"].to_numpy()).max() <= 0.0006
        # rigid: distances between rows are the same in both frames
        a, b = df[:5000], df[-5000:]
        dl = np.hypot(a["local_x"].to_numpy() - b["local_x"].to_numpy(), a["local_y"].to_numpy() - b["local_y"].to_numpy())
        dg = np.hypot(a["global_x"].to_numpy() - b["global_x"].to_numpy(), a["global_y"].to_numpy() - b["global_y"].to_numpy())
        assert np.abs(dl - dg).max() < 0.005


def test_velocity_and_acceleration_match_positions(clean, noisy):
    for site, df in _both(clean):
        s = df.with_columns(
            dy=(pl.col("local_y").shift(-1) - pl.col("local_y").shift(1)).over("vehicle_id") / 0.2,
            dv=(pl.col("v_vel").shift(-1) - pl.col("v_vel")).over("vehicle_id") / 0.1,
        ).drop_nulls("dy")
        err = (s["dy"] - s["v_vel"]).abs()
        assert err.quantile(0.99) <= 0.5 and err.max() <= 3.0, (site, err.max())
        acc = s.drop_nulls("dv")
        assert ((acc["dv"] - acc["v_acc"]).abs() <= 0.11).mean() >= 0.99
    # with the measurement errors on, v_Vel is a staircase of the recorded displacement (steps of 1-3 frames, 2 on
    # average since simulator 2.4: it changes at about half the frames; 2.3's fixed 3-frame steps gave 1/3) and v_Acc
    # saturates at +-11.2 ft/s² (facts §0), while the 1-s average speed still matches the recorded positions
    s = noisy.sort("vehicle_id", "frame_id").with_columns(
        dy=(pl.col("local_y").shift(-10) - pl.col("local_y")).over("vehicle_id"),
        vm=pl.col("v_vel").rolling_mean(10).shift(-9).over("vehicle_id"),
        step=(pl.col("v_vel") != pl.col("v_vel").shift(1)).over("vehicle_id")).drop_nulls(["dy", "vm"])
    assert (s["dy"] - s["vm"]).abs().quantile(0.99) <= 2.0
    assert 0.4 <= s["step"].mean() <= 0.56
    assert noisy["v_acc"].abs().max() == 11.2 and (noisy["v_acc"].abs() == 11.2).mean() < 0.2
    assert noisy["v_vel"].min() >= 0


def _flicker(df: pl.DataFrame) -> int:
    t = df.sort("vehicle_id", "frame_id").select(
        "lane_id", p=pl.col("lane_id").shift(1).over("vehicle_id"), n=pl.col("lane_id").shift(-1).over("vehicle_id"))
    return t.filter((pl.col("p") == pl.col("n")) & (pl.col("lane_id") != pl.col("p"))).height


def test_measurement_errors():
    a = simulate_period("us-101", 2, 0.3, 3, noise_ft=0.0)
    b = simulate_period("us-101", 2, 0.3, 3)
    keep = ["vehicle_id", "frame_id", "total_frames", "global_time", "v_length", "v_width", "v_class"]
    assert a.select(keep).equals(b.select(keep))
    d = b.select("vehicle_id", d=pl.col("local_y") - a["local_y"])
    # a constant per-vehicle offset (the detected front edge) plus a correlated, heavy-tailed error
    d = d.with_columns(e=pl.col("d") - pl.col("d").mean().over("vehicle_id"))
    e = d["e"].to_numpy()
    same = d["vehicle_id"].to_numpy()[1:] == d["vehicle_id"].to_numpy()[:-1]
    lag1 = np.corrcoef(e[:-1][same], e[1:][same])[0, 1]
    kurt = ((e - e.mean()) ** 4).mean() / e.var() ** 2
    assert 0.5 <= lag1 < 0.99, lag1
    assert kurt > 3.5, kurt
    assert 0.2 <= e.std() <= 1.0 and np.abs(d["d"].to_numpy()).max() < 12.0
    # Lane_ID comes from the recorded lateral position: it flickers near lane lines, the exact one never does
    assert _flicker(a) == 0 and _flicker(b) > 0
    # switched off, v_Vel/v_Acc are the simulated ones (exact); on, they are derived from the noisy positions
    assert not a["v_vel"].equals(b["v_vel"])


def test_vehicle_mix(clean):
    # facts §3: trucks ~3-5 %, motorcycles rare, autos ~14-19 ft long.
    for site, df in _both(clean):
        veh = df.group_by("vehicle_id").agg(pl.col("v_class", "v_length", "v_width").first())
        assert set(veh["v_class"].unique().to_list()) <= {1, 2, 3}
        assert (veh["v_class"] == 3).mean() <= 0.12
        autos = veh.filter(pl.col("v_class") == 2)
        assert 13.0 <= autos["v_length"].median() <= 19.0 and 5.5 <= autos["v_width"].median() <= 7.5
        trucks = veh.filter(pl.col("v_class") == 3)
        assert (trucks["v_length"] >= 25).all()


def test_geometry_matches_site(clean):
    for site, df in _both(clean):
        s = SITES[site]
        assert df["local_y"].min() >= -1.0 and df["local_y"].max() <= s.length_ft + 1.0
        main = df.filter(pl.col("lane_id") <= s.main_lanes)
        edges = np.array(s.lane_edges_ft)
        lane = main["lane_id"].to_numpy()
        x = main["local_x"].to_numpy()
        assert ((x >= edges[lane - 1] - 0.01) & (x <= edges[lane] + 0.01)).all()
        ramp = df.filter(pl.col("lane_id") == s.ramp_lane)
        assert ramp["local_y"].min() >= s.ramp_span_ft[0] - 1 and ramp["local_y"].max() <= s.ramp_span_ft[1] + 1


@pytest.mark.parametrize("site", ["us-101", "i-80"])  # I-80: the ramp merges into a through lane (its own rules)
def test_deterministic(site):
    a = simulate_period(site, 1, 0.3, 42)
    b = simulate_period(site, 1, 0.3, 42)
    c = simulate_period(site, 1, 0.3, 43)
    assert a.equals(b)
    assert not a.equals(c)


def _parse_fhwa(path: Path, header: bool) -> pl.DataFrame:
    if header:
        df = pl.read_csv(path, infer_schema_length=0)
    else:
        rows = [line.split() for line in path.read_text().splitlines()]
        assert all(len(r) == 18 for r in rows)
        df = pl.DataFrame(rows, schema=FHWA_HEADER, orient="row")
    df.columns = list(SCHEMA)
    return df.select(pl.col(c).cast(t) for c, t in SCHEMA.items())


def test_three_layouts_carry_the_same_values(clean, noisy, tmp_path):
    parts = [(clean["us-101"], "us-101"), (noisy, "i-80")]
    txt = writers.write_fhwa_txt(noisy, tmp_path / "a.txt")
    assert _parse_fhwa(txt, header=False).equals(noisy)
    csv_path = writers.write_fhwa_csv(noisy, tmp_path / "a.csv")
    assert csv_path.read_text().splitlines()[0] == ",".join(FHWA_HEADER)
    assert _parse_fhwa(csv_path, header=True).equals(noisy)

    dg = writers.write_datagov_csv(parts, tmp_path / writers.DATAGOV_FILE)
    raw = dg.read_bytes()
    assert raw.startswith(b"\xef\xbb\xbf") and b"\r\n" in raw and b"\n" not in raw.replace(b"\r\n", b"")
    text = raw.decode("utf-8-sig")
    rows = list(csv.reader(io.StringIO(text)))
    assert rows[0] == DATAGOV_HEADER
    body = rows[1:]
    assert len(body) == sum(p.height for p, _ in parts)
    hdr = {h: i for i, h in enumerate(DATAGOV_HEADER)}
    # the real export's quirks: separators on Total_Frames ... Time_Headway >= 1000, none on ids and times
    assert any("," in r[hdr["Time_Headway"]] for r in body) or any("," in r[hdr["Total_Frames"]] for r in body)
    assert not any("," in r[hdr["Global_Time"]] or "," in r[hdr["Frame_ID"]] for r in body)
    assert all(r[hdr["O_Zone"]] == "" and r[hdr["Movement"]] == "" for r in body[:1000])
    assert {r[hdr["Location"]] for r in body} == {"us-101", "i-80"}
    assert '"9,999.99"' in text or '"1,' in text
    parsed = pl.DataFrame([[c.replace(",", "") for c in r] for r in body], schema=DATAGOV_HEADER, orient="row")
    parsed.columns = [c.lower() for c in DATAGOV_HEADER]
    got = parsed.select(pl.col(c).cast(t) for c, t in SCHEMA.items())
    assert got.equals(pl.concat([p for p, _ in parts]))


def test_thousands_formatting():
    df = pl.DataFrame({"x": [0.0, 12.0, 999.99, 1000.0, 1156.0, 9999.99, 1066.52, 123456.7, 1234567.0]})
    got = df.select(writers._thousands("x"))["x"].to_list()
    assert got == ["0", "12", "999.99", "1,000", "1,156", "9,999.99", "1,066.52", "123,456.7", "1,234,567"]


def test_write_dataset_files(tmp_path):
    paths = write_dataset(tmp_path, seed=1, minutes=0.1, fmt="fhwa-txt", noise_ft=0.1, progress=False)
    assert sorted(p.name for p in paths) == sorted(name for _, _, name in DATASETS.values())
    for p in paths:
        first = p.read_text().splitlines()[:50]
        assert first and all(len(line.split()) == 18 for line in first)
    # each file is simulate_period with the derived seed
    df = simulate_period("i-80", 0, 0.1, period_seed(1, "i-80", 0), noise_ft=0.1)
    assert _parse_fhwa(tmp_path / "trajectories-0400-0415.txt", header=False).equals(df)
    assert math.isclose(df["frame_id"].min(), SITES["i-80"].periods[0].first_frame, abs_tol=5)


def test_worker_processes_write_the_same_bytes(tmp_path):
    from pipelines.synth.cli import run_dataset

    one, s1 = run_dataset(tmp_path / "one", seed=4, minutes=0.05, fmt="datagov-csv", workers=1)
    two, s2 = run_dataset(tmp_path / "two", seed=4, minutes=0.05, fmt="datagov-csv", workers=2)
    assert [p.name for p in one] == [p.name for p in two] == [writers.DATAGOV_FILE]
    assert one[0].read_bytes() == two[0].read_bytes()
    assert [(s.site, s.period, s.rows) for s in s1] == [(s.site, s.period, s.rows) for s in s2]
    assert not [p for p in (tmp_path / "two").iterdir() if p.name.endswith("datagov-part")]
