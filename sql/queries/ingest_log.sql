-- Every row of raw.ingest_log: one per raw file ingested.
select * from raw.ingest_log
