"""The published splits: per split samples / tracks / vehicles Parquet files and a manifest (layout in
:mod:`schemas.splits`), written under the warehouse's build folder, validated, then published atomically.

``data_version`` is the publish step's key (:func:`pipelines.etl.step_keys`): a SHA-256 chained over the raw
files' names and sha256, the code of every step (import closures and SQL files) and the ETL options, so
identical input and code give an identical version and any change gives a new one.
Parquet content is deterministic (explicit sort orders); only ``manifest.json``'s ``created_utc`` varies.
"""

from __future__ import annotations

import json
import os
import shutil
import stat
from concurrent.futures import Future, ThreadPoolExecutor
from datetime import datetime, timezone
from pathlib import Path

import duckdb
import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq

from pipelines.comments import write_comments
from pipelines.config import EtlConfig
from pipelines.integrity import file_checksum, manifest_fields, table_checksums, verified_before
from pipelines.report import StageReport
from pipelines.stages.common import StageError, Timer, connect, read_in_order, require_table, sql_text, validate
from schemas.splits import (
    SAMPLE_COLUMNS, TRACK_COLUMNS, VEHICLE_COLUMNS, SplitSamples, SplitTrack, SplitVehicle, vehicles_in_one_split,
)
from schemas.warehouse import SPLIT_FILES, SPLITS, Warehouse, remove_path

PUBLISH_SQL = ("splits/tracks",)
"""The SQL the publisher runs: the splits.tracks view left for SQL inspection."""


def _samples_of(con: duckdb.DuckDBPyConnection, dataset: int) -> pl.DataFrame:
    """The samples of one dataset: the rows of the view splits.samples (sql/splits/samples.sql), in raw-file
    order (line_number; the files are then cut by split).

    The view joins splits.sample_rows with the maneuvers and the grid on (dataset_id, line_number), which has
    DuckDB build a hash table of the 43-column grid and Polars re-sort the 47-column result. Here the three
    tables are read as they are and the labels and grid ids of each sample row are gathered by its
    line_number (unique within a dataset): the same rows, in about half the time (tests/stages/test_outputs.py
    compares the two)."""
    where = {"dataset": int(dataset)}
    rows = con.sql(sql_text("queries/publish_sample_rows"), params=where).pl().sort("line_number")
    lines = rows["line_number"].to_numpy()
    labels = con.sql(sql_text("queries/publish_maneuvers"), params=where).pl()
    grid = con.sql(sql_text("queries/publish_grid"), params=where).pl()
    return pl.concat([
        rows.drop("line_number"),
        take_rows(labels.drop("line_number"), _positions(labels, lines, "features.maneuvers", dataset)),
        take_rows(grid.drop("line_number"), _positions(grid, lines, "features.neighbour_grid", dataset)),
        rows.select("line_number"),
    ], how="horizontal")


def take_rows(frame: pl.DataFrame, rows: np.ndarray) -> pl.DataFrame:
    """``frame``'s rows ``rows``, in that order. Positions that only increase (sample rows in line order, tables
    in staging order: the usual case) are taken as a mask, which copies runs of rows: 7x cheaper than a
    gather of the 39 grid columns."""
    if rows.size < 2 or bool((rows[1:] > rows[:-1]).all()):
        mask = np.zeros(frame.height, dtype=bool)
        mask[rows] = True
        return frame.filter(pl.Series(mask))
    return frame[pl.Series(rows)]


def _positions(table: pl.DataFrame, lines: np.ndarray, name: str, dataset: int) -> np.ndarray:
    """The row of ``table`` (one dataset's rows of ``name``) holding each of ``lines``; StageError naming the
    first line it lacks."""
    have = table["line_number"].to_numpy()
    top = int(max(have.max(initial=0), lines.max(initial=0))) + 1
    row_of = np.full(top, -1, dtype=np.int32)  # one dataset's rows: fewer than 2**31; half the memory of int64
    row_of[have] = np.arange(have.size, dtype=np.int32)
    rows = row_of[lines]
    if rows.size and rows.min() < 0:
        missing = int(lines[np.argmax(rows < 0)])
        raise StageError(f"{name} has no row for dataset {dataset}, line {missing}, a row of splits.sample_rows; "
                         "run the stages in order")
    return rows


