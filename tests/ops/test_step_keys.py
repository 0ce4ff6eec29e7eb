"""Skipping unchanged steps: keyed on the raw files' hashes, the step's code and options, recorded inside the
warehouse (so a deleted warehouse or split folder is rebuilt, never wrongly skipped)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from pipelines.config import EtlConfig
from pipelines.etl import INGEST, PUBLISH, EtlBusy, run_sequence, step_code, step_keys
from pipelines.integrity import VERIFY_STAGE, verify_warehouse
from pipelines.stages import STAGES
from pipelines.versions import SqlNameError, loaded_sql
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


def _flip_byte(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))


SPLIT_DAMAGE = {
    "split folders deleted": lambda wh: shutil.rmtree(wh / "splits"),
    "a Parquet file changed": lambda wh: _flip_byte(Warehouse(wh).current_splits() / "train" / "tracks.parquet"),
    "a Parquet file removed": lambda wh: (Warehouse(wh).current_splits() / "val" / "samples.parquet").unlink(),
    "the manifest removed": lambda wh: (Warehouse(wh).current_splits() / "manifest.json").unlink(),
}


@pytest.mark.parametrize("damage", list(SPLIT_DAMAGE))
def test_damaged_splits_are_written_again_without_copying_or_renaming_the_database(
        clean_warehouse, raw_dir, tmp_path, code_root, damage):
    wh = shutil.copytree(clean_warehouse, tmp_path / "wh")
    db = wh / "ngsim.duckdb"
    before, content = db.stat(), db.read_bytes()
    SPLIT_DAMAGE[damage](wh)
    result = run_sequence(raw_dir, wh, EtlConfig(), code_root=code_root)
    assert [s.name for s in result.steps] == [VERIFY_STAGE, *ALL_STEPS]
    assert result.skipped == ALL_STEPS[:-1]  # only the splits are written again
    after = db.stat()
    assert (after.st_ino, after.st_mtime_ns) == (before.st_ino, before.st_mtime_ns) and db.read_bytes() == content
    assert verify_warehouse(wh).ok
    assert split_contents(wh) == split_contents(clean_warehouse)
    manifest, clean = Warehouse(wh).splits_manifest(), Warehouse(clean_warehouse).splits_manifest()
    assert manifest["data_version"] == clean["data_version"]
    assert manifest["checksums"] == clean["checksums"]
    assert sorted(p.name for p in (wh / "splits").iterdir()) == sorted(
        p.name for p in (clean_warehouse / "splits").iterdir())
    assert [p.name for p in (wh / ".build").iterdir() if not p.name.endswith(".lock")] == []
    again = run_sequence(raw_dir, wh, EtlConfig(), code_root=code_root)
    assert again.skipped == ALL_STEPS


def test_splits_of_another_version_are_replaced_by_the_databases_own(clean_warehouse, raw_dir, tmp_path, code_root):
    """CURRENT names a kept, sound split version other than the one ngsim.duckdb records (a publish stopped
    between its two renames, then the raw files put back): the run publishes the database's version again,
    from the database, instead of reporting the other version's splits as unchanged."""
    wh = shutil.copytree(clean_warehouse, tmp_path / "wh")
    own = Warehouse(wh).current_splits()
    other = own.with_name("0" * 16)
    shutil.copytree(own, other)
    manifest = json.loads((other / "manifest.json").read_text())
    manifest["data_version"] = other.name
    (other / "manifest.json").write_text(json.dumps(manifest))
    (wh / "splits" / "CURRENT").write_text(other.name + "\n")
    before = (wh / "ngsim.duckdb").stat()
    result = run_sequence(raw_dir, wh, EtlConfig(), code_root=code_root)
    assert result.skipped == ALL_STEPS[:-1]
    assert Warehouse(wh).current_splits() == own and verify_warehouse(wh).ok
    after = (wh / "ngsim.duckdb").stat()
    assert (after.st_ino, after.st_mtime_ns) == (before.st_ino, before.st_mtime_ns)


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


