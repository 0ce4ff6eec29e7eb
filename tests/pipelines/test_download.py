"""`ngsim download` against a local HTTP server on 127.0.0.1 serving fixture files: full transfers, an interrupted
transfer resumed with Range, a server that ignores Range, checksum and size mismatches, HTTP errors, nested-zip
extraction, the manifest that lets a re-run skip complete files, and the CLI's error lines (no traceback)."""

from __future__ import annotations

import hashlib
import io
import json
import threading
import zipfile
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pytest
from typer.testing import CliRunner

from pipelines.cli import app
from pipelines.download import MANIFEST_NAME, DownloadError, RemoteFile, download, read_manifest
from schemas.raw import DATAGOV_HEADER


class FixtureServer:
    """Serves ``files`` by name. ``cut[name] = n`` makes the next request for ``name`` send the full
    Content-Length but close the connection after n body bytes (once). ``ignore_range`` answers every request
    with 200 and the whole file. ``status[name]`` answers with that HTTP status. ``requests`` logs
    (name, Range header)."""

    def __init__(self, files: dict[str, bytes]):
        self.files = files
        self.cut: dict[str, int] = {}
        self.status: dict[str, int] = {}
        self.ignore_range = False
        self.chunked = False
        self.requests: list[tuple[str, str | None]] = []
        server = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):
                pass

            def do_GET(self):
                name = self.path.lstrip("/").split("?", 1)[0]
                rng = self.headers.get("Range")
                server.requests.append((name, rng))
                if name in server.status:
                    self.send_error(server.status[name])
                    return
                if name not in server.files:
                    self.send_error(404)
                    return
                body = server.files[name]
                if server.chunked:  # like a generated API response: no Content-Length, no Range
                    self.send_response(200)
                    self.send_header("Transfer-Encoding", "chunked")
                    self.end_headers()
                    cut = server.cut.pop(name, None)
                    payload = body if cut is None else body[:cut]
                    for i in range(0, len(payload), 4096):
                        part = payload[i:i + 4096]
                        self.wfile.write(f"{len(part):x}\r\n".encode() + part + b"\r\n")
                    if cut is None:
                        self.wfile.write(b"0\r\n\r\n")
                    self.close_connection = True
                    return
                start = 0
                if rng and not server.ignore_range:
                    start = int(rng.removeprefix("bytes=").split("-")[0])
                    if start >= len(body):
                        self.send_response(416)
                        self.send_header("Content-Range", f"bytes */{len(body)}")
                        self.send_header("Content-Length", "0")
                        self.end_headers()
                        return
                    self.send_response(206)
                    self.send_header("Content-Range", f"bytes {start}-{len(body) - 1}/{len(body)}")
                else:
                    self.send_response(200)
                self.send_header("Content-Length", str(len(body) - start))
                self.end_headers()
                payload = body[start:]
                cut = server.cut.pop(name, None)
                if cut is not None:
                    self.wfile.write(payload[:cut])
                    self.wfile.flush()
                    self.close_connection = True
                    return
                self.wfile.write(payload)

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}"
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.httpd.shutdown()
        self.httpd.server_close()


def _csv_bytes(rows: int) -> bytes:
    lines = [",".join(c.lower() for c in DATAGOV_HEADER)]
    for i in range(rows):
        lines.append(f"{i + 1},{12 + i},884,{1113433136100 + 100 * i},16.884,48.213,6042842.116,2133117.662,"
                     f"14.3,6.4,2,12.5,0,2,,,,,,,0,0,0,0,i-80")
    return ("\n".join(lines) + "\n").encode()


def _remote(server: FixtureServer, name: str, **kw) -> RemoteFile:
    body = server.files[name]
    return RemoteFile(name=name, url=f"{server.url}/{name}", size=kw.pop("size", len(body)),
                      sha256=kw.pop("sha256", hashlib.sha256(body).hexdigest()), **kw)