def _tracks_of(con: duckdb.DuckDBPyConnection, dataset: int, vehicles: pl.DataFrame) -> pl.DataFrame:
    """The staged rows of one dataset with their vehicle's split, in (vehicle, frame) order."""
    rows = read_in_order(con, "staging.trajectories", [*TRACK_COLUMNS, "line_number"],
                         where=f"dataset_id = {int(dataset)}")
    return rows.join(vehicles.select("vehicle_id", "split"), on="vehicle_id", how="left", maintain_order="left")




READERS = 2
"""Datasets read and validated at once, each on a thread with its own DuckDB cursor."""


def _read_dataset(con: duckdb.DuckDBPyConnection, dataset: int, vehicles: pl.DataFrame, samples: bool = True,
                  tracks: bool = True, check: bool = True) -> tuple[pl.DataFrame | None, pl.DataFrame | None]:
    """(samples, tracks) of one dataset (each None when not asked for), validated when ``check``. Every check of
    these schemas is per row, per vehicle or per dataset: a dataset at a time is the whole check, and the split
    files are row subsets of what was checked."""
    in_dataset = rows = None
    cursor = con.cursor()
    try:
        if samples:
            in_dataset = _samples_of(cursor, dataset)
            if check:
                validate(SplitSamples, in_dataset, f"splits.samples (dataset {dataset})")
        if tracks:
            rows = _tracks_of(cursor, dataset, vehicles.filter(pl.col("dataset_id") == dataset))
            if check:
                validate(SplitTrack, rows.select(list(TRACK_COLUMNS)), f"tracks of dataset {dataset}")
    finally:
        cursor.close()
    return in_dataset, rows


class _SplitFile:
    """One Parquet file of a split, written a dataset at a time (row groups in dataset order). The writes run
    on ``writer``, one thread per split shared by its files (pyarrow releases the GIL while it encodes), so the next
    dataset is read while the last one is written."""

    def __init__(self, path: Path, columns: dict[str, str], writer: ThreadPoolExecutor) -> None:
        self.path, self.columns, self.thread = path, list(columns), writer
        empty = pl.DataFrame(schema={c: getattr(pl, t) for c, t in columns.items()})
        # every column required (the schemas allow no null): no definition levels to write or read, 20 % less
        # time to write samples.parquet and 30 % less to read it (full-scale test split, one thread)
        self.schema = pa.schema([f.with_nullable(False) for f in empty.to_arrow().schema])
        # no dictionary pages: ids and coordinates rarely repeat within a page, and building the dictionaries
        # doubled the write time for files no smaller
        self.writer = pq.ParquetWriter(path, self.schema, compression="zstd", use_dictionary=False)
        self.rows = 0
        self.by_dataset: dict[int, int] = {}
        self.pending: list[Future] = []

    def append(self, frame: pl.DataFrame, dataset: int) -> None:
        frame = frame.select(self.columns)
        if frame.height:
            self.pending.append(self.thread.submit(self.writer.write_table, frame.to_arrow().cast(self.schema),
                                                   row_group_size=ROW_GROUP_ROWS))
        self.rows += frame.height
        self.by_dataset[dataset] = frame.height

    def close(self) -> None:
        """Waits for the file's writes (raising the first error) and closes it."""
        try:
            for done in self.pending:
                done.result()
        finally:
            self.pending = []
            self.writer.close()


def _vehicle_offsets(tracks: pl.DataFrame) -> pl.DataFrame:
    """vehicles.parquet of a split (:data:`schemas.splits.VEHICLE_COLUMNS`) from its tracks, in file order."""
    per_vehicle = tracks.group_by("dataset_id", "vehicle_id", maintain_order=True).agg(
        pl.len().cast(pl.Int32).alias("row_count"),
        pl.col("frame_id").min().alias("first_frame"),
        pl.col("frame_id").max().alias("last_frame"),
        pl.col("frame_id").n_unique().alias("frames"),
    )
    return per_vehicle.select(
        "dataset_id", "vehicle_id",
        (pl.col("row_count").cast(pl.Int64).cum_sum() - pl.col("row_count")).alias("row_start"),
        "row_count", "first_frame", "last_frame",
        ((pl.col("frames") == pl.col("row_count"))
         & (pl.col("last_frame") - pl.col("first_frame") + 1 == pl.col("row_count"))).alias("contiguous"),
    )


ROW_GROUP_ROWS = 1 << 20


