"""Raw ingestion, the first stage of ngsim-etl: every file of the raw folder into ``raw.trajectories``.

Tables written (schemas.raw holds their columns and Pandera models):

- ``raw.trajectories``: one row per freeway data line, all source columns typed (feet, ft/s, 0.1 s frames,
  Global_Time in ms), plus dataset_id 1..6 (reference order), location, period, source_file and line_number.
  Key (source_file, line_number). Exact duplicate rows are kept.
- ``raw.rejects``: one row per field (or per line, for a wrong field count or bad bytes) that could not be typed.
- ``raw.ingest_log``: one row per file in the raw folder: sha256, layout, rows read / rejected / skipped / loaded.

The tables mirror the folder: an unchanged file (same sha256 and parser version) is not parsed again, a changed
file replaces its own rows, and the rows of a file that left the folder are removed.

``parse_file`` is pure (one file -> its typed rows and rejects as Polars frames in memory, no database, no
file written), so files can be parsed in parallel; ``load_parsed`` is the single writer, inserting the frames
as they are. No work files are written and read again: at full scale (10 M rows) that saves the 2.0-2.1
cpu-s of writing Parquet and the scans. A file's columns that hold one value on every row (its name; for an
FHWA file its dataset, location and period, and the six all-NULL zone columns) are not carried as columns:
the insert adds them as SQL constants (the full-scale insert from memory, three alternating runs at load
8-13: 7.3-10.0 cpu-s with every column, 6.8-7.4 without them; same table content).
:func:`pipelines.etl.ingest_step` runs both (the ETL's only ingest sequence). The tables' DDL is
``sql/raw/<table>.sql``.
"""

from __future__ import annotations

import hashlib
import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

import duckdb
import polars as pl
from pandera.errors import SchemaError, SchemaErrors

from pipelines.config import EtlConfig
from pipelines.layouts import POLARS_TYPES, check_bounds, parse_lines, read_clean, read_lines
from pipelines.rawfolder import (
    IngestError, Layout, dataset_for_name, detect_layout, layout_head, list_raw_files, raw_layouts,
    require_readable_file,
)
from pipelines.report import StageReport
from pipelines.stages.common import connect, sql_text
from pipelines.versions import code_files, code_hash
from schemas.headers import MAX_START_DISTANCE_MS, NOMINAL_START, PDT, nearest_period
from schemas.raw import (
    DATASETS,
    FREEWAY_LOCATIONS,
    INGEST_LOG_COLUMNS,
    RAW_COLUMNS,
    REJECT_COLUMNS,
    SOURCE_COLUMNS,
    IngestLog,
    RawReject,
    RawTrajectory,
)

__all__ = [
    "IngestError",
    "IngestPlan",
    "ParsedFile",
    "file_sha256",
    "forget_raw_digests",
    "prefetch_raw_digests",
    "raw_file_sha256",
    "list_raw_files",
    "load_parsed",
    "parse_file",
    "parse_files",
    "plan_ingest",
]

INGEST_VERSION = code_hash(code_files(__name__))[:16]
"""The parser's version, derived from its code (this module's import closure, pipelines.versions): a file
logged by other parser code is parsed again."""

CHUNK_LINES = 1_000_000  # lines typed at a time: bounds the memory of the text fields of a big combined CSV

PERIOD_GAP_MS = 60_000
"""Global_Time - 100*Frame_ID is constant within a period (SOURCES.md); offsets further apart than this
belong to different periods."""