def test_full_download_records_checksums_and_rerun_skips(tmp_path):
    body = _csv_bytes(2000)
    with FixtureServer({"ngsim-i-80.csv": body}) as srv:
        files = (_remote(srv, "ngsim-i-80.csv", rows=2000),)
        rep = download(tmp_path, files, "datagov", progress=False)
        assert rep.actions == [("ngsim-i-80.csv", "downloaded", len(body))]
        assert rep.warnings == []
        assert (tmp_path / "ngsim-i-80.csv").read_bytes() == body
        entry = read_manifest(tmp_path)["files"]["ngsim-i-80.csv"]
        assert entry["sha256"] == hashlib.sha256(body).hexdigest() and entry["bytes"] == len(body)
        assert entry["rows"] == 2000
        rep2 = download(tmp_path, files, "datagov", progress=False)
        assert rep2.actions == [("ngsim-i-80.csv", "skipped", len(body))]
        assert len(srv.requests) == 1  # the re-run asked the server for nothing
    assert not list(tmp_path.glob("*.part"))


def test_interrupted_transfer_resumes_with_range(tmp_path):
    body = _csv_bytes(5000)
    with FixtureServer({"ngsim-us-101.csv": body}) as srv:
        files = (_remote(srv, "ngsim-us-101.csv"),)
        srv.cut["ngsim-us-101.csv"] = 40_000
        with pytest.raises(DownloadError, match=r"after 40,000 of [\d,]+ bytes.*run the same command again to resume"):
            download(tmp_path, files, "datagov", progress=False)
        part = tmp_path / "ngsim-us-101.csv.part"
        assert part.stat().st_size == 40_000 and not (tmp_path / "ngsim-us-101.csv").exists()
        assert MANIFEST_NAME not in [p.name for p in tmp_path.iterdir()] or \
            "ngsim-us-101.csv" not in read_manifest(tmp_path)["files"]
        rep = download(tmp_path, files, "datagov", progress=False)
        assert rep.actions == [("ngsim-us-101.csv", "resumed", len(body))]
        assert srv.requests[-1] == ("ngsim-us-101.csv", "bytes=40000-")
        assert rep.bytes_transferred == len(body) - 40_000
    assert (tmp_path / "ngsim-us-101.csv").read_bytes() == body and not part.exists()


def test_server_ignoring_range_restarts_from_zero(tmp_path):
    body = _csv_bytes(3000)
    with FixtureServer({"ngsim-i-80.csv": body}) as srv:
        files = (_remote(srv, "ngsim-i-80.csv"),)
        srv.cut["ngsim-i-80.csv"] = 10_000
        with pytest.raises(DownloadError):
            download(tmp_path, files, "datagov", progress=False)
        srv.ignore_range = True
        rep = download(tmp_path, files, "datagov", progress=False)
        assert rep.actions == [("ngsim-i-80.csv", "downloaded", len(body))]
    assert (tmp_path / "ngsim-i-80.csv").read_bytes() == body


def test_api_response_without_length_cut_midway_is_an_interruption(tmp_path):
    body = _csv_bytes(3000)
    with FixtureServer({"ngsim-us-101.csv": body}) as srv:
        srv.chunked = True
        srv.cut["ngsim-us-101.csv"] = 20_480
        files = (RemoteFile("ngsim-us-101.csv", f"{srv.url}/ngsim-us-101.csv", rows=3000),)
        with pytest.raises(DownloadError, match=r"ngsim-us-101.csv: the transfer from .* was interrupted after [\d,]+ "
                                                r"bytes \(IncompleteRead\)"):
            download(tmp_path, files, "datagov", progress=False)
        assert not (tmp_path / "ngsim-us-101.csv").exists()
        rep = download(tmp_path, files, "datagov", progress=False)
        assert rep.actions == [("ngsim-us-101.csv", "downloaded", len(body))] and rep.warnings == []
    assert (tmp_path / "ngsim-us-101.csv").read_bytes() == body


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="needs /dev/full")
def test_a_full_disk_is_a_clear_error(tmp_path):
    with FixtureServer({"a.csv": _csv_bytes(100)}) as srv:
        (tmp_path / "a.csv.part").symlink_to("/dev/full")  # every write fails with ENOSPC
        with pytest.raises(DownloadError, match=r"a.csv: cannot write .*a.csv.part \(No space left on device\)"):
            download(tmp_path, (_remote(srv, "a.csv"),), "datagov", progress=False)


