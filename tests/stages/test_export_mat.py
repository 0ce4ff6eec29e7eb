"""The streamed .mat writer of pipelines.export_mat against scipy.io.savemat of the same arrays."""

from __future__ import annotations

import io
import struct
import zlib

import numpy as np
import polars as pl
import pyarrow.parquet as pq
import pytest
import scipy.io

from pipelines import export_mat
from schemas.splits import GRID_COLUMNS, SAMPLE_COLUMNS


def _samples(rows: int, seed: int = 3) -> pl.DataFrame:
    rng = np.random.default_rng(seed)
    values = {
        "dataset_id": rng.integers(1, 7, rows),
        "vehicle_id": rng.integers(1, 3000, rows),
        "frame_id": rng.integers(0, 12000, rows),
        "local_x": rng.uniform(0, 80, rows),
        "local_y": rng.uniform(0, 2200, rows),
        "lane_id": rng.integers(1, 7, rows),
        "lateral": rng.integers(1, 4, rows),
        "longitudinal": rng.integers(1, 3, rows),
        # mostly empty cells, as in the real grids
        **{c: rng.integers(0, 3000, rows) * (rng.random(rows) < 0.2) for c in GRID_COLUMNS},
    }
    return pl.DataFrame({c: pl.Series(c, values[c]).cast(getattr(pl, t)) for c, t in SAMPLE_COLUMNS.items()})


def _tracks(seed: int = 5) -> tuple[pl.DataFrame, pl.DataFrame]:
    """Four vehicles over two datasets, sorted by (dataset, vehicle, frame), and their offsets."""
    rng = np.random.default_rng(seed)
    keys, counts = [(1, 2), (1, 7), (4, 3), (6, 11)], [5, 40, 1, 17]
    tracks = pl.concat(
        pl.DataFrame({
            "dataset_id": pl.Series([d] * n, dtype=pl.Int8),
            "vehicle_id": pl.Series([v] * n, dtype=pl.Int32),
            "frame_id": pl.Series(np.arange(100, 100 + n), dtype=pl.Int32),
            "local_x": pl.Series(rng.uniform(0, 80, n), dtype=pl.Float32),
            "local_y": pl.Series(rng.uniform(0, 2200, n), dtype=pl.Float32),
        })
        for (d, v), n in zip(keys, counts)
    )
    vehicles = pl.DataFrame({
        "dataset_id": pl.Series([d for d, _ in keys], dtype=pl.Int8),
        "vehicle_id": pl.Series([v for _, v in keys], dtype=pl.Int32),
        "row_start": pl.Series(np.cumsum([0, *counts[:-1]]), dtype=pl.Int64),
        "row_count": pl.Series(counts, dtype=pl.Int32),
    })
    return tracks, vehicles


def _write(tmp_path, samples: pl.DataFrame, cells: np.ndarray):
    source = tmp_path / "in" / "samples.parquet"
    source.parent.mkdir()
    samples.write_parquet(source, row_group_size=1000)
    path = tmp_path / "out" / "TrainSet.mat"
    path.parent.mkdir()
    export_mat.write_mat(path, source, cells, "train")
    return path


def _reference(mdict: dict) -> bytes:
    out = io.BytesIO()
    scipy.io.savemat(out, mdict, do_compression=True, oned_as="column")
    return out.getvalue()


def _elements(mat: bytes) -> list[bytes]:
    """The top-level data elements after the 128-byte header, decompressed, in file order (traj first, as the
    reference saves it)."""
    found, pos = [], 128
    while pos < len(mat):
        mdtype, nbytes = struct.unpack_from("<II", mat, pos)
        data = mat[pos + 8:pos + 8 + nbytes]
        found.append(zlib.decompress(data) if mdtype == export_mat.MI_COMPRESSED else data)
        pos += 8 + nbytes
    return found


def test_streamed_traj_and_tracks_load_like_savemat(tmp_path):
    samples = _samples(3001)  # odd: the real part needs 4 bytes of padding
    cells = export_mat.tracks_cells(*_tracks())
    path = _write(tmp_path, samples, cells)

    mat = scipy.io.loadmat(path)
    expected = samples.cast(pl.Float32).to_numpy()
    assert mat["traj"].dtype == np.float32 and mat["traj"].shape == (3001, 47)
    assert np.array_equal(mat["traj"], expected)

    ref = scipy.io.loadmat(io.BytesIO(_reference({"traj": expected, "tracks": cells})))
    assert mat["tracks"].shape == ref["tracks"].shape == (6, 11)
    for got, want in zip(mat["tracks"].flat, ref["tracks"].flat):
        assert got.dtype == want.dtype and got.shape == want.shape and np.array_equal(got, want)
    assert mat["tracks"][0][6].shape == (3, 40) and mat["tracks"][1][0].size == 0
    # the same bytes as scipy's traj element, once decompressed
    assert _elements(path.read_bytes())[0] == _elements(_reference({"traj": expected}))[0]
    assert sorted(p.name for p in path.parent.iterdir()) == ["TrainSet.mat"]


