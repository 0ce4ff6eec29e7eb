-- meta.step_keys: one row per ETL step that completed in this warehouse file: its key (a SHA-256 of its
-- inputs, code and options, see pipelines/etl.py), the tables it wrote (a JSON list) and its stage reports
-- (JSON). Written in the same DuckDB file as those tables, so it is published or lost together with them.

create schema if not exists meta;

create table if not exists meta.step_keys (
    step varchar primary key,
    key varchar,
    tables varchar,
    reports varchar,
    recorded_utc timestamptz
)
