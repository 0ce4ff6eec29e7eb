"""`ngsim download`: fetch the real US-101 and I-80 data into a raw folder, resumably and verified.

Two sources, both of the US DOT dataset "Next Generation Simulation (NGSIM) Vehicle Trajectories and Supporting
Data" (data.transportation.gov dataset 8ect-6jqj, doi:10.21949/1504477):

- ``fhwa``: the two per-location attachments ``US-101-LosAngeles-CA.zip`` and ``I-80-Emeryville-CA.zip``; the six
  FHWA ``trajectories-*.txt`` files (the input of the reference ``preprocess_data.m``) are extracted from them,
  nested zips included. The ``.csv`` copies inside the zips are not used: public audits found them cut at
  1,048,575 rows, Excel's limit.
- ``datagov``: the dataset's CSV API (Socrata SODA), filtered to ``location='us-101'`` and ``location='i-80'``,
  one combined-layout CSV per freeway (25 columns in the order of ``schemas.raw.DATAGOV_HEADER``).

Every transfer goes to ``NAME.part`` first and is resumed with an HTTP ``Range`` request after an interruption
(a server that ignores ``Range`` makes it start again from byte 0). A finished file is checked against the size
and SHA-256 published for it, where known, and then renamed into place; its size and SHA-256 are recorded in
``RAW/.ngsim-download.json`` (a hidden file: the ingest does not read it), so a re-run skips every file whose
bytes still match. Archives are kept under ``RAW/.downloads/`` (a hidden folder) and the extracted ``.txt``
files go to ``RAW/``. ``ngsim etl --raw RAW`` then reads either layout.

Errors (HTTP status, a transfer cut short, a size or checksum mismatch, a missing member) are raised as
``DownloadError`` with the file, the URL and what was expected; the CLI prints them without a traceback.
"""

from __future__ import annotations

import hashlib
import http.client
import json
import os
import socket
import urllib.error
import urllib.request
import zipfile
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable, Iterator
from urllib.parse import quote, urlencode, urlparse

from rich.console import Console
from rich.progress import BarColumn, DownloadColumn, Progress, TextColumn, TimeRemainingColumn, TransferSpeedColumn

from pipelines.ingest import file_sha256
from schemas.raw import DATAGOV_HEADER

MANIFEST_NAME = ".ngsim-download.json"
ARCHIVE_FOLDER = ".downloads"
CHUNK_BYTES = 1 << 20
TIMEOUT_S = 60.0

DATASET_PAGE = "https://data.transportation.gov/d/8ect-6jqj"
_ATTACHMENT = "https://data.transportation.gov/api/views/8ect-6jqj/files/{asset}?download=true&filename={name}"
SODA_CSV = "https://data.transportation.gov/resource/8ect-6jqj.csv"


class DownloadError(RuntimeError):
    """A download that cannot complete; the message names the file, the URL and what was expected."""


@dataclass(frozen=True)
class RemoteFile:
    """One file to fetch: its local name, its URL, what is published about it, and what to extract from it."""

    name: str
    url: str
    size: int | None = None
    """Published size in bytes, when known; a finished transfer of another size is an error."""
    sha256: str | None = None
    """Published SHA-256, when known; a finished transfer with another digest is an error."""
    rows: int | None = None
    """Data rows counted by others in this file (CSV only), reported beside the count found."""
    extract: tuple[str, ...] = ()
    """File names to extract from this zip (searched in nested zips too) into the raw folder."""
    note: str = ""


def soda_url(location: str) -> str:
    """The CSV API query of one freeway: the 25 combined-CSV columns in their file order, every row."""
    cols = ",".join(c.lower() for c in DATAGOV_HEADER)
    params = (("$select", cols), ("$where", f"location='{location}'"), ("$order", ":id"), ("$limit", "20000000"))
    return SODA_CSV + "?" + urlencode(params, quote_via=quote, safe=",:$")


