-- eval.runs: one row per training run (trajmodel/runs.py documents the columns). Created in the eval schema of
-- WAREHOUSE/eval.duckdb (the connection's default schema); columns added after the first release are added by
-- trajmodel.runs.RUNS_ADDED to an older file on its next write.

create table if not exists runs (
    run_id varchar primary key, model varchar not null, protocol varchar not null, data_version varchar,
    data_source varchar, status varchar not null, epochs integer, epochs_done integer, n_params bigint,
    config varchar, created_utc timestamp, finished_utc timestamp, train_seconds double,
    final_train_loss double, final_val_loss double, device varchar, stop_reason varchar, best_val_loss double,
    best_step bigint
)
