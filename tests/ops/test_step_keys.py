"""Skipping unchanged steps: keyed on the raw files' hashes, the step's code and options, recorded inside the
warehouse (so a deleted warehouse or split folder is rebuilt, never wrongly skipped)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from pipelines.config import EtlConfig
from pipelines.etl import INGEST, PUBLISH, EtlBusy, run_sequence, step_code, step_keys
from pipelines.stages import STAGES
from pipelines.versions import loaded_sql
from schemas.warehouse import Warehouse
from tests.ops.helpers import REPO, split_contents, table_contents

ALL_STEPS = [INGEST, *(s.name for s in STAGES), PUBLISH]


def test_rerun_of_an_unchanged_warehouse_skips_every_step_and_changes_nothing(clean_warehouse, raw_dir, tmp_path, code_root):
    wh = shutil.copytree(clean_warehouse, tmp_path / "wh")
    published = (wh / "ngsim.duckdb").stat()
    result = run_sequence(raw_dir, wh, EtlConfig(), code_root=code_root)
    assert result.skipped == ALL_STEPS
    # nothing was copied and published again: the same file (inode) with the same modification time
    now = (wh / "ngsim.duckdb").stat()
    assert (now.st_ino, now.st_mtime_ns) == (published.st_ino, published.st_mtime_ns)
    assert table_contents(wh / "ngsim.duckdb", True) == table_contents(clean_warehouse / "ngsim.duckdb", True)
    assert Warehouse(wh).splits_manifest()["data_version"] == Warehouse(clean_warehouse).splits_manifest()["data_version"]


def test_a_deleted_database_is_rebuilt_not_skipped(clean_warehouse, raw_dir, tmp_path, code_root):
    wh = shutil.copytree(clean_warehouse, tmp_path / "wh")
    (wh / "ngsim.duckdb").unlink()
    result = run_sequence(raw_dir, wh, EtlConfig(), code_root=code_root)
    assert result.skipped == []
    assert table_contents(wh / "ngsim.duckdb") == table_contents(clean_warehouse / "ngsim.duckdb")


def test_a_deleted_split_folder_is_published_again(clean_warehouse, raw_dir, tmp_path, code_root):
    wh = shutil.copytree(clean_warehouse, tmp_path / "wh")
    shutil.rmtree(wh / "splits")
    result = run_sequence(raw_dir, wh, EtlConfig(), code_root=code_root)
    assert result.skipped == ALL_STEPS[:-1]
    assert split_contents(wh) == split_contents(clean_warehouse)


def _edit(path: Path) -> None:
    """A change to a code file that changes no behaviour: one comment line more."""
    path.write_text(path.read_text() + ("\n-- edited\n" if path.suffix == ".sql" else "\n# edited\n"))


def test_changed_stage_code_reruns_that_stage_and_every_later_one(clean_warehouse, raw_dir, tmp_path, code_root):
    wh = shutil.copytree(clean_warehouse, tmp_path / "wh")
    edited = shutil.copytree(code_root, tmp_path / "code")
    _edit(edited / "pipelines" / "stages" / "s3_features_neighbour_grid.py")
    result = run_sequence(raw_dir, wh, EtlConfig(), code_root=edited)
    assert result.skipped == ALL_STEPS[:3]
    rebuilt = table_contents(wh / "ngsim.duckdb", with_keys=True)
    clean = table_contents(clean_warehouse / "ngsim.duckdb", with_keys=True)
    keys = {"meta.step_keys"}
    assert {k: v for k, v in rebuilt.items() if k not in keys} == {k: v for k, v in clean.items() if k not in keys}
    new_keys = {row[0]: row[1] for row in rebuilt["meta.step_keys"]}
    old_keys = {row[0]: row[1] for row in clean["meta.step_keys"]}
    assert [s for s in ALL_STEPS if new_keys[s] == old_keys[s]] == ALL_STEPS[:3]
    assert Warehouse(wh).splits_manifest()["data_version"] != Warehouse(clean_warehouse).splits_manifest()["data_version"]


def test_every_code_file_of_a_step_reruns_it_and_every_later_one(tmp_path):
    """Each file a step's key is derived from (its module, what that imports from the project, its SQL; the
    parser for ingest) is edited in a copy of the code, one at a time: the keys of that step and of every
    later one change, and no earlier one does."""
    root = tmp_path / "code"
    for folder in ("pipelines", "schemas", "sql"):
        shutil.copytree(REPO / folder, root / folder, ignore=shutil.ignore_patterns("__pycache__"))
    inputs = [["trajectories-0750am-0805am.txt", "0" * 64]]
    base = step_keys(inputs, EtlConfig(), root)
    assert list(base) == ALL_STEPS
    code = step_code(root)
    rel = {name: {str(p.relative_to(root)) for p in files} for name, files in code.items()}
    # the files the issue named as missing from hand-kept lists are derived now
    assert {"pipelines/ingest.py", "pipelines/layouts.py", "schemas/raw.py"} <= rel[INGEST]
    assert {"pipelines/audit.py", "pipelines/integrity.py"} <= rel[INGEST]  # their reports are recorded with it
    for stage in STAGES:
        assert stage.module.replace(".", "/") + ".py" in rel[stage.name]
        assert {f"sql/{s}.sql" for s in stage.sql} <= rel[stage.name]
    every_sql = {str(p.relative_to(root)) for p in (root / "sql").rglob("*.sql")}
    not_etl = {"sql/meta/step_keys.sql"}  # written by the sequence itself
    not_etl |= {str(p.relative_to(root)) for p in (root / "sql").rglob("*.sql")
                if p.parent.name == "eval" or p.name.startswith("eval_")}  # trajmodel's eval.duckdb
    for outside in ("sqlshell.py", "orchestration/launch.py"):  # `ngsim sql`; the Prefect server's own database
        not_etl |= {f"sql/{n}.sql" for n in loaded_sql(root / "pipelines" / outside)}
    assert every_sql - not_etl <= set().union(*rel.values())
    # named queries a module loads (sql/queries/) version the steps whose code runs them
    assert {"sql/queries/datasets_present.sql", "sql/queries/ingested_files.sql"} <= rel[INGEST]
    assert {"sql/queries/table_columns.sql", "sql/queries/provenance.sql"} <= rel[PUBLISH]
    for path in sorted({p for files in code.values() for p in files}):
        first = next(i for i, name in enumerate(ALL_STEPS) if path in code[name])
        original = path.read_text()
        _edit(path)
        keys = step_keys(inputs, EtlConfig(), root)
        path.write_text(original)
        changed = [name for name in ALL_STEPS if keys[name] != base[name]]
        assert changed == ALL_STEPS[first:], path.relative_to(root)
    assert step_keys(inputs, EtlConfig(), root) == base


def test_a_changed_raw_file_reruns_everything_but_parses_only_that_file(clean_warehouse, raw_dir, tmp_path, code_root):
    wh = shutil.copytree(clean_warehouse, tmp_path / "wh")
    raw = shutil.copytree(raw_dir, tmp_path / "raw")
    victim = sorted(raw.iterdir())[0]
    lines = victim.read_text().splitlines(keepends=True)
    victim.write_text("".join(lines[: len(lines) // 2]))
    result = run_sequence(raw, wh, EtlConfig(), code_root=code_root)
    assert result.skipped == []
    ingest = {r.stage: r for r in result.steps[0].reports}
    assert ingest[f"ingest:{victim.name}"].rows_in == len(lines) // 2
    unchanged = [n for n, r in ingest.items() if any("unchanged" in k for k in r.notes)]
    assert sorted(unchanged) == sorted(f"ingest:{p.name}" for p in raw.iterdir() if p != victim)


def test_a_second_writer_is_told_another_etl_run_is_in_progress(clean_warehouse, raw_dir, tmp_path, code_root):
    wh = shutil.copytree(clean_warehouse, tmp_path / "wh")
    with Warehouse(wh).lock("ngsim.duckdb", wait=False):
        with pytest.raises(EtlBusy, match="another ETL run is in progress"):
            run_sequence(raw_dir, wh, EtlConfig(), code_root=code_root)
