"""The published warehouse carries its own checksums, and says where its data came from.

The manifest of every published split version (``splits/<version>/manifest.json``) gets three blocks, written
by the publish step (:func:`manifest_fields`):

- ``checksums``: ``{"files": {"<split>/<name>.parquet": {"sha256", "bytes"}}, "tables": {"<schema>.<table>":
  {"rows", "hash"}}}``: the sha256 of every published Parquet file, and a content hash of every table of
  ``ngsim.duckdb`` (the ``meta`` schema excepted: it records the run itself). A table's hash is the row count
  and the sum of DuckDB's 64-bit ``hash()`` of each row's columns: it changes when a row is deleted, added or
  altered, whatever the file's page layout, and costs about 0.1 s per 2 M rows. It detects damage; it is not a
  cryptographic seal against someone forging rows on purpose.
- ``datasets``: the datasets present in raw.trajectories (id, location, period, rows).
- ``provenance``: ``{"source": "simulator" | "real", "simulator": {"seed", "minutes", "version"} | null,
  "files": [{"name", "sha256", "bytes"}]}``. The source is "simulator" only when every ingested file's sha256
  equals the one that `ngsim synth` recorded for it in the raw folder's hidden sidecar ``.ngsim-synth.json``.

:func:`verify_warehouse` compares a warehouse with its manifest and names each problem; `ngsim check` prints
them, and `ngsim etl` asks :func:`database_problems` before it trusts a skip (a damaged ``ngsim.duckdb`` is
rebuilt from the raw files, damaged splits are published again).
"""

from __future__ import annotations

import json
import os
import re
import stat
from dataclasses import dataclass, field
from pathlib import Path

import duckdb
import typer

from pipelines.ingest import file_sha256
from pipelines.layouts import IngestError
from pipelines.report import StageReport
from pipelines.stages.common import connect, sql_text, table_exists
from schemas.raw import DATASETS
from schemas.warehouse import SPLIT_FILES, SPLITS, Warehouse, WarehouseError

SIDECAR = ".ngsim-synth.json"
"""Written by `ngsim synth` into the raw folder: generator, version, seed, minutes, format, noise, files."""
PROVENANCE_TABLE = "meta.provenance"
"""One row (``provenance`` JSON) recorded by the ETL after ingestion, read by the publish step."""
INTEGRITY_SQL = ("meta/provenance",)
"""The DDL this module runs (``sql/meta/provenance.sql``); it versions the ingest step with this module."""
UNCHECKED_SCHEMAS = ("meta",)
META_TABLE = "meta.step_keys"
"""Where the ETL records each completed step's key (pipelines.etl); the publish step's key starts with the
data version of the splits published with this database."""
PUBLISH = "publish splits"
"""The name of the ETL's publish step."""
DATA_VERSION_CHARS = 16
"""A data version is the first this many hex digits of the publish step's key."""
VERSION_PATTERN = re.compile(f"[0-9a-f]{{{DATA_VERSION_CHARS}}}")
"""What a publish writes as a data version (and so the only folder names under splits/ it reads)."""
VERIFY_STAGE = "verify published warehouse"
PUBLISHED_SAMPLES = {"train": 5_922_867, "val": 859_769, "test": 1_505_756}
"""Sample counts of the CS-LSTM preprocessing of the six FHWA US-101/I-80 files, as reported by the MIAT paper
(Raskoti et al. 2025, §IV-A; the STA-LSTM test attention dump has the same 1,505,756 rows): a real warehouse of
the reference protocol built from those files must match them."""
DATASETS_STAGE = "datasets present"


class DatasetsMissing(IngestError):
    """A run that would publish fewer datasets than six, or than the published warehouse has."""


def _quote(name: str) -> str:
    return '"' + name.replace('"', '""') + '"'


