"""The three raw NGSIM layouts: split each one's lines into fields and type the fields (which layout a file is
in: :func:`pipelines.rawfolder.detect_layout`).

- ``fhwa-txt``: FHWA ``trajectories-*.txt``, 18 numeric fields separated by runs of blanks, no header
  (SOURCES.md, after sisl/NGSIM.jl).
- ``fhwa-csv``: the ``.csv`` in the same FHWA zips, comma separated, a header of the 18 names.
- ``datagov-csv``: the data.transportation.gov combined export, 25 columns ending in ``Location``; it may carry a
  UTF-8 BOM, CRLF line ends and quoted numbers with thousands separators (``"1,156"``), and its header may come
  in any letter case.

Lines are numbered as physical lines of the file, 1-based, header included. Every data line becomes either one
typed row or at least one reject (file, line, column, value, reason); blank lines are neither.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import duckdb
import numpy as np
import polars as pl

from pipelines.rawfolder import IngestError, Layout, expected_layouts
from pipelines.stages.common import connect
from schemas.raw import DATAGOV_HEADER, FHWA_HEADER, FREEWAY_LOCATIONS, RANGES, SOURCE_COLUMNS


POLARS_TYPES: dict[str, pl.DataType] = {
    "TINYINT": pl.Int8,
    "SMALLINT": pl.Int16,
    "INTEGER": pl.Int32,
    "BIGINT": pl.Int64,
    "DOUBLE": pl.Float64,
    "VARCHAR": pl.String,
}
_INT_RANGES = {"TINYINT": (-(2**7), 2**7 - 1), "SMALLINT": (-(2**15), 2**15 - 1), "INTEGER": (-(2**31), 2**31 - 1),
               "BIGINT": (-(2**53), 2**53)}
# On freeway rows of the combined CSV these are empty (SOURCES.md), and FHWA files do not have them.
NULLABLE = frozenset({"o_zone", "d_zone", "int_id", "section_id", "direction", "movement"})
DATAGOV_LOCATIONS = (*FREEWAY_LOCATIONS, "lankershim", "peachtree")
"""The Location values of the combined CSV (lower case): the two freeways, whose rows are kept, and the two
arterials, whose rows are skipped and counted. Any other value is a reject: a garbled line must not pass as a
location to skip."""
REPLACEMENT_CHAR = "\ufffd"  # what the lossy UTF-8 reader puts in place of an invalid byte
LINE_PREVIEW = 300


def read_lines(data: bytes, name: str) -> pl.DataFrame:
    """Every physical line of ``data`` as (line_number Int32, line String): BOM dropped, CR of CRLF dropped,
    invalid UTF-8 bytes replaced by U+FFFD (they become rejects), blank lines as null."""
    try:
        return (
            pl.read_csv(
                data,
                has_header=False,
                separator="\x1f",  # the ASCII unit separator: never in NGSIM text, so one field per line
                quote_char=None,
                new_columns=["line"],
                schema={"line": pl.String},
                encoding="utf8-lossy",
            )
            .with_row_index("line_number", offset=1)
            .with_columns(pl.col("line_number").cast(pl.Int32))
        )
    except pl.exceptions.PolarsError as e:
        raise IngestError(f"{name}: cannot be split into lines ({e}); expected one of: {expected_layouts()}") from None


def _target_type(col: str) -> str:
    return "VARCHAR" if col == "location" else SOURCE_COLUMNS[col]


def read_clean(data: bytes, path: Path, layout: Layout) -> pl.DataFrame | None:
    """The fast path: all data lines typed at once by a CSV reader, with their line numbers, when every line is
    clean (right field count, every value of its type, no blank line, valid UTF-8); None otherwise, and the
    caller types the file line by line to find the rejects."""
    n_lines = data.count(b"\n") + (0 if data.endswith(b"\n") else 1)
    expected = n_lines - (1 if layout.has_header else 0)
    try:
        if layout.name == "fhwa-txt":
            df = _read_blank_separated(data, layout)
            if df is None:
                return None
        else:
            # DuckDB's reader handles the combined CSV's BOM, CRLF and quoted thousands separators. Integers are
            # read as DOUBLE because its INTEGER cast rounds "2.5" to 3; integrality is checked below.
            with connect() as con:
                df = con.sql(
                    "select * from read_csv($path, header = true, columns = $columns, delim = ',', quote = '\"', "
                    "thousands = ',', auto_detect = false, strict_mode = true, null_padding = false)",
                    params={
                        "path": str(path),
                        "columns": {c: "VARCHAR" if c == "location" else "DOUBLE" for c in layout.columns},
                    },
                ).pl()
    except (pl.exceptions.PolarsError, duckdb.Error):
        return None
    if df.height != expected:
        return None
    checks = [pl.col(c).is_not_null().all().alias(f"present:{c}") for c in layout.columns if c not in NULLABLE]
    for c in layout.columns:
        duck = _target_type(c)
        if duck == "DOUBLE":
            checks.append(pl.col(c).is_finite().all().alias(f"finite:{c}"))
        elif duck != "VARCHAR" and df.schema[c] == pl.Float64:
            lo, hi = _INT_RANGES[duck]
            checks.append(((pl.col(c) == pl.col(c).round()) & pl.col(c).is_between(lo, hi)).all().alias(f"int:{c}"))
    if layout.name == "datagov-csv":
        checks.append(pl.col("location").str.strip_chars().str.to_lowercase().is_in(DATAGOV_LOCATIONS).all()
                      .alias("location"))
    if not all(df.select(checks).row(0)):
        return None
    df = df.with_columns(pl.col(c).cast(POLARS_TYPES[_target_type(c)]) for c in layout.columns)
    if layout.name == "datagov-csv":
        df = df.with_columns(pl.col("location").str.strip_chars().str.to_lowercase())
    first = 2 if layout.has_header else 1
    return df.select(pl.int_range(first, first + df.height, dtype=pl.Int32).alias("line_number"), *layout.columns)


WHITESPACE_CHUNK_BYTES = 16 << 20
"""Bytes of whole lines typed by one CSV read (a task of the two threads)."""
NORMALISE_BYTES = 256 << 10
"""Bytes of whole lines normalised at a time: the dozen masks of a piece stay in the core's cache, a third less
cpu than masks of a whole chunk (0.78 instead of 1.19 cpu-s for a 319 MB file)."""
_IS_BLANK = np.zeros(256, dtype=bool)
_IS_BLANK[list(b" \t\r\v\f")] = True


def _single_spaced(chunk: np.ndarray) -> np.ndarray | None:
    """Whole lines of an FHWA .txt with every run of blanks between fields made one space and the blanks at
    line starts and ends dropped (CR of CRLF included); None when a line is blank."""
    newline = chunk == 10
    blank = chunk == 32
    if bool(((chunk < 32) & ~newline).any()):  # tabs, CR or other control bytes: the general table
        blank = _IS_BLANK[chunk]
        chunk = np.where(blank, np.uint8(32), chunk)  # the one blank kept between fields is a space
    keep = ~blank
    keep[:-1] |= blank[:-1] & ~(blank[1:] | newline[1:])  # the last blank before each field
    out = chunk[keep]
    leading = out == 32  # what is left of a line's leading blanks: one space right after the newline
    leading[1:] &= out[:-1] == 10
    out = out[~leading]
    newline = out == 10
    if out.size and (newline[0] or bool((newline[1:] & newline[:-1]).any())):
        return None
    return out


def _line_bounds(data: bytes, start: int, end: int, size: int) -> list[int]:
    """Offsets cutting ``data[start:end]`` (whole lines) into pieces of whole lines of about ``size`` bytes."""
    bounds = [start]
    while bounds[-1] < end:
        cut = data.find(b"\n", bounds[-1] + size, end)
        bounds.append(end if cut < 0 else cut + 1)
    return bounds


def _read_blank_separated(data: bytes, layout: Layout) -> pl.DataFrame | None:
    """The FHWA .txt typed by Polars' CSV reader once its blank runs are single spaces; None when some line is
    blank or does not parse as the 18 typed fields (the caller then types it line by line for the rejects).
    Chunks of whole lines are normalised on two threads (numpy releases the GIL)."""
    schema = {c: POLARS_TYPES[_target_type(c)] for c in layout.columns}
    bounds = _line_bounds(data, 0, len(data), WHITESPACE_CHUNK_BYTES)

    def typed(start: int, end: int) -> pl.DataFrame | None:
        pieces = _line_bounds(data, start, end, NORMALISE_BYTES)
        spaced = [_single_spaced(np.frombuffer(data, dtype=np.uint8, count=b - a, offset=a))
                  for a, b in zip(pieces[:-1], pieces[1:])]
        if not spaced or any(piece is None for piece in spaced):
            return None
        text = np.concatenate(spaced)
        if not text.size:
            return None
        return pl.read_csv(text.tobytes(), has_header=False, separator=" ", quote_char=None, schema=schema,
                           truncate_ragged_lines=False)

    with ThreadPoolExecutor(max_workers=2) as pool:
        parts = list(pool.map(typed, bounds[:-1], bounds[1:]))
    if not parts or any(p is None for p in parts):
        return None
    return pl.concat(parts)


def _fields(lines: pl.DataFrame, layout: Layout) -> pl.DataFrame:
    """Adds ``f``, the list of a line's fields as text (quotes and the thousands separators inside them gone)."""
    if layout.name == "fhwa-txt":
        return lines.with_columns(pl.col("line").str.extract_all(r"[^ \t\r\n\f\v]+").alias("f"))
    quoted = pl.col("line").str.contains('"', literal=True)
    plain = lines.filter(~quoted).with_columns(pl.col("line").str.split(",").alias("f"))
    q = lines.filter(quoted)
    if q.height:
        # Between the n-th and (n+1)-th quote for odd n we are inside a quoted field: drop its commas there.
        inside = pl.int_range(pl.len()) % 2 == 1
        q = q.with_columns(
            pl.col("line")
            .str.split('"')
            .list.eval(pl.when(inside).then(pl.element().str.replace_all(",", "", literal=True)).otherwise(pl.element()))
            .list.join("")
            .str.split(",")
            .alias("f")
        )
        plain = pl.concat([plain, q]).sort("line_number")
    return plain.with_columns(pl.col("f").list.eval(pl.element().str.strip_chars()))