@dataclass(frozen=True)
class ParsedFile:
    """One raw file, parsed: its typed rows and rejects, and its counts."""

    source_file: str
    """File name as found in the raw folder."""
    sha256: str
    size_bytes: int
    layout: str
    rows_read: int
    rows_rejected: int
    rows_skipped: int
    rows_loaded: int
    skipped_locations: tuple[tuple[str, int], ...]
    """(location, rows) of the combined CSV's non-freeway rows, skipped."""
    dataset_ids: tuple[int, ...]
    varying: pl.DataFrame = field(repr=False, compare=False)
    """The rows to load, checked against ParsedTrajectory: the columns of schemas.raw.RAW_COLUMNS that are
    not in ``constants``, in that order and those types."""
    constants: tuple[tuple[str, object], ...]
    """(column, value) of the raw.trajectories columns that hold one value on every row of the file (None:
    all NULL), in RAW_COLUMNS order."""
    rejects: pl.DataFrame = field(repr=False, compare=False)
    """The rejects, schemas.raw.REJECT_COLUMNS, checked against RawReject."""
    duration_s: float
    parsed_at: datetime
    """UTC, naive."""

    def table_rows(self) -> pl.LazyFrame:
        """The file's raw.trajectories rows, every column in RAW_COLUMNS order: ``varying`` with the constants."""
        return self.varying.lazy().with_columns(
            pl.lit(v, POLARS_TYPES[RAW_COLUMNS[c]]).alias(c) for c, v in self.constants
        ).select(list(RAW_COLUMNS))


@dataclass
class IngestPlan:
    """What an ingest of a folder will do: the files present, those to parse, and reports for unchanged ones."""

    files: list[Path]
    to_parse: list[Path]
    unchanged: list[StageReport] = field(default_factory=list)

    @property
    def names(self) -> list[str]:
        return [p.name for p in self.files]


# -- files ---------------------------------------------------------------------------------------------------
_DIGESTS: dict[tuple, str] = {}
"""sha256 of the raw files hashed during this run, by :func:`_stat_key`: a run lists the folder (its step keys),
plans the ingest and parses each file, and hashes each file once for all three. Emptied at the start of every
run (:func:`forget_raw_digests`), so no digest outlives the run that computed it."""


def _stat_key(path: Path) -> tuple:
    """What identifies one version of a file's content: its inode, size, mtime and ctime (ns). Any write
    changes the ctime, which no user command sets back."""
    st = os.stat(path)
    return (str(Path(path).resolve()), st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns)


def file_sha256(path: Path) -> str:
    """The file's sha256, read and hashed on every call (checksums, downloads)."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(1 << 22):
            h.update(chunk)
    return h.hexdigest()


def raw_file_sha256(path: Path) -> str:
    """A raw file's sha256 within one ETL run: hashed once for each version of its content (:data:`_DIGESTS`)."""
    key = _stat_key(path)
    if key in _DIGESTS:
        return _DIGESTS[key]
    digest = file_sha256(path)
    if _stat_key(path) == key:  # unchanged while it was read
        _DIGESTS[key] = digest
    return digest


def prefetch_raw_digests(files: list[Path]) -> None:
    """Hashes the raw files into the run's memo one per core at a time, on threads (hashlib releases the GIL
    while it hashes): the 1.5 GB of a full-scale folder in half the time of one file after the other. A file
    that cannot be read is left out here; :func:`raw_file_sha256` then raises its error, naming it."""
    def digest(path: Path) -> None:
        try:
            raw_file_sha256(path)
        except OSError:
            pass

    with ThreadPoolExecutor(max_workers=max(1, min(len(files), len(os.sched_getaffinity(0))))) as pool:
        list(pool.map(digest, files))


def forget_raw_digests() -> None:
    """Starts a run with no remembered digests (pipelines.etl.run_sequence)."""
    _DIGESTS.clear()


def _dataset_owners(owners: dict[int, list[str]]) -> None:
    clashes = {ds: files for ds, files in owners.items() if len(files) > 1}
    if clashes:
        ds, files = sorted(clashes.items())[0]
        loc, period, _ = DATASETS[ds]
        raise IngestError(
            f"{' and '.join(sorted(files))} both hold dataset {ds} ({loc} {period}); "
            "expected each of the six periods in exactly one file: remove one of them from the raw folder"
        )


