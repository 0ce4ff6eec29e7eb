-- raw.rejects: one row per field (or per line, for a wrong field count or bad bytes) that could not be typed;
-- 1-based physical lines. Written by pipelines/ingest.py; guarded by schemas/raw.py RawReject
-- (REJECT_COLUMNS must match, tests/ingest/test_schemas.py).

create schema if not exists raw;

create table raw.rejects (
    source_file varchar,
    line_number integer,
    column_name varchar, -- source spelling of the column, or '(line)' / '(field N)' for a field count
    value       varchar, -- the offending text, NULL when the field is missing
    reason      varchar, -- what was found and what was expected
    line        varchar  -- the line as read (first 300 characters)
);