# -- what the manifest records ---------------------------------------------------------------------------
def table_checksums(con: duckdb.DuckDBPyConnection) -> dict[str, dict]:
    """``{"schema.table": {"rows", "hash"}}`` of every base table of the connection's database (not views),
    the :data:`UNCHECKED_SCHEMAS` excepted."""
    tables = con.execute(sql_text("queries/catalog_tables")).fetchall()
    out = {}
    for schema, table in tables:
        if schema in UNCHECKED_SCHEMAS:
            continue
        cols = [c for c, _ in con.execute(sql_text("queries/table_columns"),
                                          {"schema": schema, "table": table}).fetchall()]
        rows, total = con.execute(
            f"select count(*), coalesce(sum(hash({', '.join(map(_quote, cols))})::hugeint), 0)::varchar "
            f"from {_quote(schema)}.{_quote(table)}").fetchall()[0]
        out[f"{schema}.{table}"] = {"rows": int(rows), "hash": str(total)}
    return out


_VERIFIED: dict[tuple, str] = {}
"""sha256 of the published split files :func:`file_problem` found as their manifest records them, by
:func:`_identity`: the split repair takes such a file as verified, without hashing it again, when its identity is
unchanged just before it links it into the version it publishes (:func:`verified_before`). Emptied by each run's
check of the published files (:func:`published_damage`); an entry stays true as long as its identity holds."""


def _identity(st: os.stat_result) -> tuple:
    """What identifies one version of a file's content: device, inode, size, mtime and ctime (ns). On a local
    file system any write changes the ctime, and so does setting the mtime back (``touch -r``, ``os.utime``); no
    user command sets the ctime back. Not covered: a write in the instant between the check
    (:func:`verified_before`) and the link that follows it, and file systems whose ctime is not maintained or
    whose attributes are served from a cache (some network and FUSE/SMB mounts; NFS may serve cached attributes
    for up to ``acregmax`` after another client's write): there a changed file can keep its identity. ``st``:
    the file's ``lstat()``."""
    return st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns


def verified_before(path: Path, want: dict) -> bool:
    """True when ``path`` is a file verified (:func:`file_problem`) with the sha256 and size of ``want`` and not
    changed since (the same :func:`_identity`: a hard link to it changes its ctime, so ask before linking)."""
    try:
        identity = _identity(path.lstat())
    except OSError:
        return False
    return _VERIFIED.get(identity) == want.get("sha256") and identity[2] == want.get("bytes")


def file_checksum(path: Path) -> dict:
    """``{"sha256", "bytes"}`` of one file, as the manifest records each Parquet file."""
    return {"sha256": file_sha256(path), "bytes": path.stat().st_size}


def file_checksums(folder: Path) -> dict[str, dict]:
    """``{"<relative path>": {"sha256", "bytes"}}`` of every Parquet file under a split folder."""
    return {str(p.relative_to(folder)): file_checksum(p) for p in sorted(folder.rglob("*.parquet"))}


def datasets_present(con: duckdb.DuckDBPyConnection) -> list[dict]:
    rows = con.execute(sql_text("queries/datasets_present")).fetchall()
    return [{"id": int(ds), "location": DATASETS[ds][0], "period": DATASETS[ds][1], "rows": int(n)}
            for ds, n in rows if ds in DATASETS]


def read_sidecar(raw_dir: Path) -> dict | None:
    """The simulator's sidecar of a raw folder, or None when there is none or it is not a JSON object."""
    path = Path(raw_dir) / SIDECAR
    try:
        data = json.loads(path.read_bytes())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def provenance(files: list[tuple[str, str, int]], sidecar: dict | None) -> dict:
    """The manifest's provenance block for the ingested ``files`` (name, sha256, bytes) and the sidecar."""
    listed = sidecar.get("files") if isinstance(sidecar, dict) else None
    simulated = (isinstance(listed, dict) and bool(files)
                 and all(listed.get(name) == sha for name, sha, _ in files))
    simulator = None
    if simulated:
        simulator = {"seed": sidecar.get("seed"), "minutes": sidecar.get("minutes"),
                     "version": sidecar.get("version")}
    return {"source": "simulator" if simulated else "real", "simulator": simulator,
            "files": [{"name": n, "sha256": s, "bytes": int(b)} for n, s, b in sorted(files)]}