# Attachment ids, sizes and digests: USDOT data.transportation.gov 8ect-6jqj attachments as recorded by other
# users of the files (README "Real NGSIM data" cites them); the data set's page lists the attachments if an id moves.
SOURCES: dict[str, tuple[RemoteFile, ...]] = {
    "fhwa": (
        RemoteFile(
            name="US-101-LosAngeles-CA.zip",
            url=_ATTACHMENT.format(asset="a4d1630d-2970-423d-96fe-035f8731f7be", name="US-101-LosAngeles-CA.zip"),
            size=327_638_049,
            sha256="830442bb08f1f7a20a686b5879b4b82bfb7c47e526d48908db666fccc7e811dc",
            extract=("trajectories-0750am-0805am.txt", "trajectories-0805am-0820am.txt",
                     "trajectories-0820am-0835am.txt"),
        ),
        RemoteFile(
            name="I-80-Emeryville-CA.zip",
            url=_ATTACHMENT.format(asset="10ed9f47-ab08-4df2-b46a-29f1683ceffa", name="I-80-Emeryville-CA.zip"),
            size=441_781_993,
            sha256="b274bb96f20c971e37651e73ca0f86677fda8009e22885e71322716eca84ff73",
            extract=("trajectories-0400-0415.txt", "trajectories-0500-0515.txt", "trajectories-0515-0530.txt"),
        ),
    ),
    "datagov": (
        RemoteFile(name="ngsim-us-101.csv", url=soda_url("us-101"), rows=4_802_933,
                   note="generated by the API on each request: no published size or checksum"),
        RemoteFile(name="ngsim-i-80.csv", url=soda_url("i-80"), rows=4_566_387,
                   note="generated by the API on each request: no published size or checksum"),
    ),
}


@dataclass
class DownloadReport:
    """What a run did, file by file: 'downloaded', 'resumed', 'skipped' (complete before) or 'extracted'."""

    raw_dir: Path
    actions: list[tuple[str, str, int]] = field(default_factory=list)
    """(file name, action, bytes)."""
    warnings: list[str] = field(default_factory=list)
    bytes_transferred: int = 0
    seconds: float = 0.0


# -- manifest ----------------------------------------------------------------------------------------------------
def read_manifest(raw_dir: Path) -> dict:
    path = Path(raw_dir) / MANIFEST_NAME
    if not path.exists():
        return {"files": {}, "extracted": {}}
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise DownloadError(f"{path}: not a readable download manifest ({exc}); delete it to start over") from None
    if isinstance(data, dict):
        data.setdefault("extracted", {})
    if not (isinstance(data, dict) and all(isinstance(data.get(k), dict) and
                                           all(isinstance(v, dict) for v in data[k].values())
                                           for k in ("files", "extracted"))):
        raise DownloadError(f"{path}: expected a JSON object whose 'files' and 'extracted' map file names to "
                            f"objects; delete it to start over")
    return data


def _write_manifest(raw_dir: Path, manifest: dict) -> None:
    path = Path(raw_dir) / MANIFEST_NAME
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
    os.replace(tmp, path)


def _utc() -> str:
    return datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


def _recorded_complete(path: Path, entry: dict | None) -> bool:
    """The file is there with the size and digest the manifest recorded for it."""
    return bool(entry) and path.is_file() and path.stat().st_size == entry.get("bytes") \
        and file_sha256(path) == entry.get("sha256")


# -- one transfer ------------------------------------------------------------------------------------------------
def _open(url: str, start: int, name: str):
    req = urllib.request.Request(url, headers={"User-Agent": "ngsim-download", "Accept-Encoding": "identity"})
    if start:
        req.add_header("Range", f"bytes={start}-")
    try:
        return urllib.request.urlopen(req, timeout=TIMEOUT_S)
    except urllib.error.HTTPError as exc:
        if exc.code == 416 and start:
            return exc  # the partial file may already hold every byte
        raise DownloadError(f"{name}: HTTP {exc.code} {exc.reason} from {url}; expected 200 (or 206 when resuming)") from None
    except (urllib.error.URLError, OSError, http.client.HTTPException) as exc:
        reason = getattr(exc, "reason", exc)
        raise DownloadError(f"{name}: cannot reach {url} ({reason}); check the network and run again") from None


def _content_range_start(value: str | None) -> int | None:
    """The first byte of a 'bytes START-END/TOTAL' header, None when absent or unreadable."""
    if not value or not value.startswith("bytes "):
        return None
    try:
        return int(value[6:].split("-", 1)[0])
    except ValueError:
        return None


