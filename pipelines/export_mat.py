"""`ngsim export-mat`: the published splits as the reference's TrainSet.mat, ValSet.mat, TestSet.mat
(preprocess_data.m L240-253, spec 2.7): ``traj`` N x 47 single (dsId, vehId, frame, x, y, lane, lat, lon,
39 grid ids; feet), ``tracks`` a 6 x max-vehicle-id cell array whose cell {dsId, vehId} is the 3 x n single
matrix (frame; Local_X; Local_Y) of that vehicle's rows in the split, empty ``[]`` for absent vehicles.
Loaders such as CS-LSTM's ``scipy.io.loadmat(f)['traj']``, ``['tracks']``, ``T[dsId-1][vehId-1]`` read them
unchanged.

Each file is a MAT v5 file (little-endian, zlib-compressed variables): scipy encodes the header and ``tracks``
(small); ``traj`` (up to ~7 M rows, 1.3 GB uncompressed) is appended as one compressed variable streamed from
samples.parquet column by column, so no full copy of the matrix is ever in memory. Decompressed, each variable
is byte for byte what ``scipy.io.savemat(..., do_compression=True)`` writes.
"""

from __future__ import annotations

import io
import os
import struct
import zlib
from collections import deque
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import BinaryIO, NamedTuple

import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq
import scipy.io
import typer

from pipelines.integrity import verify_splits
from pipelines.memory import tune_process_memory
from schemas.splits import SAMPLE_COLUMNS
from schemas.warehouse import Warehouse, WarehouseError

MAT_NAMES = {"train": "TrainSet.mat", "val": "ValSet.mat", "test": "TestSet.mat"}
DATASET_ROWS = 6
TRAJ_NAME = b"traj"
TRAJ_WIDTH = len(SAMPLE_COLUMNS)

# MathWorks, "MAT-File Format", R2024 documentation: data types table, array classes, and miCOMPRESSED.
MI_INT8 = 1
MI_INT32 = 5
MI_UINT32 = 6
MI_SINGLE = 7
MI_MATRIX = 14
MI_COMPRESSED = 15
MX_SINGLE_CLASS = 7
MAX_ELEMENT_BYTES = 2**32 - 1  # byte counts in element tags are uint32
ZLIB_LEVEL = 1
"""zlib's fastest level, not scipy's default 6, for every chunk not marked :class:`HuffmanOnly` (the tracks
element and the traj coordinates are Huffman-only): on the full-scale splits it compressed traj 1.9x faster into
files ~10 % larger."""
HUFFMAN_COLUMNS = ("local_x", "local_y")
"""The traj columns deflated Huffman-only (:class:`HuffmanOnly`): the measured coordinates, noisy float32 bits in
which string matching finds little. Every other column (ids, frames, lanes, labels, the mostly-zero grid ids)
shrinks 5-60x by string matching at level 1 and is cheap to match."""
MAT_HEADER_BYTES = 128
MAT_TEXT_BYTES = 116  # the descriptive text at the start of the header


def tracks_cells(tracks: pl.DataFrame, vehicles: pl.DataFrame) -> np.ndarray:
    """The 6 x max-id object array of 3 x n float32 tracks; absent vehicles are empty 0 x 0 (MATLAB ``[]``)."""
    max_id = int(vehicles["vehicle_id"].max()) if vehicles.height else 0
    cells = np.empty((DATASET_ROWS, max_id), dtype=object)
    empty = np.zeros((0, 0))
    cells.fill(empty)
    fxy = tracks.select(
        pl.col("frame_id").cast(pl.Float32), pl.col("local_x"), pl.col("local_y")
    ).to_numpy().T.astype(np.float32, copy=False)
    # One slice per vehicle (thousands per split), cut at the offsets of vehicles.parquet.
    for ds, vid, start, count in vehicles.select("dataset_id", "vehicle_id", "row_start", "row_count").iter_rows():
        cells[ds - 1, vid - 1] = np.ascontiguousarray(fxy[:, start:start + count])
    return cells


# -- traj, streamed -------------------------------------------------------------------------------------------
def _padding(nbytes: int) -> bytes:
    return b"\0" * (-nbytes % 8)


def _tag(mdtype: int, nbytes: int) -> bytes:
    return struct.pack("<II", mdtype, nbytes)