def record_provenance(db_path: Path, raw_dir: Path) -> dict:
    """Writes :data:`PROVENANCE_TABLE` into the build copy ``db_path`` from raw.ingest_log and the raw folder's
    sidecar; returns the block."""
    with connect(db_path) as con:
        files = con.execute(sql_text("queries/ingested_files")).fetchall()
        block = provenance(files, read_sidecar(raw_dir))
        con.execute(sql_text(INTEGRITY_SQL[0]))
        con.execute(f"insert into {PROVENANCE_TABLE} values (?)", [json.dumps(block, sort_keys=True)])
    return block


def manifest_fields(con: duckdb.DuckDBPyConnection, staged: Path, tables: dict[str, dict]) -> dict:
    """``checksums``, ``datasets`` and ``provenance`` of a split version being published: ``con`` is the
    build copy of ngsim.duckdb (its tables final), ``staged`` the split folder with every Parquet file
    written; ``tables``: :func:`table_checksums` of ``con`` (the caller computes them while the splits are written)."""
    have = {f"{s}.{t}" for s, t in con.execute(sql_text("queries/catalog_tables")).fetchall()}
    block = None
    if PROVENANCE_TABLE in have:
        rows = con.execute(sql_text("queries/provenance")).fetchall()
        block = json.loads(rows[0][0]) if rows else None
    if block is None:  # a sequence that did not record it: the files, with no sidecar to vouch for them
        files = con.execute(sql_text("queries/ingested_files")).fetchall()
        block = provenance(files, None)
    return {"checksums": {"files": file_checksums(staged), "tables": tables},
            "datasets": datasets_present(con), "provenance": block}


# -- verification ----------------------------------------------------------------------------------------
@dataclass
class CheckReport:
    """What `ngsim check` found: ``problems`` name what is wrong (empty = the warehouse matches its manifest),
    ``checked`` what was verified."""

    warehouse: Path
    problems: list[str] = field(default_factory=list)
    checked: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    benchmark: list[str] = field(default_factory=list)
    """How a real warehouse's sample counts differ from :data:`PUBLISHED_SAMPLES` (empty = they match or were
    not compared; :attr:`notes` says which)."""

    @property
    def ok(self) -> bool:
        return not self.problems


def verify_splits(folder: Path, manifest: dict | None = None) -> list[str]:
    """What is wrong with a published split folder against its manifest's file checksums (empty when all
    match; a manifest without checksums is checked for presence of the files only). The version folder and each
    split folder must be real folders: a symbolic link (to copies elsewhere, say) is damage."""
    folder = Path(folder)
    if why := folder_problem(folder):
        return [why]
    if manifest is None:
        try:
            manifest = json.loads((folder / "manifest.json").read_bytes())
        except (OSError, ValueError) as exc:
            return [f"{folder / 'manifest.json'} is unreadable ({exc})"]
    if why := manifest_problem(manifest):
        return [f"{folder / 'manifest.json'} is damaged: {why}"]
    not_folders = _split_folders_not_folders(folder)
    problems = list(not_folders.values())
    expected = manifest.get("checksums", {}).get("files")
    if expected is None:  # an older manifest: the files' presence only
        return problems + [f"{folder / rel} is missing" for rel in SPLIT_FILES
                           if Path(rel).parts[0] not in not_folders and not (folder / rel).is_file()]
    problems += [why for rel, want in sorted(expected.items())
                 if Path(rel).parts[0] not in not_folders and (why := file_problem(folder / rel, want))]
    for path in sorted(folder.rglob("*.parquet")):
        rel = path.relative_to(folder)
        if rel.parts[0] not in not_folders and str(rel) not in expected:
            problems.append(f"{path} is not in the manifest")
    return problems