# -- parse (pure) --------------------------------------------------------------------------------------------
def _assign_periods(rows: pl.DataFrame, name: str) -> pl.DataFrame:
    """Adds dataset_id to freeway rows of the combined CSV: periods are runs of Global_Time - 100*Frame_ID,
    each mapped to the dataset of its location whose nominal start is nearest to its first Global_Time."""
    offset = (pl.col("global_time") - 100 * pl.col("frame_id").cast(pl.Int64)).alias("offset")
    groups = (
        rows.group_by("location", offset)
        .agg(pl.col("global_time").min().alias("first"), pl.len().alias("n"))
        .sort("location", "offset")
        .with_columns(
            (pl.col("offset").diff().over("location").fill_null(0) > PERIOD_GAP_MS)
            .cum_sum()
            .over("location")
            .alias("period_no")
        )
    )
    periods = groups.group_by("location", "period_no").agg(pl.col("first").min(), pl.col("n").sum()).sort(
        "location", "first"
    )
    chosen: dict[tuple[str, int], int] = {}
    owners: dict[int, list[str]] = {}
    for loc, period_no, first, n in periods.iter_rows():  # a handful of periods, not rows
        candidates = [ds for ds, (l, _, _) in DATASETS.items() if l == loc]
        ds = nearest_period(first, candidates)
        first_at = datetime.fromtimestamp(first / 1000, PDT).strftime("%Y-%m-%d %H:%M:%S PDT")
        if ds is None:
            starts = ", ".join(NOMINAL_START[d].strftime("%Y-%m-%d %H:%M PDT") for d in candidates)
            raise IngestError(
                f"{name}: a {loc} period ({n:,} rows) starts at Global_Time {first} ({first_at}), more than "
                f"{MAX_START_DISTANCE_MS // 60_000} min from every nominal start of {loc} ({starts}); "
                "expected Global_Time in ms since 1970 of one of the NGSIM periods"
            )
        owners.setdefault(ds, []).append(f"the period starting {first_at}")
        chosen[(loc, period_no)] = ds
    clashes = {ds: p for ds, p in owners.items() if len(p) > 1}
    if clashes:
        ds, p = sorted(clashes.items())[0]
        raise IngestError(
            f"{name}: {' and '.join(p)} both map to dataset {ds} ({' '.join(DATASETS[ds][:2])}); expected one "
            "period per dataset (Global_Time - 100*Frame_ID constant within a period)"
        )
    mapping = pl.DataFrame(
        {
            "location": [k[0] for k in chosen],
            "period_no": [k[1] for k in chosen],
            "dataset_id": list(chosen.values()),
        },
        schema={"location": pl.String, "period_no": groups.schema["period_no"], "dataset_id": pl.Int8},
    )
    offsets = groups.join(mapping, on=["location", "period_no"]).select("location", "offset", "dataset_id")
    return (
        rows.with_columns(offset)
        .join(offsets, on=["location", "offset"], how="left", maintain_order="left")
        .drop("offset")
    )


def _to_contract(rows: pl.DataFrame, name: str) -> pl.DataFrame:
    """rows (dataset_id + source columns) -> raw.trajectories columns, in order and types."""
    lookup = pl.DataFrame(
        {
            "dataset_id": list(DATASETS),
            "location": [v[0] for v in DATASETS.values()],
            "period": [v[1] for v in DATASETS.values()],
        },
        schema={"dataset_id": pl.Int8, "location": pl.String, "period": pl.String},
    )
    rows = rows.drop("location", strict=False).join(lookup, on="dataset_id", how="left", maintain_order="left")
    return rows.select(
        [
            (pl.col(c) if c in rows.columns else pl.lit(None)).cast(POLARS_TYPES[t]).alias(c)
            if c != "source_file"
            else pl.lit(name, pl.String).alias(c)
            for c, t in RAW_COLUMNS.items()
        ]
    )


