"""The FHWA .txt fast path (pipelines.layouts: blank runs made single spaces, then Polars' CSV reader) types a
file exactly as the line-by-line path does, whatever the blanks, and hands every unclean file to that path."""

from __future__ import annotations

import random

import numpy as np
import polars as pl
import pytest

from pipelines import layouts
from pipelines.layouts import _single_spaced, parse_lines, read_clean, read_lines
from pipelines.rawfolder import detect_layout

FIELDS = [
    ("1", "15", "865", "1113433136400", "5.225", "1.002", "6042834.423", "2133069.645", "14.8", "6.7", "2",
     "13.49", "0.04", "1", "0", "0", "0.00", "0.00"),
    ("1", "16", "865", "1113433136500", "-5.345", "2.267", "6042834.438", "2133070.916", "14.8", "6.7", "2",
     "13.49", "-11.2", "1", "0", "7", "1e2", "9999.99"),
    ("12", "20", "400", "1113433137000", "50.5", "1800.25", "6042834.1", "2133071.2", "15.0", "7.1", "3",
     "40.0", "0.0", "7", "3", "0", "120.50", "3.01"),
]


def _spaced(fields, rng: random.Random) -> str:
    """One line with random runs of spaces and tabs between, before and after the fields."""
    blank = lambda: "".join(rng.choice(" \t") for _ in range(rng.randint(1, 6)))  # noqa: E731
    lead = blank() if rng.random() < 0.7 else ""
    trail = blank() if rng.random() < 0.5 else ""
    return lead + blank().join(fields) + trail


def _slow(data: bytes, name: str) -> pl.DataFrame:
    layout = detect_layout(name, data)
    lines = read_lines(data, name).filter(pl.col("line").str.strip_chars() != "")
    rows, rejects = parse_lines(lines, layout, name, last_line_cut=None)
    assert rejects.height == 0
    return rows


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("line_end", ["\n", "\r\n"])
def test_fast_path_equals_line_by_line_typing(tmp_path, seed, line_end, monkeypatch):
    rng = random.Random(seed)
    lines = [_spaced(rng.choice(FIELDS), rng) for _ in range(500)]
    data = (line_end.join(lines) + line_end).encode()
    path = tmp_path / "trajectories-0400-0415.txt"
    path.write_bytes(data)
    monkeypatch.setattr(layouts, "WHITESPACE_CHUNK_BYTES", 1024)  # many chunks, cut at line ends
    layout = detect_layout(path.name, data)
    fast = read_clean(data, path, layout)
    assert fast is not None
    assert fast.equals(_slow(data, path.name))


def test_last_line_without_newline(tmp_path):
    data = ("\n".join("  " + "  ".join(f) for f in FIELDS)).encode()
    path = tmp_path / "trajectories-0400-0415.txt"
    fast = read_clean(data, path, detect_layout(path.name, data))
    assert fast is not None and fast.height == len(FIELDS)
    assert fast["line_number"].to_list() == [1, 2, 3]


@pytest.mark.parametrize("bad", [
    "   \n",  # a blank line
    "1 2 3\n",  # too few fields
    " ".join(FIELDS[0]) + " 5\n",  # one field too many
    " ".join(FIELDS[0]).replace("865", "8x5") + "\n",  # text in a number
    " ".join(FIELDS[0]).replace(" 15 ", " 2.5 ") + "\n",  # a fraction in an integer column
])
def test_unclean_files_go_to_the_line_by_line_path(tmp_path, bad):
    good = " ".join(FIELDS[1]) + "\n"
    data = (good * 3 + bad + good).encode()
    path = tmp_path / "trajectories-0400-0415.txt"
    assert read_clean(data, path, detect_layout(path.name, good.encode())) is None


def test_single_spacing_rules():
    text = b"  1   2\t 3 \r\n4 5  6\n\t7 8 9   \n"
    assert _single_spaced(np.frombuffer(text, np.uint8)).tobytes() == b"1 2 3\n4 5 6\n7 8 9\n"
    assert _single_spaced(np.frombuffer(b"1 2\n \t \n3 4\n", np.uint8)) is None
    assert _single_spaced(np.frombuffer(b"\n1 2\n", np.uint8)) is None