def _split_folders_not_folders(folder: Path) -> dict[str, str]:
    """{split: what is wrong} for each split folder of version folder ``folder`` that is there (as anything,
    a broken link included) but is not a real folder. A missing one is left out: its files are reported
    missing one by one."""
    return {split: why for split in SPLITS
            if os.path.lexists(folder / split) and (why := folder_problem(folder / split))}


def folder_problem(path: Path) -> str | None:
    """What is wrong with a folder of a published split version: it must be a real folder, not a symbolic link
    (whose files would live elsewhere) or a file; None when it is one."""
    try:
        st = path.lstat()
    except OSError:
        return f"{path} is missing"
    if stat.S_ISLNK(st.st_mode):
        return f"{path} is not a folder (a symbolic link)"
    if not stat.S_ISDIR(st.st_mode):
        return f"{path} is not a folder"
    return None


def file_problem(path: Path, want: dict, contents: bool = True) -> str | None:
    """What is wrong with one published file against its manifest entry ``want`` (``{"sha256", "bytes"}``);
    None when it matches. ``contents=False``: its type and size only (no hashing)."""
    try:
        st = path.lstat()
    except OSError:
        return f"{path} is missing"
    if not stat.S_ISREG(st.st_mode):
        return f"{path} is not a regular file"
    if st.st_size != want.get("bytes"):
        return f"{path} has {st.st_size:,} bytes, the manifest says {want.get('bytes'):,}"
    if contents:
        identity = _identity(st)
        if file_sha256(path) != want.get("sha256"):
            return f"{path}: its sha256 differs from the manifest's (the file was changed)"
        if _identity(path.lstat()) == identity:  # not written while it was read
            _VERIFIED[identity] = want["sha256"]
    return None


def split_repair(wh: Warehouse, version: str) -> tuple[bytes, set[str]] | None:
    """(the manifest's bytes, the files of :data:`schemas.warehouse.SPLIT_FILES` to write again) when the only
    damage of split version ``version`` is in its Parquet files: ``splits/CURRENT`` names it, its folder is a real
    folder, and its ``manifest.json`` is byte for byte the copy kept in ``manifests/`` and lists the nine files with
    checksums. None when the version must be published whole (a damaged pointer or manifest, another version
    published). The files named are those missing, of another type or size, or in a split folder that is not a
    real folder; their contents are not hashed here: :func:`pipelines.publish.repair_outputs` hashes every file
    it keeps once after staging it, except a hard-linked one that this run's check hashed and whose identity
    (device, inode, size, mtime, ctime: :func:`verified_before`) is unchanged just before the link, and writes
    again those that differ."""
    try:
        folder = wh.current_splits()
        manifest_bytes = (folder / "manifest.json").read_bytes()
        kept = (wh.manifests_root / f"{version}.json").read_bytes()
    except (WarehouseError, OSError):
        return None
    if folder.name != version or manifest_bytes != kept or folder_problem(folder):
        return None
    try:
        manifest = json.loads(manifest_bytes)
    except ValueError:
        return None
    if manifest_problem(manifest) or manifest.get("data_version") != version:
        return None
    files = manifest.get("checksums", {}).get("files")
    counts = ("samples", "track_rows", "vehicles")
    if (files is None or set(files) != set(SPLIT_FILES)
            or not all(type(manifest["splits"].get(s, {}).get(c)) is int for s in SPLITS for c in counts)):
        return None
    not_folders = _split_folders_not_folders(folder)
    return manifest_bytes, {rel for rel, want in files.items()
                            if Path(rel).parts[0] in not_folders or file_problem(folder / rel, want, False)}