def _split_constants(rows: pl.DataFrame, name: str, parsed_columns: list[str],
                     fhwa_dataset: int | None) -> tuple[pl.DataFrame, tuple[tuple[str, object], ...]]:
    """``rows`` (a file's raw.trajectories rows, :func:`_to_contract`) -> (the columns that vary, (column,
    value) of those one value on every row by construction: the file name, the source columns its layout does
    not have (NULL), and an FHWA file's dataset, location and period). Each is checked to hold that value."""
    values: dict[str, object] = {"source_file": name}
    if fhwa_dataset is not None:
        location, period, _ = DATASETS[fhwa_dataset]
        values.update(dataset_id=fhwa_dataset, location=location, period=period)
    values.update({c: None for c in SOURCE_COLUMNS if c not in parsed_columns})
    constants = tuple((c, values[c]) for c in RAW_COLUMNS if c in values)
    if rows.height:
        held = rows.select(
            (pl.col(c).is_null() if v is None else pl.col(c).eq_missing(v)).all().alias(c) for c, v in constants
        ).row(0, named=True)
        wrong = [c for c, ok in held.items() if not ok]
        if wrong:
            raise IngestError(f"{name}: the parsed rows' column {wrong[0]} holds other values than "
                              f"{values[wrong[0]]!r}; expected that one value on every row")
    return rows.drop([c for c, _ in constants]), constants


def _reject_summary(rejects: pl.DataFrame, limit: int = 5) -> str:
    lines = [
        f"line {r['line_number']}, column {r['column_name']}: {r['value']!r}: {r['reason']}"
        if r["value"] is not None
        else f"line {r['line_number']}, column {r['column_name']}: {r['reason']}"
        for r in rejects.head(limit).iter_rows(named=True)
    ]
    more = f"; and {rejects.height - limit:,} more" if rejects.height > limit else ""
    return "; ".join(lines) + more


def _schema_failure(name: str, table: str, e: SchemaError | SchemaErrors) -> IngestError:
    cases = getattr(e, "failure_cases", None)
    head = ""
    if isinstance(cases, pl.DataFrame) and cases.height:
        head = "; first failures: " + ", ".join(
            f"{r.get('column')} {r.get('check')} {r.get('failure_case')!r}" for r in cases.head(5).to_dicts()
        )
    msg = str(e).splitlines()[0][:400] if not head else ""
    return IngestError(f"{name}: rows fail the {table} schema (schemas/raw.py){head}{msg}")


def _parse_by_line(data: bytes, name: str, layout: Layout) -> tuple[pl.DataFrame, pl.DataFrame, int]:
    """The slow path, for files with some unclean line: (rows, rejects, data lines read)."""
    lines = read_lines(data, name)
    last_line_cut = None if data.endswith(b"\n") else lines.height
    lines = lines.filter(pl.col("line").is_not_null() & (pl.col("line").str.strip_chars() != ""))
    if layout.has_header:
        lines = lines.slice(1)
    if lines.height == 0:
        raise IngestError(f"{name}: the file has a header but no data rows; expected NGSIM trajectory rows")
    parts, reject_parts = [], []
    for start in range(0, lines.height, CHUNK_LINES):
        rows, rej = parse_lines(lines.slice(start, CHUNK_LINES), layout, name, last_line_cut=last_line_cut)
        parts.append(rows)
        reject_parts.append(rej)
    return pl.concat(parts), pl.concat(reject_parts), lines.height


