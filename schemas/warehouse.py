"""The warehouse folder: where every table and file lives, and how a writer publishes it.

Layout of ``<root>`` (generated output, never committed):

- ``ngsim.duckdb``: the ETL's tables (schemas ``raw``, ``staging``, ``features``, ``splits``), feet and frames.
- ``eval.duckdb``: the model side's tables (schema ``eval``: ``eval.runs``, ``eval.results``).
- ``splits/CURRENT``: the id of the published split version; ``splits/<version>/`` holds its Parquet files
  (see :mod:`schemas.splits` for the layout).
- ``manifests/<version>.json``: a copy of each kept split version's manifest, outside ``splits/``, so that
  ngsim.duckdb can still be checked against its table checksums when ``splits/`` is damaged or deleted.
- ``models/<run id>/``: checkpoints and configs of training runs; ``reports/``: evaluation tables and plots.
- ``.build/``: private work files of a writer in progress; anything left there after a crash is garbage.

Publishing protocol (why readers never block and never see half a table):
a published DuckDB file is never written in place. A writer takes the file's writer lock, copies the published
file into ``.build/``, works on the copy, checkpoints it, and moves it over the published name with one atomic
``rename``. A reader that opened the old file keeps reading the old snapshot; a reader that opens after the rename
sees the new one. A writer killed mid-way leaves the published file untouched.
"""

from __future__ import annotations

import ctypes
import errno
import fcntl
import json
import os
import re
import shutil
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import duckdb

# duckdb-cli on PyPI (1.5.x) reads storage up to v1.4.0; files created with it stay readable there.
STORAGE_VERSION = "v1.4.0"
SPLITS = ("train", "val", "test")
SPLIT_FILES = tuple(f"{split}/{name}" for split in SPLITS
                    for name in ("samples.parquet", "tracks.parquet", "vehicles.parquet"))
"""Every Parquet file of a split version (``splits/<version>/``), as its manifest's checksums name them."""


class WarehouseError(RuntimeError):
    """A warehouse that is missing, incomplete or busy; the message says which file and what to do."""


class WarehouseBusy(WarehouseError):
    """Another process holds the writer lock of a warehouse file."""