def database_problems(db_path: Path, manifest: dict | None) -> list[str]:
    """What is wrong with a published ngsim.duckdb against the manifest's table checksums (empty when it opens
    and every recorded table matches; only the opening is checked when the manifest records none)."""
    db_path = Path(db_path)
    try:
        con = duckdb.connect(str(db_path), read_only=True)
    except duckdb.Error as exc:
        return [f"{db_path} cannot be opened as a DuckDB database ({str(exc).splitlines()[0]})"]
    try:
        expected = (manifest or {}).get("checksums", {}).get("tables")
        if expected is None:
            return []
        try:
            got = table_checksums(con)
        except duckdb.Error as exc:
            return [f"{db_path} cannot be read ({str(exc).splitlines()[0]})"]
    finally:
        con.close()
    problems = []
    for table, want in sorted(expected.items()):
        have = got.get(table)
        if have is None:
            problems.append(f"{db_path}: table {table} is missing")
        elif have["rows"] != want.get("rows"):
            problems.append(f"{db_path}: table {table} has {have['rows']:,} rows, the manifest says "
                            f"{want.get('rows'):,}")
        elif have["hash"] != want.get("hash"):
            problems.append(f"{db_path}: table {table} has the recorded row count but other contents")
    for table in sorted(set(got) - set(expected)):
        problems.append(f"{db_path}: table {table} is not in the manifest")
    return problems


def published_manifest(wh: Warehouse) -> tuple[dict | None, str | None]:
    """(manifest of the published split version, None) or (None, why it cannot be read): a manifest with a
    field of the wrong type (:func:`manifest_problem`) is damaged like an unreadable one."""
    try:
        manifest = wh.splits_manifest()
    except WarehouseError as exc:
        return None, str(exc)
    if why := manifest_problem(manifest):
        path = wh.current_splits() / "manifest.json"
        return None, f"{path} is damaged: {why}; `ngsim etl --warehouse {wh.root}` publishes the splits again"
    return manifest, None


def manifest_problem(manifest: object) -> str | None:
    """Why a parsed manifest.json is not one a publish writes, field by field it reads (None when each field
    present has its type; older manifests lack some): data_version a string; checksums an object of "files"
    (path -> {"sha256" string, "bytes" integer}) and "tables" (name -> {"rows" integer, "hash" string}); splits
    an object of objects; datasets a list of objects with an integer "id"; provenance an object or null."""
    if not isinstance(manifest, dict):
        return "expected a JSON object"
    if not isinstance(manifest.get("data_version", ""), str):
        return "data_version is not a string"
    checksums = manifest.get("checksums", {})
    if not isinstance(checksums, dict):
        return "checksums is not an object"
    if "checksums" in manifest:
        for kind, fields in (("files", {"sha256": str, "bytes": int}), ("tables", {"rows": int, "hash": str})):
            entries = checksums.get(kind)
            if not isinstance(entries, dict):
                return f"checksums.{kind} is not an object"
            for name, entry in entries.items():
                if not (isinstance(entry, dict) and all(type(entry.get(f)) is t for f, t in fields.items())):
                    return (f"checksums.{kind}[{name!r}] is not an object of "
                            + ", ".join(f"{f} ({t.__name__})" for f, t in fields.items()))
    splits = manifest.get("splits", {})
    if not isinstance(splits, dict) or not all(isinstance(v, dict) for v in splits.values()):
        return "splits is not an object of objects"
    datasets = manifest.get("datasets", [])
    if not isinstance(datasets, list) or not all(isinstance(d, dict) and type(d.get("id")) is int for d in datasets):
        return "datasets is not a list of objects with an integer id"
    if not isinstance(manifest.get("provenance"), (dict, type(None))):
        return "provenance is not an object"
    return None


