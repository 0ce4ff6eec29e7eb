-- eval.results: one row per (evaluation, step): RMSE in metres (and feet), NLL where the model is
-- probabilistic, the samples counted (trajmodel/runs.py documents the columns).

create table if not exists results (
    eval_id varchar not null, run_id varchar not null, model varchar not null, split varchar not null,
    protocol varchar not null, step integer not null, horizon_s double not null, rmse_m double, rmse_ft double,
    nll double, count bigint not null, n_samples bigint, data_version varchar, data_source varchar,
    evaluated_utc timestamp not null
)