def _write_split_files(con: duckdb.DuckDBPyConnection, staged: Path, wanted: set[str], check: bool,
                       ) -> tuple[dict[str, _SplitFile | None], dict[str, _SplitFile | None], dict[str, pl.DataFrame]]:
    """Writes the files ``wanted`` (of :data:`schemas.warehouse.SPLIT_FILES`) into ``staged``, one dataset at a time: its samples
    and tracks are read (only those a wanted file needs), validated when ``check``, and appended to the splits'
    files, so the memory held is one dataset's rows and nothing is read back. Returns the samples and tracks
    files by split (None where not wanted) and each split's vehicles table (empty where no tracks were read)."""
    want_samples = any(f"{s}/samples.parquet" in wanted for s in SPLITS)
    want_tracks = any(f"{s}/{n}" in wanted for s in SPLITS for n in ("tracks.parquet", "vehicles.parquet"))
    files: list[_SplitFile] = []
    # one writer thread per split: a split's files are written in dataset order, the splits side by side
    writers = {split: ThreadPoolExecutor(max_workers=1) for split in SPLITS}

    def open_file(split: str, name: str, columns: dict[str, str]) -> _SplitFile | None:
        if f"{split}/{name}" not in wanted:
            return None
        files.append(_SplitFile(staged / split / name, columns, writers[split]))  # registered as it opens,
        return files[-1]  # so that an error closes those open

    try:
        for split in SPLITS:
            (staged / split).mkdir(exist_ok=True)
        samples = {split: open_file(split, "samples.parquet", SAMPLE_COLUMNS) for split in SPLITS}
        tracks = {split: open_file(split, "tracks.parquet", TRACK_COLUMNS) for split in SPLITS}
        offsets: dict[str, list[pl.DataFrame]] = {s: [] for s in SPLITS}
        all_vehicles = con.sql(sql_text("queries/publish_vehicle_splits")).pl()
        datasets = sorted(all_vehicles["dataset_id"].unique().to_list()) if want_samples or want_tracks else []

        def read(dataset: int) -> Future:
            return readers.submit(_read_dataset, con, dataset, all_vehicles, want_samples, want_tracks, check)

        with ThreadPoolExecutor(max_workers=READERS) as readers:
            ahead = {i: read(d) for i, d in enumerate(datasets[:READERS])}
            for i, dataset in enumerate(datasets):
                in_dataset, rows = ahead.pop(i).result()
                if i + READERS < len(datasets):
                    ahead[i + READERS] = read(datasets[i + READERS])
                for split in SPLITS:
                    if samples[split] is not None:
                        samples[split].append(in_dataset.filter(pl.col("split") == split), dataset)
                    if rows is not None:
                        part = rows.filter(pl.col("split") == split)
                        if tracks[split] is not None:
                            tracks[split].append(part, dataset)
                        offsets[split].append(_vehicle_offsets(part))
                del in_dataset, rows
        for f in files:
            f.close()
        files = []
    except BaseException:
        for f in files:
            try:
                f.close()
            except Exception:  # noqa: BLE001 - the first error is the one raised
                pass
        raise
    finally:
        for writer in writers.values():
            writer.shutdown(wait=True)
    vehicles = {split: _vehicle_offsets_chain(offsets[split]) for split in SPLITS}
    for split in SPLITS:
        if f"{split}/vehicles.parquet" in wanted:
            path = staged / split / "vehicles.parquet"
            if check:
                validate(SplitVehicle, vehicles[split], str(path))
            vehicles[split].write_parquet(path, compression="zstd")
    return samples, tracks, vehicles


def _staged_folder(warehouse: Warehouse, version: str) -> Path:
    """An empty ``.build/splits-<version>`` to write a split version into."""
    staged = warehouse.build_dir / f"splits-{version}"
    remove_path(staged)
    staged.mkdir(parents=True)
    return staged