def _int_value(t: pl.Expr) -> pl.Expr:
    as_float = t.cast(pl.Float64, strict=False)
    integral = as_float.is_finite() & (as_float == as_float.round()) & (as_float.abs() < 2.0**53)
    return pl.coalesce(t.cast(pl.Int64, strict=False), pl.when(integral).then(as_float.cast(pl.Int64)))


def _cell(col: str, tok: pl.Expr) -> tuple[pl.Expr, pl.Expr]:
    """(typed value, reason it cannot be typed or null) of one field."""
    duck = "VARCHAR" if col == "location" else SOURCE_COLUMNS[col]
    empty = tok == ""
    if duck == "VARCHAR":
        value = tok.str.to_lowercase()
        reason = (
            pl.when(empty).then(pl.lit("empty, expected a location name"))
            .when(~value.is_in(DATAGOV_LOCATIONS))
            .then(pl.lit(f"unknown location, expected one of {', '.join(DATAGOV_LOCATIONS)}"))
        )
    elif duck == "DOUBLE":
        value = tok.cast(pl.Float64, strict=False)
        reason = (
            pl.when(empty).then(pl.lit("empty, expected a number (DOUBLE)"))
            .when(value.is_null()).then(pl.lit("not a number, expected a number (DOUBLE)"))
            .when(~value.is_finite()).then(pl.lit("not a finite number, expected a number (DOUBLE)"))
        )
    else:
        lo, hi = _INT_RANGES[duck]
        as_int = _int_value(tok)
        value = pl.when(as_int.is_between(lo, hi)).then(as_int).cast(POLARS_TYPES[duck])
        reason = (
            pl.when(empty & pl.lit(col in NULLABLE)).then(pl.lit(None, pl.String))
            .when(empty).then(pl.lit(f"empty, expected an integer ({duck})"))
            .when(as_int.is_null()).then(pl.lit(f"not an integer, expected an integer ({duck})"))
            .when(~as_int.is_between(lo, hi)).then(pl.lit(f"out of range, expected an integer in {lo}..{hi} ({duck})"))
        )
    return value.alias(col), reason.alias(f"reason:{col}")


