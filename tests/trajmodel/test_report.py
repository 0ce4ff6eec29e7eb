"""`trajmodel report`: the page is written whole, self-contained (no network reference, images as data: URIs),
says which sections have no data yet, escapes hostile names, and (slow) opens in headless Chromium with every
image decoded, a row for every evaluated model and no console error; a screenshot is kept in the test's tmp dir."""

from __future__ import annotations

import base64
import json
import re
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from trajmodel.cli import app
from trajmodel.data import open_split
from trajmodel.report import build_report, pick_scenes
from trajmodel.runs import latest_runs, upsert_run

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver")


def _external_refs(page: str) -> list[str]:
    """src/href values that would need the network or another file (anything but data: URIs and #anchors)."""
    return [v for v in re.findall(r"""(?:src|href)\s*=\s*['"]([^'"]*)['"]""", page)
            if not (v.startswith("data:") or v.startswith("#"))]


def test_report_without_runs_says_what_is_missing(sim_warehouse):
    path = build_report(sim_warehouse, "cpu")
    assert path == sim_warehouse / "reports" / "index.html"
    page = path.read_text()
    assert page.startswith("<!DOCTYPE html>") and page.endswith("</html>")
    assert _external_refs(page) == [] and "<script" not in page
    assert "No data yet: no evaluated run on test" in page
    assert "No data yet: no per-maneuver breakdown; run `trajmodel benchmark" in page
    assert "No data yet: no training curves" in page
    assert "No data yet: no model predictions" in page
    assert page.count("published, real NGSIM") == 5  # the five STA-LSTM table rows, marked
    # the gallery still draws the scenes (history, truth, neighbours) without a model
    assert page.count('alt="scene ') == len(pick_scenes(open_split(sim_warehouse, "test")[0])) >= 3
    for src in re.findall(r'src="data:image/png;base64,([^"]+)"', page):
        assert base64.b64decode(src)[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list((sim_warehouse / "reports").glob(".*tmp"))


def test_report_shows_the_manifest_provenance(sim_warehouse):
    """The provenance block as the publisher builds it (pipelines.integrity.provenance) for real FHWA files."""
    from pipelines.integrity import provenance
    from schemas.warehouse import Warehouse

    manifest_path = Warehouse(sim_warehouse).current_splits() / "manifest.json"
    manifest = json.loads(manifest_path.read_text())
    manifest["provenance"] = provenance([("trajectories-0400-0415.txt", "a1" * 32, 179_300_362)], None)
    manifest_path.write_text(json.dumps(manifest))
    page = build_report(sim_warehouse, "cpu").read_text()
    assert "real NGSIM, 1 file(s): trajectories-0400-0415.txt" in page
    assert "<td>trajectories-0400-0415.txt</td><td class='num'>179,300,362</td>" in page
    assert "no &#x27;provenance&#x27; record" not in page


def test_report_escapes_names_from_the_database(sim_warehouse):
    upsert_run(sim_warehouse, {"run_id": "<img src=x onerror=alert(1)>", "model": "cv<script>", "protocol": "sta",
                               "status": "finished", "epochs": 0, "epochs_done": 0, "n_params": 0})
    res = CliRunner().invoke(app, ["report", "--warehouse", str(sim_warehouse), "--device", "cpu"])
    assert res.exit_code == 0, res.output
    page = (sim_warehouse / "reports" / "index.html").read_text()
    assert "<script>" not in page and "<img src=x" not in page and "cv&lt;script&gt;" in page


def test_report_of_a_missing_warehouse_is_a_clear_error(tmp_path):
    res = CliRunner().invoke(app, ["report", "--warehouse", str(tmp_path / "nope")])
    assert res.exit_code == 1 and "does not exist" in res.output and "Traceback" not in res.output


def _open_in_chromium(page: Path, screenshot: Path) -> dict:
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--window-size=1280,2000"):
        opts.add_argument(arg)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)
    try:
        driver.get(page.resolve().as_uri())
        state = driver.execute_script(
            "return {images: Array.from(document.images).map(i => [i.alt, i.complete, i.naturalWidth]),"
            " models: Array.from(document.querySelectorAll('#comparison-sta tr[data-model]')).map(r => r.dataset.model),"
            " benchmark_models: Array.from(document.querySelectorAll('#comparison-sta tr[data-benchmark-model]'))"
            ".map(r => r.dataset.benchmarkModel),"
            " resources: performance.getEntriesByType('resource').map(e => e.name)}")
        state["console"] = [e for e in driver.get_log("browser") if e["level"] in ("SEVERE", "WARNING")]
        driver.save_screenshot(str(screenshot))
    finally:
        driver.quit()
    return state


@pytest.mark.slow
@pytest.mark.skipif(not (CHROMIUM and CHROMEDRIVER), reason="needs Debian's chromium and chromium-driver")
def test_report_in_headless_chromium(sim_warehouse, tmp_path):
    runner = CliRunner()
    res = runner.invoke(app, ["train-all", "--warehouse", str(sim_warehouse), "--models", "physics-notebook",
                              "--no-progress"])  # the feet row; nothing to train
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["benchmark", "--warehouse", str(sim_warehouse), "--models", "cv,sta-lstm", "--seeds", "1",
                              "--budget", "0.05", "--n-boot", "100", "--no-progress"])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["report", "--warehouse", str(sim_warehouse), "--device", "cpu"])
    assert res.exit_code == 0, res.output
    page = sim_warehouse / "reports" / "index.html"
    text = page.read_text()
    assert _external_refs(text) == []
    shot = tmp_path / "report.png"
    state = _open_in_chromium(page, shot)
    assert len(state["images"]) >= 5  # RMSE plot, 3 scenes (the fixture has no braking sample), attention
    assert all(complete and width > 0 for _, complete, width in state["images"]), state["images"]
    assert sorted(state["models"]) == sorted(r["model"] for r in latest_runs(sim_warehouse))
    assert state["console"] == [], state["console"]
    assert state["resources"] == []  # nothing fetched: every asset is inline
    assert shot.stat().st_size > 10_000
    for section in ("provenance", "comparison-sta", "rmse-sta", "maneuvers", "curves", "gallery", "attention"):
        assert f"id='{section}'" in text
    assert 'alt="spatial attention sta-lstm' in text and 'alt="scene keep lane"' in text
    # the benchmark's sections: one row per model with intervals, the per-group table, the paired differences
    assert sorted(state["benchmark_models"]) == ["cv", "sta-lstm"]
    assert text.count("data-maneuver-model='cv'") == 5  # all, keep lane, left, right, braking
    assert "id='differences'" in text and "significant" in text
    assert "No data yet: no per-maneuver" not in text
    curves = list((sim_warehouse / "models").glob("*/metrics.csv"))  # written by trainings that log curves
    assert ('alt="training curves ' in text) == bool(curves)
    assert ("No data yet: no training curves" in text) == (not curves)
    print(json.dumps({"screenshot": str(shot)}))