def parse_file(path: Path, config: EtlConfig = EtlConfig()) -> ParsedFile:
    """Detects the layout of one raw file and types its rows and rejects, checked against the raw schemas.
    Touches no database and writes no file. IngestError when the file cannot be ingested, or when it has more
    rejects than allowed (none for FHWA layouts, ``config.max_reject_fraction`` of its lines for the combined
    CSV)."""
    t0 = time.perf_counter()
    path = Path(path)
    name = path.name
    require_readable_file(path)
    try:
        before = _stat_key(path)
        data = path.read_bytes()
        unchanged = _stat_key(path) == before
    except OSError as exc:
        raise IngestError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    # the sha256 of these very bytes: the one this process computed for the same file version, else hashed now
    sha = (_DIGESTS.get(before) if unchanged else None) or hashlib.sha256(data).hexdigest()
    if not data or data.isspace():  # isspace stops at the first byte that is not blank
        raise IngestError(f"{name}: the file is empty ({len(data)} bytes); expected NGSIM trajectory rows")
    layout: Layout = detect_layout(name, layout_head(data))
    fhwa_dataset = None if layout.name == "datagov-csv" else dataset_for_name(name)
    size = len(data)
    rows = read_clean(data, path, layout)
    if rows is not None:
        rows_read = rows.height
        rejects = pl.DataFrame(schema={c: POLARS_TYPES[t] for c, t in REJECT_COLUMNS.items()})
    else:
        rows, rejects, rows_read = _parse_by_line(data, name, layout)
    del data
    if rows_read == 0:
        raise IngestError(f"{name}: the file has a header but no data rows; expected NGSIM trajectory rows")
    rows_rejected = rejects["line_number"].n_unique()

    if layout.name == "datagov-csv":
        allowed = config.max_reject_fraction
        if rows_rejected > allowed * rows_read:
            raise IngestError(
                f"{name}: {rows_rejected:,} of {rows_read:,} data lines cannot be parsed "
                f"({rows_rejected / rows_read:.3%}, allowed {allowed:.3%}: `ngsim etl --max-reject-fraction`): "
                + _reject_summary(rejects)
            )
    elif rows_rejected:
        raise IngestError(
            f"{name}: {rows_rejected:,} of {rows_read:,} lines cannot be parsed as {layout.name} "
            "(an FHWA file tolerates none): " + _reject_summary(rejects)
        )

    skipped: tuple[tuple[str, int], ...] = ()
    parsed_columns = rows.columns
    if layout.name == "datagov-csv":
        freeway = pl.col("location").is_in(FREEWAY_LOCATIONS)
        skipped = tuple(
            rows.filter(~freeway).group_by("location").len().sort("location").iter_rows()
        )
        rows = _assign_periods(rows.filter(freeway), name)
    else:
        rows = rows.with_columns(pl.lit(fhwa_dataset, pl.Int8).alias("dataset_id"))
    rows = _to_contract(rows, name)
    # Data checks here, on the frame in memory and in parallel per file; load_parsed re-checks the schema.
    check_bounds(rows, name)  # file, line and column of a value outside schemas.raw.RANGES
    _validate(ParsedTrajectory, rows, name, "raw.trajectories")
    _require_unique_lines(rows, name)  # with the line above: all of RawTrajectory
    _validate(RawReject, rejects, name, "raw.rejects")
    rows_skipped = sum(n for _, n in skipped)
    dataset_ids = tuple(sorted(rows["dataset_id"].unique().to_list()))
    varying, constants = _split_constants(rows, name, parsed_columns, fhwa_dataset)
    return ParsedFile(
        source_file=name,
        sha256=sha,
        size_bytes=size,
        layout=layout.name,
        rows_read=rows_read,
        rows_rejected=rows_rejected,
        rows_skipped=rows_skipped,
        rows_loaded=rows.height,
        skipped_locations=skipped,
        dataset_ids=dataset_ids,
        varying=varying,
        constants=constants,
        rejects=rejects,
        duration_s=time.perf_counter() - t0,
        parsed_at=datetime.now(UTC).replace(tzinfo=None),
    )



