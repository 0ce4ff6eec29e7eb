"""The publisher's Parquet split files (pipelines.publish._SplitFile) on small frames."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import polars as pl
import pyarrow.parquet as pq
import pytest

from pipelines.publish import _SplitFile
from schemas.splits import TRACK_COLUMNS


def _tracks(rows: int, missing_x: bool = False) -> pl.DataFrame:
    frame = pl.DataFrame({
        "dataset_id": pl.Series([1] * rows, dtype=pl.Int8),
        "vehicle_id": pl.Series([7] * rows, dtype=pl.Int32),
        "frame_id": pl.Series(range(100, 100 + rows), dtype=pl.Int32),
        "local_x": pl.Series([1.5] * rows, dtype=pl.Float32),
        "local_y": pl.Series([float(i) for i in range(rows)], dtype=pl.Float32),
    })
    return frame.with_columns(pl.lit(None, pl.Float32).alias("local_x")) if missing_x else frame


def test_split_files_declare_every_column_required_and_read_back_the_same_rows(tmp_path):
    """No column of a split file is nullable (no definition levels to write or read); the rows and dtypes read
    back are those appended."""
    path = tmp_path / "tracks.parquet"
    with ThreadPoolExecutor(max_workers=1) as writer:
        out = _SplitFile(path, TRACK_COLUMNS, writer)
        out.append(_tracks(30), dataset=1)
        out.append(_tracks(0), dataset=2)
        out.close()
    schema = pq.read_schema(path)
    assert [(f.name, f.nullable) for f in schema] == [(c, False) for c in TRACK_COLUMNS]
    back, want = pl.read_parquet(path), _tracks(30)
    assert back.equals(want) and back.schema == want.schema
    assert out.rows == 30 and out.by_dataset == {1: 30, 2: 0}


def test_a_null_in_a_split_file_is_refused_naming_the_column(tmp_path):
    with ThreadPoolExecutor(max_workers=1) as writer:
        out = _SplitFile(tmp_path / "tracks.parquet", TRACK_COLUMNS, writer)
        with pytest.raises(ValueError, match="local_x"):
            out.append(_tracks(3, missing_x=True), dataset=1)
        out.close()