PLANTED = {
    "a name built at run time": ('def planted(table):\n    return sql_text(f"raw/{table}")\n', 2),
    "a parameter": ("def planted(name):\n    return sql_text(name)\n", 2),
    "the loader passed as a value": ('NAMES = ("raw/rejects",)\n\n\ndef planted():\n    return [*map(sql_text, NAMES)]\n', 5),
    "the loader under another name": ("from pipelines.versions import sql_text as load\n", 1),
    "an index past the tuple": ('PLANTED = ("raw/rejects",)\n\n\ndef planted():\n    return sql_text(PLANTED[1])\n', 5),
    # review item 6: each of these used to be read as loading raw/rejects alone
    "a loop variable reassigned in the body": (
        'PLANTED = ("raw/rejects",)\n\n\ndef planted():\n    for name in PLANTED:\n        name = "raw/" + name\n'
        '        sql_text(name)\n', 7),
    "a tuple rebound by global in a function": (
        'PLANTED = ("raw/rejects",)\n\n\ndef rebind():\n    global PLANTED\n    PLANTED = ("raw/trajectories",)\n\n\n'
        'def planted():\n    return sql_text(PLANTED[0])\n', 10),
    "a tuple extended by +=": (
        'PLANTED = ("raw/rejects",)\nPLANTED += ("raw/trajectories",)\n\n\ndef planted():\n    for name in PLANTED:\n'
        '        sql_text(name)\n', 7),
    "a parameter shadowing the tuple": (
        'PLANTED = ("raw/rejects",)\n\n\ndef planted(PLANTED):\n    return sql_text(PLANTED[0])\n', 5),
    "the loader looked up by its name": (
        'import pipelines.versions\n\n\ndef planted():\n    return getattr(pipelines.versions, "sql_text")("raw/rejects")\n', 5),
    "the loader's name rebound": ('def sql_text(name):\n    return name\n', 1),
    # review s18 item 5: each of these used to be read as loading raw/rejects alone
    "a tuple rebound through globals()": (
        'PLANTED = ("raw/rejects",)\n\n\ndef rebind():\n    globals()["PLANTED"] = ("raw/trajectories",)\n', 5),
    "a tuple rebound by setattr on the module": (
        'import sys\nPLANTED = ("raw/rejects",)\nsetattr(sys.modules[__name__], "PLANTED", ("raw/trajectories",))\n', 3),
    "a star import": ('from pipelines.config import *\n', 1),
    "a loop variable bound again in its function": (
        'PLANTED = ("raw/rejects",)\n\n\ndef planted(name):\n    for name in PLANTED:\n        sql_text(name)\n', 6),
}


@pytest.mark.parametrize("planted", list(PLANTED))
def test_a_sql_text_call_whose_file_the_source_does_not_name_stops_the_key_derivation(tmp_path, planted):
    root = tmp_path / "code"
    for folder in ("pipelines", "schemas", "sql"):
        shutil.copytree(REPO / folder, root / folder, ignore=shutil.ignore_patterns("__pycache__"))
    module = root / "pipelines" / "stages" / "s4_splits_vehicles.py"
    source, line = PLANTED[planted]
    lines = len(module.read_text().splitlines())
    module.write_text(module.read_text() + "\n" + source)
    with pytest.raises(SqlNameError, match=rf"s4_splits_vehicles.py:{lines + 1 + line}: "):
        step_keys([["trajectories-0750am-0805am.txt", "0" * 64]], EtlConfig(), root)


def test_the_names_sql_text_takes_are_read_from_the_source_and_every_module_spells_them_out(tmp_path):
    module = tmp_path / "m.py"
    module.write_text('SQL = ("a/one", "a/two")\nMORE: tuple[str, ...] = ("b/three",)\nTABLES = {"x": 1, "y": 2}\n\n\n'
                      'def f():\n    sql_text("c/four")\n    sql_text(SQL[1])\n'
                      '    for name in MORE:\n        sql_text(name)\n'
                      '    for table, sql in zip(TABLES, SQL):\n        versions.sql_text(sql)\n')
    assert loaded_sql(module) == {"c/four", "a/two", "b/three", "a/one"}
    # the same name bound in another scope does not count (review s18 item 5: these were refused)
    module.write_text('A = ("a/one",)\nB = ("b/two",)\n\n\ndef f():\n    for name in A:\n        sql_text(name)\n\n\n'
                      'def g(name):\n    for name2 in B:\n        sql_text(name2)\n    return name\n\n\n'
                      'def h():\n    for name in B:\n        sql_text(name)\n    raise ValueError("sql_text takes a name")\n')
    assert loaded_sql(module) == {"a/one", "b/two"}
    module.write_text('A = ("a/one",)\n\n\ndef f(name):\n    for name in A:\n        sql_text(name)\n')
    with pytest.raises(SqlNameError, match=r"m.py:6: sql_text\(name\): .* \(name is bound 2 times in its scope: lines 4, 5\)"):
        loaded_sql(module)
    for path in sorted((REPO / "pipelines").rglob("*.py")) + sorted((REPO / "schemas").rglob("*.py")):
        loaded_sql(path)  # SqlNameError, naming the file and line, for a call whose file name cannot be read
