"""Reproducible outputs: two ETL runs of the same raw files publish byte-identical Parquet files, and two
exports of one warehouse give byte-identical .mat files (the MAT header names the split version, not a time).
A damaged split pointer or split file gives export-mat a clear error, not a traceback."""

from __future__ import annotations

import hashlib

import pytest
import scipy.io
import typer

from pipelines.config import EtlConfig
from pipelines.etl import run_sequence
from pipelines.export_mat import export_mat_command
from schemas.warehouse import Warehouse


def _digests(folder):
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file() and p.suffix in (".parquet", ".mat")}


def test_same_raw_files_give_byte_identical_parquet_and_mat(sim_raw, built_warehouse, tmp_path, code_root):
    again = tmp_path / "again"
    run_sequence(sim_raw, again, EtlConfig(), code_root=code_root)
    first, second = Warehouse(built_warehouse).current_splits(), Warehouse(again).current_splits()
    assert first.name == second.name
    assert _digests(first) == _digests(second) and len(_digests(first)) == 9

    export_mat_command(built_warehouse, tmp_path / "mat1")
    export_mat_command(again, tmp_path / "mat2")
    one, two = _digests(tmp_path / "mat1"), _digests(tmp_path / "mat2")
    assert one == two and sorted(one) == ["TestSet.mat", "TrainSet.mat", "ValSet.mat"]
    header = (tmp_path / "mat1" / "TrainSet.mat").read_bytes()[:128]
    assert header.startswith(b"MATLAB 5.0 MAT-file") and first.name.encode() in header
    assert scipy.io.loadmat(tmp_path / "mat1" / "TestSet.mat")["traj"].shape[1] == 47


@pytest.mark.parametrize("pointer", [b"1\n", b"../../etc\n", b"\xff\xfe\x00garbage", None])
def test_export_mat_on_a_broken_splits_pointer_is_a_clear_error(warehouse_copy, tmp_path, capsys, pointer):
    current = warehouse_copy / "splits" / "CURRENT"
    if pointer is None:
        current.unlink()
        current.mkdir()  # a folder where the pointer file should be
    else:
        current.write_bytes(pointer)
    with pytest.raises(typer.Exit) as e:
        export_mat_command(warehouse_copy, tmp_path / "mat")
    assert e.value.exit_code == 1
    err = capsys.readouterr().err
    assert "error: export-mat" in err and "CURRENT" in err and "ngsim etl" in err, err


def test_export_mat_on_a_damaged_split_file_names_it(warehouse_copy, tmp_path, capsys):
    samples = Warehouse(warehouse_copy).current_splits() / "val" / "samples.parquet"
    samples.write_bytes(samples.read_bytes()[:100])
    with pytest.raises(typer.Exit):
        export_mat_command(warehouse_copy, tmp_path / "mat")
    err = capsys.readouterr().err
    assert "val/samples.parquet" in err and "damaged" in err, err
    assert not (tmp_path / "mat" / "ValSet.mat").exists()
