"""The three layouts of NGSIM freeway data, written from the same (already rounded) frames.

- ``fhwa-txt``: the FHWA per-period download, 18 whitespace-separated columns, no header, right-aligned with
  fixed decimals (positions 3, speeds/accelerations/headways 2, sizes 1), LF line ends; file names as the real
  downloads (``trajectories-0750am-0805am.txt``, ...).
- ``fhwa-csv``: the same columns with the 18-name header (schemas.raw.FHWA_HEADER), comma-separated, same base
  names with ``.csv``.
- ``datagov-csv``: ONE data.transportation.gov combined CSV of the 25 columns (schemas.raw.DATAGOV_HEADER),
  periods back to back, with the real export's quirks as seen in the project's real Peachtree sample
  (``shared/data/ngsim/peachtree-datagov-csv-first10000.csv``): a UTF-8 BOM, CRLF line ends, numbers in their
  shortest form ("0", "15", "33.96"), O_Zone..Movement empty on freeway rows, and thousands separators (so the
  field is quoted) on every value >= 1000 of Total_Frames, Preceding, Following, Space_Headway and
  Time_Headway, e.g. ``"1,156"`` and ``"9,999.99"``. In that sample Vehicle_ID, Frame_ID, Global_Time and
  Global_X/Y never carry separators even when >= 1000, so neither do they here.

Every writer is lossless: the frames are rounded to the decimals written (pipelines.synth.frame), so parsing any
of the three layouts gives back exactly the same values.

The combined CSV can also carry the real export's disorder (:class:`Disorder`, what ``ngsim synth --format
datagov-csv`` writes): rows not sorted, vehicles interleaved, runs of a vehicle's frames in descending order (as
in the Peachtree sample, ``shared/data/ngsim/SOURCES.md``), and on US-101 exact duplicate rows at the real
export's rate (facts §0: 517,071 of 2,400,000 rows, 21.5 %; none on I-80). The multiset of distinct rows is
unchanged, so the ingest plus the staging dedup give exactly the rows of the ordered files.
"""

from __future__ import annotations

import shutil
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import polars as pl

from schemas.raw import DATAGOV_HEADER, FHWA_HEADER

DATAGOV_FILE = "Next_Generation_Simulation__NGSIM__Vehicle_Trajectories_and_Supporting_Data.csv"
# Decimals written per float column (the rounding applied in pipelines.synth.frame).
DECIMALS = {"local_x": 3, "local_y": 3, "global_x": 3, "global_y": 3, "v_length": 1, "v_width": 1, "v_vel": 2,
            "v_acc": 2, "space_headway": 2, "time_headway": 2}
# Column widths of the .txt layout (right-aligned).
TXT_WIDTH = {"vehicle_id": 6, "frame_id": 6, "total_frames": 6, "global_time": 14, "local_x": 9, "local_y": 10,
             "global_x": 13, "global_y": 13, "v_length": 6, "v_width": 6, "v_class": 3, "v_vel": 7, "v_acc": 7,
             "lane_id": 3, "preceding": 6, "following": 6, "space_headway": 9, "time_headway": 9}
FORMATS = ("fhwa-txt", "fhwa-csv", "datagov-csv")
"""The layouts `ngsim synth --format` writes."""
THOUSANDS_COLUMNS = ("total_frames", "preceding", "following", "space_headway", "time_headway")
COLUMNS = list(TXT_WIDTH)