def _element(mdtype: int, data: bytes) -> bytes:
    """A whole data element; up to 4 bytes of data use the small element format, as scipy writes them."""
    if len(data) <= 4:
        return struct.pack("<HH", mdtype, len(data)) + data.ljust(4, b"\0")
    return _tag(mdtype, len(data)) + data + _padding(len(data))


def _traj_data_bytes(rows: int) -> int:
    return rows * TRAJ_WIDTH * 4


def _traj_subelements(rows: int) -> bytes:
    """Array flags, dimensions, name, and the tag of the real part: all of the matrix element before its data."""
    nbytes = _traj_data_bytes(rows)
    return (
        _element(MI_UINT32, struct.pack("<II", MX_SINGLE_CLASS, 0))
        + _element(MI_INT32, struct.pack("<ii", rows, TRAJ_WIDTH))
        + _element(MI_INT8, TRAJ_NAME)
        + (_tag(MI_SINGLE, nbytes) if nbytes else _element(MI_SINGLE, b""))
    )


def traj_element_bytes(rows: int) -> int:
    """Byte count of the uncompressed miMATRIX element of ``traj`` (its tag excluded, as the tag counts it).

    Arithmetic only, so that it also answers for row counts whose tags could not be written."""
    nbytes = _traj_data_bytes(rows)
    return len(_traj_subelements(0)) + nbytes + len(_padding(nbytes))


def check_traj_size(split: str, rows: int) -> None:
    """Raises ValueError when ``traj`` of ``rows`` rows does not fit a MAT v5 element (uint32 byte counts)."""
    size = traj_element_bytes(rows)
    if size > MAX_ELEMENT_BYTES:
        raise ValueError(
            f"split {split!r}: traj of {rows:,} rows x {TRAJ_WIDTH} is {size:,} bytes uncompressed, over the "
            f"{MAX_ELEMENT_BYTES:,} bytes a MAT v5 element can hold; MATLAB needs -v7.3 (HDF5) for it"
        )


def read_column(samples: pq.ParquetFile, name: str) -> Iterator[np.ndarray]:
    """One column of samples.parquet as float32 chunks, one per row group (the publisher writes up to 2**20 rows
    in each, :data:`pipelines.publish.ROW_GROUP_ROWS`): read as stored, with no batches re-cut across row groups
    (the full-scale train split's 47 columns: 1.40-1.51 instead of 1.62-1.83 cpu-s on one thread, alternating)."""
    for group in range(samples.metadata.num_row_groups):
        for chunk in samples.read_row_group(group, columns=[name], use_threads=False).column(0).chunks:
            yield chunk.to_numpy(zero_copy_only=False).astype("<f4", copy=False)


class HuffmanOnly(NamedTuple):
    """A chunk deflated with zlib's ``Z_HUFFMAN_ONLY`` strategy (Huffman codes, no string matching) instead of
    level 1; it inflates to the same bytes. For float32 coordinates, whose low mantissa bits are noise, string
    matching costs more than it saves. Measured on the full-scale test split (nice 19, one thread):
    local_x+local_y 0.35 -> 0.15 cpu-s for 12.2 -> 14.2 MB, the tracks element 0.56 -> 0.27 cpu-s for 18.7 ->
    22.2 MB."""

    data: bytes | np.ndarray


Chunk = bytes | np.ndarray | HuffmanOnly
"""A piece of a variable's bytes, deflated as a block of its own (:func:`deflate_stream`)."""


def _chunk_data(chunk: Chunk) -> bytes | np.ndarray:
    return chunk.data if isinstance(chunk, HuffmanOnly) else chunk


def traj_chunks(samples: pq.ParquetFile) -> Iterator[Chunk]:
    """The ``traj`` matrix in column-major order (MATLAB's), as consecutive float32 chunks; those of
    :data:`HUFFMAN_COLUMNS` marked :class:`HuffmanOnly`."""
    for name in SAMPLE_COLUMNS:
        for chunk in read_column(samples, name):
            yield HuffmanOnly(chunk) if name in HUFFMAN_COLUMNS else chunk


COMPRESS_THREADS = 2
"""Blocks of one variable deflated at once (zlib releases the GIL): the train traj alone is most of the export."""
COMPRESS_AHEAD = 4
"""Blocks read ahead of the writer: bounds the memory to a few blocks."""