def fetch(remote: RemoteFile, dest: Path,
          on_bytes: Callable[[int, int | None], None] = lambda n, total: None) -> tuple[str, str]:
    """Fetch ``remote`` into ``dest`` through ``dest.part``, resuming a partial file; verify; rename into place.

    Returns ('downloaded' or 'resumed', the file's SHA-256). ``on_bytes(n, total)`` is called with each chunk's size (and the total once
    known, the bytes already on disk included)."""
    part = dest.with_name(dest.name + ".part")
    start = part.stat().st_size if part.exists() else 0
    resp = _open(remote.url, start, remote.name)
    action = "resumed" if start else "downloaded"
    status = getattr(resp, "status", None) or resp.getcode()
    try:
        if status == 416:  # nothing left to send: the partial file is verified below like any other
            total = start
        else:
            length = resp.headers.get("Content-Length")
            length = int(length) if length and length.isdigit() else None
            if start and status == 206:
                got = _content_range_start(resp.headers.get("Content-Range"))
                if got != start:
                    raise DownloadError(f"{remote.name}: asked {remote.url} for bytes from {start:,} and got a range "
                                        f"starting at {got}; delete {part} and run again")
            else:  # 200: the whole file, whether or not a range was asked for
                start, action = 0, "downloaded"
            total = None if length is None else start + length
            on_bytes(0, total)
            received = 0
            try:
                with open(part, "r+b" if start else "wb") as out:
                    if start:  # drop anything past the bytes the server confirmed ('wb' already truncates)
                        out.seek(start)
                        out.truncate()
                    while True:
                        try:
                            chunk = resp.read(CHUNK_BYTES)
                        except (http.client.IncompleteRead, ConnectionError, socket.timeout, TimeoutError,
                                OSError) as exc:
                            raise DownloadError(
                                f"{remote.name}: the transfer from {remote.url} was interrupted after "
                                f"{start + received:,}{'' if total is None else f' of {total:,}'} bytes "
                                f"({type(exc).__name__}); run the same command again to resume from {part.name}"
                            ) from None
                        if not chunk:
                            break
                        out.write(chunk)
                        received += len(chunk)
                        on_bytes(len(chunk), total)
            except OSError as exc:  # opening, writing or closing the partial file (reading raised DownloadError)
                raise DownloadError(f"{remote.name}: cannot write {part} ({exc.strerror or exc}); free space or "
                                    f"choose another --raw folder, then run again to resume") from None
            if total is not None and start + received < total:
                raise DownloadError(f"{remote.name}: the transfer from {remote.url} ended after {start + received:,} "
                                    f"of {total:,} bytes; run the same command again to resume from {part.name}")
    finally:
        resp.close()
    size = part.stat().st_size
    if remote.size is not None and size != remote.size:
        if size > remote.size:
            part.unlink()
        raise DownloadError(f"{remote.name}: {size:,} bytes received from {remote.url}; expected the published "
                            f"{remote.size:,} bytes" + ("; the partial file was removed" if size > remote.size else
                                                        "; run again to resume"))
    digest = file_sha256(part)
    if remote.sha256 is not None and digest != remote.sha256:
        bad = part.with_name(dest.name + ".bad")
        os.replace(part, bad)
        raise DownloadError(f"{remote.name}: SHA-256 {digest} of the {size:,} bytes from {remote.url} differs from "
                            f"the published {remote.sha256}; the file was moved to {bad} and will be fetched "
                            f"again on the next run")
    os.replace(part, dest)
    return action, digest


# -- extraction --------------------------------------------------------------------------------------------------
def _members(zf: zipfile.ZipFile, label: str) -> Iterator[tuple[str, zipfile.ZipFile, zipfile.ZipInfo]]:
    """Every (path, zip, member) of a zip, descending into zips inside it."""
    for info in zf.infolist():
        if info.is_dir():
            continue
        yield f"{label}/{info.filename}", zf, info
        if info.filename.lower().endswith(".zip"):
            with zf.open(info) as fh, zipfile.ZipFile(fh) as inner:  # a member stream is seekable
                yield from _members(inner, f"{label}/{info.filename}")


def extract(archive: Path, names: tuple[str, ...], raw_dir: Path) -> dict[str, dict]:
    """Extract the members called ``names`` (at any depth) from ``archive`` into ``raw_dir``, each through a
    ``.part`` file; returns {name: {from, bytes, sha256}}."""
    found: dict[str, dict] = {}
    try:
        with zipfile.ZipFile(archive) as zf:
            for path, owner, info in _members(zf, archive.name):
                base = path.rsplit("/", 1)[-1]
                if base not in names or base in found:
                    continue
                dest = raw_dir / base
                part = dest.with_name(dest.name + ".part")
                h = hashlib.sha256()
                with owner.open(info) as src, open(part, "wb") as out:
                    while chunk := src.read(CHUNK_BYTES):
                        h.update(chunk)
                        out.write(chunk)
                os.replace(part, dest)
                found[base] = {"from": path, "bytes": dest.stat().st_size, "sha256": h.hexdigest()}
    except (zipfile.BadZipFile, zipfile.LargeZipFile, EOFError) as exc:
        raise DownloadError(f"{archive}: not a readable zip archive ({exc}); delete it and run again") from None
    missing = [n for n in names if n not in found]
    if missing:
        raise DownloadError(f"{archive.name}: expected {', '.join(missing)} inside it (at any depth) and found "
                            f"no such member; the archive's layout may have changed")
    return found