def test_checksum_mismatch_is_an_error_and_the_file_is_not_published(tmp_path):
    body = _csv_bytes(100)
    with FixtureServer({"US-101-LosAngeles-CA.zip": body}) as srv:
        files = (_remote(srv, "US-101-LosAngeles-CA.zip", sha256="0" * 64, extract=("x.txt",)),)
        with pytest.raises(DownloadError, match=r"SHA-256 [0-9a-f]{64} .* differs from the published 0{64}"):
            download(tmp_path, files, "fhwa", progress=False)
    archives = tmp_path / ".downloads"
    assert not (archives / "US-101-LosAngeles-CA.zip").exists()
    assert (archives / "US-101-LosAngeles-CA.zip.bad").read_bytes() == body
    assert not (archives / "US-101-LosAngeles-CA.zip.part").exists()


def test_size_mismatch_and_http_errors_name_file_and_url(tmp_path):
    body = _csv_bytes(10)
    with FixtureServer({"a.csv": body}) as srv:
        with pytest.raises(DownloadError, match=rf"a.csv: {len(body):,} bytes received from .*expected the published 999,999,999"):
            download(tmp_path, (_remote(srv, "a.csv", size=999_999_999, sha256=None),), "datagov", progress=False)
        with pytest.raises(DownloadError, match=r"missing.csv: HTTP 404 .* from http://127\.0\.0\.1:\d+/missing.csv"):
            download(tmp_path, (RemoteFile("missing.csv", f"{srv.url}/missing.csv"),), "datagov", progress=False)
        srv.status["a.csv"] = 503
        with pytest.raises(DownloadError, match=r"HTTP 503"):
            download(tmp_path / "other", (_remote(srv, "a.csv"),), "datagov", progress=False)
    with pytest.raises(DownloadError, match=r"cannot reach"):
        download(tmp_path / "x", (RemoteFile("a.csv", srv.url + "/a.csv"),), "datagov", progress=False)


