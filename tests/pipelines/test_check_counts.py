"""`ngsim check` on a real warehouse compares its published sample counts with the CS-LSTM preprocessing's
5,922,867 / 859,769 / 1,505,756 and says which way each differs; a simulated one is told apart by the manifest's
provenance and not compared."""

from __future__ import annotations

import shutil

import pytest
from typer.testing import CliRunner

from pipelines import integrity
from pipelines.cli import app
from schemas.warehouse import Warehouse


@pytest.fixture(scope="module")
def warehouses(tmp_path_factory):
    """(simulated, real) warehouses built by the real ETL: the simulator's own files (provenance 'simulator'),
    and the same files with one line dropped from each, so that no sidecar vouches for them ('real')."""
    from pipelines.etl import run_etl
    from pipelines.synth import write_dataset

    root = tmp_path_factory.mktemp("check")
    sim_raw = root / "sim-raw"
    write_dataset(sim_raw, seed=5, minutes=0.05)
    real_raw = root / "real-raw"
    real_raw.mkdir()
    for src in sorted(sim_raw.iterdir()):
        if src.suffix == ".txt":
            lines = src.read_text().splitlines(keepends=True)
            (real_raw / src.name).write_text("".join(lines[:-1]))
    shutil.copy(sim_raw / integrity.SIDECAR, real_raw / integrity.SIDECAR)
    out = []
    for name, raw in (("sim", sim_raw), ("real", real_raw)):
        run_etl(raw, root / name)
        out.append(root / name)
    return out


def check(wh, *args):
    return CliRunner().invoke(app, ["check", "--warehouse", str(wh), *args])


@pytest.mark.slow
def test_a_real_warehouse_is_compared_with_the_published_counts(warehouses, monkeypatch):
    sim, real = warehouses
    manifest = Warehouse(real).splits_manifest()
    assert manifest["provenance"]["source"] == "real"
    counts = {s: manifest["splits"][s]["samples"] for s in ("train", "val", "test")}

    res = check(real)  # a small warehouse: every count far below the published ones, still sound (exit 0)
    assert res.exit_code == 0, res.output
    for split, want in integrity.PUBLISHED_SAMPLES.items():
        assert f"DIFFERS: {split}: {counts[split]:,} samples, {want - counts[split]:,} fewer than the published " \
               f"{want:,}" in res.stderr, res.stderr
    assert check(real, "--require-published").exit_code == 1

    # the counts it would have if it were the benchmark: matched; one more train sample: "more"
    monkeypatch.setattr(integrity, "PUBLISHED_SAMPLES", {**counts, "train": counts["train"] - 1})
    res = check(real, "--require-published")
    assert res.exit_code == 1
    assert f"DIFFERS: train: {counts['train']:,} samples, 1 more than the published {counts['train'] - 1:,} " \
           "(+" in res.stderr
    assert f"ok: val: {counts['val']:,} samples, as published for the FHWA files" in res.stdout
    monkeypatch.setattr(integrity, "PUBLISHED_SAMPLES", counts)
    res = check(real, "--require-published")
    assert res.exit_code == 0, res.output
    assert "matches its manifest and the published sample counts" in res.stdout


@pytest.mark.slow
def test_a_simulated_warehouse_is_not_compared(warehouses):
    sim, _ = warehouses
    assert Warehouse(sim).splits_manifest()["provenance"]["source"] == "simulator"
    res = check(sim)
    assert res.exit_code == 0, res.output
    assert "sample counts not compared with the published FHWA ones (train 5,922,867, val 859,769, test " \
           "1,505,756): the data are simulated" in res.stdout
    assert "DIFFERS" not in res.output
    res = check(sim, "--require-published")
    assert res.exit_code == 1 and "were not compared" in res.stderr