def parse_files(files: list[Path], config: EtlConfig = EtlConfig(), workers: int | None = None) -> list[ParsedFile]:
    """:func:`parse_file` of every file, in order, ``workers`` at a time (default: one more than the cores, as
    a parse holds the GIL for parts of its time: six full-scale files in 11.3-11.5 s instead of 11.6-13.1 s on
    2 cores with nice-19 jobs beside it, 0.2 GB more memory). Threads, not processes: Polars, numpy, hashlib and file reads release the
    GIL, and threads need no spawn (Polars' pool does not survive a fork) nor a __main__ guard in the caller."""
    workers = min(len(files), len(os.sched_getaffinity(0)) + 1) if workers is None else workers
    if workers <= 1:
        return [parse_file(p, config) for p in files]
    with ThreadPoolExecutor(max_workers=workers) as pool:
        return list(pool.map(lambda p: parse_file(p, config), files))


# -- load (the single writer) --------------------------------------------------------------------------------
_TABLES = {"raw.trajectories": RAW_COLUMNS, "raw.rejects": REJECT_COLUMNS, "raw.ingest_log": INGEST_LOG_COLUMNS}
"""The raw tables and their column contract (schemas.raw); the DDL of each is ``sql/raw/<table>.sql``."""
RAW_SQL = ("raw/trajectories", "raw/rejects", "raw/ingest_log")
"""The SQL files of the raw tables, in the order of _TABLES (they version the ingest step, pipelines.etl.step_code)."""


def _table_columns(con: duckdb.DuckDBPyConnection, table: str) -> dict[str, str] | None:
    schema, name = table.split(".")
    got = con.execute(sql_text("queries/table_columns"), {"schema": schema, "table": name}).fetchall()
    return dict(got) if got else None


def _ensure_tables(con: duckdb.DuckDBPyConnection) -> None:
    """Creates the raw tables; tables of an older column contract are dropped (their files are parsed again,
    since their log goes with them)."""
    current = {t: _table_columns(con, t) for t in _TABLES}
    if any(current[t] is not None and current[t] != cols for t, cols in _TABLES.items()):
        for t in _TABLES:
            con.execute(f"drop table if exists {t}")
        current = dict.fromkeys(_TABLES)
    for t, sql in zip(_TABLES, RAW_SQL):
        if current[t] is None:
            con.execute(sql_text(sql))


def _read_log(db_path: Path) -> dict[str, dict]:
    """source_file -> its raw.ingest_log row, from the warehouse file ``db_path`` (empty when there is none or
    its raw tables follow an older contract)."""
    if not Path(db_path).exists():
        return {}
    with connect(db_path) as con:
        if any(_table_columns(con, t) != cols for t, cols in _TABLES.items()):
            return {}
        log = con.sql(sql_text("queries/ingest_log")).pl()
    return {r["source_file"]: r for r in log.iter_rows(named=True)}


class ParsedTrajectory(RawTrajectory):
    """RawTrajectory without its key's uniqueness check, for the rows of ONE parsed file: there the key
    (source_file, line_number) is unique exactly when the file name is one value and the line numbers are
    distinct, which :func:`_require_unique_lines` checks at a tenth of the cost of Pandera's hash of the
    (string, integer) pairs (0.03 instead of 0.4-1.2 cpu-s per 2 M rows)."""

    class Config:
        unique = None


def _require_unique_lines(rows: pl.DataFrame, name: str) -> None:
    """IngestError unless ``rows`` (one parsed file) hold one source_file and distinct line numbers."""
    if rows.height and (rows["source_file"].n_unique() != 1 or rows["source_file"][0] != name):
        found = rows["source_file"].unique().sort().head(3).to_list()
        raise IngestError(f"{name}: the parsed rows carry the file names {found}; expected only {name!r}")
    if rows["line_number"].n_unique() != rows.height:
        repeated = rows.filter(pl.col("line_number").is_duplicated())["line_number"].unique().sort().head(5)
        raise IngestError(f"{name}: rows fail the raw.trajectories schema (schemas/raw.py): line numbers "
                          f"{repeated.to_list()} occur more than once; expected one row per line")


def _validate(model, df: pl.DataFrame | pl.LazyFrame, name: str, table: str) -> None:
    try:
        model.validate(df, lazy=True)
    except (SchemaError, SchemaErrors) as e:
        raise _schema_failure(name, table, e) from None