def _nested_zip(members: dict[str, bytes]) -> bytes:
    """An FHWA-like archive: an outer zip holding a .csv copy and an inner zip that holds the .txt files."""
    inner = io.BytesIO()
    with zipfile.ZipFile(inner, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, data in members.items():
            zf.writestr(f"vehicle-trajectory-data/{name.split('-', 1)[1][:-4]}/{name}", data)
    outer = io.BytesIO()
    with zipfile.ZipFile(outer, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("US-101-LosAngeles-CA/us-101-vehicle-trajectory-data.zip", inner.getvalue())
        zf.writestr("US-101-LosAngeles-CA/trajectories-0750am-0805am.csv", b"cut at 1,048,575 rows\n")
    return outer.getvalue()


def test_fhwa_archive_extracts_nested_txt_files_and_records_them(tmp_path):
    txt = {"trajectories-0750am-0805am.txt": b"1 12 884 1113433136100 16.884 48.213\n" * 300,
           "trajectories-0805am-0820am.txt": b"2 13 884 1113433136200 17.0 50.0\n" * 200}
    archive = _nested_zip(txt)
    with FixtureServer({"US-101-LosAngeles-CA.zip": archive}) as srv:
        files = (_remote(srv, "US-101-LosAngeles-CA.zip", extract=tuple(txt)),)
        rep = download(tmp_path, files, "fhwa", progress=False)
        assert [a[:2] for a in rep.actions] == [("US-101-LosAngeles-CA.zip", "downloaded"),
                                               *[(n, "extracted") for n in txt]]
        for name, data in txt.items():
            assert (tmp_path / name).read_bytes() == data
        assert not (tmp_path / "trajectories-0750am-0805am.csv").exists()  # the truncated .csv copy is not used
        extracted = read_manifest(tmp_path)["extracted"]
        assert extracted["trajectories-0805am-0820am.txt"]["sha256"] == hashlib.sha256(txt["trajectories-0805am-0820am.txt"]).hexdigest()
        # only raw data is visible to the ingest: the archive and the manifest are hidden
        assert sorted(p.name for p in tmp_path.iterdir() if p.is_file() and not p.name.startswith(".")) == sorted(txt)
        (tmp_path / "trajectories-0805am-0820am.txt").write_bytes(b"edited\n")
        rep2 = download(tmp_path, files, "fhwa", progress=False)
        assert ("US-101-LosAngeles-CA.zip", "skipped", len(archive)) in rep2.actions
        assert (tmp_path / "trajectories-0805am-0820am.txt").read_bytes() == txt["trajectories-0805am-0820am.txt"]
        assert len(srv.requests) == 1


def test_archive_without_an_expected_member(tmp_path):
    archive = _nested_zip({"trajectories-0750am-0805am.txt": b"1\n"})
    with FixtureServer({"US-101-LosAngeles-CA.zip": archive}) as srv:
        files = (_remote(srv, "US-101-LosAngeles-CA.zip", extract=("trajectories-0820am-0835am.txt",)),)
        with pytest.raises(DownloadError, match=r"expected trajectories-0820am-0835am.txt inside it"):
            download(tmp_path, files, "fhwa", progress=False)


def test_cli_mirror_downloads_and_prints_errors_without_traceback(tmp_path):
    files = {"ngsim-us-101.csv": _csv_bytes(50), "ngsim-i-80.csv": _csv_bytes(70)}
    runner = CliRunner()
    with FixtureServer(files) as srv:
        srv.cut["ngsim-i-80.csv"] = 500
        res = runner.invoke(app, ["download", "--raw", str(tmp_path / "raw"), "--source", "datagov",
                                  "--mirror", srv.url, "--no-progress"])
        assert res.exit_code == 1, res.output
        assert "error: ngsim-i-80.csv: the transfer from" in res.output and "Traceback" not in res.output
        res = runner.invoke(app, ["download", "--raw", str(tmp_path / "raw"), "--source", "datagov",
                                  "--mirror", srv.url, "--no-progress"])
        assert res.exit_code == 0, res.output
        assert "skipped" in res.output and "resumed" in res.output
        # the row counts differ from the real export's: reported, not fatal
        assert "warning: ngsim-us-101.csv: 50 data lines; others counted 4,802,933" in res.output
        # the FHWA zips have published checksums: the fixture server's bytes do not match them
        srv.files["US-101-LosAngeles-CA.zip"] = b"not the real archive"
        res = runner.invoke(app, ["download", "--raw", str(tmp_path / "fhwa"), "--source", "fhwa",
                                  "--mirror", srv.url, "--no-progress"])
        assert res.exit_code == 1 and "expected the published 327,638,049 bytes" in res.output
        assert "Traceback" not in res.output
    res = runner.invoke(app, ["download", "--raw", str(tmp_path / "r2"), "--no-progress", "--mirror", "ftp://example"])
    assert res.exit_code == 1 and res.output.startswith("error: --") and "Traceback" not in res.output
    res = runner.invoke(app, ["download", "--raw", str(tmp_path / "r2"), "--no-progress", "--source", "kaggle"])
    assert res.exit_code == 2 and "'kaggle' is not one of" in res.output and "'datagov'" in res.output
    assert "Traceback" not in res.output and not (tmp_path / "r2").exists()
    (tmp_path / "afile").write_text("x")
    res = runner.invoke(app, ["download", "--raw", str(tmp_path / "afile"), "--mirror", "http://127.0.0.1:9"])
    assert res.exit_code == 1 and "exists and is not a folder" in res.output


def test_manifest_of_another_source_or_corrupt_is_refused(tmp_path):
    (tmp_path / MANIFEST_NAME).write_text(json.dumps({"source": "fhwa", "files": {}}))
    with pytest.raises(DownloadError, match="holds the 'fhwa' download"):
        download(tmp_path, (), "datagov", progress=False)
    (tmp_path / MANIFEST_NAME).write_text(json.dumps({"source": "datagov", "files": {"a.csv": [1, 2]}}))
    with pytest.raises(DownloadError, match="map file names to objects"):
        download(tmp_path, (), "datagov", progress=False)
    (tmp_path / MANIFEST_NAME).write_text("{not json")
    with pytest.raises(DownloadError, match="not a readable download manifest"):
        download(tmp_path, (), "datagov", progress=False)


def test_configured_sources_filter_to_the_two_freeways():
    from urllib.parse import parse_qs, urlparse

    from pipelines.download import SOURCES

    for f, loc in zip(SOURCES["datagov"], ("us-101", "i-80")):
        q = parse_qs(urlparse(f.url).query)
        assert q["$where"] == [f"location='{loc}'"]
        assert q["$select"][0].split(",") == [c.lower() for c in DATAGOV_HEADER]
    extracted = [n for f in SOURCES["fhwa"] for n in f.extract]
    from schemas.raw import DATASETS

    assert sorted(extracted) == sorted(d for _, _, d in DATASETS.values())
    assert all(len(f.sha256) == 64 and f.size > 0 for f in SOURCES["fhwa"])