def _fixed(col: str, d: int) -> pl.Expr:
    """A float column as text with exactly d decimals (exact for values already rounded to d decimals)."""
    scaled = (pl.col(col).abs() * 10**d).round(0).cast(pl.Int64)
    whole = (scaled // 10**d).cast(pl.String)
    frac = (scaled % 10**d).cast(pl.String).str.zfill(d)
    sign = pl.when((pl.col(col) < 0) & (scaled > 0)).then(pl.lit("-")).otherwise(pl.lit(""))
    return pl.concat_str([sign, whole, pl.lit("."), frac])


def _fhwa_text(df: pl.DataFrame, pad: bool) -> pl.DataFrame:
    exprs = []
    for c in COLUMNS:
        e = _fixed(c, DECIMALS[c]) if c in DECIMALS else pl.col(c).cast(pl.String)
        if pad:
            e = e.str.pad_start(TXT_WIDTH[c])
        exprs.append(e.alias(c))
    return df.select(exprs)


CHUNK_ROWS = 200_000
"""Rows formatted at a time (bounds the memory of the text columns)."""


def _chunks(df: pl.DataFrame):
    for start in range(0, max(df.height, 1), CHUNK_ROWS):
        yield start == 0, df.slice(start, CHUNK_ROWS)


def write_fhwa_txt(df: pl.DataFrame, path: Path) -> Path:
    """The FHWA .txt: 18 whitespace-separated right-aligned columns, no header."""
    line = pl.concat_str([pl.col(c) for c in COLUMNS], separator=" ").alias("line")
    with open(path, "wb") as fh:
        for _, part in _chunks(df):
            _fhwa_text(part, pad=True).select(line).write_csv(fh, include_header=False, quote_style="never")
    return path


def write_fhwa_csv(df: pl.DataFrame, path: Path) -> Path:
    """The FHWA .csv: the 18-name header, comma-separated, fixed decimals."""
    with open(path, "wb") as fh:
        for first, part in _chunks(df):
            text = _fhwa_text(part, pad=False)
            text.columns = FHWA_HEADER
            text.write_csv(fh, include_header=first, quote_style="necessary")
    return path


def _shortest(col: str) -> pl.Expr:
    """Shortest text of a float ("0", "15", "33.96"), as in the data.transportation.gov export."""
    return pl.col(col).cast(pl.String).str.replace(r"\.0$", "")


def _thousands(col: str) -> pl.Expr:
    """Text of a non-negative number with thousands separators ("1,156", "9,999.99", "12")."""
    txt = pl.col(col).cast(pl.String).str.replace(r"\.0$", "")
    whole = txt.str.extract(r"^(\d+)", 1)
    rest = txt.str.slice(whole.str.len_chars())
    n = whole.cast(pl.Int64)
    parts = []
    for k in (4, 3, 2, 1):  # values up to 10^15
        grp = (n // 10 ** (3 * k)) % 1000
        parts.append(pl.when(n >= 10 ** (3 * k)).then(
            pl.concat_str([pl.when(n >= 10 ** (3 * k + 3)).then(grp.cast(pl.String).str.zfill(3))
                           .otherwise(grp.cast(pl.String)), pl.lit(",")])).otherwise(pl.lit("")))
    last = pl.when(n >= 1000).then((n % 1000).cast(pl.String).str.zfill(3)).otherwise((n % 1000).cast(pl.String))
    return pl.concat_str(parts + [last, rest])


def datagov_text(df: pl.DataFrame, location: str) -> pl.DataFrame:
    """One period's rows as the 25 text columns of the combined CSV (header names = DATAGOV_HEADER)."""
    out = []
    fhwa = dict(zip(COLUMNS, FHWA_HEADER))
    fhwa["v_length"] = "v_length"
    for name in DATAGOV_HEADER:
        src = name.lower()
        if src in ("o_zone", "d_zone", "int_id", "section_id", "direction", "movement"):
            out.append(pl.lit(None, pl.String).alias(name))
        elif src == "location":
            out.append(pl.lit(location).alias(name))
        elif src in THOUSANDS_COLUMNS:
            out.append(_thousands(src).alias(name))
        elif src in DECIMALS:
            out.append(_shortest(src).alias(name))
        else:
            out.append(pl.col(src).cast(pl.String).alias(name))
    return df.select(out)


US101_DUPLICATE_SHARE = 517_071 / 2_400_000
"""Share of the real US-101 combined-CSV rows that are exact duplicates of another row (facts §0)."""


@dataclass(frozen=True)
class Disorder:
    """The real combined export's row order and duplicates, drawn from `seed` (see the module docstring)."""

    seed: int
    run_frames: float = 150.0
    """Mean length of a run of one vehicle's consecutive frames written together."""
    descending_share: float = 0.25
    """Share of the runs written with descending frames."""
    jitter_frames: int = 600
    """Runs are ordered by their first frame plus a uniform jitter of up to this many frames (interleaving)."""
    duplicate_share: dict | None = None
    """Location -> share of the written rows that are exact duplicates (default: US-101's real share)."""

    def shares(self) -> dict:
        return self.duplicate_share if self.duplicate_share is not None else {"us-101": US101_DUPLICATE_SHARE}

    def settings(self) -> dict:
        return asdict(self) | {"duplicate_share": self.shares()}

    def order(self, df: pl.DataFrame, location: str, part: int) -> np.ndarray:
        """Row indices of `df` (sorted by vehicle then frame) in the written order, duplicates included."""
        n = df.height
        if n == 0:
            return np.zeros(0, np.int64)
        rng = np.random.default_rng([self.seed, part, 11])
        vid = df["vehicle_id"].to_numpy()
        frame = df["frame_id"].to_numpy().astype(np.int64)
        cut = np.r_[True, vid[1:] != vid[:-1]] | (rng.random(n) < 1.0 / self.run_frames)
        run = np.cumsum(cut) - 1
        starts = np.flatnonzero(cut)
        n_runs = len(starts)
        lengths = np.diff(np.r_[starts, n])
        pos = np.arange(n) - starts[run]
        desc = rng.random(n_runs) < self.descending_share
        within = np.where(desc[run], lengths[run] - 1 - pos, pos)
        key = frame[starts] + rng.integers(-self.jitter_frames, self.jitter_frames + 1, n_runs)
        rows, keys, inner = [np.arange(n)], [key[run]], [within]
        dup = self.shares().get(location, 0.0)
        if dup > 0:
            # extra copies d per original row: d / (1 + d) of the written rows are duplicates
            pick = rng.random(n_runs) < dup / (1.0 - dup)
            extra = np.flatnonzero(pick[run])
            key2 = frame[starts] + rng.integers(-self.jitter_frames, self.jitter_frames + 1, n_runs)
            rows.append(extra)
            keys.append(key2[run[extra]])
            inner.append(within[extra])
        rows_a, keys_a, inner_a = np.concatenate(rows), np.concatenate(keys), np.concatenate(inner)
        runs_a = run[rows_a] + np.where(np.arange(len(rows_a)) >= n, n_runs, 0)  # a copy is a run of its own
        o = np.lexsort((inner_a, runs_a, keys_a))
        return rows_a[o]


def write_datagov_part(df: pl.DataFrame, location: str, path: Path, disorder: Disorder | None = None,
                       part: int = 0) -> Path:
    """One period's rows of the combined CSV, without BOM and header (see join_datagov_parts); in the order of
    `disorder` (part: the period's index, so that each period draws its own disorder) or as given."""
    if disorder is not None:
        df = df[disorder.order(df, location, part)]
    with open(path, "wb") as fh:
        for _, part in _chunks(df):
            if part.height:
                datagov_text(part, location).write_csv(fh, include_header=False, line_terminator="\r\n",
                                                       quote_style="necessary")
    return path


def join_datagov_parts(parts: list[Path], path: Path) -> Path:
    """The combined CSV from period parts: BOM, header, then the parts back to back (the parts are removed)."""
    with open(path, "wb") as fh:
        fh.write(b"\xef\xbb\xbf" + (",".join(DATAGOV_HEADER) + "\r\n").encode())
        for part in parts:
            with open(part, "rb") as src:
                shutil.copyfileobj(src, fh, 1 << 22)
            part.unlink()
    return path


def write_datagov_csv(parts: list[tuple[pl.DataFrame, str]], path: Path, disorder: Disorder | None = None) -> Path:
    """The combined CSV: BOM, header, then each (frame, location) part back to back, CRLF line ends; with the real
    export's disorder and duplicates if `disorder` is given."""
    tmp = []
    for i, (df, location) in enumerate(parts):
        tmp.append(write_datagov_part(df, location, path.with_name(f".{path.name}.part{i}"), disorder, i))
    return join_datagov_parts(tmp, path)
