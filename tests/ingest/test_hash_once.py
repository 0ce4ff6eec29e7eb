"""A raw file is hashed once per run: the step keys' listing, the ingest plan and the parse share one sha256
per version of the file's content (pipelines.ingest.raw_file_sha256), a rewritten file is hashed again, and
the checksum hash (pipelines.ingest.file_sha256) remembers nothing."""

from __future__ import annotations

import hashlib
import os
import types

import pytest

from pipelines import etl, ingest
from pipelines.rawfolder import list_raw_files
from tests.ingest.helpers import download_name, sample_rows, write_txt


class CountingHashlib:
    """Stands in for ``hashlib`` inside pipelines.ingest: counts the sha256 objects made."""

    def __init__(self) -> None:
        self.made = 0

    def sha256(self, *args):
        self.made += 1
        return hashlib.sha256(*args)


@pytest.fixture
def counting(monkeypatch) -> CountingHashlib:
    monkeypatch.setattr(ingest, "_DIGESTS", {})
    counter = CountingHashlib()
    monkeypatch.setattr(ingest, "hashlib", types.SimpleNamespace(sha256=counter.sha256))
    return counter


def test_listing_plan_and_parse_hash_each_file_once(tmp_path, counting):
    raw = tmp_path / "raw"
    raw.mkdir()
    for ds in (1, 4):
        write_txt(raw / download_name(ds), sample_rows(ds))
    files = list_raw_files(raw)  # listed once, as a run does
    digests = etl.input_digests(files)  # the step keys
    plan = ingest.plan_ingest(files, tmp_path / "absent.duckdb")
    parsed = ingest.parse_files(plan.to_parse)
    assert counting.made == 2
    assert [[p.source_file, p.sha256] for p in parsed] == digests
    assert all(sha == hashlib.sha256((raw / name).read_bytes()).hexdigest() for name, sha in digests)


def test_a_rewritten_file_is_hashed_again_even_with_its_old_size_and_mtime(tmp_path, counting):
    path = write_txt(tmp_path / download_name(1), sample_rows(1))
    first = ingest.raw_file_sha256(path)
    st = os.stat(path)
    changed = path.read_bytes().replace(b"40.250", b"41.250")  # one speed (ft/s), same width
    assert len(changed) == st.st_size and changed != path.read_bytes()
    path.write_bytes(changed)
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))  # same size, same mtime: only the ctime tells
    second = ingest.raw_file_sha256(path)
    assert second == hashlib.sha256(changed).hexdigest() != first
    assert ingest.parse_file(path).sha256 == second
    assert counting.made == 2


def test_checksums_and_a_new_run_hash_the_file_again(tmp_path, counting):
    path = write_txt(tmp_path / download_name(1), sample_rows(1))
    ingest.raw_file_sha256(path)
    ingest.raw_file_sha256(path)
    assert counting.made == 1
    ingest.file_sha256(path)  # integrity checksums and downloads: never remembered
    assert counting.made == 2
    ingest.forget_raw_digests()  # what every run_sequence does first
    ingest.raw_file_sha256(path)
    assert counting.made == 3


def test_prefetch_hashes_each_file_once_on_threads_and_leaves_errors_to_the_listing(tmp_path, counting):
    raw = tmp_path / "raw"
    raw.mkdir()
    for ds in (1, 2, 4):
        write_txt(raw / download_name(ds), sample_rows(ds))
    files = list_raw_files(raw)
    gone = raw / "vanished.txt"  # listed, then removed before the hashing: no error from the prefetch itself
    ingest.prefetch_raw_digests([*files, gone])
    assert counting.made == 3
    assert [ingest.raw_file_sha256(f) for f in files] == [hashlib.sha256(f.read_bytes()).hexdigest() for f in files]
    assert counting.made == 3  # served from the memo
    with pytest.raises(OSError):
        ingest.raw_file_sha256(gone)