def parse_lines(
    lines: pl.DataFrame, layout: Layout, source_file: str, *, last_line_cut: int | None
) -> tuple[pl.DataFrame, pl.DataFrame]:
    """Types one slice of data lines (blank lines and the header already removed).

    Returns (rows, rejects): rows hold ``line_number`` and the layout's columns in contract names and DuckDB
    types (schemas.raw.SOURCE_COLUMNS, plus ``location`` for the combined CSV), one per line without reject;
    rejects follow schemas.raw.REJECT_COLUMNS. ``last_line_cut`` is the number of the last line of the file
    when the file does not end with a newline (a truncated write), else None.
    """
    n_expected = len(layout.columns)
    df = _fields(lines, layout).with_columns(
        pl.col("f").list.len().cast(pl.Int32).alias("n_fields"),
        pl.col("line").str.contains(REPLACEMENT_CHAR, literal=True).alias("bad_utf8"),
        *[pl.col("f").list.get(i, null_on_oob=True).alias(f"value:{c}") for i, c in enumerate(layout.columns)],
    )
    typed = []
    reasons = []
    for col in layout.columns:
        value, reason = _cell(col, pl.col(f"value:{col}"))
        typed.append(value)
        reasons.append(reason)
    line_ok = (pl.col("n_fields") == n_expected) & ~pl.col("bad_utf8")
    # lazy, so that the casts shared by a value and its reason are computed once
    df = df.lazy().with_columns(*typed, *[pl.when(line_ok).then(r) for r in reasons]).collect()
    reason_cols = [f"reason:{c}" for c in layout.columns]
    bad = ~line_ok | pl.any_horizontal(pl.col(reason_cols).is_not_null())
    rows = df.filter(~bad).select("line_number", *layout.columns)

    problems = df.filter(bad)
    line_preview = pl.col("line").str.slice(0, LINE_PREVIEW)
    rejects = [
        problems.filter(line_ok)
        .select("line_number", line_preview.alias("line"), *reason_cols, *[f"value:{c}" for c in layout.columns])
        .unpivot(on=reason_cols, index=["line_number", "line", *[f"value:{c}" for c in layout.columns]],
                 variable_name="column_name", value_name="reason")
        .filter(pl.col("reason").is_not_null())
        .with_columns(pl.col("column_name").str.strip_prefix("reason:"))
        .with_columns(
            pl.coalesce(
                *[pl.when(pl.col("column_name") == c).then(pl.col(f"value:{c}")) for c in layout.columns]
            ).alias("value"),
            pl.col("column_name").replace_strict(dict(zip(layout.columns, layout.spelled, strict=True))),
        )
        .select("line_number", "column_name", "value", "reason", "line"),
    ]
    enc = problems.filter(pl.col("bad_utf8")).with_columns(
        pl.col("f").list.eval(pl.element().str.contains(REPLACEMENT_CHAR, literal=True)).list.arg_max().alias("i")
    )
    rejects.append(
        enc.select(
            "line_number",
            pl.when(pl.col("i") < n_expected)
            .then(pl.col("i").replace_strict(dict(enumerate(layout.spelled)), default=None, return_dtype=pl.String))
            .otherwise(pl.format("(field {})", pl.col("i") + 1))
            .alias("column_name"),
            pl.col("f").list.get(pl.col("i")).alias("value"),
            pl.lit("bytes that are not valid UTF-8 (shown as U+FFFD), expected UTF-8 text").alias("reason"),
            line_preview.alias("line"),
        )
    )
    count = problems.filter(~pl.col("bad_utf8") & (pl.col("n_fields") != n_expected))
    cut_note = (
        pl.when(pl.col("line_number") == (last_line_cut or -1))
        .then(pl.lit(" (truncated line: the file ends without a newline)"))
        .otherwise(pl.lit(""))
    )
    rejects.append(
        count.select(
            "line_number",
            pl.when(pl.col("n_fields") < n_expected)
            .then(pl.col("n_fields").replace_strict(dict(enumerate(layout.spelled)), default=None, return_dtype=pl.String))
            .otherwise(pl.lit(f"(field {n_expected + 1})"))
            .alias("column_name"),
            pl.when(pl.col("n_fields") > n_expected).then(pl.col("f").list.get(n_expected, null_on_oob=True))
            .alias("value"),
            pl.format(
                "{} fields, expected {}{}",
                pl.col("n_fields"),
                pl.lit(f"{n_expected} ({layout.name})"),
                cut_note,
            ).alias("reason"),
            line_preview.alias("line"),
        )
    )
    rej = (
        pl.concat(rejects)
        .with_columns(pl.lit(source_file).alias("source_file"))
        .select("source_file", "line_number", "column_name", "value", "reason", "line")
        .sort("line_number", "column_name")
    )
    return rows, rej