def publish_outputs(db_path: Path, warehouse: Warehouse, config: EtlConfig, version: str,
                    read_only: bool = False) -> list[StageReport]:
    """Writes, validates and publishes ``splits/<version>/`` (``version``: the data version); also leaves splits.tracks (a view) in the
    DuckDB file for SQL inspection. Returns its report (samples, track rows and vehicles per split).
    ``read_only``: ``db_path`` is the published file, opened read-only, which has the view and the comments
    already (only the splits are written again, :func:`pipelines.etl.republish_step`)."""
    timer = Timer()
    with connect(db_path, read_only=read_only) as con:
        for table in ("splits.samples", "splits.sample_rows", "splits.vehicles", "staging.trajectories",
                      "features.maneuvers", "features.neighbour_grid"):
            require_table(con, table, "publish")
        staged = _staged_folder(warehouse, version)
        # the tables are final: their content hashes for the manifest are computed while the splits are written
        hasher = ThreadPoolExecutor(max_workers=1)
        table_hashes = hasher.submit(_table_checksums, con)
        try:
            samples, tracks, split_vehicles = _write_split_files(con, staged, set(SPLIT_FILES), check=True)
            manifest = {"data_version": version, "created_utc": datetime.now(timezone.utc).isoformat(),
                        "protocol": config.protocol, "splits": {}}
            vehicle_keys: dict[str, pl.DataFrame] = {}
            notes: dict[str, int] = {}
            for split in SPLITS:
                folder = staged / split
                vehicles = split_vehicles[split]
                _check_samples_have_tracks(con, folder)
                vehicle_keys[split] = vehicles.select("dataset_id", "vehicle_id")
                in_db = con.execute(sql_text("queries/publish_split_samples"), {"split": split}).fetchall()[0][0]
                if in_db != samples[split].rows:
                    raise StageError(f"{folder}/samples.parquet has {samples[split].rows:,} rows, "
                                     f"splits.sample_rows {in_db:,} for {split}")
                max_id = vehicles.group_by("dataset_id").agg(pl.col("vehicle_id").max()).sort("dataset_id")
                manifest["splits"][split] = {
                    "samples": samples[split].rows,
                    "track_rows": tracks[split].rows,
                    "vehicles": vehicles.height,
                    "samples_by_dataset": {str(d): n for d, n in sorted(samples[split].by_dataset.items()) if n},
                    "max_vehicle_id": {str(d): int(n) for d, n in max_id.rows()},
                }
                notes.update({f"{split} samples": samples[split].rows, f"{split} track rows": tracks[split].rows,
                              f"{split} vehicles": vehicles.height})
            _check_disjoint(vehicle_keys)
            manifest.update(manifest_fields(con, staged, table_hashes.result()))  # checksums, datasets, provenance
            (staged / "manifest.json").write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
        except BaseException:
            shutil.rmtree(staged, ignore_errors=True)
            raise
        finally:
            hasher.shutdown(wait=True)
        if not read_only:  # in one transaction: one commit, not one per COMMENT (0.06 s for 201, not 0.8-0.9)
            con.execute("begin transaction")
            try:
                con.execute(f"create or replace view splits.tracks as {sql_text(PUBLISH_SQL[0])}")
                write_comments(con)  # COMMENT ON every table, view and column, from the schemas (catalog only)
                con.execute("commit")
            except BaseException:
                con.execute("rollback")
                raise
    warehouse.publish_splits(staged, version)
    written = sum(f.rows for f in samples.values())
    return [StageReport("publish splits", f"splits/{version}", written, written, {}, notes, timer.seconds)]