@dataclass(frozen=True)
class Warehouse:
    """One warehouse folder. All paths derive from ``root``."""

    root: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root).resolve())

    # -- paths ---------------------------------------------------------------------------------------
    @property
    def db_path(self) -> Path:
        return self.root / "ngsim.duckdb"

    @property
    def eval_db_path(self) -> Path:
        return self.root / "eval.duckdb"

    @property
    def build_dir(self) -> Path:
        return self.root / ".build"

    @property
    def splits_root(self) -> Path:
        return self.root / "splits"

    @property
    def manifests_root(self) -> Path:
        return self.root / "manifests"

    @property
    def models_dir(self) -> Path:
        return self.root / "models"

    @property
    def reports_dir(self) -> Path:
        return self.root / "reports"

    # -- writers -------------------------------------------------------------------------------------
    @contextmanager
    def lock(self, name: str, *, wait: bool) -> Iterator[None]:
        """Exclusive writer lock for the published file ``name``; ``wait=False`` fails fast if it is held."""
        self.build_dir.mkdir(parents=True, exist_ok=True)
        lock_path = self.build_dir / f"{name}.lock"
        with open(lock_path, "a+") as fh:
            try:
                fcntl.flock(fh, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
            except BlockingIOError:
                fh.seek(0)
                holder = fh.read().strip() or "unknown"
                raise WarehouseBusy(
                    f"{self.root / name} is being written by another process ({holder}); "
                    "wait for it to finish (only one writer at a time)"
                ) from None
            fh.seek(0)
            fh.truncate()
            fh.write(f"pid {os.getpid()}")
            fh.flush()
            try:
                yield
            finally:
                fh.seek(0)
                fh.truncate()
                fcntl.flock(fh, fcntl.LOCK_UN)

    @contextmanager
    def building(self, name: str = "ngsim.duckdb", *, wait: bool = False, fresh: bool = False) -> Iterator[Path]:
        """A private, writable copy of the published DuckDB file ``name`` (an empty database when ``fresh``, e.g.
        because the published one is damaged), published atomically on success.

        On an exception the copy is deleted and the published file stays as it was. Callers open their own
        short-lived connections on the yielded path and must close them before the block ends.
        """
        published = self.root / name
        with self.lock(name, wait=wait):
            self._sweep(name)
            work = self.build_dir / f"{name}.{os.getpid()}.{uuid.uuid4().hex[:8]}"
            if published.exists() and not fresh:
                shutil.copyfile(published, work)
            else:
                create_database(work)
            try:
                yield work
                checkpoint(work)
                os.replace(work, published)
                _fsync_dir(self.root)
            finally:
                for p in (work, work.with_name(work.name + ".wal")):
                    p.unlink(missing_ok=True)

    def _sweep(self, name: str) -> None:
        """Removes work files left by crashed writers (safe: we hold the writer lock)."""
        for p in self.build_dir.glob(f"{name}.*"):
            if not p.name.endswith(".lock"):
                if p.is_dir():
                    shutil.rmtree(p, ignore_errors=True)
                else:
                    p.unlink(missing_ok=True)

    # -- readers -------------------------------------------------------------------------------------
    def require(self, name: str = "ngsim.duckdb") -> Path:
        path = self.root / name
        if not self.root.is_dir():
            raise WarehouseError(f"warehouse folder {self.root} does not exist; run `ngsim etl` first")
        if not path.exists():
            raise WarehouseError(f"{path} does not exist; run `ngsim etl --warehouse {self.root}` first")
        return path

    def connect_read_only(self, name: str = "ngsim.duckdb") -> duckdb.DuckDBPyConnection:
        """A read-only connection to the published snapshot of ``name``. Keep it short-lived."""
        return duckdb.connect(str(self.require(name)), read_only=True)

    # -- splits (Parquet) ----------------------------------------------------------------------------
    def current_splits(self) -> Path:
        """Folder of the published split version (see :mod:`schemas.splits`)."""
        pointer = self.splits_root / "CURRENT"
        if not pointer.exists():
            raise WarehouseError(
                f"{pointer} does not exist: the warehouse {self.root} has no published splits; "
                f"run `ngsim etl --warehouse {self.root}` first"
            )
        try:
            name = pointer.read_bytes().decode("ascii").strip()
        except (OSError, UnicodeDecodeError) as exc:
            raise WarehouseError(f"{pointer} cannot be read as a split version name ({exc}); "
                                 f"`ngsim etl --warehouse {self.root}` publishes the splits again") from None
        if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_-]{0,127}", name):  # a plain folder name: no '..', no '/'
            raise WarehouseError(f"{pointer} is damaged: it holds {name[:40]!r}, expected the name of a split "
                                 f"version folder; `ngsim etl --warehouse {self.root}` publishes the splits again")
        folder = self.splits_root / name
        if not (folder / "manifest.json").is_file():
            raise WarehouseError(f"{folder}/manifest.json is missing: the split version named in {pointer} is "
                                 f"incomplete; `ngsim etl --warehouse {self.root}` publishes the splits again")
        return folder

    def splits_manifest(self) -> dict:
        path = self.current_splits() / "manifest.json"
        try:
            manifest = json.loads(path.read_bytes())
        except (OSError, ValueError) as exc:
            raise WarehouseError(f"{path} is damaged ({exc}); `ngsim etl --warehouse {self.root}` publishes the "
                                 "splits again") from None
        if not isinstance(manifest, dict):
            raise WarehouseError(f"{path} is damaged: expected a JSON object")
        return manifest

    def publish_splits(self, staged: Path, version: str, keep: int = 2) -> Path:
        """Moves a fully written split folder into place as ``splits/<version>`` and points CURRENT at it.

        ``staged`` must be on the warehouse's file system (write it under :attr:`build_dir`). Older versions
        beyond ``keep`` are removed; a reader holding an open Parquet file of one keeps its snapshot.
        """
        self.splits_root.mkdir(parents=True, exist_ok=True)
        self.manifests_root.mkdir(parents=True, exist_ok=True)
        copy = self.manifests_root / f".{version}.json.{uuid.uuid4().hex[:8]}"
        copy.write_bytes((Path(staged) / "manifest.json").read_bytes())
        os.replace(copy, self.manifests_root / f"{version}.json")
        target = self.splits_root / version
        if not target.exists():
            os.replace(staged, target)
        elif exchange(staged, target):  # the same version written again (damaged splits): swapped in one step
            remove_path(Path(staged), ignore_errors=True)  # now the old folder (a symbolic link: never followed)
        else:  # no atomic exchange here: the old folder leaves, the new one comes, the old one back on failure
            replaced = self.build_dir / f"{Path(staged).name}.replaced.{uuid.uuid4().hex[:8]}"
            os.replace(target, replaced)
            try:
                os.replace(staged, target)
            except BaseException:
                os.replace(replaced, target)
                raise
            shutil.rmtree(replaced, ignore_errors=True)
        tmp = self.splits_root / f".CURRENT.{uuid.uuid4().hex[:8]}"
        tmp.write_text(version + "\n")
        os.replace(tmp, self.splits_root / "CURRENT")
        _fsync_dir(self.splits_root)
        versions = sorted(
            (p for p in self.splits_root.iterdir() if p.is_dir() and p.name != version),
            key=lambda p: p.stat().st_mtime,
            reverse=True,
        )
        for old in versions[max(0, keep - 1):]:
            shutil.rmtree(old, ignore_errors=True)
        copies = sorted(self.manifests_root.glob("*.json"), key=lambda p: p.stat().st_mtime, reverse=True)
        for old in copies[keep:]:
            old.unlink(missing_ok=True)
        return target

    def sweep_staged_splits(self) -> None:
        """Removes split folders left in :attr:`build_dir` by a crashed publish (``splits-*``: staged or replaced
        ones); the caller holds the writer lock of ngsim.duckdb."""
        for p in self.build_dir.glob("splits-*"):
            remove_path(p, ignore_errors=True)


