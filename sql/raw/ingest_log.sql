-- raw.ingest_log: one row per file now in the raw folder, from its latest ingest: sha256, layout, parser
-- version and rows read / rejected / skipped / loaded. Written by pipelines/ingest.py; guarded by
-- schemas/raw.py IngestLog (INGEST_LOG_COLUMNS must match, tests/ingest/test_schemas.py).

create schema if not exists raw;

create table raw.ingest_log (
    source_file       varchar,
    sha256            varchar,
    size_bytes        bigint,
    layout            varchar,   -- a key of LAYOUTS
    ingest_version    varchar,   -- hash of the parser code; a file parsed by other code is parsed again
    rows_read         bigint,    -- data lines (blank lines and the header excluded)
    rows_rejected     bigint,    -- lines with at least one reject
    rows_skipped      bigint,    -- rows of non-freeway locations (combined CSV)
    rows_loaded       bigint,    -- rows in raw.trajectories = read - rejected - skipped
    skipped_locations varchar,   -- e.g. 'lankershim:123,peachtree:10000'; '' when none
    dataset_ids       varchar,   -- e.g. '1' (FHWA) or '1,2,3,4,5,6' (combined); '' when none
    duration_s        double,    -- parse time, s
    ingested_at       timestamp  -- UTC
);
