"""The raw folder is listed once per run: by `ngsim etl` or `ngsim demo` before it starts anything (the flow then
gets the names), or by the run itself; the step keys and the ingest plan use that one listing."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

import pytest

from pipelines import etl
from pipelines.config import EtlConfig
from pipelines.ingest import file_sha256
from pipelines.rawfolder import IngestError
from tests.ops.helpers import REPO, ops_env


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


DEMO = """
import shutil, sys
from pathlib import Path
from pipelines import demo, etl
raw_dir, warehouse = Path(sys.argv[1]), Path(sys.argv[2])
demo.write_dataset = lambda out, seed, minutes: shutil.copytree(raw_dir, out)  # the session's simulator files
listings = []
for module in (demo, etl):
    real = module.list_raw_files
    module.list_raw_files = lambda folder, real=real: listings.append(folder) or real(folder)
demo.demo_command(warehouse, minutes=0.25)
print("listings:", len(listings))
"""


@pytest.mark.slow
def test_ngsim_demo_lists_the_raw_folder_once_and_shows_the_hashes_of_the_run(raw_dir, prefect_server, tmp_path):
    res = subprocess.run([sys.executable, "-c", DEMO, str(raw_dir), str(tmp_path / "wh")], cwd=REPO,
                         env=ops_env(prefect_server, tmp_path / "home"), capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    assert "listings: 1" in res.stdout
    for f in sorted(raw_dir.iterdir()):
        assert f.name in res.stdout and file_sha256(f)[:12] in res.stdout, f.name