def verify_warehouse(warehouse_dir: Path) -> CheckReport:
    """Every check `ngsim check` makes: the folder, the splits pointer, the manifest, each Parquet file's sha256,
    each table of ngsim.duckdb against its recorded content hash, eval.duckdb opening read-only."""
    wh = Warehouse(Path(warehouse_dir))
    report = CheckReport(wh.root)
    if not wh.root.is_dir():
        report.problems.append(f"warehouse folder {wh.root} does not exist; run `ngsim etl --warehouse {wh.root}`")
        return report
    manifest, why = published_manifest(wh)
    if manifest is None:
        report.problems.append(why)
    else:
        folder = wh.current_splits()
        problems = verify_splits(folder, manifest)
        report.problems += problems
        if "checksums" not in manifest:
            report.notes.append(f"{folder}/manifest.json records no checksums (written before they existed); "
                                "only the files' presence and the database's opening were checked")
        else:
            report.checked.append(f"{len(manifest['checksums']['files'])} Parquet files of {folder.name} (sha256)")
        present = [d["id"] for d in manifest.get("datasets", [])]
        if "datasets" in manifest and sorted(present) != sorted(DATASETS):
            missing = [f"{ds} ({' '.join(DATASETS[ds][:2])})" for ds in DATASETS if ds not in present]
            report.notes.append(f"the published splits hold {len(present)} of the 6 datasets; missing: "
                                + ", ".join(missing))
        compare_published_counts(manifest, report)
    if not wh.db_path.exists():
        report.problems.append(f"{wh.db_path} is missing")
    else:
        older, problems = database_damage(wh, manifest)
        if older:
            report.problems.append(
                f"{wh.db_path} holds data version {older}, the published splits {manifest['data_version']}: a run "
                f"was stopped while publishing; `ngsim etl --warehouse {wh.root}` finishes it")
        report.problems += problems
        if manifest and "checksums" in manifest and not problems:
            report.checked.append(f"{len(manifest['checksums']['tables'])} tables of {wh.db_path.name} (content hash)")
    if wh.eval_db_path.exists():
        try:
            duckdb.connect(str(wh.eval_db_path), read_only=True).close()
            report.checked.append(f"{wh.eval_db_path.name} opens read-only")
        except duckdb.Error as exc:
            report.problems.append(f"{wh.eval_db_path} cannot be opened ({str(exc).splitlines()[0]})")
    return report


def compare_published_counts(manifest: dict, report: CheckReport) -> None:
    """Compares a real warehouse's published sample counts with :data:`PUBLISHED_SAMPLES`: each match goes to
    ``report.checked``, each difference (with its direction) to ``report.benchmark``; a warehouse the counts do
    not apply to (simulated, another protocol, fewer than six datasets) gets a note saying why it was not
    compared."""
    published = ", ".join(f"{s} {n:,}" for s, n in PUBLISHED_SAMPLES.items())
    source = (manifest.get("provenance") or {}).get("source")
    present = sorted(d.get("id") for d in manifest.get("datasets", []) if isinstance(d, dict))
    why_not = None
    if source != "real":
        why_not = ("the data are simulated (manifest provenance.source = 'simulator')" if source == "simulator"
                   else "the manifest records no provenance (published before it was recorded)")
    elif manifest.get("protocol") != "reference":
        why_not = f"the split protocol is {manifest.get('protocol')!r}, not 'reference'"
    elif "datasets" in manifest and present != sorted(DATASETS):
        why_not = f"the warehouse holds {len(present)} of the 6 datasets"
    if why_not:
        report.notes.append(f"sample counts not compared with the published FHWA ones ({published}): {why_not}")
        return
    for split, want in PUBLISHED_SAMPLES.items():
        have = ((manifest.get("splits") or {}).get(split) or {}).get("samples")
        if not isinstance(have, int):
            report.benchmark.append(f"{split}: the manifest records no sample count (published: {want:,})")
        elif have == want:
            report.checked.append(f"{split}: {have:,} samples, as published for the FHWA files")
        else:
            way = "more" if have > want else "fewer"
            report.benchmark.append(f"{split}: {have:,} samples, {abs(have - want):,} {way} than the published "
                                    f"{want:,} ({(have - want) / want:+.3%})")


def published_damage(wh: Warehouse) -> tuple[list[str], list[str]]:
    """(problems of ngsim.duckdb, problems of the published splits) against the manifest, before a run
    trusts any skip; both empty for a sound warehouse, and for one that has never been published."""
    _VERIFIED.clear()
    if not wh.db_path.exists() and not (wh.splits_root / "CURRENT").exists():
        return [], []
    manifest, why = published_manifest(wh)
    splits = [why] if manifest is None else verify_splits(wh.current_splits(), manifest)
    database = []
    if wh.db_path.exists():
        _, database = database_damage(wh, manifest)  # an interrupted publish is not damage: this run finishes it
    return database, splits