def _count_rows(path: Path) -> int:
    """Data lines of a CSV with a header line (line ends counted; a last line without one counted too)."""
    n, last = 0, b"\n"
    with open(path, "rb") as fh:
        while chunk := fh.read(1 << 22):
            n += chunk.count(b"\n")
            last = chunk[-1:]
    return n + (last != b"\n") - 1


# -- the command -------------------------------------------------------------------------------------------------
def with_mirror(files: tuple[RemoteFile, ...], mirror: str) -> tuple[RemoteFile, ...]:
    """The same files fetched from ``MIRROR/NAME`` (an HTTP or HTTPS folder holding the files under their names)."""
    parsed = urlparse(mirror)
    if parsed.scheme not in ("http", "https") or not parsed.netloc:
        raise DownloadError(f"--mirror {mirror!r}: expected an http:// or https:// URL of a folder")
    base = mirror.rstrip("/")
    return tuple(RemoteFile(f.name, f"{base}/{quote(f.name)}", f.size, f.sha256, f.rows, f.extract, f.note)
                 for f in files)


def download(raw_dir: Path, files: tuple[RemoteFile, ...], source: str, progress: bool = True,
             console: Console | None = None) -> DownloadReport:
    """Fetch ``files`` into ``raw_dir`` (archives under ``.downloads/``), extract what they name, record each."""
    raw_dir = Path(raw_dir)
    if raw_dir.exists() and not raw_dir.is_dir():
        raise DownloadError(f"--raw {raw_dir}: exists and is not a folder")
    raw_dir.mkdir(parents=True, exist_ok=True)
    archives = raw_dir / ARCHIVE_FOLDER
    manifest = read_manifest(raw_dir)
    if manifest.get("source") not in (None, source):
        raise DownloadError(f"{raw_dir / MANIFEST_NAME}: this folder holds the {manifest['source']!r} download; "
                            f"use another --raw folder for --source {source} (ngsim etl reads one layout at a time)")
    manifest["source"] = source
    report = DownloadReport(raw_dir)
    console = console or Console(stderr=True)
    t0 = datetime.now(timezone.utc)
    bar = Progress(TextColumn("{task.description}"), BarColumn(), DownloadColumn(), TransferSpeedColumn(),
                   TimeRemainingColumn(), console=console, disable=not progress, transient=False)
    with bar:
        for f in files:
            dest = (archives if f.extract else raw_dir) / f.name
            dest.parent.mkdir(parents=True, exist_ok=True)
            entry = manifest["files"].get(f.name)
            if _recorded_complete(dest, entry) and (f.sha256 is None or entry["sha256"] == f.sha256):
                report.actions.append((f.name, "skipped", entry["bytes"]))
            else:
                task = bar.add_task(f.name, total=f.size)

                def on_bytes(n: int, total: int | None, task=task) -> None:
                    report.bytes_transferred += n
                    bar.update(task, advance=n, total=total if total is not None else f.size)

                part = dest.with_name(dest.name + ".part")
                if part.exists():
                    bar.update(task, completed=part.stat().st_size)
                action, digest = fetch(f, dest, on_bytes)
                entry = {"url": f.url, "bytes": dest.stat().st_size, "sha256": digest, "completed_utc": _utc(),
                         "verified_against": "published size and SHA-256" if f.sha256 else "nothing published"}
                manifest["files"][f.name] = entry
                _write_manifest(raw_dir, manifest)
                report.actions.append((f.name, action, entry["bytes"]))
            if f.rows is not None:
                rows = _count_rows(dest)
                entry["rows"] = rows
                if rows != f.rows:
                    report.warnings.append(f"{f.name}: {rows:,} data lines; others counted {f.rows:,} in this export")
            for name in f.extract:
                if not _recorded_complete(raw_dir / name, manifest["extracted"].get(name)):
                    manifest["extracted"].update(extract(dest, f.extract, raw_dir))
                    _write_manifest(raw_dir, manifest)
                    report.actions.extend((n, "extracted", manifest["extracted"][n]["bytes"]) for n in f.extract)
                    break
            else:
                report.actions.extend((n, "skipped", manifest["extracted"][n]["bytes"]) for n in f.extract)
    _write_manifest(raw_dir, manifest)
    report.seconds = (datetime.now(timezone.utc) - t0).total_seconds()
    return report


def download_command(raw: Path, source: str, mirror: str | None = None, progress: bool = True) -> DownloadReport:
    """`ngsim download`: the configured files of ``source`` (or the same names under ``mirror``)."""
    if source not in SOURCES:
        raise DownloadError(f"--source {source!r}: expected one of {', '.join(SOURCES)}")
    files = SOURCES[source] if mirror is None else with_mirror(SOURCES[source], mirror)
    return download(raw, files, source, progress=progress)

