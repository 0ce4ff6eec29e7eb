"""Property-based fuzzing of the raw parsers (Hypothesis): valid files in the three layouts, truncated, with
bytes flipped, columns dropped or duplicated (in every line or in one). Each case either parses to the clean
file's rows or is refused with an IngestError naming the file and where (a line, or the whole file: empty, no
data rows), and never raises anything else.

What "the clean file's rows" means per mutation:
- flips, drops and duplications: exactly the clean rows. Flipped bytes are drawn from bytes that can never
  turn one valid number into another (no digits, signs, '.', 'e', blanks; see FLIP_BYTES);
- truncation: the rows of the lines that survive whole. A file cut inside the last field of a line, so that
  it still ends in a complete-looking number without its newline, cannot be told from a file that simply
  lacks a final newline (both are common): that one row may then differ from the clean one in its last
  column, and only there. This is a known limit, stated, not hidden.

Examples per layout: 25 (a few seconds); set NGSIM_FUZZ_EXAMPLES for a longer run.
"""

from __future__ import annotations

import os
import re
import tempfile
from pathlib import Path

import polars as pl
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pipelines.config import EtlConfig
from pipelines.ingest import IngestError, parse_file
from tests.ingest.helpers import download_name, sample_rows, write_datagov, write_fhwa_csv, write_txt

EXAMPLES = int(os.environ.get("NGSIM_FUZZ_EXAMPLES", "25"))
FLIP_BYTES = b"xqzXQZ#;@!%&?|~\x00\x01\x7f\xff\xc3\n,\""
"""Bytes a flip may write: none of them can make a valid number out of a valid number."""
WHOLE_FILE = ("the file is empty", "no data rows")


def _clean_file(folder: Path, layout: str) -> Path:
    if layout == "fhwa-txt":
        return write_txt(folder / download_name(1), sample_rows(1, vehicles=3, frames=5))
    if layout == "fhwa-csv":
        return write_fhwa_csv(folder / download_name(5, "csv"), sample_rows(5, vehicles=3, frames=5))
    return write_datagov(folder / "combined.csv", [(sample_rows(2, vehicles=2, frames=4), "us-101"),
                                                    (sample_rows(6, vehicles=2, frames=3), "i-80")])


def _rows(path: Path) -> pl.DataFrame:
    return parse_file(path, EtlConfig()).table_rows().collect().sort("line_number")


def _split_fields(line: bytes, layout: str) -> list[bytes]:
    return re.split(rb"(\s+)", line) if layout == "fhwa-txt" else line.split(b",")


def _join_fields(parts: list[bytes], layout: str) -> bytes:
    return b"".join(parts) if layout == "fhwa-txt" else b",".join(parts)


def _edit_fields(data: bytes, layout: str, op: str, field: int, line: int | None) -> bytes:
    """Drops or duplicates field ``field`` (modulo the count) of line ``line`` (modulo, 0-based), or of every
    line when ``line`` is None (the header included)."""
    lines = data.split(b"\n")
    targets = range(len(lines)) if line is None else [line % max(1, len(lines) - 1)]
    for i in targets:
        parts = _split_fields(lines[i].rstrip(b"\r"), layout)
        cr = b"\r" if lines[i].endswith(b"\r") else b""
        if layout == "fhwa-txt":
            idx = [k for k, p in enumerate(parts) if p and not p.isspace()]
            if not idx:
                continue
            k = idx[field % len(idx)]
            if op == "drop":
                parts[k] = b""
            else:
                parts[k] = parts[k] + b" " + parts[k]
        else:
            k = field % len(parts)
            parts = parts[:k] + parts[k + 1:] if op == "drop" else parts[:k + 1] + parts[k:]
        lines[i] = _join_fields(parts, layout) + cr
    return b"\n".join(lines)


mutations = st.one_of(
    # no subnormals: trajmodel's training flushes denormals process-wide (torch.set_flush_denormal), and then
    # Hypothesis cannot draw them (FloatingPointError) when this runs after a training test in one session
    st.tuples(st.just("truncate"), st.floats(0.0, 1.0, allow_subnormal=False)),
    st.tuples(st.just("flip"), st.lists(st.tuples(st.floats(0.0, 1.0, allow_subnormal=False), st.sampled_from(list(FLIP_BYTES))),
                                         min_size=1, max_size=3)),
    st.tuples(st.sampled_from(["drop", "duplicate"]), st.integers(0, 30), st.one_of(st.none(), st.integers(0, 40))),
)


def _mutate(data: bytes, layout: str, mutation) -> tuple[bytes, int | None]:
    """The mutated bytes, and for a truncation the length kept."""
    kind = mutation[0]
    if kind == "truncate":
        keep = int(mutation[1] * len(data))
        return data[:keep], keep
    if kind == "flip":
        out = bytearray(data)
        for where, byte in mutation[1]:
            out[min(len(out) - 1, int(where * len(out)))] = byte
        return bytes(out), None
    return _edit_fields(data, layout, "drop" if kind == "drop" else "duplicate", mutation[1], mutation[2]), None


def _check(layout: str, mutation) -> None:
    with tempfile.TemporaryDirectory(prefix="fuzz-") as tmp:
        folder = Path(tmp)
        path = _clean_file(folder, layout)
        clean = _rows(path)
        data = path.read_bytes()
        mutated, kept = _mutate(data, layout, mutation)
        if mutated == data:
            return
        path.write_bytes(mutated)
        try:
            rows = _rows(path)
        except IngestError as exc:
            msg = str(exc)
            assert msg.startswith(path.name) or str(path) in msg, msg
            assert "line " in msg or any(w in msg for w in WHOLE_FILE), msg
            return
        if kept is None:
            assert rows.equals(clean), (mutation, rows, clean)
            return
        # a truncation: the lines kept whole parse as before; a cut inside the last field may leave one row
        # that differs from its clean row in the last column only
        whole = mutated.count(b"\n") - (1 if layout != "fhwa-txt" else 0)
        assert rows.head(whole).equals(clean.head(whole)), mutation
        assert rows.height <= whole + 1
        if rows.height == whole + 1:
            assert not mutated.endswith(b"\n")
            last, ref = rows.tail(1), clean.slice(whole, 1)
            assert last.drop("time_headway").equals(ref.drop("time_headway")), (mutation, last, ref)


fuzz = settings(max_examples=EXAMPLES, deadline=None, derandomize=EXAMPLES <= 25,
                suppress_health_check=[HealthCheck.too_slow])


@pytest.mark.parametrize("layout", ["fhwa-txt", "fhwa-csv", "datagov-csv"])
@fuzz
@given(mutation=mutations)
def test_a_mutated_file_parses_to_the_clean_rows_or_is_refused_with_file_and_line(layout, mutation):
    _check(layout, mutation)


@pytest.mark.parametrize("layout", ["fhwa-txt", "fhwa-csv", "datagov-csv"])
@pytest.mark.parametrize("op", ["drop", "duplicate"])
def test_a_column_dropped_or_duplicated_everywhere_is_refused(tmp_path, layout, op):
    path = _clean_file(tmp_path, layout)
    path.write_bytes(_edit_fields(path.read_bytes(), layout, op, 5, None))
    with pytest.raises(IngestError, match=re.escape(path.name) + ".*line 1"):
        _rows(path)