def _report(p: ParsedFile, replaced: int) -> StageReport:
    dropped = {}
    if p.rows_rejected:
        dropped["unparsable (raw.rejects)"] = p.rows_rejected
    for loc, n in p.skipped_locations:
        dropped[f"location {loc} (not US-101/I-80)"] = n
    notes = {"rows of the previous version replaced": replaced} if replaced else {}
    return StageReport(
        stage=f"ingest:{p.source_file}",
        table="raw.trajectories",
        rows_in=p.rows_read,
        rows_out=p.rows_loaded,
        dropped=dropped,
        notes=notes,
        duration_s=p.duration_s,
    )


def load_parsed(db_path: Path, parsed: list[ParsedFile], raw_dir_files: list[str]) -> list[StageReport]:
    """Writes parsed files into the DuckDB file ``db_path``: each replaces its own rows in raw.trajectories,
    raw.rejects and raw.ingest_log; rows of files not in ``raw_dir_files`` (the names now in the raw folder)
    are removed. Validates with the Pandera models first. One StageReport per parsed file, then one per
    removed file. Checks the frames against the Pandera models (columns and types; parse_file checked the
    values), the datasets' owners and the row counts. All in one transaction: on an error nothing
    changes."""
    t0 = time.perf_counter()
    names = [p.source_file for p in parsed]
    if len(set(names)) != len(names):
        raise IngestError(f"load_parsed got the same file twice: {sorted(n for n in names if names.count(n) > 1)}")
    missing = [n for n in names if n not in raw_dir_files]
    if missing:
        raise IngestError(f"{missing[0]} was parsed but is not in the raw folder listing {raw_dir_files}")
    for p in parsed:
        # parse_file checked the data; a LazyFrame is checked for columns and types only (pandera's default)
        _validate(RawTrajectory, p.table_rows(), p.source_file, "raw.trajectories")
        _validate(RawReject, p.rejects.lazy(), p.source_file, "raw.rejects")

    reports: list[StageReport] = []
    with connect(db_path) as con:
        # raw rows are keyed by (source_file, line_number); letting DuckDB insert them in any order lets it
        # load the files with all its threads
        con.execute("set preserve_insertion_order = false")
        _ensure_tables(con)
        kept = con.execute(sql_text("queries/ingest_kept_datasets")).fetchall()
        owners: dict[int, list[str]] = {}
        for f, ids in kept:
            if f in raw_dir_files and f not in names:
                for ds in filter(None, ids.split(",")):
                    owners.setdefault(int(ds), []).append(f)
        for p in parsed:
            for ds in p.dataset_ids:
                owners.setdefault(ds, []).append(p.source_file)
        _dataset_owners(owners)

        con.execute("begin transaction")
        try:
            for p in parsed:
                replaced = con.execute(sql_text("queries/ingest_file_rows"), {"file": p.source_file}).fetchall()[0][0]
                for t in _TABLES:
                    con.execute(f"delete from {t} where source_file = ?", [p.source_file])
                constant_sql = "".join(f", ?::{RAW_COLUMNS[c]} as {c}" for c, _ in p.constants)
                for table, frame, extra, values in (
                    ("raw.trajectories", p.varying, constant_sql, [v for _, v in p.constants]),
                    ("raw.rejects", p.rejects, "", []),
                ):
                    con.register("parsed_rows", frame)  # read in place through Arrow, not copied
                    try:
                        con.execute(f"insert into {table} by name select *{extra} from parsed_rows", values)
                    finally:
                        con.unregister("parsed_rows")
                con.execute(
                    f"insert into raw.ingest_log values ({', '.join('?' * len(INGEST_LOG_COLUMNS))})",
                    [
                        p.source_file, p.sha256, p.size_bytes, p.layout, INGEST_VERSION, p.rows_read,
                        p.rows_rejected, p.rows_skipped, p.rows_loaded,
                        ",".join(f"{loc}:{n}" for loc, n in p.skipped_locations),
                        ",".join(map(str, p.dataset_ids)), p.duration_s, p.parsed_at,
                    ],
                )
                reports.append(_report(p, replaced))
            present = [r[0] for r in con.execute(sql_text("queries/ingest_present_files")).fetchall()]
            for gone in (f for f in present if f not in raw_dir_files):
                n = con.execute(sql_text("queries/ingest_file_rows"), {"file": gone}).fetchall()[0][0]
                for t in _TABLES:
                    con.execute(f"delete from {t} where source_file = ?", [gone])
                reports.append(
                    StageReport(
                        stage=f"ingest:{gone}", table="raw.trajectories", rows_in=0, rows_out=0,
                        dropped={"file no longer in the raw folder": n},
                    )
                )
            log = con.sql(sql_text("queries/ingest_log")).pl()
            _validate(IngestLog, log, "raw.ingest_log", "raw.ingest_log")
            counts = dict(con.execute(sql_text("queries/ingest_rows_per_file")).fetchall())
            for f, loaded in log.select("source_file", "rows_loaded").iter_rows():
                if counts.get(f, 0) != loaded:
                    raise IngestError(f"{f}: raw.trajectories holds {counts.get(f, 0):,} rows, its log says {loaded:,}")
            con.execute("commit")
        except BaseException:
            con.execute("rollback")
            raise
        finally:
            con.execute("reset preserve_insertion_order")  # the setting belongs to the database instance
    if reports and not parsed:
        reports[-1].duration_s = time.perf_counter() - t0
    return reports