def database_reference(wh: Warehouse, manifest: dict) -> tuple[str | None, dict]:
    """(the interrupted publish's data version or None, the manifest whose table checksums ngsim.duckdb must match).

    The database is checked against the manifest of the version it records only when that is a well-formed
    version whose kept manifest has table checksums; a made-up or forgotten version (the ``meta`` schema itself is
    not checksummed) is checked against the published manifest, so a tampered database is still damage."""
    older = interrupted_publish(wh.db_path, manifest)
    if older:
        previous = _with_table_checksums(version_manifest(wh, older))
        if previous is not None:
            return older, previous
    return None, manifest


def database_damage(wh: Warehouse, manifest: dict | None) -> tuple[str | None, list[str]]:
    """(the interrupted publish's data version or None, what is wrong with ngsim.duckdb).

    When the published manifest cannot be read (a damaged ``splits/``, or none), the kept manifest of the version
    the database records is the reference (``splits/<version>/manifest.json``, else the copy in ``manifests/``).
    A database that records a published data version of which no manifest with table checksums is left cannot be
    verified: that is damage too (it is rebuilt from the raw files, never published from)."""
    if manifest is not None:
        older, against = database_reference(wh, manifest)
        return older, database_problems(wh.db_path, against)
    own = recorded_version(wh.db_path)
    kept = _with_table_checksums(version_manifest(wh, own)) if own else None
    if own and kept is None:
        return None, [f"{wh.db_path} records data version {own}, but no manifest of that version is left "
                      f"(splits/{own}/manifest.json, manifests/{own}.json) to check its tables against"]
    return None, database_problems(wh.db_path, kept)


def _with_table_checksums(manifest: dict | None) -> dict | None:
    """``manifest`` when it holds table checksums to check ngsim.duckdb against, else None."""
    if manifest is not None and manifest.get("checksums", {}).get("tables") is not None:
        return manifest
    return None


def recorded_version(db_path: Path) -> str | None:
    """The data version the publish step recorded in ``db_path`` (meta.step_keys), when it is one a publish
    writes; None for none, an unreadable file or a made-up value."""
    try:
        with connect(db_path, read_only=True) as con:
            if not table_exists(con, META_TABLE):
                return None
            rows = con.execute(sql_text("queries/step_record"), {"step": PUBLISH}).fetchall()
    except duckdb.Error:
        return None  # an unreadable file: database_problems names it
    version = rows[0][0][:DATA_VERSION_CHARS] if rows and isinstance(rows[0][0], str) else None
    return version if version is not None and VERSION_PATTERN.fullmatch(version) else None


def interrupted_publish(db_path: Path, manifest: dict | None) -> str | None:
    """The data version ``db_path`` records when it differs from the published ``manifest``'s, else None.

    A run stopped after ``splits/CURRENT`` switched to its new splits and before its ngsim.duckdb was renamed
    into place leaves the new splits beside the previous, intact database; that database then records the
    data version it was published with, not the manifest's. The next run builds from it and publishes again."""
    if not isinstance(manifest, dict) or "data_version" not in manifest:
        return None
    version = recorded_version(db_path)
    return version if version is not None and version != manifest["data_version"] else None


def version_manifest(wh: Warehouse, version: str) -> dict | None:
    """The manifest of split version ``version`` if it is still kept (the last two are): its split folder's,
    else the copy in ``manifests/`` (schemas.warehouse); None when neither can be read."""
    if not VERSION_PATTERN.fullmatch(version):
        return None  # never a path outside splits/
    for path in (wh.splits_root / version / "manifest.json", wh.manifests_root / f"{version}.json"):
        try:
            manifest = json.loads(path.read_bytes())
        except (OSError, ValueError):
            continue
        if manifest_problem(manifest) is None:
            return manifest
    return None