_SPELLED = {c.lower(): c for c in (*DATAGOV_HEADER, *FHWA_HEADER)}


def _bound(value: float) -> str:
    return f"{value:,g}" if abs(value) < 1e6 else f"{value:.0f}"


def check_bounds(rows: pl.DataFrame, source_file: str, limit: int = 5) -> None:
    """IngestError naming file, line, column, value and the expected range for the first ``limit`` values of
    ``rows`` (contract columns with ``line_number``) outside :data:`schemas.raw.RANGES`; a missing value counts
    as outside."""
    present = [c for c in RANGES if c in rows.columns]
    outside = {c: ~pl.col(c).is_between(RANGES[c][0], RANGES[c][1]).fill_null(False) | pl.col(c).is_null()
               for c in present}
    flagged = rows.select("line_number", *present, *[e.alias(f"outside:{c}") for c, e in outside.items()]).filter(
        pl.any_horizontal(pl.col(f"outside:{c}") for c in present))
    if not flagged.height:
        return
    found = []
    for r in flagged.head(limit).iter_rows(named=True):
        for c in present:
            if r[f"outside:{c}"]:
                low, high, unit = RANGES[c]
                found.append(f"line {r['line_number']}, column {_SPELLED.get(c, c)}: {r[c]!r}, expected "
                             f"{_bound(low)} to {_bound(high)} ({unit})")
    more = f"; and more on {flagged.height - limit:,} other lines" if flagged.height > limit else ""
    raise IngestError(
        f"{source_file}: {flagged.height:,} of {rows.height:,} data lines hold values outside the realistic "
        f"range (schemas/raw.py RANGES): " + "; ".join(found[: 2 * limit]) + more
    )