# -- folder --------------------------------------------------------------------------------------------------
def _rejects_allowed(entry: dict, config: EtlConfig) -> bool:
    """Whether a logged file's rejects are within what ``config`` allows (parse_file's test, on its counts)."""
    if entry["layout"] != "datagov-csv":
        return entry["rows_rejected"] == 0
    return entry["rows_rejected"] <= config.max_reject_fraction * entry["rows_read"]


def plan_ingest(files: list[Path], db_path: Path, config: EtlConfig = EtlConfig()) -> IngestPlan:
    """Sorts the raw folder's ``files`` (its listing, :func:`pipelines.rawfolder.list_raw_files`) into
    to-parse and unchanged: same sha256 and parser version as in raw.ingest_log of ``db_path``, and, for the
    combined CSV, no more rejects than ``config.max_reject_fraction`` allows now (a file loaded under a looser
    fraction is parsed again, and refused as it would be on its first ingest). Catches, before any parsing, a
    layout that is unknown and FHWA file names that are not the six or that name one period twice."""
    owners: dict[int, list[str]] = {}
    for p, layout in raw_layouts(files).items():
        if layout.name != "datagov-csv":
            owners.setdefault(dataset_for_name(p.name), []).append(p.name)
    _dataset_owners(owners)

    log = _read_log(db_path)
    plan = IngestPlan(files=files, to_parse=[])
    for p in files:
        entry = log.get(p.name)
        if (entry and entry["ingest_version"] == INGEST_VERSION and entry["sha256"] == raw_file_sha256(p)
                and _rejects_allowed(entry, config)):
            dropped = {"unparsable (raw.rejects)": entry["rows_rejected"]} if entry["rows_rejected"] else {}
            for item in filter(None, entry["skipped_locations"].split(",")):
                loc, n = item.rsplit(":", 1)
                dropped[f"location {loc} (not US-101/I-80)"] = int(n)
            plan.unchanged.append(
                StageReport(
                    stage=f"ingest:{p.name}", table="raw.trajectories", rows_in=entry["rows_read"],
                    rows_out=entry["rows_loaded"], dropped=dropped,
                    notes={"unchanged since the last ingest (not parsed again)": entry["rows_loaded"]},
                )
            )
        else:
            plan.to_parse.append(p)
    return plan