def datasets_report(db_path: Path) -> StageReport:
    """The report row naming each dataset present in raw.trajectories of ``db_path`` with its rows."""
    with connect(db_path, read_only=True) as con:
        present = datasets_present(con)
    total = sum(d["rows"] for d in present)
    notes = {f"dataset {d['id']} ({d['location']} {d['period']}) rows": d["rows"] for d in present}
    missing = [ds for ds in DATASETS if ds not in {d["id"] for d in present}]
    if missing:
        notes[f"datasets missing: {', '.join(map(str, missing))}"] = len(missing)
    return StageReport(DATASETS_STAGE, "raw.trajectories", total, total, {}, notes)


def damage_report(database: list[str], splits: list[str]) -> StageReport:
    """The report row that says what a run found damaged and rebuilds."""
    notes = {f"damaged, rebuilt from the raw files: {p}": 1 for p in database}
    notes.update({f"damaged, published again: {p}": 1 for p in splits})
    return StageReport(VERIFY_STAGE, "ngsim.duckdb, splits/", len(notes), 0, {}, notes)


def check_datasets(db_path: Path, wh: Warehouse, allow_partial: bool) -> None:
    """DatasetsMissing when the build copy ``db_path`` (after ingestion) holds fewer than the six datasets or
    drops one the published warehouse has, unless ``allow_partial``."""
    if allow_partial:
        return
    with connect(db_path, read_only=True) as con:
        present = {d["id"] for d in datasets_present(con)}
    manifest, _ = published_manifest(wh)
    published = {d["id"] for d in (manifest or {}).get("datasets", []) if isinstance(d, dict) and "id" in d}
    dropped = sorted(published - present)
    missing = sorted(set(DATASETS) - present)
    if not dropped and not missing:
        return
    def names(ids: list[int]) -> str:
        return ", ".join(f"{ds} ({DATASETS[ds][0]} {DATASETS[ds][1]}, {DATASETS[ds][2]})" for ds in ids)
    what = (f"would drop dataset(s) {names(dropped)} that the published warehouse {wh.root} holds"
            if dropped else f"would publish {len(present)} of the 6 datasets; missing: {names(missing)}")
    raise DatasetsMissing(f"the raw files {what}; put the missing files back in the raw folder, or pass "
                          "--allow-partial to publish the datasets present (the manifest records which)")


def check_command(warehouse: Path, require_published: bool = False) -> CheckReport:
    """`ngsim check --warehouse DIR [--require-published]`: prints what was verified, every problem, and how a
    real warehouse's sample counts differ from the published ones; exit 1 when there is a problem (and, with
    ``require_published``, when the counts differ or could not be compared)."""
    report = verify_warehouse(warehouse)
    for line in report.checked:
        typer.echo(f"ok: {line}")
    for line in report.notes:
        typer.echo(f"note: {line}")
    for line in report.problems:
        typer.echo(f"DAMAGED: {line}", err=True)
    for line in report.benchmark:
        typer.echo(f"DIFFERS: {line}", err=True)
    if report.problems:
        typer.echo(f"{len(report.problems)} problem(s) in {report.warehouse}; `ngsim etl --warehouse "
                   f"{report.warehouse}` rebuilds what is damaged from the raw files", err=True)
        raise typer.Exit(1)
    if report.benchmark:
        typer.echo(f"warehouse {report.warehouse} matches its manifest, but its sample counts are not the "
                   "published benchmark's (check the raw files: all six FHWA files, whole, unedited)", err=True)
        if require_published:
            raise typer.Exit(1)
        return report
    compared = any(line.endswith("as published for the FHWA files") for line in report.checked)
    if require_published and not compared:
        typer.echo(f"--require-published: the sample counts of {report.warehouse} were not compared with the "
                   "published ones (see the note above)", err=True)
        raise typer.Exit(1)
    typer.echo(f"warehouse {report.warehouse} matches its manifest"
               + (" and the published sample counts" if compared else ""))
    return report
