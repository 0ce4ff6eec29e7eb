"""Training runs and evaluation results: ``warehouse/models/<run id>/`` and the ``eval`` schema of eval.duckdb.

``eval.runs``: one row per training run (run_id, model, protocol, data_version, data_source (see
:func:`data_source`), status 'running' | 'finished' | 'failed', epochs, epochs_done, n_params, config JSON,
created_utc, finished_utc, train_seconds, final_train_loss and final_val_loss in ft^2 (MSE) or NLL units, device,
stop_reason 'early_stop' | 'budget' | 'max_epochs' | 'failed', best_val_loss, best_step).
``eval.results``: one row per (evaluation, step): eval_id, run_id, model, split, protocol, step (1-based),
horizon_s, rmse_m, rmse_ft, nll (NULL where the model is not probabilistic), count (samples having the step),
n_samples, data_version, data_source, evaluated_utc.
eval.duckdb is only written through ``Warehouse.building("eval.duckdb", wait=True)`` (copy, modify, atomic publish).
"""

from __future__ import annotations

import json
import uuid
from datetime import datetime, timezone
from pathlib import Path

import duckdb

from schemas.warehouse import Warehouse, WarehouseError

SQL_DIR = Path(__file__).resolve().parents[1] / "sql"
"""The project's SQL files: the repository's sql/ (a clone, an editable install), or the copy a wheel installs
beside the packages (pyproject's force-include). trajmodel reads them itself: it imports nothing of pipelines."""

# columns added after the first release: an eval.duckdb written before them gets them (NULL) on its next write
RUNS_ADDED = {"stop_reason": "varchar", "best_val_loss": "double", "best_step": "bigint"}
RUN_FIELDS = [
    "run_id", "model", "protocol", "data_version", "data_source", "status", "epochs", "epochs_done", "n_params",
    "config", "created_utc", "finished_utc", "train_seconds", "final_train_loss", "final_val_loss", "device",
    "stop_reason", "best_val_loss", "best_step",
]
RESULT_FIELDS = [
    "eval_id", "run_id", "model", "split", "protocol", "step", "horizon_s", "rmse_m", "rmse_ft", "nll", "count",
    "n_samples", "data_version", "data_source", "evaluated_utc",
]


class RunNotFound(WarehouseError):
    pass


def sql_text(name: str) -> str:
    """The text of ``sql/<name>.sql``: ``eval/<table>`` (its DDL) or ``queries/eval_<query>`` (a named query)."""
    return (SQL_DIR / f"{name}.sql").read_text()


def utc_now() -> datetime:
    return datetime.now(timezone.utc).replace(tzinfo=None)


def new_run_id(model: str) -> str:
    return f"{model}-{utc_now():%Y%m%dT%H%M%S}-{uuid.uuid4().hex[:6]}"


def run_dir(warehouse_dir: Path, run_id: str) -> Path:
    return Warehouse(warehouse_dir).models_dir / run_id


NO_PROVENANCE = "unknown (no provenance in manifest)"


def _short_sha(sha) -> str:
    return str(sha)[:12] if sha else "?"


def data_source(manifest: dict) -> str:
    """One line saying where the split's data came from, from the manifest's ``provenance`` record (written by
    the publisher: ``{"source": "simulator" | "real", "simulator": {"seed", "minutes", "version"} | None,
    "files": [{"name", "sha256", "bytes"}]}``): "simulator <version>, seed S, M min per file" or "real NGSIM,
    N files (name sha256[:12], ...)"; :data:`NO_PROVENANCE` for warehouses published before the record existed."""
    prov = manifest.get("provenance")
    if not isinstance(prov, dict):
        return NO_PROVENANCE
    files = prov.get("files") or []
    if prov.get("source") == "simulator":
        sim = prov.get("simulator") or {}
        return f"simulator {sim.get('version', '?')}, seed {sim.get('seed', '?')}, {sim.get('minutes', '?')} min per file"
    if prov.get("source") == "real":
        names = ", ".join(f"{f.get('name', '?')} sha256 {_short_sha(f.get('sha256'))}" for f in files)
        return f"real NGSIM, {len(files)} file(s): {names}" if files else "real NGSIM (no files listed)"
    return f"unknown (provenance source {prov.get('source')!r})"