def test_row_limit_raises_naming_split_and_rows():
    # 48 bytes of subelements before the data, then 188 bytes a row: 22,845,570 rows fit in 2**32 - 1 bytes
    rows_max = 22_845_570
    assert export_mat.traj_element_bytes(rows_max) <= 2**32 - 1 < export_mat.traj_element_bytes(rows_max + 1)
    export_mat.check_traj_size("train", rows_max)
    with pytest.raises(ValueError, match=r"'train'.*22,845,571 rows.*-v7\.3"):
        export_mat.check_traj_size("train", rows_max + 1)
    with pytest.raises(ValueError, match="'val'.*30,000,000 rows"):
        export_mat.check_traj_size("val", 30_000_000)


def test_no_rows_writes_an_empty_traj(tmp_path):
    tracks, vehicles = _tracks()
    path = _write(tmp_path, _samples(0), export_mat.tracks_cells(tracks.clear(), vehicles.clear()))
    mat = scipy.io.loadmat(path)
    ref = scipy.io.loadmat(io.BytesIO(_reference({"traj": np.zeros((0, 47), np.float32)})))
    assert mat["traj"].dtype == ref["traj"].dtype == np.float32
    assert mat["traj"].shape == ref["traj"].shape == (0, 47)
    assert mat["tracks"].shape == (6, 0)
    assert _elements(path.read_bytes())[0] == _elements(_reference({"traj": ref["traj"]}))[0]


def test_failure_mid_stream_leaves_no_file(tmp_path, monkeypatch):
    real, calls = export_mat.read_column, []

    def failing(samples, name):
        calls.append(name)
        if len(calls) == 3:
            raise OSError("disk went away")
        return real(samples, name)

    monkeypatch.setattr(export_mat, "read_column", failing)
    with pytest.raises(OSError, match="disk went away"):
        _write(tmp_path, _samples(2000), export_mat.tracks_cells(*_tracks()))
    assert calls == list(SAMPLE_COLUMNS)[:3]
    assert list((tmp_path / "out").iterdir()) == []


def test_blocks_deflated_on_threads_inflate_to_the_concatenated_chunks():
    rng = np.random.default_rng(0)
    chunks = [b"head", rng.normal(size=300_000).astype("<f4"), b"", np.zeros(70_000, "<f4"), b"\0" * 4]
    stream = b"".join(export_mat.deflate_stream(iter(chunks)))
    assert zlib.decompress(stream) == b"".join(bytes(memoryview(c)) for c in chunks)  # checks the adler32 too
    assert zlib.decompress(b"".join(export_mat.deflate_stream(iter([])))) == b""


def test_chunks_marked_huffman_only_inflate_to_the_same_bytes_and_are_not_string_matched():
    rng = np.random.default_rng(1)
    zeros = np.zeros(100_000, "<f4")  # 400 kB that string matching shrinks to almost nothing
    chunks = [b"head", export_mat.HuffmanOnly(rng.normal(size=50_000).astype("<f4")), zeros,
              export_mat.HuffmanOnly(zeros), export_mat.HuffmanOnly(b"")]
    stream = b"".join(export_mat.deflate_stream(iter(chunks)))
    assert zlib.decompress(stream) == b"".join(bytes(memoryview(export_mat._chunk_data(c))) for c in chunks)
    # Huffman codes spend at least one bit per byte; level 1 codes the zeros as a few long matches
    huffman = b"".join(export_mat.deflate_stream(iter([export_mat.HuffmanOnly(zeros)])))
    matched = b"".join(export_mat.deflate_stream(iter([zeros])))
    assert len(huffman) >= zeros.nbytes // 8 > 20 * len(matched)


def test_only_the_coordinates_of_traj_are_huffman_coded(tmp_path):
    source = tmp_path / "samples.parquet"
    _samples(3000).write_parquet(source, row_group_size=1000)
    marked = [isinstance(c, export_mat.HuffmanOnly) for c in export_mat.traj_chunks(pq.ParquetFile(source))]
    assert marked == [name in ("local_x", "local_y") for name in SAMPLE_COLUMNS for _ in range(3)]  # 3 row groups