def repair_outputs(db_path: Path, warehouse: Warehouse, version: str, manifest_bytes: bytes,
                   damaged: set[str]) -> list[StageReport] | None:
    """Writes again the ``damaged`` files of ``splits/<version>/`` from the published ``db_path`` (opened
    read-only), whose manifest ``manifest_bytes`` stays as it is: the version is built in ``.build/`` from the
    files written again and the sound ones, and swapped in whole
    (:meth:`schemas.warehouse.Warehouse.publish_splits`). A sound file is hard-linked into the staged folder
    only when its published name is its only one and lies inside the version folder (:func:`own_file`), else
    copied, so that no published file shares its inode with a file elsewhere. Every staged file is then checked
    once against the manifest: a linked one whose published file this run verified already and is unchanged
    just before the link (same inode, size, mtime and ctime, :func:`pipelines.integrity.verified_before`) is
    not hashed again, any other is hashed; a kept one that differs is written again too. A file written again must have the
    sha256 and size that the manifest records for it: it is then byte for byte the file that was validated when
    the version was first published, so it is not validated again. None (nothing published) when one differs:
    the caller publishes the version whole, with a new manifest."""
    timer = Timer()
    manifest = json.loads(manifest_bytes)
    expected = manifest["checksums"]["files"]
    published = warehouse.splits_root / version
    staged = _staged_folder(warehouse, version)
    try:
        kept = sorted(set(expected) - damaged)
        trusted = set()  # linked, and verified by this run's check with nothing changed since
        for rel in kept:
            (staged / rel).parent.mkdir(exist_ok=True)
            if own_file(published / rel, published):
                if verified_before(published / rel, expected[rel]):
                    trusted.add(rel)
                link_or_copy(published / rel, staged / rel)
            else:
                shutil.copyfile(published / rel, staged / rel)
        changed = {rel for rel in kept if rel not in trusted and file_checksum(staged / rel) != expected[rel]}
        for rel in changed:
            (staged / rel).unlink()
        rewrite = damaged | changed
        if rewrite:
            with connect(db_path, read_only=True) as con:
                _write_split_files(con, staged, rewrite, check=False)
        for rel in sorted(rewrite):
            if file_checksum(staged / rel) != expected[rel]:
                shutil.rmtree(staged, ignore_errors=True)
                return None
        (staged / "manifest.json").write_bytes(manifest_bytes)
    except BaseException:
        shutil.rmtree(staged, ignore_errors=True)
        raise
    warehouse.publish_splits(staged, version)
    notes = {f"written again: {rel}": 1 for rel in sorted(rewrite)}
    notes[f"kept as published: {len(expected) - len(rewrite)} of {len(expected)} files"] = 1
    for split in SPLITS:
        counts = manifest["splits"][split]
        notes.update({f"{split} samples": counts["samples"], f"{split} track rows": counts["track_rows"],
                      f"{split} vehicles": counts["vehicles"]})
    total = sum(manifest["splits"][split]["samples"] for split in SPLITS)
    return [StageReport("publish splits", f"splits/{version}", total, total, {}, notes, timer.seconds)]


def own_file(path: Path, folder: Path) -> bool:
    """True when ``path`` is a regular file whose only name is ``path`` and which lies inside ``folder`` (no
    symbolic link on the way out of it): a hard link to it then shares its inode with no file outside the
    warehouse (a user's own ``ln``/``cp -al`` copy, or a split folder linked in from elsewhere)."""
    try:
        st = path.lstat()
        inside = path.resolve(strict=True).is_relative_to(folder.resolve(strict=True))
    except OSError:
        return False
    return stat.S_ISREG(st.st_mode) and st.st_nlink == 1 and inside


def link_or_copy(source: Path, target: Path) -> None:
    """``target`` as a hard link to ``source`` (published files are never written in place, so the two names can
    share one file), or a copy where the file system has no hard links."""
    try:
        os.link(source, target)
    except OSError:
        shutil.copyfile(source, target)


def _table_checksums(con: duckdb.DuckDBPyConnection) -> dict[str, dict]:
    """:func:`pipelines.integrity.table_checksums` on a cursor of its own (it runs on a thread beside the readers)."""
    cursor = con.cursor()
    try:
        return table_checksums(cursor)
    finally:
        cursor.close()


def _vehicle_offsets_chain(parts: list[pl.DataFrame]) -> pl.DataFrame:
    """The per-dataset offsets of a split joined into one table whose row_start counts from the file start."""
    schema = {c: getattr(pl, t) for c, t in VEHICLE_COLUMNS.items()}
    if not parts:
        return pl.DataFrame(schema=schema)
    frame = pl.concat(parts)
    start = (pl.col("row_count").cast(pl.Int64).cum_sum() - pl.col("row_count")).alias("row_start")
    return frame.with_columns(start).select(list(VEHICLE_COLUMNS)).cast(schema)


def _check_samples_have_tracks(con: duckdb.DuckDBPyConnection, folder: Path) -> None:
    orphans = con.execute(
        sql_text("queries/publish_orphan_samples"),
        {"samples": str(folder / "samples.parquet"), "vehicles": str(folder / "vehicles.parquet")},
    ).fetchall()
    if orphans:
        raise StageError(f"{folder}/samples.parquet has vehicles missing from tracks: {orphans}")


def _check_disjoint(vehicle_keys: dict[str, pl.DataFrame]) -> None:
    shared = vehicles_in_one_split(vehicle_keys)
    if shared.height:
        raise StageError(f"vehicles in more than one split: {shared.head(5).rows()}")