def provenance_files(manifest: dict) -> list[dict]:
    """The raw files of the manifest's provenance record (name, sha256, bytes); [] without one."""
    prov = manifest.get("provenance")
    return list(prov.get("files") or []) if isinstance(prov, dict) else []


def _connect(path: Path, read_only: bool = False) -> duckdb.DuckDBPyConnection:
    """A connection whose default schema is ``eval`` of the file (the file is named eval.duckdb, so its catalog
    is also called ``eval`` and an unqualified ``eval.runs`` would be ambiguous)."""
    con = duckdb.connect(str(path), read_only=read_only)
    db = con.execute("select current_database()").fetchall()[0][0]
    if not read_only:
        con.execute(f'create schema if not exists "{db}".eval')
    if con.execute(sql_text("queries/eval_has_schema"), {"db": db}).fetchall()[0][0]:
        con.execute(f'use "{db}".eval')
    return con


def _ensure(con: duckdb.DuckDBPyConnection) -> None:
    con.execute(sql_text("eval/runs"))
    for col, typ in RUNS_ADDED.items():
        con.execute(f"alter table runs add column if not exists {col} {typ}")
    con.execute(sql_text("eval/results"))


def upsert_run(warehouse_dir: Path, row: dict) -> None:
    """Writes (or replaces) the eval.runs row of ``row['run_id']``."""
    values = [row.get(f) for f in RUN_FIELDS]
    with Warehouse(warehouse_dir).building("eval.duckdb", wait=True) as db:
        con = _connect(db)
        try:
            _ensure(con)
            con.execute("delete from runs where run_id = ?", [row["run_id"]])
            con.execute(f"insert into runs ({', '.join(RUN_FIELDS)}) values ({', '.join('?' * len(RUN_FIELDS))})", values)
        finally:
            con.close()


def append_results(warehouse_dir: Path, rows: list[dict]) -> None:
    with Warehouse(warehouse_dir).building("eval.duckdb", wait=True) as db:
        con = _connect(db)
        try:
            _ensure(con)
            con.executemany(
                f"insert into results ({', '.join(RESULT_FIELDS)}) values ({', '.join('?' * len(RESULT_FIELDS))})",
                [[r.get(f) for f in RESULT_FIELDS] for r in rows],
            )
        finally:
            con.close()


def _query(warehouse_dir: Path, name: str, params: dict | None = None) -> list[dict]:
    """The rows (dicts) of the named query ``sql/queries/eval_<name>.sql``; [] before eval.duckdb has both tables."""
    wh = Warehouse(warehouse_dir)
    if not wh.eval_db_path.exists():
        return []
    con = _connect(wh.require("eval.duckdb"), read_only=True)
    try:
        tables = {r[0] for r in con.execute(sql_text("queries/eval_tables")).fetchall()}
        if not {"runs", "results"} <= tables:
            return []
        cur = con.execute(sql_text(f"queries/eval_{name}"), params or {})
        cols = [d[0] for d in cur.description]
        return [dict(zip(cols, r)) for r in cur.fetchall()]
    finally:
        con.close()


def get_run(warehouse_dir: Path, run_id: str) -> dict:
    rows = _query(warehouse_dir, "run", {"run_id": run_id})
    if not rows:
        raise RunNotFound(
            f"run {run_id!r} is not in {Warehouse(warehouse_dir).eval_db_path} (eval.runs); "
            f"list runs with `trajmodel runs --warehouse {warehouse_dir}`"
        )
    row = rows[0]
    row["config"] = json.loads(row["config"]) if row["config"] else {}
    return row


def all_runs(warehouse_dir: Path) -> list[dict]:
    return _query(warehouse_dir, "all_runs")


def latest_runs(warehouse_dir: Path) -> list[dict]:
    """The latest finished run of each model name: dicts with run_id, model, protocol, data_version,
    data_source, epochs_done, n_params, created_utc, finished_utc, final_val_loss, ..., and recorded_rmse_m: the
    last-step RMSE (m) of the run's first evaluation on test (None before one)."""
    return _query(warehouse_dir, "latest_runs")


def latest_results(warehouse_dir: Path, split: str = "test") -> list[dict]:
    """Rows of eval.results of the latest evaluation of every run on ``split`` (one row per step)."""
    return _query(warehouse_dir, "latest_results", {"split": split})