_AT_FDCWD = -100
_RENAME_EXCHANGE = 2


def exchange(a: Path, b: Path) -> bool:
    """Swaps the paths ``a`` and ``b`` in one atomic step (Linux ``renameat2`` with ``RENAME_EXCHANGE``): a
    reader sees one or the other, never neither. False where the system or file system cannot do it."""
    try:
        renameat2 = ctypes.CDLL(None, use_errno=True).renameat2
    except (OSError, AttributeError):
        return False
    renameat2.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    if renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    code = ctypes.get_errno()
    if code in (errno.ENOSYS, errno.EINVAL, errno.EOPNOTSUPP):
        return False
    raise OSError(code, os.strerror(code), str(b))


def remove_path(path: Path, ignore_errors: bool = False) -> None:
    """Removes whatever is at ``path`` without following a symbolic link: a link or a file is unlinked, a real
    folder removed with its contents (errors ignored when ``ignore_errors``); nothing there is fine."""
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=ignore_errors)
    else:
        path.unlink(missing_ok=True)


def create_database(path: Path) -> None:
    """Creates an empty DuckDB file in the storage version that the PyPI CLI can also open."""
    con = duckdb.connect()
    try:
        con.execute(f"ATTACH '{path}' AS fresh (STORAGE_VERSION '{STORAGE_VERSION}')")
        con.execute("DETACH fresh")
    finally:
        con.close()


def checkpoint(path: Path) -> None:
    """Folds any write-ahead log into the file so that a single file is published."""
    con = duckdb.connect(str(path))
    try:
        con.execute("CHECKPOINT")
    finally:
        con.close()


def _fsync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
