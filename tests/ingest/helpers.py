"""Small hand-built NGSIM files for the ingestion tests, written by plain Python (independent of the parser and of
the simulator's writers), and a pure-Python oracle of what a data line means."""

from __future__ import annotations

import csv
import io
from pathlib import Path

import duckdb
import polars as pl

from pipelines import etl
from pipelines.config import EtlConfig
from pipelines.rawfolder import list_raw_files
from pipelines.report import StageReport
from schemas.headers import NOMINAL_START_MS
from schemas.raw import DATAGOV_HEADER, DATASETS, FHWA_HEADER, SOURCE_COLUMNS

REPO = Path(__file__).resolve().parents[2]
DATA = REPO / "tests" / "data"
PEACHTREE = DATA / "peachtree-datagov-csv-slice.csv"
FHWA_COLS = [c.lower() for c in FHWA_HEADER]


def download_name(ds: int, ext: str = "txt") -> str:
    return DATASETS[ds][2].replace(".txt", f".{ext}")


def sample_rows(ds: int, vehicles: int = 3, frames: int = 4, first_frame: int = 10) -> list[dict]:
    """Plausible FHWA rows (18 columns, contract names) of one dataset: each vehicle drives one lane."""
    t0 = NOMINAL_START_MS[ds] + 30_000  # 30 s after the nominal start
    rows = []
    for v in range(1, vehicles + 1):
        for k in range(frames):
            f = first_frame + k
            rows.append(
                {
                    "vehicle_id": v, "frame_id": f, "total_frames": frames + 400, "global_time": t0 + 100 * (f - first_frame),
                    "local_x": 6.0 + 12.0 * (v % 5) + 0.125 * k, "local_y": 30.0 * v + 4.5 * k,
                    "global_x": 6451137.655 + v, "global_y": 1873337.481 - k, "v_length": 14.5 + v, "v_width": 6.2,
                    "v_class": 2 if v % 3 else 3, "v_vel": 40.25 + k, "v_acc": -1.5 + k, "lane_id": 1 + v % 5,
                    "preceding": 0 if v == 1 else v - 1, "following": v + 1 if v < vehicles else 0,
                    "space_headway": 0.0 if v == 1 else 1234.5, "time_headway": 9999.99 if v == 1 else 1.5,
                }
            )
    return rows


def _num(v) -> str:
    return f"{v:.3f}" if isinstance(v, float) else str(v)


def txt_line(row: dict) -> str:
    return "".join(f"{_num(row[c]):>14}" for c in FHWA_COLS)


def write_txt(path: Path, rows: list[dict]) -> Path:
    path.write_text("".join(txt_line(r) + "\n" for r in rows))
    return path


def write_fhwa_csv(path: Path, rows: list[dict]) -> Path:
    lines = [",".join(FHWA_HEADER)] + [",".join(_num(r[c]) for c in FHWA_COLS) for r in rows]
    path.write_text("\n".join(lines) + "\n")
    return path


def _thousands(v) -> str:
    text = f"{v:,.2f}" if isinstance(v, float) else f"{v:,}"
    return f'"{text}"' if "," in text else text


def datagov_line(row: dict, location: str) -> str:
    out = []
    for name in DATAGOV_HEADER:
        c = name.lower()
        if c == "location":
            out.append(location)
        elif c in ("o_zone", "d_zone", "int_id", "section_id", "direction", "movement"):
            out.append("")
        elif c in ("total_frames", "preceding", "following", "space_headway", "time_headway"):
            out.append(_thousands(row[c]))
        else:
            out.append(_num(row[c]))
    return ",".join(out)


def write_datagov(path: Path, parts: list[tuple[list[dict], str]], header_case=str, extra: list[str] = ()) -> Path:
    """The combined CSV with its quirks: BOM, CRLF, quoted thousands separators; ``extra`` lines appended raw."""
    lines = [",".join(header_case(h) for h in DATAGOV_HEADER)]
    for rows, loc in parts:
        lines += [datagov_line(r, loc) for r in rows]
    lines += list(extra)
    path.write_bytes(b"\xef\xbb\xbf" + "\r\n".join(lines).encode() + b"\r\n")
    return path


def oracle_csv_rows(path: Path) -> list[dict]:
    """What each data line of a combined CSV says, by the standard library (test oracle)."""
    text = path.read_bytes().decode("utf-8-sig")
    reader = csv.reader(io.StringIO(text, newline=""))
    header = [h.lower() for h in next(reader)]
    out = []
    for line_number, fields in enumerate(reader, start=2):
        row = {"line_number": line_number}
        for h, v in zip(header, fields, strict=True):
            v = v.replace(",", "")
            if h == "location":
                row[h] = v.lower()
            elif v == "":
                row[h] = None
            elif SOURCE_COLUMNS[h] == "DOUBLE":
                row[h] = float(v)
            else:
                row[h] = int(v)
        out.append(row)
    return out


def table(db: Path, sql: str) -> pl.DataFrame:
    with duckdb.connect(str(db), read_only=True) as con:
        return con.sql(sql).pl()


def ingest(raw: Path, db: Path, config: EtlConfig = EtlConfig()) -> list[StageReport]:
    """The ETL's own ingest step (:func:`pipelines.etl.ingest_step`, what ``ngsim etl`` runs) on the folder
    ``raw`` into the DuckDB file ``db``, under the key a run would give it; its per-file reports, in folder
    order, then one per file removed from the folder."""
    files = list_raw_files(Path(raw))
    key = etl.step_keys(etl.input_digests(files), config)[etl.INGEST]
    result = etl.ingest_step(files, Path(db), config, key)
    return [r for r in result.reports if r.stage.startswith("ingest:")]
