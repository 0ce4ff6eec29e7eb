"""The raw folder is listed once per run: by `ngsim etl` before it starts anything (the flow then gets the names),
or by the run itself; the step keys and the ingest plan use that one listing."""

from __future__ import annotations

import os
import shutil

import pytest

from pipelines import etl
from pipelines.config import EtlConfig
from pipelines.rawfolder import IngestError


@pytest.fixture
def listings(monkeypatch):
    """Counts the calls of the one listing function as the run sequence sees it."""
    calls = []
    real = etl.list_raw_files

    def counted(raw_dir):
        calls.append(raw_dir)
        return real(raw_dir)

    monkeypatch.setattr(etl, "list_raw_files", counted)
    return calls


def test_a_run_lists_the_raw_folder_once_or_uses_the_callers_listing(clean_warehouse, raw_dir, tmp_path, code_root,
                                                                      listings):
    wh = shutil.copytree(clean_warehouse, tmp_path / "wh")
    listed = etl.run_sequence(raw_dir, wh, EtlConfig(), code_root=code_root)
    assert len(listings) == 1
    names = [p.name for p in sorted(raw_dir.iterdir()) if not p.name.startswith(".")]
    given = etl.run_sequence(raw_dir, wh, EtlConfig(), code_root=code_root, raw_names=names)
    assert len(listings) == 1  # not listed again
    assert [s.key for s in given.steps] == [s.key for s in listed.steps]  # the same files, the same keys


@pytest.mark.parametrize("name", ["../escape.txt", "sub/x.txt", ".hidden", "", ".."])
def test_a_listed_name_outside_the_raw_folder_is_refused(tmp_path, name):
    with pytest.raises(IngestError, match="expected a file name inside the raw folder"):
        etl.listed_files(tmp_path, [name])


def test_a_listed_file_that_went_away_is_named(tmp_path):
    with pytest.raises(IngestError, match=r"gone.txt: cannot be read .*listed in the raw folder"):
        etl.input_digests([tmp_path / "gone.txt"])


def test_a_listed_name_that_is_not_a_regular_file_is_refused_before_anything_reads_it(tmp_path):
    os.mkfifo(tmp_path / "pipe.txt")  # reading it would block the run forever
    (tmp_path / "folder.txt").mkdir()
    with pytest.raises(IngestError, match=r"pipe.txt is not a regular file"):
        etl.listed_files(tmp_path, ["pipe.txt"])
    with pytest.raises(IngestError, match=r"folder.txt is a folder"):
        etl.listed_files(tmp_path, ["folder.txt"])