def _deflate_block(block: bytes | np.ndarray, strategy: int) -> bytes:
    """One block as raw deflate ended by a sync flush: it ends on a byte boundary, so blocks deflated apart
    (each with its own strategy) concatenate into one valid deflate stream (pigz's method)."""
    zipper = zlib.compressobj(ZLIB_LEVEL, zlib.DEFLATED, -zlib.MAX_WBITS, zlib.DEF_MEM_LEVEL, strategy)
    return zipper.compress(block) + zipper.flush(zlib.Z_SYNC_FLUSH)


def deflate_stream(chunks: Iterator[Chunk]) -> Iterator[bytes]:
    """The zlib stream (RFC 1950) of the concatenated ``chunks``, each deflated as a block of its own on
    :data:`COMPRESS_THREADS` threads (at level 1, or Huffman-only when marked :class:`HuffmanOnly`): zlib's
    header, the blocks in order, an empty final block and the adler32 of all the data. It inflates to exactly
    the concatenated chunks."""
    yield zlib.compressobj(ZLIB_LEVEL).flush()[:2]  # the header zlib writes at this level
    adler = zlib.adler32(b"")
    with ThreadPoolExecutor(max_workers=COMPRESS_THREADS) as pool:
        pending: deque[Future] = deque()
        for chunk in chunks:
            data, strategy = ((chunk.data, zlib.Z_HUFFMAN_ONLY) if isinstance(chunk, HuffmanOnly)
                              else (chunk, zlib.Z_DEFAULT_STRATEGY))
            adler = zlib.adler32(data, adler)
            pending.append(pool.submit(_deflate_block, data, strategy))
            if len(pending) >= COMPRESS_AHEAD:
                yield pending.popleft().result()
        while pending:
            yield pending.popleft().result()
    yield zlib.compressobj(ZLIB_LEVEL, zlib.DEFLATED, -zlib.MAX_WBITS).flush(zlib.Z_FINISH)  # final, empty
    yield struct.pack(">I", adler)


def write_compressed(fh: BinaryIO, chunks: Iterator[Chunk], what: str) -> int:
    """Appends one miCOMPRESSED element holding the concatenated ``chunks`` (a whole miMATRIX element) at the
    end of ``fh``; returns the uncompressed byte count."""
    tag_pos = fh.tell()
    # The compressed byte count is known only at the end: a placeholder now, patched below.
    fh.write(_tag(MI_COMPRESSED, 0))
    written = 0

    def counted() -> Iterator[Chunk]:
        nonlocal written
        for chunk in chunks:
            written += memoryview(_chunk_data(chunk)).nbytes
            yield chunk

    for piece in deflate_stream(counted()):
        fh.write(piece)
    end = fh.tell()
    compressed = end - tag_pos - 8
    if compressed > MAX_ELEMENT_BYTES:
        raise ValueError(f"{what} compresses to {compressed:,} bytes, over the {MAX_ELEMENT_BYTES:,} bytes a MAT v5 "
                         "element can hold")
    fh.seek(tag_pos)
    fh.write(_tag(MI_COMPRESSED, compressed))
    fh.seek(end)
    return written


def write_traj(fh: BinaryIO, split: str, samples: pq.ParquetFile) -> None:
    """Appends ``traj`` at the end of ``fh`` as one miCOMPRESSED element holding its miMATRIX element."""
    rows = samples.metadata.num_rows
    check_traj_size(split, rows)
    head = _tag(MI_MATRIX, traj_element_bytes(rows)) + _traj_subelements(rows)
    nbytes = _traj_data_bytes(rows)

    def chunks() -> Iterator[Chunk]:
        yield head
        yield from traj_chunks(samples)
        yield _padding(nbytes)

    written = write_compressed(fh, chunks(), f"split {split!r}: traj of {rows:,} rows")
    if written != len(head) + nbytes + len(_padding(nbytes)):
        raise ValueError(f"split {split!r}: samples.parquet gave {written - len(head):,} bytes of traj for "
                         f"{rows:,} rows")


