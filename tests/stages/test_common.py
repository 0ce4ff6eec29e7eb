"""pipelines.stages.common: reading a table in the staging order whether or not it was stored that way."""

from __future__ import annotations

import duckdb
import polars as pl
import pytest

from pipelines.stages.common import is_sorted_by, read_in_order


def test_is_sorted_by_compares_keys_lexicographically():
    frame = pl.DataFrame({"a": [1, 1, 2, 2], "b": [5, 7, 0, 0], "c": [9, 0, 1, 2]})
    assert is_sorted_by(frame, ("a", "b", "c"))
    assert not is_sorted_by(frame, ("b",))
    assert not is_sorted_by(frame.reverse(), ("a", "b", "c"))
    assert is_sorted_by(frame.head(1), ("a",)) and is_sorted_by(frame.head(0), ("a",))
    assert not is_sorted_by(pl.DataFrame({"a": [1, 1], "b": [2, 1]}), ("a", "b"))


def test_read_in_order_sorts_rows_stored_out_of_order(tmp_path):
    con = duckdb.connect(str(tmp_path / "w.duckdb"))
    con.execute("create table t as select * from (values (2, 1, 'x'), (1, 9, 'y'), (1, 3, 'z')) v(k1, k2, s)")
    got = read_in_order(con, "t", ["k1", "k2", "s"], keys=("k1", "k2"))
    assert got["s"].to_list() == ["z", "y", "x"]
    got = read_in_order(con, "t", ["k1", "k2", "s"], keys=("k1", "k2"), where="k1 = 1")
    assert got["s"].to_list() == ["z", "y"]
    with pytest.raises(ValueError, match="order keys"):
        read_in_order(con, "t", ["k1", "s"], keys=("k1", "k2"))
    con.close()
