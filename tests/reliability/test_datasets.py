"""No dataset disappears silently: a raw-folder entry that is not a regular readable file is an error naming
it, and a run that would publish fewer datasets than the warehouse has, or fewer than six, stops unless
``allow_partial`` is set; the manifest records the datasets present."""

from __future__ import annotations

import os
import shutil
import socket

import pytest

from pipelines.ingest import IngestError, list_raw_files, parse_file
from schemas.raw import DATASETS
from tests.ingest.helpers import download_name, sample_rows, write_txt


@pytest.fixture
def raw(tmp_path):
    folder = tmp_path / "raw"
    folder.mkdir()
    for ds in DATASETS:
        write_txt(folder / download_name(ds), sample_rows(ds))
    return folder


def test_a_folder_named_like_a_raw_file_is_an_error_naming_it(raw):
    victim = raw / download_name(4)
    victim.unlink()
    victim.mkdir()
    with pytest.raises(IngestError, match=r"trajectories-0400-0415.txt is a folder; every entry of the raw folder"):
        list_raw_files(raw)


def test_special_files_and_dangling_links_are_errors_naming_them(raw, tmp_path):
    fifo = raw / "trajectories-0500-0515.txt"
    fifo.unlink()
    os.mkfifo(fifo)
    with pytest.raises(IngestError, match=r"trajectories-0500-0515.txt is not a regular file"):
        list_raw_files(raw)
    fifo.unlink()
    fifo.symlink_to(tmp_path / "nowhere.txt")
    with pytest.raises(IngestError, match=r"trajectories-0500-0515.txt: cannot be read \(No such file"):
        list_raw_files(raw)
    fifo.unlink()
    with socket.socket(socket.AF_UNIX) as s:
        s.bind(str(raw / "sock"))
        with pytest.raises(IngestError, match=r"sock is not a regular file"):
            list_raw_files(raw)


def test_hidden_entries_are_not_raw_data(raw):
    (raw / ".ngsim-synth.json").write_text("{}")
    (raw / ".cache").mkdir()
    assert [p.name for p in list_raw_files(raw)] == sorted(download_name(ds) for ds in DATASETS)


@pytest.mark.skipif(os.geteuid() == 0, reason="root reads a file whatever its mode bits")
def test_an_unreadable_file_is_an_error_naming_it(raw):
    victim = raw / download_name(2)
    victim.chmod(0)
    try:
        with pytest.raises(IngestError, match=r"trajectories-0805am-0820am.txt: cannot be read \(Permission denied"):
            list_raw_files(raw)
        with pytest.raises(IngestError, match=r"cannot be read \(Permission denied"):
            parse_file(victim)
    finally:
        victim.chmod(0o644)


def test_a_symlink_to_a_regular_file_is_raw_data(raw, tmp_path):
    real = tmp_path / "elsewhere.txt"
    shutil.move(raw / download_name(6), real)
    (raw / download_name(6)).symlink_to(real)
    assert download_name(6) in [p.name for p in list_raw_files(raw)]


def test_a_regular_file_whose_read_fails_is_an_error_naming_it(raw):
    """/proc/self/mem is a regular file that cannot be read from offset 0, even by root (EIO)."""
    victim = raw / download_name(3)
    victim.unlink()
    victim.symlink_to("/proc/self/mem")
    with pytest.raises(IngestError, match=r"trajectories-0820am-0835am.txt: cannot be read \("):
        list_raw_files(raw)
    with pytest.raises(IngestError, match=r"trajectories-0820am-0835am.txt: cannot be read \("):
        parse_file(victim)