# -- files ----------------------------------------------------------------------------------------------------
def encode_tracks(tracks: np.ndarray) -> bytes:
    """``tracks`` as one miCOMPRESSED element: scipy encodes the cell array uncompressed (fast), and it is
    deflated here Huffman-only (:class:`HuffmanOnly`: frames and coordinates interleaved, as float32)."""
    encoded = io.BytesIO()
    scipy.io.savemat(encoded, {"tracks": tracks}, do_compression=False, oned_as="column")
    view = encoded.getbuffer()
    element = io.BytesIO()
    write_compressed(element, iter([HuffmanOnly(view[MAT_HEADER_BYTES:])]), "tracks")
    del view
    return element.getvalue()


def _write_file(path: Path, samples: Path, split: str, tracks_element: Callable[[], bytes], version: str = "") -> None:
    """The header, ``traj`` streamed from ``samples``, then ``tracks`` (the reference saves traj first), to a
    temporary name in the same folder, then one rename: the final name never holds half a file."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as fh:
            fh.write(mat_header(version))
            source = pq.ParquetFile(samples)
            try:
                write_traj(fh, split, source)
            finally:
                source.close()
            fh.write(tracks_element())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_mat(path: Path, samples: Path, tracks: np.ndarray, split: str, version: str = "") -> None:
    """One .mat file: ``traj`` streamed from ``samples`` (the split's samples.parquet) and the ``tracks`` cells."""
    element = encode_tracks(tracks)
    _write_file(path, samples, split, lambda: element, version)


def _split_tracks(folder: Path, split: str) -> tuple[bytes, int]:
    """(compressed tracks element, max vehicle id) of a split."""
    cells = tracks_cells(pl.read_parquet(folder / split / "tracks.parquet"),
                         pl.read_parquet(folder / split / "vehicles.parquet"))
    return encode_tracks(cells), cells.shape[1]


def export_mat_command(warehouse: Path, out: Path) -> list[Path]:
    """Writes the three .mat files of the published split version into ``out``; returns their paths.

    Two threads (zlib releases the GIL, and compression dominates): each split's tracks are compressed as a
    job of their own, so that while one thread streams the large train traj, the other compresses the train
    tracks and writes the val and test files."""
    tune_process_memory()
    try:
        folder = Warehouse(warehouse).current_splits()
        damaged = verify_splits(folder)
        if damaged:
            raise WarehouseError(f"the published splits {folder} are damaged: {'; '.join(damaged)}; "
                                 f"`ngsim etl --warehouse {warehouse}` rebuilds them")
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        paths = {split: out / name for split, name in MAT_NAMES.items()}
        with ThreadPoolExecutor(max_workers=2) as pool:
            files = {}
            for split in ("train", "val", "test"):  # FIFO: a file's tracks job always starts before the file job
                tracks = pool.submit(_split_tracks, folder, split)
                files[split] = pool.submit(_export_split, folder, split, paths[split], tracks)
            for split in ("train", "val", "test"):
                print(files[split].result())
    except (WarehouseError, OSError, ValueError, pa.ArrowException, pl.exceptions.PolarsError) as exc:
        typer.echo(f"error: export-mat from {warehouse}: {exc}", err=True)
        raise typer.Exit(1) from None
    return [paths[s] for s in ("train", "val", "test")]


def _export_split(folder: Path, split: str, path: Path, tracks: Future) -> str:
    samples = folder / split / "samples.parquet"
    _write_file(path, samples, split, lambda: tracks.result()[0], folder.name)
    rows = pq.read_metadata(samples).num_rows
    width = tracks.result()[1]
    return f"{path}: traj {rows:,} x {TRAJ_WIDTH}, tracks {DATASET_ROWS} x {width}"


def mat_header(version: str = "") -> bytes:
    """The 128-byte MAT v5 header: 116 bytes of text, the 8-byte subsystem offset, version 0x0100 and the
    byte-order mark, laid out as scipy writes them. scipy's text carries the creation time, so two exports of
    one warehouse would differ; this text names the split version instead, and the same warehouse gives
    byte-identical files."""
    encoded = io.BytesIO()
    scipy.io.savemat(encoded, {})
    header = encoded.getvalue()[:MAT_HEADER_BYTES]
    text = f"MATLAB 5.0 MAT-file, Platform: posix, written by ngsim export-mat, split version {version or '-'}"
    return text.encode("ascii", "replace")[:MAT_TEXT_BYTES].ljust(MAT_TEXT_BYTES, b" ") + header[MAT_TEXT_BYTES:]
