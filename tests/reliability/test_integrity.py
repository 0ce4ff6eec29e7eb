"""The published warehouse carries its own checksums: `ngsim check` names what is damaged, and the next ETL run
notices the damage before it trusts a skip and rebuilds what was damaged, saying so; the manifest records the
datasets present and where the data came from. No dataset disappears without an error."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import duckdb
import pytest
import typer

import pipelines.integrity
import pipelines.publish
import schemas.warehouse
from pipelines.audit import SuspiciousData
from pipelines.config import EtlConfig
from pipelines.etl import run_sequence
from pipelines.integrity import (
    PUBLISH, SIDECAR, VERIFY_STAGE, DatasetsMissing, check_command, provenance, published_damage, read_sidecar,
    file_sha256, verify_splits, verify_warehouse,
)
from schemas.raw import DATASETS
from schemas.warehouse import SPLITS, Warehouse
from tests.reliability.conftest import tree_hashes


def _parquet(wh):
    folder = Warehouse(wh).current_splits()
    return {k: v for k, v in tree_hashes(folder).items() if k.endswith(".parquet")}


def _flip_byte(path, at):
    data = bytearray(path.read_bytes())
    data[at] ^= 0xFF
    path.write_bytes(bytes(data))


def _delete_dataset_4(wh):  # what `ngsim sql` could do before it was sandboxed
    con = duckdb.connect(str(wh / "ngsim.duckdb"))
    con.execute("delete from raw.trajectories where dataset_id = 4")
    con.close()


def _checksums_a_list(wh, both=False):  # a hand-edited manifest whose field has the wrong type
    folder = Warehouse(wh).current_splits()
    text = json.dumps({"data_version": folder.name, "checksums": [1], "splits": {}})
    (folder / "manifest.json").write_text(text)
    if both:  # the copy kept in manifests/ too: ngsim.duckdb has no manifest left to be checked against
        (Warehouse(wh).manifests_root / f"{folder.name}.json").write_text(text)


DAMAGE = {
    "rows deleted": (_delete_dataset_4, "table raw.trajectories has"),
    "database clobbered": (lambda wh: (wh / "ngsim.duckdb").write_bytes(b"1\n\n\n"), "cannot be opened as a DuckDB"),
    "table altered": (lambda wh: duckdb.connect(str(wh / "ngsim.duckdb")).execute(
        "update staging.trajectories set local_y = local_y + 1 "
        "where vehicle_id = (select min(vehicle_id) from staging.trajectories)").close(), "other contents"),
    "pointer clobbered": (lambda wh: (wh / "splits" / "CURRENT").write_bytes(b"1\n"), "CURRENT"),
    "manifest clobbered": (lambda wh: (Warehouse(wh).current_splits() / "manifest.json").write_text("{"),
                           "manifest.json is damaged"),
    "manifest field of the wrong type": (_checksums_a_list, "manifest.json is damaged: checksums is not an object"),
    "both manifests' field of the wrong type": (lambda wh: _checksums_a_list(wh, both=True),
                                                "manifest.json is damaged: checksums is not an object"),
    "parquet changed": (lambda wh: _flip_byte(Warehouse(wh).current_splits() / "train" / "tracks.parquet", 200),
                        "train/tracks.parquet: its sha256 differs"),
    "parquet removed": (lambda wh: (Warehouse(wh).current_splits() / "test" / "samples.parquet").unlink(),
                        "test/samples.parquet is missing"),
}


def test_the_manifest_records_checksums_datasets_and_provenance(built_warehouse, sim_raw):
    wh = Warehouse(built_warehouse)
    manifest = wh.splits_manifest()
    files = manifest["checksums"]["files"]
    assert len(files) == 9
    for rel, want in files.items():
        assert file_sha256(wh.current_splits() / rel) == want["sha256"]
    assert {"raw.trajectories", "staging.trajectories", "features.neighbour_grid", "splits.vehicles"} <= set(
        manifest["checksums"]["tables"])
    assert [d["id"] for d in manifest["datasets"]] == list(DATASETS)
    prov = manifest["provenance"]
    assert sorted(f["name"] for f in prov["files"]) == sorted(p.name for p in sim_raw.glob("*.txt"))
    for f in prov["files"]:
        assert f["sha256"] == file_sha256(sim_raw / f["name"]) and f["bytes"] == (sim_raw / f["name"]).stat().st_size
    report = verify_warehouse(wh.root)
    assert report.ok, report.problems


def test_ngsim_synth_output_is_recorded_as_simulated_and_edited_files_as_real(sim_output, built_warehouse):
    if not (sim_output / SIDECAR).exists():
        pytest.skip(f"`ngsim synth` does not write {SIDECAR} in this tree yet (issue 10)")
    files = [(p.name, file_sha256(p), p.stat().st_size) for p in sorted(sim_output.glob("*.txt"))]
    prov = provenance(files, read_sidecar(sim_output))
    assert prov["source"] == "simulator", prov
    assert prov["simulator"]["seed"] == 5 and prov["simulator"]["minutes"] == 0.05 and prov["simulator"]["version"]
    # built_warehouse ingested the simulator's files thinned to every 4th vehicle, beside the same sidecar
    published = Warehouse(built_warehouse).splits_manifest()["provenance"]
    assert published["source"] == "real" and published["simulator"] is None


def test_provenance_is_simulator_only_when_every_file_matches_the_sidecar():
    files = [("a.txt", "1" * 64, 10), ("b.txt", "2" * 64, 20)]
    sidecar = {"generator": "ngsim synth", "version": "x", "seed": 3, "minutes": 1.0,
               "files": {"a.txt": "1" * 64, "b.txt": "2" * 64}}
    assert provenance(files, sidecar)["simulator"] == {"seed": 3, "minutes": 1.0, "version": "x"}
    assert provenance(files, {**sidecar, "files": {"a.txt": "1" * 64, "b.txt": "3" * 64}})["source"] == "real"
    assert provenance(files, {**sidecar, "files": {"a.txt": "1" * 64}})["source"] == "real"
    assert provenance(files, None) == {"source": "real", "simulator": None, "files": [
        {"name": "a.txt", "sha256": "1" * 64, "bytes": 10}, {"name": "b.txt", "sha256": "2" * 64, "bytes": 20}]}


@pytest.mark.slow
@pytest.mark.parametrize("damage", list(DAMAGE))
def test_check_names_the_damage_and_the_next_run_rebuilds_it(warehouse_copy, built_warehouse, sim_raw, damage,
                                                              capsys, code_root):
    clean_parquet = _parquet(built_warehouse)
    clean_tables = Warehouse(built_warehouse).splits_manifest()["checksums"]["tables"]
    check_command(warehouse_copy)  # sound: no exit
    harm, needle = DAMAGE[damage]
    harm(warehouse_copy)
    with pytest.raises(typer.Exit):
        check_command(warehouse_copy)
    err = capsys.readouterr().err
    assert "DAMAGED" in err and needle in err, err

    result = run_sequence(sim_raw, warehouse_copy, EtlConfig(), code_root=code_root)
    verify = [r for r in result.reports if r.stage == VERIFY_STAGE]
    assert verify and any(needle in note for note in verify[0].notes), result.reports
    assert "warning: damaged" in capsys.readouterr().out
    assert verify_warehouse(warehouse_copy).ok
    assert _parquet(warehouse_copy) == clean_parquet
    tables = Warehouse(warehouse_copy).splits_manifest()["checksums"]["tables"]
    volatile = "raw.ingest_log"  # it records when and how fast each file was parsed
    assert tables[volatile]["rows"] == clean_tables[volatile]["rows"]
    assert {k: v for k, v in tables.items() if k != volatile} == {
        k: v for k, v in clean_tables.items() if k != volatile}
    again = run_sequence(sim_raw, warehouse_copy, EtlConfig(), code_root=code_root)  # and now every step is trusted again
    assert len(again.skipped) == len(again.steps)


class Killed(BaseException):
    """Stands for a kill -9 between the two renames of a publish."""


@pytest.mark.slow
def test_a_run_stopped_between_the_splits_switch_and_the_database_rename_is_finished_not_rebuilt(
        warehouse_copy, sim_raw, monkeypatch, code_root, tmp_path):
    wh = Warehouse(warehouse_copy)
    old_version = wh.splits_manifest()["data_version"]
    old_db = wh.db_path.read_bytes()
    raw = Path(shutil.copytree(sim_raw, tmp_path / "raw"))  # new data: one vehicle fewer in one file
    edited = raw / DATASETS[4][2]
    lines = edited.read_text().splitlines(keepends=True)
    last = max(int(line.split(None, 1)[0]) for line in lines)
    edited.write_text("".join(line for line in lines if int(line.split(None, 1)[0]) != last))

    def killed(path):
        raise Killed

    monkeypatch.setattr(schemas.warehouse, "checkpoint", killed)  # runs after CURRENT switched, before the rename
    with pytest.raises(Killed):
        run_sequence(raw, warehouse_copy, EtlConfig(), code_root=code_root)
    monkeypatch.undo()
    new_version = wh.splits_manifest()["data_version"]
    assert new_version != old_version and wh.db_path.read_bytes() == old_db  # the window: new splits, old tables

    problems = verify_warehouse(warehouse_copy).problems
    assert problems == [f"{wh.db_path} holds data version {old_version}, the published splits {new_version}: a run "
                        f"was stopped while publishing; `ngsim etl --warehouse {wh.root}` finishes it"]
    assert published_damage(wh) == ([], [])  # the database is sound against its own (kept) manifest

    result = run_sequence(raw, warehouse_copy, EtlConfig(), code_root=code_root)
    assert VERIFY_STAGE not in [s.name for s in result.steps]  # not called damage, not rebuilt from scratch
    reparsed = [r.stage for r in result.reports if r.stage.startswith("ingest:")
                and "unchanged since the last ingest (not parsed again)" not in r.notes]
    assert reparsed == [f"ingest:{edited.name}"]  # built on the previous database: only the new file is parsed
    assert verify_warehouse(warehouse_copy).ok and wh.splits_manifest()["data_version"] == new_version


@pytest.mark.slow
@pytest.mark.parametrize("recorded", ["0" * 64, "../../../../tmp/x", "ffffffffffffffff-not-kept"])
def test_a_made_up_publish_key_does_not_pass_a_tampered_database_off_as_an_interrupted_publish(
        warehouse_copy, recorded):
    """The meta schema is not checksummed: whatever version the database claims, unless its kept manifest has
    table checksums the database is checked against the published manifest, and a changed table is damage."""
    wh = Warehouse(warehouse_copy)
    con = duckdb.connect(str(wh.db_path))
    con.execute("update meta.step_keys set key = ? where step = 'publish splits'", [recorded])
    con.execute("update staging.trajectories set local_y = local_y + 1 "
                "where vehicle_id = (select min(vehicle_id) from staging.trajectories)")
    con.close()
    problems = verify_warehouse(warehouse_copy).problems
    assert not any("stopped while publishing" in p for p in problems), problems
    assert any("other contents" in p for p in problems), problems
    database, _ = published_damage(wh)
    assert any("other contents" in p for p in database), database


@pytest.mark.slow
def test_with_the_pointer_damaged_the_database_is_checked_against_its_own_kept_manifest(
        warehouse_copy, built_warehouse, sim_raw, code_root):
    """splits/CURRENT unreadable and a table altered: the database is checked against the kept manifest of the
    version it records, so the damage is found and rebuilt from the raw files, not republished from."""
    wh = Warehouse(warehouse_copy)
    (wh.splits_root / "CURRENT").write_bytes(b"1\n")
    DAMAGE["table altered"][0](warehouse_copy)
    database, splits = published_damage(wh)
    assert any("other contents" in p for p in database), database
    assert splits and "CURRENT" in splits[0]
    result = run_sequence(sim_raw, warehouse_copy, EtlConfig(), code_root=code_root)
    assert result.skipped == []  # rebuilt from the raw files
    assert verify_warehouse(warehouse_copy).ok and _parquet(warehouse_copy) == _parquet(built_warehouse)


@pytest.mark.slow
def test_a_run_that_would_drop_datasets_stops_unless_allowed(warehouse_copy, sim_raw, tmp_path, code_root):
    before = tree_hashes(warehouse_copy)
    raw = shutil.copytree(sim_raw, tmp_path / "raw")
    (raw / DATASETS[4][2]).unlink()
    with pytest.raises(DatasetsMissing, match=r"would drop dataset\(s\) 4 \(i-80 0400-0415.*--allow-partial"):
        run_sequence(raw, warehouse_copy, EtlConfig(), code_root=code_root)
    assert tree_hashes(warehouse_copy) == before  # nothing published

    only_i80 = tmp_path / "i80"
    only_i80.mkdir()
    for ds in (4, 5, 6):
        shutil.copy(sim_raw / DATASETS[ds][2], only_i80)
    fresh = tmp_path / "fresh"
    with pytest.raises(DatasetsMissing, match=r"would publish 3 of the 6 datasets; missing: 1 \(us-101"):
        run_sequence(only_i80, fresh, EtlConfig(), code_root=code_root)
    result = run_sequence(only_i80, fresh, EtlConfig(allow_partial=True), code_root=code_root)
    present = next(r for r in result.reports if r.stage == "datasets present")
    assert sorted(present.notes) == ["dataset 4 (i-80 0400-0415) rows", "dataset 5 (i-80 0500-0515) rows",
                                     "dataset 6 (i-80 0515-0530) rows", "datasets missing: 1, 2, 3"]
    manifest = Warehouse(fresh).splits_manifest()
    assert [d["id"] for d in manifest["datasets"]] == [4, 5, 6]
    assert any("3 of the 6 datasets" in n for n in verify_warehouse(fresh).notes)


@pytest.mark.slow
def test_strict_refuses_suspicious_raw_data_that_a_default_run_counts(sim_raw, tmp_path, code_root):
    raw = shutil.copytree(sim_raw, tmp_path / "raw")
    victim = raw / DATASETS[2][2]
    lines = victim.read_text().splitlines(keepends=True)
    fields = lines[9].split()
    fields[4] = f"{float(fields[4]) + 2.5:.3f}"  # the same vehicle and frame as line 10, 2.5 ft further right
    victim.write_text("".join(lines) + "  ".join(fields) + "\n")
    where = f"{victim.name}:10"
    with pytest.raises(SuspiciousData, match=r"--strict.*conflicting rows on one .*" + where):
        run_sequence(raw, tmp_path / "strict", EtlConfig(strict=True), code_root=code_root)
    assert not (tmp_path / "strict" / "splits").exists()
    result = run_sequence(raw, tmp_path / "default", EtlConfig(), code_root=code_root)
    audit = next(r for r in result.reports if r.stage == "audit raw data")
    assert any(k.startswith("conflicting rows") and where in k for k in audit.notes), audit.notes
    assert json.loads((Warehouse(tmp_path / "default").current_splits() / "manifest.json").read_text())["datasets"]
    with pytest.raises(SuspiciousData):  # a strict re-run refuses the recorded findings too, even with no change
        run_sequence(raw, tmp_path / "default", EtlConfig(strict=True), code_root=code_root)


def test_a_manifest_without_checksums_still_has_its_files_checked_for_presence(tmp_path):
    """Manifests written before checksums existed record none: verify_splits then checks presence only."""
    folder = tmp_path / "v1"
    for split in SPLITS:
        (folder / split).mkdir(parents=True)
        for name in ("samples.parquet", "tracks.parquet", "vehicles.parquet"):
            (folder / split / name).write_bytes(b"PAR1")
    (folder / "manifest.json").write_text('{"data_version": "v1", "splits": {}}')
    assert verify_splits(folder) == []
    (folder / "test" / "samples.parquet").unlink()
    assert verify_splits(folder) == [f"{folder / 'test' / 'samples.parquet'} is missing"]


UNREADABLE_MANIFEST = {
    "manifest clobbered": lambda wh: (Warehouse(wh).current_splits() / "manifest.json").write_text("{"),
    "split folders deleted": lambda wh: shutil.rmtree(wh / "splits"),
}


@pytest.mark.slow
@pytest.mark.parametrize("unreadable", list(UNREADABLE_MANIFEST))
def test_a_tampered_database_is_found_with_the_published_manifest_unreadable_and_rebuilt(
        warehouse_copy, built_warehouse, sim_raw, code_root, unreadable):
    """The copy of each manifest in manifests/ is the reference when splits/ cannot give one: the altered table
    is damage, so the run rebuilds from the raw files instead of publishing the altered rows as correct."""
    DAMAGE["table altered"][0](warehouse_copy)
    UNREADABLE_MANIFEST[unreadable](warehouse_copy)
    database, _ = published_damage(Warehouse(warehouse_copy))
    assert any("other contents" in p for p in database), database
    result = run_sequence(sim_raw, warehouse_copy, EtlConfig(), code_root=code_root)
    assert result.skipped == []
    assert verify_warehouse(warehouse_copy).ok and _parquet(warehouse_copy) == _parquet(built_warehouse)
    tables = Warehouse(warehouse_copy).splits_manifest()["checksums"]["tables"]
    clean = Warehouse(built_warehouse).splits_manifest()["checksums"]["tables"]
    assert tables["staging.trajectories"] == clean["staging.trajectories"]


@pytest.mark.slow
def test_a_database_with_no_manifest_of_its_version_left_is_rebuilt_not_trusted(warehouse_copy, sim_raw, code_root):
    shutil.rmtree(warehouse_copy / "splits")
    shutil.rmtree(warehouse_copy / "manifests")  # e.g. a warehouse published before the copies were kept
    database, _ = published_damage(Warehouse(warehouse_copy))
    assert database and "no manifest of that version is left" in database[0], database
    result = run_sequence(sim_raw, warehouse_copy, EtlConfig(), code_root=code_root)
    assert result.skipped == [] and verify_warehouse(warehouse_copy).ok


def _staged_copy(wh: Warehouse, marker: str) -> Path:
    staged = wh.build_dir / f"splits-{wh.current_splits().name}"
    shutil.copytree(wh.current_splits(), staged)
    (staged / "marker").write_text(marker)
    return staged


def test_publishing_a_version_again_swaps_the_folders_and_leaves_nothing_behind(warehouse_copy):
    wh = Warehouse(warehouse_copy)
    version = wh.current_splits().name
    wh.publish_splits(_staged_copy(wh, "new"), version)
    assert (wh.current_splits() / "marker").read_text() == "new" and wh.current_splits().name == version
    assert [p.name for p in wh.build_dir.iterdir() if not p.name.endswith(".lock")] == []
    assert json.loads((wh.manifests_root / f"{version}.json").read_text())["data_version"] == version


def test_without_an_atomic_exchange_a_failed_rename_puts_the_old_folder_back(warehouse_copy, monkeypatch):
    wh = Warehouse(warehouse_copy)
    version = wh.current_splits().name
    staged = _staged_copy(wh, "new")
    monkeypatch.setattr(schemas.warehouse, "exchange", lambda a, b: False)
    real = schemas.warehouse.os.replace

    def failing(src, dst):
        if Path(src) == staged:
            raise OSError(5, "Input/output error")
        return real(src, dst)

    monkeypatch.setattr(schemas.warehouse.os, "replace", failing)
    with pytest.raises(OSError):
        wh.publish_splits(staged, version)
    monkeypatch.undo()
    assert wh.current_splits().name == version and not (wh.current_splits() / "marker").exists()
    assert verify_splits(wh.current_splits()) == []
    assert not list(wh.build_dir.glob("*.replaced.*"))


@pytest.mark.slow
def test_split_folders_a_crashed_publish_left_in_build_are_swept(warehouse_copy, sim_raw, code_root):
    wh = Warehouse(warehouse_copy)
    left = wh.build_dir / f"splits-{wh.current_splits().name}.replaced.0123abcd"
    shutil.copytree(wh.current_splits(), left)
    run_sequence(sim_raw, warehouse_copy, EtlConfig(), code_root=code_root)
    assert not left.exists()


def _inodes(folder):
    files = json.loads((folder / "manifest.json").read_bytes())["checksums"]["files"]
    assert len(files) == 9
    return {rel: (folder / rel).stat().st_ino for rel in files}


@pytest.mark.slow
def test_a_rerun_whose_only_damage_is_one_split_file_writes_that_file_alone(warehouse_copy, sim_raw, code_root,
                                                                             monkeypatch):
    """One flipped byte in train/tracks.parquet and a stray file: the re-run writes that one file again (the
    recorded bytes), keeps the other eight files (same inodes) and the manifest (same bytes), and drops the
    stray file; before, every file and the manifest were written again. The re-run's check of the published files
    hashes every file, and the repair that follows links the eight sound ones into the version it publishes
    without hashing them again (before: each was hashed twice, by the check and by the repair)."""
    wh = Warehouse(warehouse_copy)
    folder = wh.current_splits()
    manifest = (folder / "manifest.json").read_bytes()
    before = _inodes(folder)
    _flip_byte(folder / "train" / "tracks.parquet", 200)
    (folder / "val" / "stray.parquet").write_bytes(b"PAR1")
    real, hashed = pipelines.integrity.file_sha256, []

    def counting(path):
        hashed.append(os.stat(path).st_ino)
        return real(path)

    monkeypatch.setattr(pipelines.integrity, "file_sha256", counting)
    result = run_sequence(sim_raw, warehouse_copy, EtlConfig(), code_root=code_root)
    sound = {k: v for k, v in before.items() if k != "train/tracks.parquet"}
    assert {rel: hashed.count(ino) for rel, ino in sound.items()} == {rel: 1 for rel in sound}
    folder = wh.current_splits()
    after = _inodes(folder)
    assert after["train/tracks.parquet"] != before["train/tracks.parquet"]
    assert {k: v for k, v in after.items() if k != "train/tracks.parquet"} == sound
    assert (folder / "manifest.json").read_bytes() == manifest
    assert not (folder / "val" / "stray.parquet").exists()
    assert verify_warehouse(warehouse_copy).ok
    publish = [r for r in result.reports if r.stage == PUBLISH]
    assert "written again: train/tracks.parquet" in publish[0].notes, publish
    assert [p.name for p in wh.build_dir.iterdir() if not p.name.endswith(".lock")] == []


@pytest.mark.slow
def test_a_sound_file_changed_after_the_check_with_its_mtime_set_back_is_written_again(warehouse_copy, sim_raw,
                                                                                       code_root, monkeypatch):
    """The repair takes a file the run's check verified as sound only when nothing changed it since: one byte of
    val/samples.parquet flipped in place after the check, its size kept and its mtime set back, is hashed again
    and written again (review s19 #1: 8aabf9c kept it and reported it kept as published)."""
    wh = Warehouse(warehouse_copy)
    folder = wh.current_splits()
    _flip_byte(folder / "train" / "tracks.parquet", 200)
    victim = folder / "val" / "samples.parquet"
    real = pipelines.integrity.split_repair

    def tamper_then_repair(w, version):
        st = victim.stat()
        _flip_byte(victim, 5000)
        os.utime(victim, ns=(st.st_atime_ns, st.st_mtime_ns))
        return real(w, version)

    monkeypatch.setattr(pipelines.integrity, "split_repair", tamper_then_repair)
    result = run_sequence(sim_raw, warehouse_copy, EtlConfig(), code_root=code_root)
    notes = [r for r in result.reports if r.stage == PUBLISH][0].notes
    assert "written again: val/samples.parquet" in notes and "written again: train/tracks.parquet" in notes, notes
    assert verify_warehouse(warehouse_copy).ok


@pytest.mark.slow
def test_a_repair_shares_no_inode_with_a_file_outside_the_version_folder(warehouse_copy, sim_raw, code_root, tmp_path):
    """train/ a symbolic link to correct copies outside the warehouse, a user's own hard link to test/vehicles.parquet,
    and one flipped byte in val/tracks.parquet: the symlinked folder is damage ("not a folder"), and after the
    re-run train/ is a real folder and no published file shares its inode with a file outside splits/<v>/ (before:
    the repair hard-linked the outside files into the published version)."""
    wh = Warehouse(warehouse_copy)
    folder = wh.current_splits()
    outside = tmp_path / "outside-train"
    shutil.move(folder / "train", outside)
    (folder / "train").symlink_to(outside)
    mine = tmp_path / "my-vehicles.parquet"
    os.link(folder / "test" / "vehicles.parquet", mine)
    assert verify_splits(folder) == [f"{folder / 'train'} is not a folder (a symbolic link)"]
    _flip_byte(folder / "val" / "tracks.parquet", 200)
    result = run_sequence(sim_raw, warehouse_copy, EtlConfig(), code_root=code_root)
    folder = wh.current_splits()
    assert not (folder / "train").is_symlink() and (folder / "train").is_dir()
    outside_inodes = {p.stat().st_ino for p in [*outside.iterdir(), mine]}
    for rel in json.loads((folder / "manifest.json").read_bytes())["checksums"]["files"]:
        st = (folder / rel).stat()
        assert st.st_ino not in outside_inodes and st.st_nlink == 1, rel
    assert verify_warehouse(warehouse_copy).ok
    publish = [r for r in result.reports if r.stage == PUBLISH][0]
    assert {"written again: val/tracks.parquet", "written again: train/samples.parquet"} <= set(publish.notes)
    assert not any(n == "written again: test/vehicles.parquet" for n in publish.notes)  # copied, not rebuilt


@pytest.mark.slow
def test_a_version_folder_that_is_a_symlink_is_published_again_and_the_link_removed_not_followed(
        warehouse_copy, sim_raw, code_root, tmp_path):
    """splits/<v> a symbolic link to a copy outside the warehouse: damage ("not a folder"); the re-run publishes
    the version as a real folder, removes the link without touching the outside copy, and leaves nothing in
    .build/, so a later repair works (before: the link was swapped into .build/ and the next repair stopped with
    "Cannot call rmtree on a symbolic link")."""
    wh = Warehouse(warehouse_copy)
    folder = wh.current_splits()
    outside = tmp_path / "outside-version"
    shutil.move(folder, outside)
    folder.symlink_to(outside)
    assert verify_splits(folder) == [f"{folder} is not a folder (a symbolic link)"]
    kept = tree_hashes(outside)
    run_sequence(sim_raw, warehouse_copy, EtlConfig(), code_root=code_root)
    assert not folder.is_symlink() and verify_warehouse(warehouse_copy).ok
    assert tree_hashes(outside) == kept
    assert [p.name for p in wh.build_dir.iterdir() if not p.name.endswith(".lock")] == []
    _flip_byte(folder / "val" / "tracks.parquet", 200)
    run_sequence(sim_raw, warehouse_copy, EtlConfig(), code_root=code_root)
    assert verify_warehouse(warehouse_copy).ok


@pytest.mark.slow
def test_a_file_written_again_that_is_not_the_recorded_one_has_the_version_published_whole(
        warehouse_copy, built_warehouse, sim_raw, code_root, monkeypatch):
    """When the file written again differs from the manifest's checksum (here: other row groups), nothing of
    that repair is published: every file is written again under a new manifest, and the warehouse verifies."""
    wh = Warehouse(warehouse_copy)
    created = wh.splits_manifest()["created_utc"]
    (wh.current_splits() / "test" / "samples.parquet").unlink()
    monkeypatch.setattr(pipelines.publish, "ROW_GROUP_ROWS", 64)
    result = run_sequence(sim_raw, warehouse_copy, EtlConfig(), code_root=code_root)
    publish = [r for r in result.reports if r.stage == PUBLISH][0]
    assert not any(note.startswith("written again") for note in publish.notes)
    assert wh.splits_manifest()["created_utc"] != created
    assert verify_warehouse(warehouse_copy).ok
